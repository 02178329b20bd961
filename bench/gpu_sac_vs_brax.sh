#!/usr/bin/env bash
# One device call (~9 min): our SAC loop vs brax's sac.train on the cup env (same settings)
# and where a training step's time goes (the ceiling on any SAC loop); optionally the
# learned-reward step cost at batch 16,384. Caps in seconds, each run its own process.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name --format=csv,noheader
# Each implementation in its own process under its own cap, so a slow compile of one
# cannot take the other's row with it (the x-brax ratio is then ours / brax by hand).
run() { local cap=$1; shift; timeout "$cap" python "$@" 2>&1 | grep --line-buffered -v -i warp \
  | tee -a "$OUT/sac_bench.txt"; }
run "${OURS_S:-100}" -m bench.sac_throughput --which=ours
run "${BREAKDOWN_S:-230}" -m bench.sac_step_breakdown --out="$OUT/sac_step_breakdown.json"
run "${BRAX_S:-180}" -m bench.sac_throughput --which=brax
# Optional (ENV_S=90): measured on an H100 on 2026-12-13, results/env_bench_16k_h100.json.
if [ -n "${ENV_S:-}" ]; then
  run "$ENV_S" -m bench.env_throughput --batches=16384 --steps=100 --rewards=hand,learned \
    --out="$OUT/env_bench_16k.json"
fi
