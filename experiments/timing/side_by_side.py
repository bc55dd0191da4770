"""Summarises one side-by-side timing run of side_by_side.sh into OUTDIR/timing.json and prints a row.

Usage: python3 side_by_side.py TASK EPISODES OUTDIR --commit C --started T --beside B --command CMD

Per side, over the first EPISODES episodes:
  - steps: environment steps in those episodes;
  - wall_s: from the process start to the end of episode EPISODES (ours: the trainer's cumulative
    `wall_seconds`; theirs: the time of the EPISODES-th wandb.log() call minus the start time in
    run_info.txt, whole seconds), so both include the start-up;
  - s_per_step_after_first: wall per step over episodes 1..EPISODES-1 (start-up and the first
    episode's warm-up left out; every later step runs the task's updates per step);
  - user_s, max_rss_mb: from /usr/bin/time -v of the whole process (theirs: run_authors.sh and its
    python, which runs a few seconds past the last episode before the stop).
"""
import argparse, csv, datetime, json, re


def ours(outdir, episodes):
    with open(f"{outdir}/ours/progress.csv") as f:
        rows = list(csv.DictReader(f))[:episodes]
    if len(rows) < episodes:
        raise SystemExit(f"side_by_side.py: ours has {len(rows)} episodes, fewer than {episodes}")
    steps = [int(r["steps"]) for r in rows]
    ends = [float(r["wall_seconds"]) for r in rows]
    return steps, ends


def theirs(outdir, episodes):
    with open(f"{outdir}/theirs/run_info.txt") as f:
        started = re.search(r"start=(\S+)", f.readline()).group(1)
    start = datetime.datetime.strptime(started, "%Y-%m-%dT%H:%M:%SZ").replace(
        tzinfo=datetime.timezone.utc).timestamp()
    with open(f"{outdir}/theirs/wandb_log.jsonl") as f:
        logs = [json.loads(l) for l in f if l.endswith("\n")][:episodes]
    if len(logs) < episodes:
        raise SystemExit(f"side_by_side.py: theirs has {len(logs)} episodes, fewer than {episodes}")
    return [int(d["Episode Length"]) for d in logs], [d["_time"] - start for d in logs]


def gnu_time(path):
    text = open(path).read()
    user = float(re.search(r"User time \(seconds\): ([\d.]+)", text).group(1))
    rss_kb = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", text).group(1))
    return user, rss_kb / 1024


def side(steps, ends, time_file):
    user_s, rss_mb = gnu_time(time_file)
    later_steps = sum(steps[1:])
    return {
        "steps": sum(steps),
        "steps_per_episode": steps,
        "wall_s": round(ends[-1], 3),
        "s_per_step_after_first": round((ends[-1] - ends[0]) / later_steps, 6) if later_steps else None,
        "user_s": user_s,
        "max_rss_mb": round(rss_mb, 1),
    }


def main():
    p = argparse.ArgumentParser()
    p.add_argument("task"), p.add_argument("episodes", type=int), p.add_argument("outdir")
    for flag in ("--commit", "--started", "--beside", "--command"):
        p.add_argument(flag, required=True)
    a = p.parse_args()
    cpu = next(l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name"))
    ours_side = side(*ours(a.outdir, a.episodes), f"{a.outdir}/ours_time.txt")
    theirs_side = side(*theirs(a.outdir, a.episodes), f"{a.outdir}/theirs_time.txt")
    record = {
        "task": a.task, "episodes": a.episodes, "command": a.command, "commit": a.commit,
        "started_utc": a.started, "machine": f"{cpu}, one thread per side, run one after the other",
        "beside": a.beside, "ours": ours_side, "theirs": theirs_side,
        "ratio_per_step_after_first": round(
            theirs_side["s_per_step_after_first"] / ours_side["s_per_step_after_first"], 2),
    }
    with open(f"{a.outdir}/timing.json", "w") as f:
        json.dump(record, f, indent=1)
        f.write("\n")
    o, t = ours_side, theirs_side
    print(f"| {a.task} | {a.episodes} | {o['steps']} / {t['steps']} | {o['wall_s']:.0f} / {t['wall_s']:.0f} | "
          f"{o['s_per_step_after_first'] * 1e3:.1f} / {t['s_per_step_after_first'] * 1e3:.1f} | "
          f"{record['ratio_per_step_after_first']:.2f} | {o['max_rss_mb']:.0f} / {t['max_rss_mb']:.0f} |")


if __name__ == "__main__":
    main()
