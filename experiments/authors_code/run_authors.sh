#!/bin/bash
# Runs the authors' NLBAC training (main.py of their public repository, commit 241348d) on this CPU,
# one thread, with the README command of a task (minus --cuda), and captures every wandb.log() call.
#
# Usage: run_authors.sh TASK SEED [OUTDIR]     TASK: car-following | unicycle | pvtol
#                                              | unicycle-learned-barrier | pvtol-learned-barrier
#        (the last two: their learned barrier certificate variant, neural_barrier_certificate/ in their
#        repository, with its README command)
#        STOP_AFTER=N run_authors.sh ...        stop once N episodes are logged
#        touch OUTDIR/STOP                      stop a running one early (after the episodes logged so far)
# Needs REF_DIR holding (see ../../README.md, "Against the authors' code"):
#   - the repository's task folders (NLBAC_SimulatedCarsFollowing_RL_training/, NLBAC_Unicycle_RL_training/,
#     NLBAC_pvtol_RL_training/, neural_barrier_certificate/), each task's sac_cbf_clf/model.py patched from
#     device("cuda") to device("cpu");
#   - venv/: torch, numpy 1.26.4, torchdiffeq 0.2.5, gym 0.15.7, joblib, psutil, tqdm, cloudpickle 1.2.2.
# The stand-ins for wandb, mpi4py and tensorflow come from ./stubs (next to this script).
# The episode count is the README's (200 / 200 / 400) so that the run is the authors' run; stop it
# whenever the budget is spent (or set STOP_AFTER): export.py turns the episodes logged so far into a CSV.
set -euo pipefail
TASK=$1; SEED=$2; OUTDIR=${3:-${REF_DIR}/runs/$TASK/s$SEED}
HERE=$(cd "$(dirname "$0")" && pwd)
case "$TASK" in
  car-following) CODE=NLBAC_SimulatedCarsFollowing_RL_training/Simulated_Car_Following_RL_training
    FLAGS="--env SimulatedCars --gamma_b 0.5 --max_episodes 200 --updates_per_step 2 --batch_size 256 --start_steps 200";;
  unicycle) CODE=NLBAC_Unicycle_RL_training/Unicycle_RL_training
    FLAGS="--env Unicycle --gamma_b 50 --max_episodes 200 --updates_per_step 2 --batch_size 128 --start_steps 1000";;
  pvtol) CODE=NLBAC_pvtol_RL_training/Pvtol_RL_training
    FLAGS="--env Pvtol --gamma_b 0.8 --max_episodes 400 --updates_per_step 1 --batch_size 256 --start_steps 1000";;
  unicycle-learned-barrier)
    CODE=neural_barrier_certificate/neural_barrier_certificate_NLBAC_Unicycle_RL_training/Unicycle_RL_training
    FLAGS="--env Unicycle --gamma_b 5 --max_episodes 200 --updates_per_step 2 --batch_size 128 --start_steps 1000";;
  pvtol-learned-barrier)
    CODE=neural_barrier_certificate/neural_barrier_certificate_NLBAC_pvtol_RL_training/Pvtol_RL_training
    FLAGS="--env Pvtol --gamma_b 1 --max_episodes 210 --updates_per_step 1 --batch_size 256 --start_steps 1000";;
  *) echo "run_authors.sh: unknown task '$TASK' (car-following, unicycle, pvtol, unicycle-learned-barrier, pvtol-learned-barrier)" >&2; exit 2;;
esac
grep -q 'device("cpu")' "$REF_DIR/$CODE/sac_cbf_clf/model.py" \
  || { echo "run_authors.sh: $REF_DIR/$CODE/sac_cbf_clf/model.py still uses cuda; patch it to cpu" >&2; exit 2; }
mkdir -p "$OUTDIR" && cd "$OUTDIR"
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
export PYTHONPATH=$HERE/stubs WANDB_CAPTURE_FILE="$OUTDIR/wandb_log.jsonl"
export PYTHONUNBUFFERED=1 PYTHONHASHSEED=0
: > "$WANDB_CAPTURE_FILE"
{ echo "task=$TASK seed=$SEED start=$(date -u +%FT%TZ) host_cpu=$(grep -m1 'model name' /proc/cpuinfo | cut -d: -f2 | xargs)";
  echo "command=python $CODE/main.py $FLAGS --seed $SEED";
  echo "venv=$("$REF_DIR/venv/bin/python" -c 'import torch, numpy, gym; print("torch", torch.__version__, "numpy", numpy.__version__, "gym", gym.__version__)')"; } > run_info.txt
"$REF_DIR/venv/bin/python" "$REF_DIR/$CODE/main.py" $FLAGS --seed "$SEED" &
PID=$!
trap 'kill $PID 2>/dev/null || true' EXIT
rm -f STOP
while kill -0 $PID 2>/dev/null; do
  LOGGED=$(wc -l < "$WANDB_CAPTURE_FILE")
  if { [ -n "${STOP_AFTER:-}" ] && [ "$LOGGED" -ge "$STOP_AFTER" ]; } || [ -e STOP ]; then
    kill $PID; wait $PID 2>/dev/null || true
    echo "stopped after $LOGGED episodes at $(date -u +%FT%TZ) ($([ -e STOP ] && echo "OUTDIR/STOP" || echo "STOP_AFTER=$STOP_AFTER"))" >> run_info.txt
    exit 0
  fi
  sleep 5
done
wait $PID
