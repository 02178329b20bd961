#!/usr/bin/env bash
# One device call (~10 min): our SAC loop vs brax's sac.train on the cup env (same settings),
# then the learned-reward step cost at batch 16,384 with the final reward-model default.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name --format=csv,noheader
# Each implementation in its own process under its own cap, so a slow compile of one
# cannot take the other's row with it (the x-brax ratio is then ours / brax by hand).
timeout ${OURS_S:-130} python -m bench.sac_throughput --which=ours 2>&1 | grep --line-buffered -v -i warp
timeout ${BRAX_S:-330} python -m bench.sac_throughput --which=brax 2>&1 | grep --line-buffered -v -i warp
timeout ${ENV_S:-80} python -m bench.env_throughput --batches=16384 --steps=100 \
  --rewards=hand,learned --out=$OUT/env_bench_16k.json 2>&1 | grep --line-buffered -v -i warp
