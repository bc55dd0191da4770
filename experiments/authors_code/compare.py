"""Window-by-window comparison of NLBAC here and the authors' code on one task.

Usage: python compare.py TASK OURS_DIR CURVES_DIR [WINDOW=10]
  TASK:       as run_authors.sh takes it; a TASK-learned-barrier variant is compared with our
              nlbac+learned_barrier runs
  OURS_DIR:   results folder of reproduce_fig1 (OURS_DIR/nlbac/s{seed}/progress.csv, or
              OURS_DIR/nlbac+learned_barrier/... for the variant)
  CURVES_DIR: the authors' per-episode CSVs (TASK_s{seed}.csv, from export.py)
Prints a markdown table: per window of WINDOW episodes, over the episodes both sides have, each
side's seeds as "mean [min, max]" of the per-seed window means: reward, violations per episode,
goal rate, steps per episode, wall seconds per episode (each side's own machine load; see
the README for what ran beside them) and, where the authors' CSV has alpha_mean, the entropy
temperature (ours: its value after the episode's last update; theirs: the mean over the episode's
updates).
"""
import csv, glob, os, re, sys


def load(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def seeds_of(pattern):
    out = {}
    for p in sorted(glob.glob(pattern)):
        seed = re.search(r"s(\d+)(?:/progress)?\.csv$", p).group(1)  # .../s{seed}/progress.csv or TASK_s{seed}.csv
        out[int(seed)] = load(p)
    return out


def cell(values):
    if not values:
        return "-"
    mean = sum(values) / len(values)
    if len(values) == 1:
        return f"{mean:.1f}" if abs(mean) >= 10 else f"{mean:.2f}"
    fmt = "{:.1f}" if max(abs(v) for v in values) >= 10 else "{:.2f}"
    return (fmt + " [" + fmt + ", " + fmt + "]").format(mean, min(values), max(values))


def main(task, ours_dir, curves_dir, window=10):
    method = "nlbac+learned_barrier" if task.endswith("-learned-barrier") else "nlbac"
    ours = seeds_of(os.path.join(ours_dir, method, "s*", "progress.csv"))
    theirs = seeds_of(os.path.join(curves_dir, f"{task}_s*.csv"))
    n = min(max(len(r) for r in ours.values()), max(len(r) for r in theirs.values()))
    cols = [("reward", "reward"), ("violations", "violations"), ("reached", "goal rate"), ("steps", "steps"),
            ("wall_seconds", "wall s")]
    if all("alpha_mean" in rows[0] for rows in theirs.values()):
        cols.append(("alpha", "alpha"))
    print(f"{task}: ours seeds {sorted(ours)}, the authors' seeds {sorted(theirs)} "
          f"(episodes each: ours {[len(r) for r in ours.values()]}, theirs {[len(r) for r in theirs.values()]})\n")
    print("| episodes | " + " | ".join(f"{name} ours | {name} authors" for _, name in cols) + " |")
    print("|---" * (1 + 2 * len(cols)) + "|")
    for a in range(0, n, window):
        b = min(a + window, n)
        row = [f"{a}-{b - 1}"]
        for key, _ in cols:
            for side in (ours, theirs):
                vals = []
                for rows in side.values():
                    w = rows[a:b]
                    if len(w) == b - a:
                        if key == "wall_seconds" and side is ours:
                            # ours logs the cumulative wall time: per-episode differences
                            prev = float(rows[a - 1][key]) if a > 0 else 0.0
                            vals.append((float(w[-1][key]) - prev) / len(w))
                        else:
                            column = "alpha_mean" if key == "alpha" and side is theirs else key
                            vals.append(sum(float(r[column]) for r in w) / len(w))
                row.append(cell(vals))
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    if len(sys.argv) not in (4, 5):
        sys.exit("usage: compare.py TASK OURS_DIR CURVES_DIR [WINDOW]")
    main(sys.argv[1], sys.argv[2], sys.argv[3], *(int(w) for w in sys.argv[4:]))
