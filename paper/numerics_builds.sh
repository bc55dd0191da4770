# Sourced by paper/portable_numerics.sh and paper/cross_cpu_numerics.sh:
# from the repository root, sets default_bin and portable_bin (the two
# arguments when given, else builds both: the default build into target/ and
# the portable-numerics build, without the `avx512` feature, into
# target/portable/), a scratch directory $work removed on exit, and one
# thread per run.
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
