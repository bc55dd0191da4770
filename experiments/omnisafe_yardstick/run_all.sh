#!/usr/bin/env bash
# Every yardstick run: OmniSafe's PPOLag, TRPOLag and CPO, seeds FIRST..LAST
# (default 0..4), 200 episodes each, into results/<algo>/s<seed>/; a finished
# run (progress.csv present) is skipped, so the script resumes.
# Usage: REF_DIR=... VENV=... run_all.sh [FIRST] [LAST]
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
: "${REF_DIR:?set REF_DIR to the NLBAC repository of the paper authors}" "${VENV:?set VENV to the venv made by setup.sh}"
first=${1:-0}; last=${2:-4}
for seed in $(seq "$first" "$last"); do
  for algo in PPOLag TRPOLag CPO; do
    out="$here/results/$algo/s$seed"
    [ -f "$out/progress.csv" ] && continue
    rm -rf "$out"
    "$VENV/bin/python" "$here/run_omnisafe.py" --algo "$algo" --seed "$seed" --out "$out" > /dev/null
    echo "$algo seed $seed done"
  done
done
