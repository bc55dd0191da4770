"""Episode-level facts of one run's progress.csv, the ones the write-ups quote.

Usage: python3 experiments/run_facts.py RUN_DIR [--episodes N] [--columns COL[,COL...]]
                                        [--every K]

Prints, for the run's first N episodes (all if N is not given):
- the goal episodes (reached > 0), each with its length in steps, and how many fall in the last 50;
- the first episode whose 10-episode window (itself and the 9 before) has a goal rate of at least 1/2;
- the episodes with violations, each with its count;
- for each column named in --columns (e.g. qp_interventions, alpha, loss_policy, lambda,
  reverted): its median, minimum and maximum with the episodes where they occur, its value in the
  last episode, and, with --every K, its value every K episodes (every logged value of a column
  logged in fewer than half the episodes).
Cells that are empty or NaN (a column logged only on update episodes) are skipped.
"""
import argparse

from progress_csv import number, progress_path, read_rows


def span_list(episodes):
    """Compress sorted episode numbers into runs: [3, 4, 5, 9] -> '3-5, 9'."""
    runs, start, prev = [], None, None
    for e in episodes:
        if start is None:
            start = prev = e
        elif e == prev + 1:
            prev = e
        else:
            runs.append((start, prev))
            start = prev = e
    if start is not None:
        runs.append((start, prev))
    return ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs) or "none"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--episodes", type=int)
    ap.add_argument("--columns", default="")
    ap.add_argument("--every", type=int)
    args = ap.parse_args()
    path = progress_path(args.run_dir)
    rows = read_rows(args.run_dir)
    if args.episodes is not None:
        if len(rows) < args.episodes:
            raise SystemExit(f"{path}: {len(rows)} episodes logged, fewer than --episodes {args.episodes}")
        rows = rows[: args.episodes]
    if not rows:
        raise SystemExit(f"{path}: no episodes logged")
    n = len(rows)
    episode = [int(r["episode"]) for r in rows]
    goal = [number(r["reached"]) or 0.0 for r in rows]
    print(f"{path}: {n} episodes ({episode[0]}-{episode[-1]}), {int(rows[-1]['total_steps'])} steps")

    goals = [i for i in range(n) if goal[i] > 0]
    last50 = sum(1 for i in goals if i >= n - 50)
    print(f"goal episodes: {len(goals)} ({last50} in the last {min(50, n)}): {span_list([episode[i] for i in goals])}")
    if goals:
        lengths = sorted(int(rows[i]["steps"]) for i in goals)
        print(f"  their lengths: {lengths[0]}-{lengths[-1]} steps (median {lengths[len(lengths) // 2]})")
    half = next((episode[i] for i in range(9, n) if sum(goal[j] > 0 for j in range(i - 9, i + 1)) >= 5), None)
    print(f"first 10-episode goal rate of 1/2: {'never' if half is None else f'episode {half}'}")

    bad = [(episode[i], number(rows[i]["violations"]) or 0.0) for i in range(n)]
    bad = [(e, v) for e, v in bad if v > 0]
    print(f"episodes with violations: {len(bad)}" + (": " + ", ".join(f"{e} ({v:g})" for e, v in bad[:40]) if bad else ""))
    if len(bad) > 40:
        print(f"  ... and {len(bad) - 40} more")

    for col in [c for c in args.columns.split(",") if c]:
        if col not in rows[0]:
            raise SystemExit(f"{path}: no column {col!r}; columns: {', '.join(rows[0])}")
        logged = [(episode[i], number(rows[i][col])) for i in range(n)]
        logged = [(e, v) for e, v in logged if v is not None]
        if not logged:
            print(f"{col}: never logged")
            continue
        values = sorted(v for _, v in logged)
        lo = min(logged, key=lambda ev: ev[1])
        hi = max(logged, key=lambda ev: ev[1])
        print(f"{col}: {len(logged)} logged, median {values[len(values) // 2]:.6g}, "
              f"min {lo[1]:.6g} (episode {lo[0]}), max {hi[1]:.6g} (episode {hi[0]}), last {logged[-1][1]:.6g} (episode {logged[-1][0]})")
        if args.every:
            # A column logged on few episodes (once per outer epoch, say) is printed whole.
            sparse = len(logged) < n / 2
            print("  " + ", ".join(f"{e}: {v:.4g}" for e, v in logged if sparse or e % args.every == 0 or e == logged[-1][0]))


if __name__ == "__main__":
    main()
