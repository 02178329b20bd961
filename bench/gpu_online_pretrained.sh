#!/usr/bin/env bash
# One device call: an online run (train.online, GPU preset's networks) whose SAC starts
# from the offline clone of the scripted controller (SACConfig.pretrain_*), keeps a
# DAgger clone term beside SAC's loss, and learns its reward from the simulated pool
# (REWARD=learned) or the hand-coded reward (REWARD=hand, the control with the same
# demonstrations); then its policy is assessed as the study does (1000 episodes, 200
# rated) against the scripted controller. ONLINE_S caps the run, EXTRA adds options.
# $OUT: online_<REWARD>.tgz (the run with its policy) and assess_<REWARD>.json/.log.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
R=${REWARD:-learned}
if [ "$R" = learned ]; then W="--learned_weight=1 --hand_weight=0"; else W="--learned_weight=0 --hand_weight=1"; fi
run=/tmp/runs/online_$R
start=$(date +%s)
timeout ${ONLINE_S:-420} python -m train.online --preset=gpu --out=$run $W \
  --sac.num_timesteps=1228800 --query_every=204800 --pairs_per_round=50 --label_budget=300 \
  --query_guided=0.25 --sac.guide_noise=0 --sac.bc_weight=1 --sac.bc_q_filter=false \
  --sac.bc_relabel=true --sac.pretrain_updates=32000 --sac.pretrain_rounds=3 \
  --sac.pretrain_episodes=1024 --sac.pretrain_noise=0 --sac.init_alpha=0.1 ${EXTRA:-} \
  2>&1 | grep -v -i warp | tail -40
echo "online wall: $(( $(date +%s) - start )) s"
(cd /tmp/runs && tar czf $OUT/online_$R.tgz --exclude=queries online_$R)
[ -d $run/sac ] && timeout 150 python -m eval.assess --run_dir=$run/sac --against=scripted \
  --n_episodes=1000 --n_rated=200 --out=$OUT/assess_$R.json 2>&1 | grep -v -i warp | tail -8 \
  | tee $OUT/assess_$R.log
ls -la $OUT
