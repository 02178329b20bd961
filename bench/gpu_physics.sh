#!/usr/bin/env bash
# One device call: what the physics costs and how well it holds, on one GPU.
#   carry: [".wheels", ".baseline"]   (.baseline: `git archive <rev> mjx_stretch bench
#   eval train models pyproject.toml | tar x -C .baseline` of the model to compare with)
# Writes to $OUT: env_new.json, env_baseline.json (env throughput, hand and learned
# reward, scripted success over 1000 episodes), physics.json (bench.physics_fidelity).
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
pip show warp-lang 2>/dev/null | head -2 || echo "warp-lang: not installed"
B=${BATCHES:-1024,4096,16384}
if [ -d .baseline ]; then
  (cd .baseline && timeout ${BASE_S:-150} python -m bench.env_throughput --batches=$B \
    --steps=50 --out=$OUT/env_baseline.json 2>&1 | grep -v -i warp)
fi
timeout ${NEW_S:-240} python -m bench.env_throughput --batches=$B --steps=50 \
  --rewards=${REWARDS:-hand,learned} --scripted_episodes=1000 --out=$OUT/env_new.json 2>&1 | grep -v -i warp
if [ "${FID_S:-200}" != 0 ]; then
  timeout ${FID_S:-200} python -m bench.physics_fidelity --seeds=16 --hold_s=20 \
    --out=$OUT/physics.json 2>&1 | grep -v -i warp
fi
ls -la $OUT
