"""Writes tests/data/pvtol_safety_reference.json: the authors' PvtolEnv stepped
from states the golden runs never reach (hazards, the safety pilot, both
altitude bounds, the goal), to check those terms of the Rust env.

Usage: python3 pvtol_safety_reference.py PVTOL_DIR > tests/data/pvtol_safety_reference.json
PVTOL_DIR is the authors' NLBAC_pvtol_RL_training/Pvtol_RL_training (holding
envs/pvtol_env.py). gym (only `gym.Env` and `spaces.Box` are used) and the
rendering helper are stubbed; numpy is required. The state and the pilot's
one-element array are set directly before stepping (float64 actions).
"""
import json
import sys
import types

import numpy as np

gym = types.ModuleType("gym")
gym.Env = object
gym.spaces = types.ModuleType("gym.spaces")
gym.spaces.Box = lambda low=None, high=None, shape=None: (low, high, shape)
sys.modules["gym"] = gym
sys.modules["gym.spaces"] = gym.spaces
utils = types.ModuleType("envs.utils")
utils.to_pixel = lambda *a, **k: 0
sys.modules["envs.utils"] = utils
sys.path.insert(0, sys.argv[1])
from envs.pvtol_env import PvtolEnv  # noqa: E402

CASES = [
    ("hazard 0, 0.1 m off centre", [-2.5, -2.4, 0, 0, 0, 1, -2.5], [[0, 0]]),
    ("hazard 3 at centre and the pilot 3 m left", [0.0, 3.5, 0, 0, 0, 1, 10.0], [[0, 0]]),
    ("pilot 1.5 m right and below y_min", [0.0, -150, 0, 0, 0, 1, -5.0], [[0, 0]]),
    ("pilot 1.5 m left", [0.0, 0.0, 0, 0, 0, 1, 5.0], [[0, 0]]),
    ("through hazard 0 with the pilot lagging", [-2.5, -2.5, 0, 3.0, 0.5, 1, -8.0], [[0.3, -1.0], [1.0, 2.0], [-3.5, 15]]),
    ("drifting in hazard 4", [-4.5, 0.1, 2.0, -0.3, 0.2, 1.3, -4.4], [[0.5, -7.0]] * 5),
    ("above y_max", [0.0, 101, 0.3, 0, 1, 2, 0.0], [[0.1, 0.1]] * 3),
    ("into the goal, then one step past it", [1.95, 2.0, -0.2, 2.0, 2.0, 1.1, 1.9], [[0.0, 0.5]] * 3),
]


def info_value(key, v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    return int(v) if key.startswith("num_") else float(v)


cases = []
for name, s0, acts in CASES:
    env = PvtolEnv(0)
    env.state = np.array(s0, dtype=float)
    env.safety_operator = np.array([env.state[6]])
    steps = []
    for a in acts:
        obs, r, c, pre, nxt, done, info = env.step(np.array(a, dtype=np.float64))
        steps.append({"obs": [float(x) for x in obs], "state": [float(x) for x in env.state], "reward": float(r),
                      "constraint": float(c), "done": bool(done),
                      "info": {k: info_value(k, v) for k, v in info.items()}})
    cases.append({"name": name, "initial_state": [float(x) for x in s0], "actions": [[float(x) for x in a] for a in acts],
                  "steps": steps})
json.dump({"source": "authors' envs/pvtol_env.py (NLBAC @ 241348d), gym stubbed, numpy " + np.__version__
           + "; state and pilot set directly before stepping", "cases": cases}, sys.stdout, indent=1)
print()
