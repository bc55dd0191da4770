"""How far a SAC-RCBF run's critic is from the returns its own data shows, at the stored actions and
at the policy's.

Usage: python3 experiments/rcbf_stored_action/critic_probe.py RUN_DIR --action-low L1,L2 --action-high H1,H2
                                                               [--states 4000] [--window 20000]

Reads RUN_DIR/checkpoint.safetensors (the critics and the policy) and RUN_DIR/memory.safetensors (the
replay memory, in the order the transitions were stored), both written by `nlbac train`. The action box
[L, H] is the task's (`ACTION_LOW`, `ACTION_HIGH` in `src/task/<task>/env.rs`: Unicycle -3.5,-12 to
3.5,12, PVTOL -3.5,-15 to 3.5,15), needed to map the policy's tanh output to actions as the library does.

For the first and the last WINDOW transitions of the memory it prints, over STATES states drawn from
those where at least 500 steps of the episode follow (so that the discounted sum below misses at most
0.99^500 = 0.7 % of the future):
- the return the data shows: the discounted sum (gamma 0.99) of the logged rewards to the episode's end;
- min(Q1, Q2) at the stored action, at the policy's mean action and at a sampled one;
- how far the policy's mean action lies from the stored one, per action entry (mean absolute difference),
  and how often the mean action sits at its bound.
A critic that fits its data gives values near the data's return at the stored actions. Values far above
every return an episode can reach, at the stored actions as well, are the bootstrapped overestimation of
actions the memory does not contain.

The networks are evaluated with numpy in float64 from the float32 weights: ReLU MLPs of the layouts the
checkpoint names (`critic.linear1-3` for Q1, `critic.linear4-6` for Q2, input [obs, action]; `policy.linear1-2`,
then `mean_linear` and `log_std_linear`, log-std clamped to [-20, 2]).
"""
import argparse

import numpy as np
from safetensors.numpy import load_file

GAMMA = 0.99
TAIL = 500


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--action-low", required=True)
    ap.add_argument("--action-high", required=True)
    ap.add_argument("--states", type=int, default=4000)
    ap.add_argument("--window", type=int, default=20000)
    args = ap.parse_args()
    low = np.array([float(v) for v in args.action_low.split(",")])
    high = np.array([float(v) for v in args.action_high.split(",")])
    net = load_file(f"{args.run_dir}/checkpoint.safetensors")
    mem = load_file(f"{args.run_dir}/memory.safetensors")

    def layer(name, x):
        return x @ net[name + ".weight"].T.astype(np.float64) + net[name + ".bias"].astype(np.float64)

    def relu(x):
        return np.maximum(x, 0.0)

    def min_q(obs, action):
        x = np.concatenate([obs, action], axis=1)
        q1 = layer("critic.linear3", relu(layer("critic.linear2", relu(layer("critic.linear1", x)))))
        q2 = layer("critic.linear6", relu(layer("critic.linear5", relu(layer("critic.linear4", x)))))
        return np.minimum(q1, q2)[:, 0]

    def policy_action(obs, rng=None):
        h = relu(layer("policy.linear2", relu(layer("policy.linear1", obs))))
        mean = layer("policy.mean_linear", h)
        if rng is not None:
            log_std = np.clip(layer("policy.log_std_linear", h), -20.0, 2.0)
            mean = mean + np.exp(log_std) * rng.standard_normal(mean.shape)
        return (high - low) / 2 * np.tanh(mean) + (high + low) / 2

    obs = mem["memory.obs"].astype(np.float64)
    action = mem["memory.action"].astype(np.float64)
    reward = mem["memory.reward"][:, 0].astype(np.float64)
    mask = mem["memory.mask"][:, 0].astype(np.float64)
    t = mem["memory.t"][:, 0]
    n = len(reward)
    if len(low) != action.shape[1] or len(high) != action.shape[1]:
        raise SystemExit(f"the memory's actions have {action.shape[1]} entries; --action-low/--action-high give {len(low)}/{len(high)}")
    # An episode starts where the time stamp falls back.
    starts = [0] + [i for i in range(1, n) if t[i] < t[i - 1]]
    ends = starts[1:] + [n]
    data_return = np.zeros(n)
    usable = np.zeros(n, dtype=bool)
    for a, b in zip(starts, ends):
        g = 0.0
        for i in range(b - 1, a - 1, -1):
            g = reward[i] + GAMMA * mask[i] * g
            data_return[i] = g
        usable[a:max(a, b - TAIL)] = True
    print(f"{args.run_dir}: {n} transitions in {len(starts)} episodes; the step's reward ranges over [{reward.min():.4g}, {reward.max():.4g}]")
    rng = np.random.default_rng(0)
    for label, (a, b) in [(f"first {args.window}", (0, min(args.window, n))), (f"last {args.window}", (max(0, n - args.window), n))]:
        candidates = np.arange(a, b)[usable[a:b]]
        if len(candidates) == 0:
            print(f"{label}: no state with {TAIL} steps of its episode after it")
            continue
        idx = rng.choice(candidates, size=min(args.states, len(candidates)), replace=False)
        o, stored = obs[idx], action[idx]
        mean = policy_action(o)
        gap = np.abs(mean - stored).mean(axis=0)
        at_bound = (np.abs(mean - np.where(mean > (high + low) / 2, high, low)) < 0.01 * (high - low)).mean(axis=0)
        print(f"{label} transitions ({len(idx)} states): data's return {data_return[idx].mean():.1f}; "
              f"min Q at the stored action {min_q(o, stored).mean():.1f}, at the policy's mean action {min_q(o, mean).mean():.1f}, "
              f"at a sampled action {min_q(o, policy_action(o, rng)).mean():.1f}")
        print(f"  |mean action - stored action| per entry {np.array2string(gap, precision=3)}; "
              f"mean action within 1 % of a bound {np.array2string(at_bound, precision=3)}; "
              f"stored actions' mean {np.array2string(stored.mean(axis=0), precision=3)}, std {np.array2string(stored.std(axis=0), precision=3)}")


if __name__ == "__main__":
    main()
