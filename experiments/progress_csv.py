"""Reading the `progress.csv` that every training run writes, for the scripts in this folder.

A run directory holds one `progress.csv`: a header, then one row per episode (column `episode`
counts from 0). Cells are decimal text; a column logged only on some episodes (an update's losses,
an outer epoch's multiplier) is empty or NaN on the others. `reached` is the episode's goal
indicator on Unicycle and PVTOL (the number of steps at the goal on car following): an episode
counts as a goal episode when it is above 0.

The scripts import this module by name, which works because Python puts a script's own folder
first on its path (`python3 experiments/<script>.py ...`).
"""
import csv
import math
import os


def progress_path(run_dir):
    """The path of RUN_DIR's progress.csv."""
    return os.path.join(run_dir, "progress.csv")


def read_rows(run_dir):
    """The rows of RUN_DIR/progress.csv, each a dict from column name to cell text."""
    with open(progress_path(run_dir), newline="") as f:
        return list(csv.DictReader(f))


def number(cell):
    """The cell as a float, or None when it is empty, NaN or not a number."""
    try:
        v = float(cell)
    except ValueError:
        return None
    return None if math.isnan(v) else v


def per_episode(row, column):
    """The value of COLUMN that window means average: `reached` as a 0/1 goal indicator, any other
    column as its number (an unparsable cell raises, since a mean over it would be meaningless)."""
    v = float(row[column])
    return float(v > 0) if column == "reached" else v


def window_mean(rows, column):
    """The mean of `per_episode(row, COLUMN)` over ROWS (which must not be empty)."""
    return sum(per_episode(r, column) for r in rows) / len(rows)


def format_mean(mean, column):
    """A window mean as the write-ups print it: rates (`reached`) and values below 10 in magnitude
    with 2 decimals, others with 1."""
    return f"{mean:.2f}" if column == "reached" or abs(mean) < 10 else f"{mean:.1f}"


def windows(n, width):
    """The row ranges of the window tables, as (label, start, end) with END exclusive: consecutive
    windows of WIDTH episodes over the first N (the last may be shorter), then all N."""
    spans = [(f"{a}-{min(a + width, n) - 1}", a, min(a + width, n)) for a in range(0, n, width)]
    return spans + [(f"all {n}", 0, n)]
