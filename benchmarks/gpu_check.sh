#!/usr/bin/env bash
# Training-step throughput on a GPU machine: the JAX step (f32 and bf16) and the same recipe in PyTorch on the
# GPU, at the paper's size (ResNet-50, 224 px, batch 32) and for ResNet-18. About 4-6 minutes, mostly XLA
# compilation (one per precision and architecture).
#
# Needs a Python with jax (CUDA), optax, safetensors, numpy and torch; pcjax is used from this checkout (no
# install). Writes $OUT/bench_train_step_gpu.txt when OUT is set (the device tool's output folder).
#
#     bash benchmarks/gpu_check.sh            # from the repository root, on the GPU machine
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
report=${OUT:-/tmp}/bench_train_step_gpu.txt

{
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
  "$PY" -c "import jax, torch; print('jax', jax.__version__, jax.devices()); print('torch', torch.__version__, torch.cuda.is_available())"
  "$PY" -m benchmarks.bench_train_step --configs resnet50:224:32,resnet18:224:32 --precision f32 bf16 \
    --steps 10 --torch-device cuda
} 2>&1 | tee "$report"
echo "wrote $report"
