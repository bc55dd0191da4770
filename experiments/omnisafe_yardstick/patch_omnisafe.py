"""Make an installed OmniSafe 0.5.0 importable without safety-gymnasium.

OmniSafe's `omnisafe/envs/__init__.py` imports its Safety-Gymnasium adapters
unconditionally; safety-gymnasium 1.0.0 does not import on Python 3.11 and
this yardstick does not use it (the environment is a custom CMDP). The patch
wraps those two imports so that a missing or broken safety-gymnasium leaves
them out. Idempotent; prints what it did. Run with the venv's python:

    venv/bin/python experiments/omnisafe_yardstick/patch_omnisafe.py
"""

import importlib.util
import pathlib
import sys

MARK = "# patched by nlbac experiments/omnisafe_yardstick/patch_omnisafe.py"
IMPORTS = (
    "from omnisafe.envs.safety_gymnasium_env import SafetyGymnasiumEnv\n",
    "from omnisafe.envs.safety_gymnasium_modelbased import SafetyGymnasiumModelBased\n",
)


def main() -> int:
    spec = importlib.util.find_spec("omnisafe")
    if spec is None or spec.origin is None:
        print("omnisafe is not installed in this interpreter", file=sys.stderr)
        return 1
    init = pathlib.Path(spec.origin).parent / "envs" / "__init__.py"
    text = init.read_text()
    if MARK in text:
        print(f"{init}: already patched")
        return 0
    for line in IMPORTS:
        if line not in text:
            print(f"{init}: expected line not found: {line.strip()}", file=sys.stderr)
            return 1
        guarded = f"try:  {MARK}\n    {line}except Exception:  # safety-gymnasium missing or broken\n    pass\n"
        text = text.replace(line, guarded)
    init.write_text(text)
    print(f"{init}: patched")
    return 0


if __name__ == "__main__":
    sys.exit(main())
