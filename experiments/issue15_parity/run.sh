#!/usr/bin/env bash
# Issue 15's refactor check: short runs of all seven algorithms, made by a
# binary before and a binary after the task seam, must write the same
# progress.csv cell for cell (timing columns aside), and both must pass the
# golden update record.
#
#   bash experiments/issue15_parity/run.sh BEFORE_BIN AFTER_BIN OUT_DIR
#
# BEFORE_BIN: `cargo build --release` of a checkout of e5fc524 (target/release/nlbac);
# AFTER_BIN: the same at the commit under test. Writes OUT_DIR/{before,after}/<algo>/
# and prints the comparison (compare.py) and both check-update verdicts.
set -euo pipefail
before=$1; after=$2; out=$3
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
for side in before after; do
  bin=$before; [ "$side" = after ] && bin=$after
  for algo in nlbac sac-rcbf mbppo-lag lac cpo ppo-lag trpo-lag; do
    # Enough episodes for each method's first updates: NLBAC updates from step
    # 257, the on-policy methods after a 1200-step epoch, MBPPO-Lag after its
    # 3000-step model epoch.
    case $algo in nlbac) eps=3;; mbppo-lag) eps=11;; *) eps=6;; esac
    "$bin" train --algo "$algo" --env car-following --seed 3 --episodes "$eps" \
      --out "$out/$side/$algo" --quiet --checkpoint-every 1 --force > /dev/null
  done
  echo "check-update ($side): $("$bin" check-update --record "$root/tests/data/golden_update/golden_update_seed0.safetensors" > /dev/null && echo pass || echo FAIL)"
done
for algo in nlbac sac-rcbf mbppo-lag lac cpo ppo-lag trpo-lag; do
  python3 "$here/compare.py" "$out/before/$algo/progress.csv" "$out/after/$algo/progress.csv"
done
