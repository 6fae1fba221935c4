#!/usr/bin/env bash
# On a machine with a CUDA GPU: the CUDA path end to end, in well under 10 minutes.
#   bash benchmarks/gpu_check.sh            (after `make test`'s set-up, or any venv
#                                            with StackArena and a CUDA build of torch)
# It checks that torch sees the GPU, trains a tiny sweep on it through Ray (each task
# asking for half a GPU), plays a tournament with --device cuda, and prints the
# throughput benchmarks' figures with --device cuda beside their CPU references.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
PLATFORM=${PLATFORM:-.venv/bin/platform}
ROOT=$(mktemp -d /tmp/stackarena-gpu.XXXXXX)
trap 'rm -rf "$ROOT"' EXIT

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -c "import torch; assert torch.cuda.is_available(), 'torch sees no CUDA device'; \
print('torch', torch.__version__, 'CUDA', torch.version.cuda, torch.cuda.get_device_name(0))"

TINY=(--set warmup_steps=200 --set update_after=100 --set batch_size=64 --set hidden=64,64
      --set checkpoint_every=1000 --set log_every=500)
time "$PLATFORM" sweep cartpoles --lambda 1 --leader 0 --seeds 2 --steps 2000 "${TINY[@]}" \
  --device cuda --gpus-per-task 0.5 --workers 2 --root "$ROOT" --name gpu
time "$PLATFORM" sweep cartpoles --lambda 1 --leader 0 --seeds 8 --pack 8 --steps 2000 \
  "${TINY[@]}" --device cuda --workers 2 --root "$ROOT" --name gpu-packed
time "$PLATFORM" tournament round-robin gpu --games 5 --device cuda --gpus-per-task 0.5 --root "$ROOT"
"$PLATFORM" runs gpu --root "$ROOT"

"$PY" benchmarks/leader_update.py --device cuda
"$PY" benchmarks/leader_update.py --device cpu
"$PY" benchmarks/population_throughput.py --device cuda --hidden 256 --ks 1,8,16,32,64 \
  --rounds 1 --no-fencing
if "$PY" -c "import stable_baselines3" 2>/dev/null; then
  "$PY" benchmarks/train_throughput.py --device cuda --rounds 1
fi
echo "gpu check: done"
