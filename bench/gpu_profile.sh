#!/usr/bin/env bash
# One device call (< 10 min): where a GPU training step's time goes, and compilation
# cold against warm.
#   carry: [".wheels"]     PROFILE_ARGS: overrides for bench.profile_sac (e.g. the sweep's
#                          winner: --sac.num_envs=4096 --sac.n_step=3 ...)
# 1. bench.profile_sac at the GPU preset: a jax.profiler trace of 2 epochs and one
#    evaluation, the top ops and stages read from it, and the stage timings of
#    bench.sac_step_breakdown; the trace itself comes back as trace.tgz (TensorBoard /
#    https://ui.perfetto.dev).
# 2. bench.compile_cache: a short GPU-preset baseline twice on one new cache, cold then
#    warm: compile time and time to the first evaluation (the step-0 record).
# Writes to $OUT: profile.json, profile.txt, trace.tgz, compile_cache.json.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader | tee "$OUT/profile.txt"
timeout "${PROFILE_S:-300}" python -m bench.profile_sac --trace_dir=/tmp/sac_trace \
  --out="$OUT/profile.json" ${PROFILE_ARGS:-} 2>&1 | grep -v -i warp | tee -a "$OUT/profile.txt"
tar czf "$OUT/trace.tgz" -C /tmp sac_trace 2>/dev/null && ls -la "$OUT/trace.tgz"
timeout $((580 - SECONDS)) python -m bench.compile_cache --preset=gpu \
  --args="${COMPILE_ARGS:---sac.num_timesteps=2000000 --sac.num_evals=2 --eval_episodes=1000}" \
  --out="$OUT/compile_cache.json" 2>&1 | grep -v -i warp | tee -a "$OUT/profile.txt"
