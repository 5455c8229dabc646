#!/usr/bin/env bash
# The GPU benchmark suite as run on the offline GPU host (after `source .c2/install.sh`, see
# ../shared/device/README.md). Results land in benchmarks/results/*_<tag>.json and are copied to $OUT.
#   bash benchmarks/gpu_suite.sh [env|buffer|learner|study ...]
set -uo pipefail
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl
TAG=$(nvidia-smi --query-gpu=name --format=csv,noheader | head -1 | grep -o 'H[0-9]\+' | tr 'A-Z' 'a-z')
TAG=${TAG:-gpu}
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
filt() { grep -v '^Module ' ; }
[ $# -gt 0 ] || set -- env buffer learner
for what in "$@"; do
  case $what in
    env) timeout 420 python benchmarks/env_throughput.py --worlds 2048,8192 --res 64,128 --steps 20 \
           --baseline-steps 40 --device-tag "$TAG" 2>&1 | filt | tee "$OUT/env.log" ;;
    buffer) timeout 240 python benchmarks/buffer_throughput.py --iters 50 --capacity 20000 \
           --device-tag "$TAG" 2>&1 | filt | tee "$OUT/buffer.log" ;;
    learner) timeout 300 python benchmarks/learner_throughput.py --device-tag "$TAG" 2>&1 | filt \
           | tee "$OUT/learner.log" ;;
    study) timeout 560 python benchmarks/peg_insert_study.py --device-tag "$TAG" ${STUDY_ARGS:-} 2>&1 | filt \
           | tee "$OUT/study.log" ;;
  esac
  cp benchmarks/results/*_"$TAG"*.json benchmarks/results/*_"$TAG"*.png "$OUT"/ 2>/dev/null
done
ls -la "$OUT"
