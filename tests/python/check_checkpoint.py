#!/usr/bin/env python3
"""Read an nlbac checkpoint with the reference Python safetensors library.

Usage: check_checkpoint.py PATH

Loads PATH with ``safetensors.numpy.load_file`` and reads its header with
``safetensors.safe_open(..., framework="numpy").metadata()``, then prints one
JSON object to stdout:

    {
      "tensors":  {name: {"dtype": "float32", "shape": [4, 3],
                          "head": [first <= 8 values, flattened row-major],
                          "head_bits": [the same values' raw bits, hex]}},
      "metadata": {the __metadata__ string map, verbatim},
      "parsed":   {"config": json.loads(config), "state": json.loads(state)},
      "problems": [anything that makes the file an invalid nlbac checkpoint]
    }

Exit status: 0 if the file is a valid nlbac checkpoint, 1 if it loads but has
problems (listed in "problems"), 2 on a usage or load error (message on stderr).
Used by tests/checkpoint.rs to check interoperability with PyTorch-side tools.
"""
import json
import sys

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

REQUIRED_KEYS = (
    "format", "format_version", "crate_version", "algo", "env",
    "seed", "episode", "step", "config", "state",
)
UNSIGNED_OF_SIZE = {1: np.uint8, 2: np.uint16, 4: np.uint32, 8: np.uint64}


def describe(arr):
    flat = np.ascontiguousarray(arr).reshape(-1)
    head = flat[:8]
    bits = head.view(UNSIGNED_OF_SIZE[arr.dtype.itemsize])
    return {
        "dtype": str(arr.dtype),
        "shape": [int(d) for d in arr.shape],
        "head": [v.item() for v in head],
        "head_bits": [format(int(b), "x") for b in bits],
    }


def main(argv):
    if len(argv) != 2:
        print("usage: check_checkpoint.py PATH", file=sys.stderr)
        return 2
    path = argv[1]
    try:
        tensors = load_file(path)
        with safe_open(path, framework="numpy") as f:
            metadata = f.metadata() or {}
            keys = sorted(f.keys())
    except Exception as e:  # noqa: BLE001 - report any load failure
        print(f"cannot load {path}: {e}", file=sys.stderr)
        return 2

    problems = []
    if keys != sorted(tensors):
        problems.append("safe_open and load_file disagree on the tensor names")
    for key in REQUIRED_KEYS:
        if key not in metadata:
            problems.append(f"metadata has no {key!r} key")
    if metadata.get("format") != "nlbac-checkpoint":
        problems.append(f"format is {metadata.get('format')!r}")
    for key in ("seed", "episode", "step", "format_version"):
        if key in metadata and not metadata[key].isdigit():
            problems.append(f"metadata {key!r} is not an unsigned integer")
    parsed = {}
    for key in ("config", "state"):
        if key in metadata:
            try:
                parsed[key] = json.loads(metadata[key])
            except ValueError as e:
                problems.append(f"metadata {key!r} is not valid JSON: {e}")

    out = {
        "tensors": {name: describe(arr) for name, arr in sorted(tensors.items())},
        "metadata": metadata,
        "parsed": parsed,
        "problems": problems,
    }
    json.dump(out, sys.stdout, indent=1, sort_keys=True)
    sys.stdout.write("\n")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
