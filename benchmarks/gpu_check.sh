#!/usr/bin/env bash
# pcjax against PyTorch on a GPU machine, at the paper's size (ResNet-50, 224 px): train-step throughput in f32 and
# bf16 at B = 32 originals and at the batch that fills the card, inference images/s, and the projected wall time
# of the paper's 15-epoch Pascal3D+ recipe (28,648 training objects, batch 32), JAX against PyTorch.
# One framework per process (each may take the whole card); about 4-7 minutes, mostly XLA compilation.
#
# Needs only a Python with jax (CUDA), torch (CUDA) and numpy (opencv is not used); pcjax runs from this checkout
# (no install; optax is used when installed, else benchmarks/gpu_bench.py writes the same Adam-L2 out).
# Writes the report to $OUT/gpu_check.txt and JSON beside it when OUT is set (the device tool's output folder).
#
#     bash benchmarks/gpu_check.sh            # from anywhere, on the GPU machine; STEPS=10 by default
set -uo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" PYTHONUNBUFFERED=1
PY=${PYTHON:-python3}
dir=${OUT:-/tmp}
steps=${STEPS:-10}
report="$dir/gpu_check.txt"

{
  date -Is
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || echo "nvidia-smi not found"
  "$PY" -c "import jax; print('jax', jax.__version__, jax.devices())" || echo "jax (CUDA) not importable"
  "$PY" -c "import torch; print('torch', torch.__version__, 'cuda', torch.cuda.is_available())" || echo "no torch"
  timeout 330 "$PY" -m benchmarks.gpu_bench --framework jax --steps "$steps" --json "$dir/gpu_jax.json" \
    || echo "jax part failed or ran out of time (exit $?)"
  timeout 150 "$PY" -m benchmarks.gpu_bench --framework torch --steps "$steps" --json "$dir/gpu_torch.json" \
    || echo "torch part failed or ran out of time (exit $?)"
  "$PY" -m benchmarks.gpu_bench --project "$dir/gpu_jax.json" "$dir/gpu_torch.json"
} 2>&1 | tee "$report"
echo "wrote $report"
