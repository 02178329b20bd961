#!/usr/bin/env bash
# One device call (< 10 min): SAC settings timed to 90% and 95% success on one GPU
# (bench.sac_sweep: the project's trainer, 1000 deterministic evaluation episodes every
# EVAL_EVERY env steps, compilation and evaluations inside every time; a fresh
# compilation cache per call, so every run compiles cold).
#   carry: [".wheels"]        GROUP=a|b|c|brax (or RUNS="..."), BUDGET_S per run
# The grid (num_envs 1k/4k/16k, batch 1k/8k/32k, updates a step, n-step, critic width,
# bf16) is too big for one call, so it is cut into groups, most informative first:
#   a: the GPU preset against the FastSAC-style candidate (4k envs, batch 8k, 4 updates,
#      3-step returns, 3x512 critic, bf16): does the practice pay here at all?
#   b: what of it matters: the candidate without n-step, without bf16, and scaled to
#      16k envs / batch 32k / 2 updates with a 3x1024 critic
#   c: the rest: 1k envs with batch 8k and 3-step returns; 4k envs, batch 8k, plain
#   brax: BEST (a run entry, default the candidate without n-step) trained by ours and
#      by brax's sac.train in the same call, for the time-to-95% ratio
# Writes to $OUT: sweep_$GROUP.json, sweep_$GROUP.txt.
set -u
GROUP=${GROUP:-a}
CAND="num_envs=4096:batch_size=8192:grad_updates_per_step=4:n_step=3:critic_hidden_sizes=512,512,512:network_dtype=bfloat16"
NO_NSTEP="num_envs=4096:batch_size=8192:grad_updates_per_step=4:critic_hidden_sizes=512,512,512:network_dtype=bfloat16"
NO_BF16="num_envs=4096:batch_size=8192:grad_updates_per_step=4:n_step=3:critic_hidden_sizes=512,512,512"
BIG="num_envs=16384:batch_size=32768:grad_updates_per_step=2:n_step=3:critic_hidden_sizes=1024,1024,1024:network_dtype=bfloat16"
case "$GROUP" in
  a) DEF_RUNS="base;$CAND"; DEF_BUDGET=250 ;;
  b) DEF_RUNS="$NO_NSTEP;$NO_BF16;$BIG"; DEF_BUDGET=165 ;;
  c) DEF_RUNS="num_envs=1024:batch_size=8192:grad_updates_per_step=8:n_step=3;num_envs=4096:batch_size=8192:grad_updates_per_step=4"; DEF_BUDGET=250 ;;
  brax) BEST=${BEST:-$NO_NSTEP}; DEF_RUNS="$BEST;brax:$BEST"; DEF_BUDGET=250 ;;
  *) echo "GROUP must be a, b, c or brax (or set RUNS)"; exit 2 ;;
esac
RUNS=${RUNS:-$DEF_RUNS}
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache_sweep_$$   # cold: compile time is part of the result
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader | tee "$OUT/sweep_$GROUP.txt"
LEFT=$((575 - SECONDS))
timeout "$LEFT" python -m bench.sac_sweep --runs="$RUNS" --budget_s="${BUDGET_S:-$DEF_BUDGET}" \
  --total_s=$((LEFT - 15)) --min_run_s=90 --eval_every_steps="${EVAL_EVERY:-500000}" \
  --eval_episodes=1000 --out="$OUT/sweep_$GROUP.json" ${ARGS:-} 2>&1 \
  | grep --line-buffered -v -i "warp" | tee -a "$OUT/sweep_$GROUP.txt"
