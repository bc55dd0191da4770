#!/bin/bash
# Times the first EPISODES episodes of one NLBAC seed in our code and in the authors' code, one after
# the other on the same machine, each single-threaded, with the task's README settings on both sides
# (issue 16, item 6). The two codes draw different random numbers, so their episodes differ in length:
# compare the time per environment step (every step of these tasks runs the same number of updates
# once the warm-up is over), not per episode.
#
# Usage: REF_DIR=... experiments/timing/side_by_side.sh TASK SEED EPISODES OUTDIR ["BESIDE"]
#   TASK: unicycle | pvtol | car-following; BESIDE: what else ran on the machine (recorded as given).
#   Writes OUTDIR/ours/ (progress.csv, run.json of `nlbac train`), OUTDIR/theirs/ (run_authors.sh's
#   capture), OUTDIR/ours_time.txt and OUTDIR/theirs_time.txt (/usr/bin/time -v), and
#   OUTDIR/timing.json (both sides' wall per step and per episode over the first EPISODES episodes,
#   the commit, the machine, the command) via side_by_side.py.
# Run from the repository root after `cargo build --release`.
set -euo pipefail
TASK=$1; SEED=$2; EPISODES=$3; OUT=$4; BESIDE=${5:-"not recorded"}
HERE=$(cd "$(dirname "$0")" && pwd)
ROOT=$(cd "$HERE/../.." && pwd)
[ -x "$ROOT/target/release/nlbac" ] || { echo "side_by_side.sh: build first (cargo build --release)" >&2; exit 2; }
: "${REF_DIR:?side_by_side.sh: set REF_DIR (experiments/authors_code/README.md)}"
[ -e "$OUT" ] && { echo "side_by_side.sh: $OUT exists; choose a new directory" >&2; exit 2; }
mkdir -p "$OUT" && OUT=$(cd "$OUT" && pwd)   # absolute: run_authors.sh changes directory
COMMIT=$(git -C "$ROOT" rev-parse --short HEAD)
git -C "$ROOT" diff --quiet HEAD || COMMIT="$COMMIT-dirty"
STARTED=$(date -u +%FT%TZ)

RAYON_NUM_THREADS=1 /usr/bin/time -v -o "$OUT/ours_time.txt" "$ROOT/target/release/nlbac" train \
  --algo nlbac --env "$TASK" --seed "$SEED" --episodes "$EPISODES" --out "$OUT/ours" --threads 1 --quiet
STOP_AFTER=$EPISODES /usr/bin/time -v -o "$OUT/theirs_time.txt" \
  "$ROOT/experiments/authors_code/run_authors.sh" "$TASK" "$SEED" "$OUT/theirs"

python3 "$HERE/side_by_side.py" "$TASK" "$EPISODES" "$OUT" \
  --commit "$COMMIT" --started "$STARTED" --beside "$BESIDE" \
  --command "REF_DIR=\$REF_DIR experiments/timing/side_by_side.sh $TASK $SEED $EPISODES $OUT"
