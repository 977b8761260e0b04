#!/usr/bin/env bash
# On the GPU machine: install the carried wheels (.device/whl) and set the paths.
# Usage: source benchmarks/device_env.sh
python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/site .device/whl/*.whl \
  && export PYTHONPATH=/tmp/site:$PWD
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
