"""Can the early learning-curve gap between our NLBAC and the authors' be told from seed noise?

Usage (from the repository root, Python 3 standard library only):
    python3 experiments/loop_parity/seed_statistics.py

Per window of 10 episodes (0-9, 10-19, 20-29) and metric (reward, violations per episode), it
compares the per-seed window means of
- ours, default config (`experiments/results/nlbac/s*/progress.csv`, 10 seeds), and
- ours with the authors' NODE time input, `node_time: "reference"`, the config under which the
  loop-level comparison found both loops to take the same decisions
  (`experiments/ablation_node_time/s*/progress.csv`, 3 seeds),
with the authors' code run here (`experiments/authors_code/curves/car_following/seed*.csv`, 3 seeds),
and prints: the means and sample standard deviations over seeds; the exact two-sided permutation
p-value of the difference of means (every split of the pooled seeds into groups of the two sizes;
its smallest possible value is 2 / C(n1 + n2, n1), 0.1 for 3 against 3 seeds); and the seeds per
code a two-sample comparison needs to detect the observed difference with 80 % power at a 5 % level,
n = 2 (1.96 + 0.84)^2 s^2 / d^2 with s the pooled standard deviation and d the observed difference
(a normal approximation: it takes the observed difference as the true one).
"""
import csv
import glob
import itertools
import math

WINDOWS = [(0, 10), (10, 20), (20, 30)]
SOURCES = {
    "ours (default)": "experiments/results/nlbac/s*/progress.csv",
    "ours (node_time reference)": "experiments/ablation_node_time/s*/progress.csv",
}
THEIRS = "experiments/authors_code/curves/car_following/seed*.csv"


def window_means(pattern, column, lo, hi):
    out = []
    for path in sorted(glob.glob(pattern)):
        with open(path) as f:
            rows = list(csv.DictReader(f))
        if len(rows) < hi:
            raise SystemExit(f"{path}: {len(rows)} episodes, window {lo}-{hi - 1} needs {hi}")
        out.append(sum(float(r[column]) for r in rows[lo:hi]) / (hi - lo))
    if not out:
        raise SystemExit(f"no file matches {pattern}")
    return out


def mean_sd(v):
    m = sum(v) / len(v)
    return m, math.sqrt(sum((x - m) ** 2 for x in v) / (len(v) - 1))


def permutation_p(a, b):
    """Exact two-sided p of |mean(a) - mean(b)| over every split of a + b into groups of len(a), len(b)."""
    pooled, n = a + b, len(a)
    observed = abs(sum(a) / len(a) - sum(b) / len(b))
    total = sum(pooled)
    hits = count = 0
    for idx in itertools.combinations(range(len(pooled)), n):
        s = sum(pooled[i] for i in idx)
        diff = abs(s / n - (total - s) / len(b))
        hits += diff >= observed - 1e-12
        count += 1
    return hits / count


def seeds_needed(a, b):
    (ma, sa), (mb, sb) = mean_sd(a), mean_sd(b)
    pooled = math.sqrt(((len(a) - 1) * sa ** 2 + (len(b) - 1) * sb ** 2) / (len(a) + len(b) - 2))
    d = abs(ma - mb)
    return math.inf if d == 0 else math.ceil(2 * (1.96 + 0.84) ** 2 * pooled ** 2 / d ** 2)


def main():
    print("| ours | metric | episodes | ours: mean ± sd (seeds) | theirs: mean ± sd (seeds) | permutation p | seeds per code for 80 % power |")
    print("|---|---|---|---|---|---|---|")
    for name, pattern in SOURCES.items():
        for their_col, our_col in (("reward", "reward"), ("violations", "violations")):
            for lo, hi in WINDOWS:
                a = window_means(pattern, our_col, lo, hi)
                b = window_means(THEIRS, their_col, lo, hi)
                (ma, sa), (mb, sb) = mean_sd(a), mean_sd(b)
                n = seeds_needed(a, b)
                print(f"| {name} | {our_col} | {lo}-{hi - 1} | {ma:.1f} ± {sa:.1f} ({len(a)}) | {mb:.1f} ± {sb:.1f} ({len(b)}) | "
                      f"{permutation_p(a, b):.3f} | {n} |")


if __name__ == "__main__":
    main()
