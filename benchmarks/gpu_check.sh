#!/usr/bin/env bash
# The prepared GPU check (see benchmarks/gpu_check.py): every script on CUDA, both stages, with and without
# --compile; SPS per stage and peak GPU memory. On a lent device: bash benchmarks/gpu_check.sh
set -uo pipefail
cd "$(dirname "$0")/.."
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
python benchmarks/gpu_check.py "$@"
