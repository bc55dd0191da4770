"""Window-by-window comparison of our constrained on-policy baselines with
OmniSafe's (issue 22), from the committed per-episode CSVs alone.

    python3 paper/yardstick_windows.py [RESULTS] [YARDSTICK] [WINDOW] [BEFORE]

RESULTS (default experiments/results) holds our runs `<method>/s<seed>/`,
YARDSTICK (default experiments/omnisafe_yardstick/results) OmniSafe's
`<Algo>/s<seed>/`; WINDOW is the window length in episodes (default 50);
BEFORE (default experiments/results_before_issue22) our runs before the fix.
Only runs with 200 episodes count. For every pair (ours, OmniSafe's) and
window it prints, per metric, our mean over seeds with [min, max], OmniSafe's
with [min, max], and whether our mean lies inside, above or below their
range; then, for each of our four methods, the same windows before and after
the fix on the seeds that both have. Standard library only.
"""

import csv
import pathlib
import statistics
import sys

PAIRS = (("ppo-lag", "PPOLag"), ("trpo-lag", "TRPOLag"), ("cpo", "CPO"))
METRICS = (("reward", "reward"), ("violations", "violations"), ("safety_cost", "safety cost"), ("lambda", "lambda"))
EPISODES = 200


def runs(root: pathlib.Path, name: str) -> dict[int, list[dict[str, str]]]:
    out = {}
    for d in sorted((root / name).glob("s*")):
        p = d / "progress.csv"
        if not p.is_file() or not d.name[1:].isdigit():
            continue
        with open(p) as f:
            rows = list(csv.DictReader(f))
        if len(rows) >= EPISODES:
            out[int(d.name[1:])] = rows[:EPISODES]
    return out


def window_means(seeds: dict[int, list[dict[str, str]]], key: str, lo: int, hi: int) -> list[float]:
    vals = []
    for rows in seeds.values():
        xs = [float(r[key]) for r in rows[lo:hi] if key in r and r[key] not in ("", "NaN", "nan")]
        if xs:
            vals.append(sum(xs) / len(xs))
    return vals


def cell(vals: list[float]) -> str:
    if not vals:
        return "-"
    return f"{statistics.mean(vals):.1f} [{min(vals):.1f}, {max(vals):.1f}]"


def verdict(ours: list[float], theirs: list[float]) -> str:
    if not ours or not theirs:
        return ""
    m = statistics.mean(ours)
    if m < min(theirs):
        return "below"
    if m > max(theirs):
        return "above"
    return "inside"


def main() -> None:
    results = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "experiments/results")
    yardstick = pathlib.Path(sys.argv[2] if len(sys.argv) > 2 else "experiments/omnisafe_yardstick/results")
    window = int(sys.argv[3]) if len(sys.argv) > 3 else 50
    for ours_name, their_name in PAIRS:
        ours, theirs = runs(results, ours_name), runs(yardstick, their_name)
        print(f"\n### {ours_name} (ours, seeds {sorted(ours)}) vs OmniSafe {their_name} (seeds {sorted(theirs)})\n")
        print("Cells: per-episode mean over the window, mean [min, max] over seeds.\n")
        print("| episodes | metric | ours | OmniSafe | ours vs their range |")
        print("|---|---|---|---|---|")
        for lo in range(0, EPISODES, window):
            hi = lo + window
            for key, label in METRICS:
                o, t = window_means(ours, key, lo, hi), window_means(theirs, key, lo, hi)
                if not o and not t:
                    continue
                print(f"| {lo}-{hi - 1} | {label} | {cell(o)} | {cell(t)} | {verdict(o, t)} |")
    before_root = pathlib.Path(sys.argv[4] if len(sys.argv) > 4 else "experiments/results_before_issue22")
    print("\n### Ours before and after the fix (same seeds)\n")
    print("Cells: per-episode mean over the window, mean [min, max] over seeds.\n")
    print("| method | seeds | episodes | safety cost before | after | violations before | after | reward before | after |")
    print("|---|---|---|---|---|---|---|---|---|")
    for method in ("ppo-lag", "trpo-lag", "cpo", "mbppo-lag"):
        after, before = runs(results, method), runs(before_root, method)
        common = sorted(set(after) & set(before))
        after = {k: after[k] for k in common}
        before = {k: before[k] for k in common}
        if not common:
            continue
        for lo in range(0, EPISODES, window):
            hi = lo + window
            cells = []
            for key in ("safety_cost", "violations", "reward"):
                cells += [cell(window_means(before, key, lo, hi)), cell(window_means(after, key, lo, hi))]
            print(f"| {method} | {len(common)} | {lo}-{hi - 1} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
