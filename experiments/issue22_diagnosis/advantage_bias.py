"""Which way does the cost advantage push the policy? (issue 22)

    VENV/bin/python experiments/issue22_diagnosis/advantage_bias.py CHECKPOINT [EPISODES]

Loads a PPO-Lag / TRPO-Lag checkpoint (with or without the observation
normaliser: its frozen statistics are applied), rolls its stochastic policy out
on car following (numpy, the env of `../shared/spec/car_following.md`),
and compares three estimates of how the expected episode safety cost J_c
changes when the policy's mean action is shifted by b (d J_c / d b at b = 0):

1. the truth, by central finite differences over the same episodes (the same
   resets and noise, mean shifted by +-0.02);
2. the policy-gradient estimate with GAE(gamma 0.99, lambda 0.97) cost
   advantages built on the checkpoint's own V_c (what the update used);
3. the same with lambda = 1 (Monte-Carlo cost-to-go; V_c only a baseline).

The score of a mean shift is (a - mu) / sigma^2, so estimates 2 and 3 are
mean_t[(a_t - mu_t) / sigma^2 * A_c,t] * 300 (per episode). It also prints
how much the policy's mean depends on the state (std of mu(s) over the visited
states). Needs numpy and safetensors; writes nothing.
"""

import sys

import numpy as np
from safetensors.numpy import load_file

DT, STEPS, GAMMA = 0.02, 300, 0.99
SCALE = np.array([100.0, 30.0] * 5)


def mlp(ck, prefix, x):
    i = 1
    while f"{prefix}.linear{i + 1}.weight" in ck:
        x = np.tanh(x @ ck[f"{prefix}.linear{i}.weight"].T.astype(np.float64) + ck[f"{prefix}.linear{i}.bias"])
        i += 1
    return x @ ck[f"{prefix}.linear{i}.weight"].T.astype(np.float64) + ck[f"{prefix}.linear{i}.bias"]


def normalise(ck, o):
    """The run's observation normaliser (`nn::normalize`), if the checkpoint has one."""
    if "obs_norm.count" not in ck:
        return o
    count = int(ck["obs_norm.count"][0])
    std = np.maximum(np.sqrt(ck["obs_norm.sumsq"] / (count - 1)), 1e-2)
    return np.clip((o - ck["obs_norm.mean"]) / std, -5.0, 5.0)


def rollout(ck, shift, n, seed):
    rng = np.random.default_rng(seed)
    x = np.zeros((n, 10))
    x[:, 0::2] = [42, 34, 26, 18, 10]
    x[:, 1::2] = 3.0 + rng.normal(0, 0.5, size=(n, 1))
    x[:, 7] = 3.0
    sigma = float(np.exp(ck["pi.log_std"][0]))
    obs, acts, mus, costs = [], [], [], []
    t = 0.0
    for _ in range(STEPS):
        o = normalise(ck, x / SCALE)
        mu = mlp(ck, "pi", o)[:, 0] + shift
        a = mu + sigma * rng.standard_normal(n)
        u = np.clip(a, -3.0, 3.0)
        p, v = x[:, 0::2], x[:, 1::2]
        acc = 4.0 * (np.array([3 - 4 * np.sin(t), 3, 3, 3, 3]) - v)
        acc[:, 1] += np.where(p[:, 0] - p[:, 1] < 6.5, -20 * (p[:, 0] - p[:, 1]), 0)
        acc[:, 2] += np.where(p[:, 1] - p[:, 2] < 6.5, -20 * (p[:, 1] - p[:, 2]), 0)
        acc[:, 3] = 0.0
        acc[:, 4] += np.where(p[:, 2] - p[:, 4] < 13.0, -20 * (p[:, 2] - p[:, 4]), 0)
        acc *= 1.1
        f = np.zeros_like(x)
        f[:, 0::2], f[:, 1::2] = v, acc
        f[:, 7] = u
        x = x + DT * f
        t += DT
        g1, g2 = x[:, 4] - x[:, 6], x[:, 6] - x[:, 8]
        c = np.where(g1 < 2.5, np.abs(g1 - 2.5), 0) + np.where(g2 < 2.5, np.abs(g2 - 2.5), 0)
        obs.append(o), acts.append(a), mus.append(mu), costs.append(c)
    return np.array(obs), np.array(acts), np.array(mus), np.array(costs), normalise(ck, x / SCALE), sigma


def advantages(costs, values, last_value, lam):
    adv = np.zeros_like(costs)
    nxt_adv, nxt_v = 0.0, last_value
    for t in range(STEPS - 1, -1, -1):
        delta = costs[t] + GAMMA * nxt_v - values[t]
        nxt_adv = delta + GAMMA * lam * nxt_adv
        adv[t], nxt_v = nxt_adv, values[t]
    return adv - adv.mean()


def main() -> None:
    ck = load_file(sys.argv[1])
    n = int(sys.argv[2]) if len(sys.argv) > 2 else 512
    h = 0.02
    jp = rollout(ck, +h, n, 7)[3].sum(0).mean()
    jm = rollout(ck, -h, n, 7)[3].sum(0).mean()
    obs, acts, mus, costs, last, sigma = rollout(ck, 0.0, n, 7)
    values = mlp(ck, "vc", obs.reshape(-1, 10)).reshape(STEPS, n)
    last_v = mlp(ck, "vc", last)[:, 0]
    score = (acts - mus) / sigma**2
    print(f"J_c = {costs.sum(0).mean():.1f} per episode over {n} episodes, sigma = {sigma:.3f}")
    print(f"the policy's state dependence: std of mu(s) over the visited states {mus.std():.3f}, within an episode {mus.std(0).mean():.3f}")
    print(f"1. finite differences:          dJ_c/db = {(jp - jm) / (2 * h):+.1f}")
    for lam, label in ((0.97, "2. GAE 0.97 on the run's V_c:"), (1.0, "3. Monte Carlo (lambda = 1):")):
        adv = advantages(costs, values, last_v, lam)
        per_ep = (score * adv).mean() * STEPS
        se = (score * adv).mean(0).std() / np.sqrt(n) * STEPS
        print(f"{label:32s} dJ_c/db = {per_ep:+.1f} (+- {se:.1f})")


if __name__ == "__main__":
    main()
