#!/usr/bin/env bash
# Do committed runs made on one CPU kind reproduce on this one? For each
# listed run, trains its first K episodes again with the default build and
# with the portable-numerics build (no `avx512` feature), and compares every
# non-timing column of those K rows with the committed
# experiments/results_<task>/<method>/s<seed>/progress.csv. Prints the CPU kind
# each side recorded (run.json's numerics; the check's own from each
# build's checkpoint).
#
# What it is for: the runs of the three-task benchmark were made on an AVX2
# machine; a later session may run on an AVX-512 one. The default build
# takes gemm's AVX-512 kernels there and so differs from the committed rows;
# the portable build takes the AVX2+FMA kernels on both, so it should match,
# except where src/provenance.rs says it cannot (SAC-RCBF's GP goes through
# faer, which follows the CPU; products with an inner dimension above 512
# are blocked by the L1 cache gemm detects).
#
# Usage: paper/cross_cpu_numerics.sh [DEFAULT_BIN PORTABLE_BIN]
#   (default: builds both, into target/ and target/portable/)
# Environment: RUNS="task:method:seed:K ..." (default below).
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -eq 2 ]; then
  default_bin=$1 portable_bin=$2
else
  cargo build --release -q --bin nlbac
  cargo build --release -q --bin nlbac --no-default-features --features cli,report,mimalloc --target-dir target/portable
  default_bin=target/release/nlbac portable_bin=target/portable/release/nlbac
fi
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
export RAYON_NUM_THREADS=1
runs=${RUNS:-"unicycle:lac:0:30 unicycle:nlbac:3:20 unicycle:ppo-lag:0:20 pvtol:cpo:0:10 unicycle:mbppo-lag:0:20 unicycle:sac-rcbf:0:5"}
echo "this machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(grep -o -m1 'avx512f' /proc/cpuinfo || echo 'no avx512f')"
for spec in $runs; do
  IFS=: read -r task method seed k <<< "$spec"
  committed=experiments/results_$task/$method/s$seed
  env=$task
  for build in default portable; do
    bin_var=${build}_bin
    "${!bin_var}" train --algo "$method" --env "$env" --seed "$seed" --episodes "$k" --config "$committed/config.json" \
      --out "$work/$task.$method.$build" --quiet 2> "$work/$task.$method.$build.log"
  done
  python3 - "$committed" "$work/$task.$method.default" "$work/$task.$method.portable" "$k" <<'PY'
import csv, json, struct, sys
committed, default, portable, k = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
def rows(run):
    r = list(csv.DictReader(open(f"{run}/progress.csv")))[:k]
    cols = [c for c in r[0] if "second" not in c]  # wall_seconds, updates_per_second: timing
    return cols, [[row[c] for c in cols] for row in r]
def kind(numerics):
    return {"avx512": "AVX-512", "avx2+fma": "AVX2"}.get((numerics or {}).get("linalg_kernels"), "unrecorded") + \
        f" (gemm {(numerics or {}).get('gemm_kernels', '?')})"
def checkpoint_numerics(run):
    raw = open(f"{run}/checkpoint.safetensors", "rb").read()
    n = struct.unpack("<Q", raw[:8])[0]
    meta = json.loads(raw[8:8 + n])["__metadata__"]
    return json.loads(meta["numerics"]) if "numerics" in meta else None
try:
    recorded = json.load(open(f"{committed}/run.json")).get("numerics")
except FileNotFoundError:
    recorded = None
cols, ref = rows(committed)
name = committed.split("results_")[1]
print(f"{name}, first {k} episodes; committed on {kind(recorded)}")
for label, run in [("default", default), ("portable", portable)]:
    c, mine = rows(run)
    assert c == cols, f"{label}: other columns"
    cells = [(i, cols[j]) for i in range(k) for j in range(len(cols)) if mine[i][j] != ref[i][j]]
    first = f"; first at episode {cells[0][0]}, column {cells[0][1]}" if cells else ""
    verdict = "identical" if not cells else f"DIFFERENT in {len(cells)} of {k * len(cols)} cells{first}"
    print(f"  {label:8} build on {kind(checkpoint_numerics(run))}: {verdict}")
PY
done
