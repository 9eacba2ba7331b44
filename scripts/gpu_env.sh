#!/usr/bin/env bash
# Prepare a bare GPU machine: install the carried wheels and lay out ../shared.
set -e
python -m pip install --no-index --no-deps -q .wheels/*.whl 2>&1 | grep -v -i warning || true
mkdir -p ../shared/assets ../shared/scenes
cp -n .shared/assets/* ../shared/assets/ 2>/dev/null || true
cp -n .shared/scenes/* ../shared/scenes/ 2>/dev/null || true
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__, torch.cuda.get_device_name())"
