"""Window-by-window comparison of our constrained on-policy baselines with
OmniSafe's (issue 22), from the committed per-episode CSVs alone.

    python3 paper/yardstick_windows.py [RESULTS] [YARDSTICK] [WINDOW]

RESULTS (default experiments/results) holds our runs `<method>/s<seed>/`,
YARDSTICK (default experiments/omnisafe_yardstick/results) OmniSafe's
`<Algo>/s<seed>/`; WINDOW is the window length in episodes (default 50).
Only runs with 200 episodes count. For every pair (ours, OmniSafe's) and
window it prints, per metric, our mean over seeds with [min, max], OmniSafe's
with [min, max], and whether our mean lies inside, above or below their
range. Standard library only.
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


if __name__ == "__main__":
    main()
