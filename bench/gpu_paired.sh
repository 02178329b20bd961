#!/usr/bin/env bash
# Issue 17's comparison on one GPU: the online run from the clone (train.online
# --preset=gpu_clone, learned reward, sized by EXTRA) and the GPU preset's SAC baseline
# (study.baseline --preset=gpu; BASELINE_STEPS overrides its 6M steps, keeping its
# 600k-step evaluation cadence), trained side by side (their
# compilations overlap), then the online policy assessed against the baseline on the
# same 1000 start states, 200 rated (eval.assess --against: paired t, Wilcoxon,
# McNemar).
#
# The work outlasts one call's limit, so it runs in its own process session (setsid),
# which lives until the machine goes back; the first call starts it, and every call
# (this script again, on the same warm machine) waits up to WAIT_S for it and brings
# back what is finished into $OUT: paired.log, the runs' records, assess_paired.json.
#   run(carry=[".wheels"]): bash bench/gpu_paired.sh   # repeat until $OUT has DONE
# A run that fails leaves FAILED (with the exit statuses) in $OUT instead.
set -u -o pipefail
work=/tmp/runs/paired
if [ "${1:-}" = --work ]; then
  cd /tmp/paired_repo || exit 1
  export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable PYTHONUNBUFFERED=1
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
  start=$(date +%s)
  ( timeout ${ONLINE_S:-1500} python -m train.online --preset=gpu_clone --out=$work/online \
      --learned_weight=1 --hand_weight=0 \
      ${EXTRA:---sac.num_timesteps=819200 --label_budget=200} 2>&1 | grep --line-buffered -v -i warp \
      | sed -u 's/^/[online] /'
    echo $? > $work/online.rc
    echo "[online] wall: $(( $(date +%s) - start )) s" ) &
  ( timeout ${BASELINE_S:-1500} python -m study.baseline --preset=gpu --run_root=$work \
      ${BASELINE_STEPS:+--sac.num_timesteps=$BASELINE_STEPS --sac.num_evals=$(( (BASELINE_STEPS + 599999) / 600000 ))} \
      --sac.checkpoint_replay=false 2>&1 | grep --line-buffered -v -i warp | sed -u 's/^/[baseline] /'
    echo $? > $work/baseline.rc
    echo "[baseline] wall: $(( $(date +%s) - start )) s" ) &
  wait
  base=$(ls -d $work/baseline-*/ 2>/dev/null | head -1)
  if [ "$(cat $work/online.rc $work/baseline.rc)" != "$(printf '0\n0')" ] || [ -z "$base" ]; then
    echo "online rc $(cat $work/online.rc), baseline rc $(cat $work/baseline.rc)" > $work/FAILED
    exit 1
  fi
  timeout 600 python -m eval.assess --run_dir=$work/online/sac --against=$base \
    --n_episodes=1000 --n_rated=200 --out=$work/assess_paired.json 2>&1 | grep -v -i warp \
    || { echo "assess failed" > $work/FAILED; exit 1; }
  echo "all wall: $(( $(date +%s) - start )) s"
  touch $work/DONE
  exit 0
fi

: "${OUT:?run this on the device machine, where \$OUT is set}"
if [ ! -d $work ]; then
  pip install -q --no-deps --target /tmp/site .wheels/*.whl > /tmp/pip.log 2>&1 \
    || { tail -5 /tmp/pip.log; exit 1; }
  mkdir -p $work
  rm -rf /tmp/paired_repo && cp -r . /tmp/paired_repo
  setsid nohup bash /tmp/paired_repo/bench/gpu_paired.sh --work > $work/paired.log 2>&1 \
    < /dev/null &
  echo "started the work in its own session"
fi
deadline=$(( $(date +%s) + ${WAIT_S:-560} ))
while [ ! -f $work/DONE ] && [ ! -f $work/FAILED ] && [ $(date +%s) -lt $deadline ]; do
  sleep 10
done
tail -c 6000 $work/paired.log
# Records only: checkpoints and replay are too large to come back.
cd /tmp/runs && tar czf $OUT/paired_records.tgz --exclude=checkpoints --exclude=queries \
  --exclude='*.npz' paired 2>/dev/null
cp $work/paired.log $OUT/ 2>/dev/null
[ -f $work/FAILED ] && cp $work/FAILED $OUT/ && cat $work/FAILED
[ -f $work/DONE ] && cp $work/assess_paired.json $OUT/ 2>/dev/null && touch $OUT/DONE
ls -la $OUT
