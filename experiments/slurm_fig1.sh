#!/usr/bin/env bash
# Fig. 1 on a cluster: one array task per shard, each running its share of the
# (method, seed) jobs as single-threaded processes; then one plotting step
# merges whatever runs exist. Submit with:  sbatch --array=1-20 experiments/slurm_fig1.sh
# and, after the array has finished:        cargo run --release --example reproduce_fig1 -- --full --plot-only
#SBATCH --job-name=nlbac-fig1
#SBATCH --cpus-per-task=2
#SBATCH --time=04:00:00
set -euo pipefail
cd "${SLURM_SUBMIT_DIR:-$(dirname "$0")/..}"
shards=${SLURM_ARRAY_TASK_COUNT:-20}
cargo run --release --example reproduce_fig1 -- --full --jobs "${SLURM_CPUS_PER_TASK:-2}" \
  --shard "${SLURM_ARRAY_TASK_ID:-1}/${shards}"
# The same with GNU parallel on one machine:
#   parallel -j 4 cargo run --release --example reproduce_fig1 -- --full --jobs 1 --shard {}/4 ::: 1 2 3 4
