#!/usr/bin/env bash
# One device call: the offline clone bench at the GPU preset's policy size (CLONE_S
# seconds at most), then the GPU preset's oracle (bench/gpu_paper.sh, PAPER_S seconds).
# $OUT gets clone_gpu.json/.log and what gpu_paper.sh returns.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
timeout ${CLONE_S:-150} python -m bench.clone_precision --hidden_sizes=256,256,256 \
  --layer_norm=true --episodes=1024 --noise=0 --rounds=1,3 --updates=32000 \
  --batch_size=1024 --eval_episodes=512 --out=$OUT/clone_gpu.json 2>&1 | grep -v -i warp \
  | tee $OUT/clone_gpu.log
SITE_READY=1 bash bench/gpu_paper.sh
