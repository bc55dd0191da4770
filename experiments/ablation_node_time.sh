#!/usr/bin/env bash
# Ablation of our one deliberate deviation from the reference (paper/NOTES.md #1):
# train NLBAC with the reference's NODE time convention (t = (k+1) dt in the NODE
# memory) on the seeds of the reference curves, for the episodes where our
# curves and the authors' differ most. Usage: experiments/ablation_node_time.sh [EPISODES] [SEEDS...]
set -euo pipefail
cd "$(dirname "$0")/.."
episodes=${1:-30}
shift || true
seeds=${*:-0 1 2}
cargo build --release --bin nlbac
mkdir -p experiments/ablation_node_time
git rev-parse --short HEAD > experiments/ablation_node_time/COMMIT   # the code the binary was built from
for s in $seeds; do
  RAYON_NUM_THREADS=1 target/release/nlbac train --algo nlbac --env car-following --seed "$s" \
    --episodes "$episodes" --config experiments/configs/node_time_reference.json \
    --out "experiments/ablation_node_time/s$s" --resume --quiet &
done
wait
