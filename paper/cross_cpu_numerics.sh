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
# gemm also blocks products longer than 512 by the L1 data cache it reads
# from /sys/devices/system/cpu/*/cache (src/provenance.rs). EMULATE_L1D=SIZE:WAYS
# (e.g. 32K:8, an AVX2 EPYC's) runs both trainings in a private mount
# namespace where that directory shows this L1d instead of the real one
# (needs root, for unshare and mount).
#
# Usage: paper/cross_cpu_numerics.sh [DEFAULT_BIN PORTABLE_BIN]
#   (default: builds both, into target/ and target/portable/)
# Environment: RUNS="task:method:seed:K ..." (default below), EMULATE_L1D.
set -euo pipefail
cd "$(dirname "$0")/.."
source paper/numerics_builds.sh "$@"
launch=()
if [ -n "${EMULATE_L1D:-}" ]; then
  IFS=: read -r l1d_size l1d_ways <<< "$EMULATE_L1D"
  [ -n "$l1d_size" ] && [ -n "$l1d_ways" ] || { echo "error: EMULATE_L1D must be SIZE:WAYS, e.g. 32K:8" >&2; exit 2; }
  fake=$work/cpu
  for cache in /sys/devices/system/cpu/cpu[0-9]*/cache/index*; do
    copy=$fake/${cache#/sys/devices/system/cpu/}
    mkdir -p "$copy"
    for f in "$cache"/*; do [ -f "$f" ] && cat "$f" > "$copy/$(basename "$f")" 2>/dev/null || true; done
    if [ "$(cat "$cache/level")" = 1 ] && [ "$(cat "$cache/type")" != Instruction ]; then
      echo "$l1d_size" > "$copy/size"
      echo "$l1d_ways" > "$copy/ways_of_associativity"
    fi
  done
  unshare -m true 2>/dev/null || { echo "error: EMULATE_L1D needs unshare -m (root)" >&2; exit 2; }
  launch=(unshare -m bash -c 'mount --bind "$0" /sys/devices/system/cpu && exec "$@"' "$fake")
  echo "emulated L1d for gemm: $l1d_size, $l1d_ways-way"
fi
runs=${RUNS:-"unicycle:lac:0:30 unicycle:nlbac:3:20 unicycle:ppo-lag:0:20 pvtol:cpo:0:10 unicycle:mbppo-lag:0:20 unicycle:sac-rcbf:0:5"}
echo "this machine: $(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs), $(grep -o -m1 'avx512f' /proc/cpuinfo || echo 'no avx512f')"
for spec in $runs; do
  IFS=: read -r task method seed k <<< "$spec"
  committed=experiments/results_$task/$method/s$seed
  env=$task
  for build in default portable; do
    bin_var=${build}_bin
    "${launch[@]}" "${!bin_var}" train --algo "$method" --env "$env" --seed "$seed" --episodes "$k" --config "$committed/config.json" \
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
    n = numerics or {}
    l1d = f", L1d {n['l1d_cache']}" if n.get("l1d_cache") else ""
    return {"avx512": "AVX-512", "avx2+fma": "AVX2"}.get(n.get("linalg_kernels"), "unrecorded") + \
        f" (gemm {n.get('gemm_kernels', '?')}{l1d})"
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
