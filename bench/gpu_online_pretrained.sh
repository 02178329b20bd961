#!/usr/bin/env bash
# One device call: an online run (train.online --preset=gpu_clone) whose SAC starts
# from the offline clone of the scripted controller (SACConfig.pretrain_*), keeps a
# DAgger clone term beside SAC's loss, and learns its reward from the simulated pool
# (REWARD=learned) or the hand-coded reward (REWARD=hand, the control with the same
# demonstrations); then its policy is assessed as the study does (1000 episodes, 200
# rated) against the scripted controller. ONLINE_S caps the run, EXTRA adds options:
# the preset's 2M steps do not fit one call, so size it, e.g.
#   EXTRA="--sac.num_timesteps=819200 --label_budget=200" (BENCHMARKS.md's run).
# $OUT: online_<REWARD>.tgz (the run with its policy) and assess_<REWARD>.json/.log.
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader
R=${REWARD:-learned}
if [ "$R" = learned ]; then W="--learned_weight=1 --hand_weight=0"; else W="--learned_weight=0 --hand_weight=1"; fi
run=/tmp/runs/online_$R
start=$(date +%s)
# The study's online_clone config (train.online's gpu_clone preset); EXTRA sizes it.
timeout ${ONLINE_S:-420} python -m train.online --preset=gpu_clone --out=$run $W ${EXTRA:-} \
  2>&1 | grep -v -i warp | tail -40
echo "online wall: $(( $(date +%s) - start )) s"
(cd /tmp/runs && tar czf $OUT/online_$R.tgz --exclude=queries online_$R)
[ -d $run/sac ] && timeout 150 python -m eval.assess --run_dir=$run/sac --against=scripted \
  --n_episodes=1000 --n_rated=200 --out=$OUT/assess_$R.json 2>&1 | grep -v -i warp | tail -8 \
  | tee $OUT/assess_$R.log
ls -la $OUT
