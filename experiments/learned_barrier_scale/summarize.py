"""Table of the learned-barrier variants on Unicycle, seed 0: what each does to SAC's temperature.

Usage: python3 experiments/learned_barrier_scale/summarize.py [--episodes 40] [--every 10]
Reads the committed README-settings run (experiments/results_unicycle/nlbac+learned_barrier/s0) and
the variants here (unicycle_s0_<variant>/progress.csv, each trained with unicycle_<variant>.json).
Prints two markdown tables: per variant and every EVERY-th episode, `alpha` (the entropy
temperature), `f_learned_barrier` and `f_clf` (the hinged means at the episode's last update) and the
constraint part of the policy loss; then per variant, over its first N episodes (fewer where its run
was stopped earlier, as the table says), the violations per episode, the goal rate and the largest
`alpha`.
"""
import argparse
import csv
import os

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
VARIANTS = [
    ("README settings (gamma_b 5, signal x1, plain CLF)", os.path.join(ROOT, "experiments/results_unicycle/nlbac+learned_barrier/s0")),
    ("signal x0.005", os.path.join(HERE, "unicycle_s0_scale_0.005")),
    ("CLF balanced", os.path.join(HERE, "unicycle_s0_balanced")),
    ("signal x0.005, CLF balanced", os.path.join(HERE, "unicycle_s0_scale_0.005_balanced")),
    ("gamma_b 0.5", os.path.join(HERE, "unicycle_s0_gamma_b_0.5")),
    ("PVTOL's SAC settings (batch 256, 1 update per step)", os.path.join(HERE, "unicycle_s0_pvtol_sac")),
]


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--every", type=int, default=10)
    a = p.parse_args()
    print(f"Unicycle, seed 0, at most {a.episodes} episodes per variant.\n")
    print("| variant | episode | alpha | f_learned_barrier | f_clf | policy loss, constraint part |")
    print("|---|---|---|---|---|---|")
    totals = []
    for name, run in VARIANTS:
        path = os.path.join(run, "progress.csv")
        if not os.path.exists(path):
            print(f"| {name} | (no run) | | | | |")
            continue
        rows = list(csv.DictReader(open(path)))
        rows = rows[: a.episodes]
        for i in sorted(set(list(range(0, len(rows), a.every)) + [len(rows) - 1])):
            r = rows[i]
            cells = [float(r[k]) for k in ("alpha", "f_learned_barrier", "f_clf", "loss_policy_constraint")]
            print(f"| {name} | {i} | " + " | ".join(f"{v:.3g}" for v in cells) + " |")
        viol = sum(float(r["violations"]) for r in rows) / len(rows)
        goal = sum(float(r["reached"]) > 0 for r in rows) / len(rows)
        totals.append((name, len(rows), viol, goal, max(float(r["alpha"]) for r in rows)))
    print("\n| variant | episodes | violations per episode | goal rate | largest alpha |")
    print("|---|---|---|---|---|")
    for name, n, viol, goal, amax in totals:
        print(f"| {name} | {n} | {viol:.1f} | {goal:.2f} | {amax:.3g} |")


if __name__ == "__main__":
    main()
