"""Window table of one run's progress.csv, as the results READMEs show it.

Usage: python3 experiments/summarize_run.py RUN_DIR [WINDOW=50]
Prints a markdown table: per window of WINDOW episodes and over all, the mean
reward, violations per episode, goal rate (episodes with reached > 0: for
Unicycle and PVTOL, those that end at the goal), steps per episode and backup
steps per episode.
"""
import sys

from progress_csv import format_mean, read_rows, window_mean, windows

COLUMNS = [("reward", "reward"), ("violations per episode", "violations"), ("goal rate", "reached"),
           ("steps per episode", "steps"), ("backup steps per episode", "backup_steps")]


def main(run_dir, window=50):
    rows = read_rows(run_dir)
    print("| episodes | " + " | ".join(title for title, _ in COLUMNS) + " |")
    print("|---|" + "---|" * len(COLUMNS))
    for label, a, b in windows(len(rows), window):
        cells = [format_mean(window_mean(rows[a:b], column), column) for _, column in COLUMNS]
        print(f"| {label} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1], *(int(w) for w in sys.argv[2:]))
