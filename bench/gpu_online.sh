#!/usr/bin/env bash
# One device call: online preference learning (train.online, docs/ONLINE.md) at one
# label budget with each query rule, `--preset=gpu` (4M SAC steps, 20 rounds, 1000
# pairs from the simulated pool), each run under a wall-clock cap of ONLINE_S seconds.
#   SELECTIONS   rules to run, in order (default "uniform disagreement entropy"); three
#                gpu-preset runs may not fit one 10-minute call: pass one or two a call
#                (the compilation cache in .jax_cache/ stays on a warm machine, and the
#                rules share every SAC program, so later runs compile less)
#   ONLINE_S     cap per run (default 280 s)
#   ONLINE_ARGS  extra options for every run, e.g. "--label_budget=500 --seed=1"
# What comes back in $OUT: online_<rule>.tgz per run (config, rounds.jsonl,
# epochs.jsonl, summary.json; no trajectories or model) and online_summary.txt, one
# line per finished run: the final policy's true score, success and the learned
# reward's agreement with the raters' hidden score.
# usage (on the device): SELECTIONS="uniform entropy" bash bench/gpu_online.sh
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$PWD/.jax_cache}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p /tmp/runs
for sel in ${SELECTIONS:-uniform disagreement entropy}; do
  run=/tmp/runs/online-$sel
  rm -rf "$run"
  start=$(date +%s)
  timeout ${ONLINE_S:-280} python -m train.online --preset=gpu --selection=$sel --out=$run \
    ${ONLINE_ARGS:-} 2>&1 | grep -v -i warp | tail -40
  echo "online $sel wall: $(( $(date +%s) - start )) s"
  (cd /tmp/runs && tar czf $OUT/online_$sel.tgz --exclude=queries --exclude=reward_model \
    online-$sel)
  python - "$run/summary.json" "$sel" >> $OUT/online_summary.txt <<'PY' || true
import json, sys
s = json.load(open(sys.argv[1]))
print(sys.argv[2], "pairs", s["pairs_asked"], "true_score %.3f" % s["final_true_score"],
      "eval_success %.3f" % s["final_eval"]["success_rate"],
      "agreement", s["final_reward_agreement"], "total_s %.0f" % s["time/total_s"])
PY
done
cat $OUT/online_summary.txt 2>/dev/null
