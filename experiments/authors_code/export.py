"""Turns the wandb.log() calls captured from a run of the authors' code into a per-episode CSV.

Usage: python export.py TASK RUN_DIR OUT_CSV
  TASK as run_authors.sh takes it (a -learned-barrier variant logs the same keys as its task).
  RUN_DIR holds wandb_log.jsonl and run_info.txt (written by run_authors.sh).
Columns: episode, steps, reward, violations, safety_cost, reached, wall_seconds
  - reward, violations, safety_cost: the logged 'Episode Reward', 'Episode Number of Safety
    Violations', 'Episode Safety Cost' (for PVTOL these sum the hazard, pilot and altitude terms,
    as the authors' main.py does);
  - reached: car following logs 'Episode Number of reaching destination'; Unicycle and PVTOL log no
    goal flag, and their episodes end early only at the goal (at 1200 / 2000 steps otherwise), so
    reached = 1 if 'Episode Length' is below that limit (a goal met on exactly the last step counts
    as not reached);
  - wall_seconds: time between this log call and the previous one (the first: since the start
    time in run_info.txt), i.e. the episode's wall time including its updates.
  - alpha_mean: only where their logger's progress.txt (under RUN_DIR/*/*/) has 'Averagealpha' (the
    Unicycle codes log it): the entropy temperature averaged over the episode's updates.
Safe to run while training is still going: a partially written last line is skipped.
"""
import datetime, glob, json, re, sys

MAX_STEPS = {"unicycle": 1200, "pvtol": 2000}


def main(task, run_dir, out_csv):
    with open(f"{run_dir}/run_info.txt") as f:
        started = re.search(r"start=(\S+)", f.readline()).group(1)
    start = datetime.datetime.strptime(started, "%Y-%m-%dT%H:%M:%SZ").replace(
        tzinfo=datetime.timezone.utc).timestamp()
    task = task.removesuffix("-learned-barrier")
    rows, last = [], start
    with open(f"{run_dir}/wandb_log.jsonl") as f:
        for line in f:
            if not line.endswith("\n"):
                break
            d = json.loads(line)
            if task in MAX_STEPS:
                reached = int(d["Episode Length"] < MAX_STEPS[task])
            else:
                reached = int(d["Episode Number of reaching destination"])
            rows.append([len(rows), d.get("Episode Length", ""), repr(float(d["Episode Reward"])),
                         d["Episode Number of Safety Violations"], repr(float(d["Episode Safety Cost"])),
                         reached, "%.3f" % (d["_time"] - last)])
            last = d["_time"]
    header = "episode,steps,reward,violations,safety_cost,reached,wall_seconds"
    alphas = logged_alpha(run_dir)
    if alphas is not None:
        header += ",alpha_mean"
        rows = [r + [alphas[i] if i < len(alphas) else ""] for i, r in enumerate(rows)]
    with open(out_csv, "w") as f:
        f.write(header + "\n")
        for r in rows:
            f.write(",".join(str(v) for v in r) + "\n")
    print(f"{run_dir}: {len(rows)} episodes -> {out_csv}")


def logged_alpha(run_dir):
    """Per-episode 'Averagealpha' of their EpochLogger's progress.txt, or None where it is not logged."""
    paths = glob.glob(f"{run_dir}/*/*/progress.txt")
    if len(paths) != 1:
        return None
    with open(paths[0]) as f:
        lines = [l for l in f if l.endswith("\n")]
    header = lines[0].rstrip("\n").split("\t")
    if "Averagealpha" not in header:
        return None
    column = header.index("Averagealpha")
    return [l.rstrip("\n").split("\t")[column] for l in lines[1:]]


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: export.py TASK RUN_DIR OUT_CSV")
    main(*sys.argv[1:])
