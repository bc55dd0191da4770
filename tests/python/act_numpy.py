"""Deterministic NLBAC primary action computed in numpy from a checkpoint.

Usage: python3 act_numpy.py CHECKPOINT OBS_JSON
OBS_JSON is a JSON list of observations (each a list of 10 floats). Prints a
JSON list of actions. The forward pass is written from the documented layout
only (PyTorch nn.Linear: weight [out, in], bias [out]; ReLU MLP linear1 ->
linear2 -> mean_linear; action = 3 tanh(mean)), independently of the Rust code.
"""
import json
import sys

import numpy as np
from safetensors.numpy import load_file


def main() -> int:
    tensors = load_file(sys.argv[1])
    obs = np.asarray(json.loads(sys.argv[2]), dtype=np.float64)

    def linear(x, name):
        w = tensors[f"policy.{name}.weight"].astype(np.float64)
        b = tensors[f"policy.{name}.bias"].astype(np.float64)
        return x @ w.T + b

    h = np.maximum(linear(obs, "linear1"), 0.0)
    h = np.maximum(linear(h, "linear2"), 0.0)
    mean = linear(h, "mean_linear")
    print(json.dumps((3.0 * np.tanh(mean)).tolist()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
