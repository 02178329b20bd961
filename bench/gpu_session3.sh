#!/usr/bin/env bash
# Short device call: our SAC loop vs brax's sac.train on the cup env (same settings),
# then the learned-reward step cost at batch 16,384 with the final reward-model default.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name --format=csv,noheader
timeout ${SAC_S:-200} python -m bench.sac_throughput 2>&1 | grep -v -i warp | tail -15
timeout ${ENV_S:-80} python -m bench.env_throughput --batches=16384 --steps=100 \
  --rewards=hand,learned --out=$OUT/env_bench_16k.json 2>&1 | grep -v -i warp
