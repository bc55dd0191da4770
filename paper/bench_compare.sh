#!/usr/bin/env bash
# Same-machine comparison of the benchmark across commits (the numbers in
# paper/performance.md). Builds `examples/bench` at each commit in a git
# worktree (sharing one target dir), then runs them interleaved, one thread.
# Usage: paper/bench_compare.sh COMMIT... (default: the commits of the report)
set -euo pipefail
cd "$(dirname "$0")/.."
commits=${*:-"6ccac6e ebfc291 HEAD"}
target=${BENCH_TARGET_DIR:-target/bench_compare}
mkdir -p "$target/bin"
for c in $commits; do
  rev=$(git rev-parse --short "$c")
  if [ ! -x "$target/bin/bench-$rev" ]; then
    wt=$(mktemp -d)
    git worktree add -f "$wt" "$rev" >/dev/null
    find "$wt/src" "$wt/experiments" -name '*.rs' -exec touch {} +
    (cd "$wt" && CARGO_TARGET_DIR="$OLDPWD/$target" cargo build --release --example bench -q)
    cp "$target/release/examples/bench" "$target/bin/bench-$rev"
    git worktree remove --force "$wt"
  fi
done
for round in 1 2 3; do
  for c in $commits; do
    rev=$(git rev-parse --short "$c")
    echo "## $rev round $round"
    RAYON_NUM_THREADS=1 "$target/bin/bench-$rev" --reps 30
  done
done
