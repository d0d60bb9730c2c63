#!/usr/bin/env bash
# GPU check: on a machine with a CUDA GPU and the requirements installed (bash setup.sh), train PickCube-v1 with
# upstream ManiSkill's command and print the GPU, the training SPS and the wall time to eval success_once >= 0.9.
#   bash benchmarks/gpu_check.sh [extra ppo.py flags]
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
$PY -c "import sapien; sapien.render.RenderSystem(); print('Vulkan: ok')"
exp="gpu_check_$(date +%s)"
$PY ppo.py --env-id PickCube-v1 --num-envs 1024 --update-epochs 8 --num-minibatches 32 \
  --total-timesteps 10_000_000 --no-capture-video --exp-name "$exp" "$@"
$PY benchmarks/summarize.py runs/PickCube-v1__"$exp"__*
