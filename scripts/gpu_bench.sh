#!/usr/bin/env bash
# The GPU benchmarks in one command, for the first CUDA machine at hand (under 8 minutes in all, each part capped):
#   1. benchmarks/model_gpu.py: the served path (Policy.infer) of oasis-base (random weights, bf16), eager against
#      --compile default and reduce-overhead, batch 1, 2, 4, 8: p50/p99, peak memory; then DA3 on one view
#      (max-autotune's compile alone can pass the budget: run model_gpu.py --modes off,max-autotune by hand for it)
#   2. benchmarks/fleet.py on oasis-base (random weights, bf16, cuda): 1, 2, 4, 8, 16 robots at one server, and
#      4 servers of one robot against one server of 4; oasis-serve --compile $OASIS_GPU_FLEET_COMPILE (default off:
#      each server compiles anew, which the budget holds only for a mode part 1 measured as quick to warm up)
# Without a CUDA device it refuses (exit 2) before measuring anything.
#
#   scripts/gpu_bench.sh [LOG]     LOG: where the figures are copied too (default gpu_bench.log)
#
# Settings (environment): VENV (default .venv, whose torch must be a CUDA build), OASIS_GPU_FLEET_SECONDS (streaming
# per fleet run, default 5), OASIS_GPU_FLEET_COMPILE (default off), OASIS_GPU_MODEL_S and OASIS_GPU_FLEET_S (caps of
# the two parts, default 280 and 180: 7.7 minutes in all at most).
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ $# -gt 1 || ${1:-} == -* ]]; then
    echo "usage: scripts/gpu_bench.sh [LOG]" >&2
    exit 2
fi
LOG=${1:-gpu_bench.log}
PY=${VENV:-.venv}/bin/python
SECONDS_PER_RUN=${OASIS_GPU_FLEET_SECONDS:-5}
FLEET_COMPILE=${OASIS_GPU_FLEET_COMPILE:-off}
MODEL_CAP=${OASIS_GPU_MODEL_S:-280}
FLEET_CAP=${OASIS_GPU_FLEET_S:-180}

if [[ ! -x $PY ]]; then
    echo "gpu_bench.sh: no $PY: build the environment first (make venv)" >&2
    exit 2
fi
if ! "$PY" -c "import sys, torch; sys.exit(0 if torch.cuda.is_available() else 1)"; then
    echo "gpu_bench.sh: needs CUDA: torch sees no CUDA device here ($("$PY" -c 'import torch; print("torch", torch.__version__)')), nothing measured" >&2
    exit 2
fi

: >"$LOG"
run() {  # run CAP_S LABEL COMMAND...: one part, capped, its output on the terminal and in the log
    local cap=$1 label=$2 start=$SECONDS status=0
    shift 2
    echo "== $label (cap ${cap} s): $*" | tee -a "$LOG"
    timeout --signal=INT --kill-after=20 "$cap" "$@" 2>&1 | tee -a "$LOG" || status=$?
    echo "== $label: exit $status after $((SECONDS - start)) s" | tee -a "$LOG"
}

nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>&1 | tee -a "$LOG" || true
run "$MODEL_CAP" model_gpu "$PY" benchmarks/model_gpu.py --modes off,default,reduce-overhead --batches 1,2,4,8 \
    --iterations 50
run "$FLEET_CAP" fleet "$PY" benchmarks/fleet.py --config configs/model/oasis-base.yaml --device cuda --dtype bf16 \
    --robots 1,2,4,8,16 --separate 4 --seconds "$SECONDS_PER_RUN" --compile "$FLEET_COMPILE"
echo "== all parts in $SECONDS s; figures in $LOG" | tee -a "$LOG"
