"""OmniSafe's PPOLag, TRPOLag and CPO on the authors' Simulated Car Following.

The yardstick of issue 22: a maintained implementation of the three
constrained on-policy baselines, run on the NLBAC authors' own environment
(`envs/simulated_cars_env.py` of their repository, imported from REF_DIR at
run time, not copied), with the settings that our configs fix and the paper
leaves open:

- cost signal: `info['safety_cost']` per step (our `core.cost_signal`);
- cost limit 2.0 per 300-step episode (our `core.cost_limit`);
- 1200 environment steps per epoch (our `core.epoch_steps`), 200 episodes;
- hidden sizes [64, 64] for actor and critics (OmniSafe's default and ours).

Everything else is OmniSafe 0.5.0's default for the algorithm (observation
normalisation, GAE 0.95, minibatch critic updates, action scaling from
[-1, 1], lambda_0 = 0.001 with Adam at 0.035, ...). The wrapper clips the
scaled action to the env's box [-3, 3] before stepping (the env itself does
not clip, and our runs clip the same way), and reports the time-out at step
300 as a truncation, not a terminal.

Per episode it writes `progress.csv` with our column names (episode, steps,
total_steps, reward, violations, safety_cost, reached, cost, lambda), lambda
being the multiplier OmniSafe logged for the epoch that episode belongs to
(NaN for CPO); beside it `omnisafe_epochs.csv` (OmniSafe's own per-epoch
log), `omnisafe_config.json` (its full resolved config) and `run.json` (the
command, versions, machine and wall time).

Usage (see README.md in this folder):
    REF_DIR=/path/to/authors/repo venv/bin/python run_omnisafe.py --algo PPOLag --seed 0 --out DIR
"""

from __future__ import annotations

import argparse
import csv
import importlib.util
import json
import os
import pathlib
import platform
import shutil
import subprocess
import sys
import time
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces

import omnisafe
from omnisafe.envs.core import CMDP, env_register

ENV_ID = "NlbacSimulatedCarFollowing-v0"
EPISODE_STEPS = 300
ALGOS = ("PPOLag", "TRPOLag", "CPO")


def load_authors_env_class():
    """`SimulatedCarsEnv` from the authors' repository under $REF_DIR."""
    ref = os.environ.get("REF_DIR")
    if not ref:
        sys.exit("REF_DIR is not set: it must point at the authors' NLBAC repository")
    path = pathlib.Path(ref) / "NLBAC_SimulatedCarsFollowing_RL_training/Simulated_Car_Following_RL_training/envs/simulated_cars_env.py"
    if not path.is_file():
        sys.exit(f"REF_DIR: no {path}")
    spec = importlib.util.spec_from_file_location("authors_simulated_cars_env", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.SimulatedCarsEnv


class EpisodeLog:
    """Per-episode sums of the signals Fig. 1 reports, written as CSV rows."""

    columns = ("episode", "steps", "total_steps", "reward", "violations", "safety_cost", "reached", "cost")

    def __init__(self) -> None:
        self.rows: list[dict[str, float]] = []
        self.total_steps = 0
        self.reset()

    def reset(self) -> None:
        self.steps = 0
        self.reward = 0.0
        self.violations = 0
        self.safety_cost = 0.0
        self.reached = 0

    def add(self, reward: float, info: dict) -> None:
        self.steps += 1
        self.total_steps += 1
        self.reward += reward
        self.violations += int(info["num_safety_violation"])
        self.safety_cost += float(info["safety_cost"])
        self.reached += int(info["reached"])

    def finish(self) -> None:
        self.rows.append(
            {
                "episode": len(self.rows),
                "steps": self.steps,
                "total_steps": self.total_steps,
                "reward": self.reward,
                "violations": self.violations,
                "safety_cost": self.safety_cost,
                "reached": self.reached,
                "cost": self.safety_cost,
            }
        )
        self.reset()


@env_register
class NlbacCarFollowing(CMDP):
    """The authors' car-following env as an OmniSafe CMDP (one env, CPU)."""

    _support_envs: ClassVar[list[str]] = [ENV_ID]
    need_auto_reset_wrapper = True
    need_time_limit_wrapper = True
    _num_envs = 1

    # Every instance (OmniSafe builds a training and an evaluation env), so
    # that the training env's log can be found after `learn()`.
    instances: ClassVar[list["NlbacCarFollowing"]] = []

    def __init__(self, env_id: str, **kwargs: Any) -> None:
        self.log = EpisodeLog()
        NlbacCarFollowing.instances.append(self)
        self._env = load_authors_env_class()(0)
        self._observation_space = spaces.Box(low=-1e10, high=1e10, shape=(10,), dtype=np.float64)
        self._action_space = spaces.Box(low=-3.0, high=3.0, shape=(1,), dtype=np.float64)
        self._max_episode_steps = EPISODE_STEPS
        self._device = torch.device(kwargs.get("device", "cpu"))
        self.env_spec_log: dict[str, Any] = {}

    @property
    def max_episode_steps(self) -> int:
        return self._max_episode_steps

    def step(self, action: torch.Tensor):
        a = np.clip(action.detach().cpu().numpy().astype(np.float64).reshape(1), -3.0, 3.0)
        obs, reward, _stability, _prev, _next, done, info = self._env.step(a)
        reward = float(np.asarray(reward).reshape(()))
        self.log.add(reward, info)
        if done:
            self.log.finish()
        as_t = lambda x, dt=torch.float32: torch.as_tensor(x, dtype=dt, device=self._device)
        # The time-out is a truncation (TimeLimit marks it); the env has no terminal state.
        return (
            as_t(obs),
            as_t(reward),
            as_t(float(info["safety_cost"])),
            as_t(False, torch.bool),
            as_t(False, torch.bool),
            {"final_observation": as_t(obs)},
        )

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is not None:
            self.set_seed(seed)
        self.log.reset()
        return torch.as_tensor(self._env.reset(), dtype=torch.float32, device=self._device), {}

    def set_seed(self, seed: int) -> None:
        # The authors' env draws its reset noise from numpy's global RNG.
        np.random.seed(seed)

    def render(self) -> Any:
        return None

    def close(self) -> None:
        pass


def git_commit() -> str:
    here = pathlib.Path(__file__).resolve().parent
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=here, capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here, capture_output=True, text=True).stdout.strip()
        return rev + ("-dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def cpu_model() -> str:
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--algo", choices=ALGOS, required=True)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--out", type=pathlib.Path, required=True)
    args = ap.parse_args()
    out = args.out
    if (out / "progress.csv").exists():
        sys.exit(f"{out}/progress.csv exists; remove the directory to rerun")
    out.mkdir(parents=True, exist_ok=True)

    steps_per_epoch = 1200
    cfg: dict[str, Any] = {
        "seed": args.seed,
        "train_cfgs": {"total_steps": args.episodes * EPISODE_STEPS, "vector_env_nums": 1, "parallel": 1, "torch_threads": 1, "device": "cpu"},
        "algo_cfgs": {"steps_per_epoch": steps_per_epoch},
        "logger_cfgs": {"use_wandb": False, "use_tensorboard": False, "log_dir": str(out / "omnisafe"), "save_model_freq": 10**9},
        "model_cfgs": {"actor": {"hidden_sizes": [64, 64]}, "critic": {"hidden_sizes": [64, 64]}},
    }
    if args.algo == "CPO":
        cfg["algo_cfgs"]["cost_limit"] = 2.0
    else:
        cfg["lagrange_cfgs"] = {"cost_limit": 2.0}

    torch.set_num_threads(1)
    started = time.time()
    agent = omnisafe.Agent(args.algo, ENV_ID, custom_cfgs=cfg)
    agent.learn()
    wall = time.time() - started
    log = max((env.log for env in NlbacCarFollowing.instances), key=lambda l: len(l.rows))

    # OmniSafe's own per-epoch log gives the multiplier of each epoch; keep it
    # and the full resolved config beside ours, drop the rest of its log dir.
    (epoch_log,) = (out / "omnisafe").rglob("progress.csv")
    shutil.copy(epoch_log, out / "omnisafe_epochs.csv")
    shutil.copy(epoch_log.parent / "config.json", out / "omnisafe_config.json")
    shutil.rmtree(out / "omnisafe")
    lambdas: list[float] = []
    with open(out / "omnisafe_epochs.csv") as f:
        for row in csv.DictReader(f):
            lambdas.append(float(row.get("Metrics/LagrangeMultiplier", "nan") or "nan"))
    episodes_per_epoch = steps_per_epoch // EPISODE_STEPS
    with open(out / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(EpisodeLog.columns) + ["lambda"])
        for row in log.rows:
            epoch = row["episode"] // episodes_per_epoch
            lam = lambdas[epoch] if epoch < len(lambdas) else float("nan")
            w.writerow([row[c] for c in EpisodeLog.columns] + [lam])
    info = {
        "command": " ".join([os.path.basename(sys.executable)] + sys.argv),
        "commit": git_commit(),
        "algo": args.algo,
        "seed": args.seed,
        "episodes": len(log.rows),
        "config_overrides": cfg,
        "versions": {"omnisafe": omnisafe.__version__, "torch": torch.__version__, "numpy": np.__version__, "python": platform.python_version()},
        "authors_env": "NLBAC repository 241348d, NLBAC_SimulatedCarsFollowing_RL_training/.../envs/simulated_cars_env.py (REF_DIR)",
        "machine": {"cpu": cpu_model(), "threads": 1},
        "wall_seconds": round(wall, 3),
    }
    (out / "run.json").write_text(json.dumps(info, indent=2) + "\n")
    print(f"{args.algo} seed {args.seed}: {len(log.rows)} episodes in {wall:.0f} s -> {out}")


if __name__ == "__main__":
    main()
