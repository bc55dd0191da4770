#!/usr/bin/env bash
# Do the default build and the portable-numerics build
# (every default feature but `avx512`: no AVX-512 kernels) give the same numbers on this
# CPU? Compares, between the two `nlbac` binaries, the golden-update replay
# (`check-update`) and short training runs (every non-timing column of
# progress.csv and every tensor of the final checkpoint), and prints the
# numerics each build recorded. On an AVX2 CPU both builds take the same
# kernels, so everything must match; on an AVX-512 CPU the default build's
# numbers differ (that is what the portable build is for).
#
# Usage: paper/portable_numerics.sh [DEFAULT_BIN PORTABLE_BIN]
#   (default: builds both, into target/ and target/portable/)
# Environment: EPISODES=2, ALGOS="nlbac ppo-lag sac-rcbf"
set -euo pipefail
cd "$(dirname "$0")/.."
source paper/numerics_builds.sh "$@"
status=0
same() { if cmp -s "$2" "$3"; then echo "identical: $1"; else echo "DIFFERENT: $1"; status=1; fi; }

for build in default portable; do
  bin_var=${build}_bin
  "${!bin_var}" check-update --record tests/data/golden_update/golden_update_seed0.safetensors > "$work/check-update.$build"
  for algo in ${ALGOS:-nlbac ppo-lag sac-rcbf}; do
    "${!bin_var}" train --algo "$algo" --env car-following --seed 0 --episodes "${EPISODES:-2}" --out "$work/$algo.$build" --quiet
  done
done
same "check-update on the golden record" "$work/check-update.default" "$work/check-update.portable"
for algo in ${ALGOS:-nlbac ppo-lag sac-rcbf}; do
  for build in default portable; do
    python3 - "$work/$algo.$build" > "$work/$algo.$build.digest" <<'PY'
import csv, hashlib, json, struct, sys
run = sys.argv[1]
rows = list(csv.DictReader(open(f"{run}/progress.csv")))
cols = [c for c in rows[0] if "second" not in c]  # wall_seconds, updates_per_second: timing
print("progress.csv", hashlib.sha256(json.dumps([[r[c] for c in cols] for r in rows]).encode()).hexdigest())
raw = open(f"{run}/checkpoint.safetensors", "rb").read()
n = struct.unpack("<Q", raw[:8])[0]
header = json.loads(raw[8:8 + n])
meta = header.pop("__metadata__")
print("tensors", hashlib.sha256(raw[8 + n:]).hexdigest())
print("numerics", meta.get("numerics"), file=sys.stderr)
PY
  done
  same "$algo: progress.csv (non-timing columns) and checkpoint tensors" "$work/$algo.default.digest" "$work/$algo.portable.digest"
done
exit $status
