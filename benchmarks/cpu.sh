#!/usr/bin/env bash
# The README's Speed tables, measured again on this machine's CPU (about 15 minutes on 2 cores):
#   VPT_REPO=<checkout or bare mirror of openai/Video-Pre-Training> bash benchmarks/cpu.sh [NAME ...]
# Each benchmark's whole output goes to benchmarks/results/<machine>/<name>.txt (benchmarks/record.py), so that a
# run on another CPU adds a folder. Run it on a quiet machine: nothing else beside it. NAMEs pick a subset.
set -uo pipefail
cd "$(dirname "$0")/.."
PY="${PYTHON:-python}"
declare -A RUN=(
  [bench_vpt]="benchmarks/bench_vpt.py --frames 256 --cnn-frames 128 --rounds 2 ${VPT_REPO:+--vpt-repo $VPT_REPO}"
  [bench_siglip]="benchmarks/bench_siglip.py --frames 48"
  [bench_train]="benchmarks/bench_train.py --steps 30"
  [bench_synthetic]="benchmarks/bench_synthetic.py"
  [bench_env_one_core]="benchmarks/bench_env.py --one-core"
  [bench_reader]="benchmarks/bench_reader.py"
  [bench_conv]="benchmarks/bench_conv.py"
  [bench_distributed]="benchmarks/bench_distributed.py"
  [bench_idm_small]="benchmarks/bench_idm.py --layout small --frames 256 --rounds 2 ${VPT_REPO:+--vpt-repo $VPT_REPO}"
)
ORDER=(bench_vpt bench_siglip bench_train bench_synthetic bench_env_one_core bench_reader bench_conv bench_distributed bench_idm_small)
[ $# -gt 0 ] && ORDER=("$@")
status=0
for name in "${ORDER[@]}"; do
  [ -n "${RUN[$name]:-}" ] || { echo "unknown benchmark $name (known: ${!RUN[*]})" >&2; exit 2; }
  echo "== $name" >&2
  # shellcheck disable=SC2086
  "$PY" benchmarks/record.py "$name" -- "$PY" ${RUN[$name]} > /dev/null || status=1
done
exit $status
