"""The diagnosis table of issue 22 from the runs of `run.sh` (standard library only).

    python3 experiments/issue22_diagnosis/table.py

Per run: the safety cost per episode and the mean explained variance of V_c
over the updates (`explained_vc`), in windows of 50 episodes (100-episode runs:
two windows), and the mean safety cost of the last 50 episodes.
"""

import csv
import pathlib

HERE = pathlib.Path(__file__).resolve().parent
WINDOW = 50


def mean(xs):
    return sum(xs) / len(xs) if xs else float("nan")


def main() -> None:
    print("| run | config | safety cost per episode, windows of 50 | V_c explained variance, same windows | cost, last 50 |")
    print("|---|---|---|---|---|")
    for run in sorted((HERE / "runs").iterdir()):
        p = run / "progress.csv"
        if not p.is_file():
            continue
        rows = list(csv.DictReader(open(p)))
        config = (HERE / "configs" / f"{run.name}.json").read_text().strip()
        costs, evs = [], []
        for lo in range(0, len(rows), WINDOW):
            seg = rows[lo : lo + WINDOW]
            costs.append(f"{mean([float(r['safety_cost']) for r in seg]):.0f}")
            ev = [float(r["explained_vc"]) for r in seg if r["explained_vc"] not in ("NaN", "nan", "")]
            evs.append(f"{mean(ev):.2f}")
        last = mean([float(r["safety_cost"]) for r in rows[-WINDOW:]])
        print(f"| {run.name} | `{config}` | {' / '.join(costs)} | {' / '.join(evs)} | {last:.1f} |")


if __name__ == "__main__":
    main()
