#!/usr/bin/env bash
# One device call: env throughput sweep (hand vs learned reward), the scripted
# controller over 1000 episodes, then the GPU baseline under a wall-clock cap.
# usage (on the device): bash bench/gpu_baseline.sh  ($OUT receives the results)
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
python -m bench.env_throughput --batches=1024,4096,16384 --steps=100 --rewards=hand,learned \
  --scripted_episodes=1000 --out=$OUT/env_bench.json 2>&1 | grep -v -i warp
timeout ${BASELINE_S:-330} python -m study.baseline --preset=gpu --run_root=/tmp/runs \
  --sac.checkpoint_replay=false ${BASELINE_ARGS:-} 2>&1 | grep -v -i warp | tail -60
run=$(ls -d /tmp/runs/baseline-* | head -1)
cp $run/metrics.jsonl $run/config.json $OUT/ 2>/dev/null
cp $run/eval.json $OUT/baseline_eval.json 2>/dev/null
cp $run/reward_curve.png $OUT/baseline_reward_curve.png 2>/dev/null
