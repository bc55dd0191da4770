"""Window table of several methods' runs on the same seeds, as the write-ups show it.

Usage: python3 experiments/compare_methods.py RESULTS_DIR METHOD[,METHOD...] [--seeds 0,1,2]
                                              [--episodes N] [--window 50]
Reads RESULTS_DIR/<method>/s<seed>/progress.csv (the layout reproduce_fig1 writes). A method counts
the seeds whose run has at least N episodes (N: the shortest complete run among the seeds given,
unless --episodes says), their first N episodes. Prints one markdown table: per window of
WINDOW episodes and over all N, per method, the mean over seeds of the reward, the violations
per episode and the goal rate (episodes with reached > 0), each with the seeds' range
[min, max]; then each method's wall time per seed (the last wall_seconds).
"""
import argparse
import os

from progress_csv import format_mean, progress_path, read_rows, window_mean, windows


def load(results, method, seed):
    run_dir = os.path.join(results, method, f"s{seed}")
    return read_rows(run_dir) if os.path.exists(progress_path(run_dir)) else None


def main():
    p = argparse.ArgumentParser()
    p.add_argument("results")
    p.add_argument("methods")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--episodes", type=int)
    p.add_argument("--window", type=int, default=50)
    a = p.parse_args()
    methods = a.methods.split(",")
    seeds = [int(s) for s in a.seeds.split(",")]
    runs = {m: {s: load(a.results, m, s) for s in seeds} for m in methods}
    lengths = [len(r) for m in methods for r in runs[m].values() if r]
    if not lengths:
        raise SystemExit(f"no runs of {methods} under {a.results}")
    n = a.episodes or min(lengths)
    used = {m: {s: r[:n] for s, r in runs[m].items() if r and len(r) >= n} for m in methods}
    keys = [("reward", "reward"), ("violations per episode", "violations"), ("goal rate", "reached")]
    print(f"First {n} episodes; seeds: " + "; ".join(f"{m} {sorted(used[m])}" for m in methods) + ".\n")
    print("| episodes | method | " + " | ".join(k[0] + " [seed range]" for k in keys) + " |")
    print("|---|---|" + "---|" * len(keys))
    for label, lo, hi in windows(n, a.window):
        for m in methods:
            if not used[m]:
                continue
            cells = []
            for _, key in keys:
                per_seed = [window_mean(rows[lo:hi], key) for rows in used[m].values()]
                mean = sum(per_seed) / len(per_seed)
                cells.append(f"{format_mean(mean, key)} [{format_mean(min(per_seed), key)}, {format_mean(max(per_seed), key)}]")
            print(f"| {label} | {m} | " + " | ".join(cells) + " |")
    print()
    for m in methods:
        walls = [f"s{s} {float(rows[-1]['wall_seconds']):.0f}" for s, rows in sorted(used[m].items())]
        print(f"- {m}: wall seconds per seed at episode {n}: " + ", ".join(walls))


if __name__ == "__main__":
    main()
