#!/usr/bin/env bash
# The GPU benchmarks in one command, for the first CUDA machine at hand (under 8 minutes in all, each part capped):
#   1. benchmarks/model_gpu.py: oasis-base (random weights, bf16), eager against torch.compile reduce-overhead
#      (max-autotune's compile alone can pass the budget: run model_gpu.py by hand for it)
#   2. benchmarks/fleet.py on oasis-base (random weights, bf16, cuda): 1, 2, 4, 8, 16 robots at one server, and
#      4 servers of one robot against one server of 4
# Without a CUDA device it refuses (exit 2) before measuring anything.
#
#   scripts/gpu_bench.sh [LOG]     LOG: where the figures are copied too (default gpu_bench.log)
#
# Settings (environment): VENV (default .venv, whose torch must be a CUDA build), OASIS_GPU_FLEET_SECONDS (streaming
# per fleet run, default 6), OASIS_GPU_MODEL_S and OASIS_GPU_FLEET_S (caps of the two parts, default 150 and 300).
set -euo pipefail
cd "$(dirname "$0")/.."

if [[ $# -gt 1 || ${1:-} == -* ]]; then
    echo "usage: scripts/gpu_bench.sh [LOG]" >&2
    exit 2
fi
LOG=${1:-gpu_bench.log}
PY=${VENV:-.venv}/bin/python
SECONDS_PER_RUN=${OASIS_GPU_FLEET_SECONDS:-6}
MODEL_CAP=${OASIS_GPU_MODEL_S:-150}
FLEET_CAP=${OASIS_GPU_FLEET_S:-300}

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
run "$MODEL_CAP" model_gpu "$PY" benchmarks/model_gpu.py --modes eager,reduce-overhead --iterations 50
run "$FLEET_CAP" fleet "$PY" benchmarks/fleet.py --config configs/model/oasis-base.yaml --device cuda --dtype bf16 \
    --robots 1,2,4,8,16 --separate 4 --seconds "$SECONDS_PER_RUN"
echo "== all parts in $SECONDS s; figures in $LOG" | tee -a "$LOG"
