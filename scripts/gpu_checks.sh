#!/usr/bin/env bash
# The GPU figures of docs/benchmarks.md in one command, on a machine with a CUDA build of torch:
#
# - seconds per DBD gradient step at Dreamer-v1 size and at the small CPU size, each speed option next to plain
#   float32 (scripts/benchmark_train.py; the goal is >= 30 gradient steps/s at Dreamer-v1 size on an H100);
# - a short learning run: DBD's MlpPolicy on Pendulum-v1 for 10k steps with the Pendulum-v1 block of
#   zoo_configs/dbd_cpu.yml (scripts/benchmark_learning.py; the target is a mean return >= -200 within 10k steps).
#
# Usage: bash scripts/gpu_checks.sh [OUT_DIR]     (default runs/gpu; the logs, curve.csv and model.zip go there)
set -euo pipefail
if [[ "${1:-}" == "-h" || "${1:-}" == "--help" ]]; then
    sed -n '2,9p' "$0" | sed 's/^# \{0,1\}//'
    exit 0
fi
out=${1:-runs/gpu}
mkdir -p "$out"
export PYTHONUNBUFFERED=1
export MUJOCO_GL=${MUJOCO_GL:-egl}

python - <<'PY' 2>&1 | tee "$out/device.txt"
import torch

if not torch.cuda.is_available():
    raise SystemExit("scripts/gpu_checks.sh needs a CUDA device, and torch.cuda.is_available() is False")
print(f"torch {torch.__version__}, {torch.cuda.get_device_name(0)}")
PY

python scripts/benchmark_train.py --device cuda --sizes dreamer-v1 small --steps 20 --rounds 3 \
    --variants float32 channels_last compile channels_last+compile bfloat16 bfloat16+channels_last bfloat16+channels_last+compile \
    2>&1 | tee "$out/benchmark_train.txt"

python scripts/benchmark_learning.py pendulum --algos dbd --zoo-config zoo_configs/dbd_cpu.yml --out "$out/learning" \
    2>&1 | tee "$out/benchmark_learning.txt"
