#!/usr/bin/env bash
# Encode and train-step numbers for both precisions on the machine's accelerator (a GPU), in a few minutes:
#   bash benchmarks/device.sh            (from the repository root; needs a JAX with the GPU plugin installed)
# Runs benchmarks/bench_device.py: VPT-1x and SigLIP2-B/16 encoding and the adapter train step, fp32 and bf16.
set -euo pipefail
cd "$(dirname "$0")/.."
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
PY="${PYTHON:-python}"
command -v nvidia-smi >/dev/null && nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$PY" -c "import jax; print('jax', jax.__version__, jax.devices())"
timeout 290 "$PY" benchmarks/bench_device.py "$@"
