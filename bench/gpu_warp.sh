#!/usr/bin/env bash
# Work on MJX's Warp backend on one GPU (issues 14, 17 and 18), run in a process session
# of its own (setsid) on the warm device machine so that it outlives one call's limit;
# each call adds what it carries, waits up to WAIT_S and brings back what is finished.
# warp-lang is too large for one call (bench/warp_parts.sh), and a call carries 64 MiB
# with the working tree, so pieces go as many to a call as fit beside it; one a call:
#   call 1: carry [".wheels", ".warp/SHA256"] (and .warp/kernels.tgz)  starts the work
#   calls 2-4: carry [".warp/part_aa"], [".warp/part_ab"], [".warp/part_ac"]
#   then: carry []                                                   waits, brings back
# A call brings back warp_kernels.tgz, Warp's compiled kernels: copy it to .warp/kernels.tgz
# and carry it in a later session's call, with the last piece or before (it saves the minutes a
# fresh machine spends compiling them; Warp recompiles what does not match).
# WORK=bench (the default), one stage after another, so the GPU never waits between calls:
#   1. bench.warp_physics on JAX: the scripted controller over 1000 episodes, the held
#      cup (standing, turning, wrist), env steps/s at BATCHES (warp_jax.json; WARP_ARGS:
#      more of its flags, for both backends);
#   2. once every piece is there: warp-lang reassembled (sha256 checked) and unpacked,
#      then the same on Warp and on Warp with NOSLIP noslip iterations (warp.json);
#   2b. the hand-coded and the learned reward through the env step on Warp
#      (bench.env_throughput at LEARNED_BATCHES envs: env_learned_warp.json);
#   3. if Warp stepped the env: SAC (bench.sac_sweep, SAC_RUNS, default the GPU preset)
#      timed to 90% and 95% success on Warp, then on JAX (sweep_warp.json, sweep_jax.json;
#      SAC_IMPLS picks the backends).
#   STAGES (default "jax warp learned sac") picks stages: STAGES=sac SAC_IMPLS=warp
#   SAC_RUNS="..." runs a sweep on Warp alone; SAC_WARM=1 runs each sweep again on the
#   compilation cache the first filled; EVAL_EVERY sets how often a run is evaluated.
# WORK=paper (STAGES default "paper"; e.g. "warp learned paper" checks the env first,
#   "paper profile sac" profiles and times SAC after it; stages run in this file's order):
#   `make paper PRESET=gpu` on Warp
#   (--env.impl=warp, contact capacity NACONMAX) through bench/gpu_paper.sh (no
#   rendering: the report is rendered on a CPU machine from what it brings back), one
#   call of the study per group of PAPER_GROUPS (";"-separated --policies lists, "all"
#   for the rest of the preset; default Tables I-II's policies, timed apart, then all),
#   into one run root, JOBS runs at a time (the study's --jobs); PAPER_ARGS go to every
#   group. A call brings back paper_gpu.tgz, the study's records as they stand (the
#   runs' logs in logs/), and the state.tgz of the last group that ended (see
#   bench/gpu_paper.sh for carrying both over).
# Stage "profile" (either WORK): bench.profile_sac on Warp at the GPU preset
#   (PROFILE_ARGS), profile.json; its trace comes back as trace.tgz when under 15 MB.
#   PROFILE_S (600) is its limit: on a fresh machine Warp compiles its kernels within it.
# The work takes its settings (WORK, STAGES and the rest) from the call that starts it.
# $OUT gets warp.log and the JSON written so far (WORK=paper: the archives above; land
# them with `python -m bench.land_paper` and commit before the next call);
# DONE when all stages ended, FAILED (with the reason)
# when warp-lang's pieces did not match, a paper stage failed, or the work died.
set -u -o pipefail
work=/tmp/warpwork
if [ "${1:-}" = --work ]; then
  cd /tmp/warp_repo || exit 1
  export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable PYTHONUNBUFFERED=1
  nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
  # PyPI's warp-lang 1.18.0 is built with CUDA 13 and needs an R580 or newer driver.
  drv=$(nvidia-smi --query-gpu=driver_version --format=csv,noheader | head -1 | cut -d. -f1)
  [ "${drv:-0}" -ge 580 ] || echo "driver $drv: older than R580, warp-lang 1.18.0 will not load"
  start=$(date +%s)
  stage() { echo "== $1 at $(( $(date +%s) - start )) s"; }
  args="--batches=${BATCHES:-1024,4096,16384,65536} --scripted_episodes=${EPISODES:-1000} ${WARP_ARGS:-}"
  if [ "${WORK:-bench}" = paper ]; then STAGES=" ${STAGES:-paper} "; else
    STAGES=" ${STAGES:-jax warp learned sac} "; fi
  has() { [[ "$STAGES" == *" $1 "* ]]; }
  if has jax; then
    stage "1: JAX backend"
    timeout ${JAX_S:-600} python -m bench.warp_physics --impls=jax $args \
      --out=$work/warp_jax.json 2>&1 | grep --line-buffered -v -i "import warp\|import mujoco_warp"
  fi
  stage "2: waiting for warp-lang's pieces"
  until [ -f $work/parts/part_aa ] && [ -f $work/parts/part_ab ] && [ -f $work/parts/part_ac ] \
        && [ -f $work/parts/SHA256 ]; do
    sleep 5
  done
  cat $work/parts/part_a? > /tmp/warp_min.tar.xz
  if ! echo "$(cat $work/parts/SHA256)  /tmp/warp_min.tar.xz" | sha256sum -c -; then
    echo "warp-lang's pieces do not match their sha256" > $work/FAILED; exit 1
  fi
  tar xJf /tmp/warp_min.tar.xz -C /tmp/site && rm /tmp/warp_min.tar.xz
  python -c "import warp as wp; wp.init(); print('warp', wp.__version__, wp.get_cuda_devices())"
  if has warp; then
    stage "2: Warp backend"
    timeout ${WARP_S:-900} python -m bench.warp_physics --impls=warp --noslip=${NOSLIP:-10} \
      $args --out=$work/warp.json 2>&1
  fi
  if has learned; then
    # The learned reward fused into the step on Warp, beside the hand-coded one; one
    # env config serves every batch, so its contact capacity is the largest batch's.
    lb=${LEARNED_BATCHES:-16384,65536}
    stage "2: hand-coded and learned reward on Warp at $lb envs"
    timeout ${LEARNED_S:-400} python -m bench.env_throughput --batches=$lb --steps=50 \
      --rewards=hand,learned --env.impl=warp \
      --env.warp_naconmax=$(( 32 * $(echo $lb | tr , '\n' | sort -n | tail -1) )) \
      --out=$work/env_learned_warp.json 2>&1
  fi
  if has paper; then
    # bench/gpu_paper.sh runs the study (one implementation of its run root, what it
    # keeps and what it brings back); its output goes to $work/out, which calls copy.
    mkdir -p $work/out
    warp="--env.impl=warp --env.warp_naconmax=${NACONMAX:-131072} --jobs=${JOBS:-1}"
    IFS=';' read -ra groups <<< "${PAPER_GROUPS:-baseline,rlhf_large,rlhf_small,ours;all}"
    for group in "${groups[@]}"; do
      policies=""; [ "$group" = all ] || policies="--policies=$group"
      stage "paper: $group, ${JOBS:-1} at a time"
      OUT=$work/out SITE_READY=1 PAPER_S=${PAPER_S:-3000} \
        PAPER_ARGS="$warp $policies ${PAPER_ARGS:-}" bash bench/gpu_paper.sh \
        || { echo "the study failed in group $group" > $work/FAILED; exit 1; }
    done
  fi
  if has profile; then
    stage "profile: SAC's training step on Warp"
    timeout ${PROFILE_S:-600} python -m bench.profile_sac --env_impl=warp \
      --trace_dir=/tmp/sac_trace --out=$work/profile.json ${PROFILE_ARGS:-} 2>&1 \
      | grep --line-buffered -v -i "import warp\|import mujoco_warp"
    tar czf $work/.trace.tgz -C /tmp sac_trace 2>/dev/null \
      && [ $(stat -c %s $work/.trace.tgz) -lt 15000000 ] && mv $work/.trace.tgz $work/trace.tgz
  fi
  # STAGES="paper profile sac": the profile and SAC's timing after the study, on the Warp
  # kernels it compiled (the study first: it is what a session's device time must finish).
  has paper && ! has sac && { stage "all done"; touch $work/DONE; exit 0; }
  if has sac && { ! has warp || python - $work/warp.json <<'EOF'
import json, sys
rows = json.load(open(sys.argv[1]))["rows"]
sys.exit(0 if any(r["impl"] == "warp" and r.get("finite") for r in rows) else 1)
EOF
  }; then
    export JAX_COMPILATION_CACHE_DIR=/tmp/jax_cache_sac   # cold: compilation is in the time
    # SAC_WARM=1: each sweep again on the cache the first filled (sweep_<impl>_warm.json),
    # if the first ended well; the first pass starts from an empty cache on every machine.
    passes=""; [ "${SAC_WARM:-0}" = 1 ] && passes="_warm"
    n_runs=$(echo "${SAC_RUNS:-base}" | tr ';' '\n' | grep -c .)
    for impl in $(echo "${SAC_IMPLS-warp,jax}" | tr , ' '); do
      rm -rf "$JAX_COMPILATION_CACHE_DIR"
      for pass in "" $passes; do
        [ -n "$pass" ] && [ "${sweep_rc:-1}" != 0 ] && { echo "no warm pass: the cold one failed"; continue; }
        stage "3: SAC on $impl${pass:+, warm cache}"
        timeout $(( (${SAC_BUDGET_S:-300} + 60) * n_runs )) python -m bench.sac_sweep --env_impl=$impl \
          --runs="${SAC_RUNS:-base}" --budget_s=${SAC_BUDGET_S:-300} \
          --eval_every_steps=${EVAL_EVERY:-500000} --eval_episodes=1000 \
          --out=$work/sweep_$impl$pass.json 2>&1 | grep --line-buffered -v -i "import warp"
        sweep_rc=${PIPESTATUS[0]}
      done
    done
  else
    stage "3: no SAC (not in STAGES, or Warp stepped no env)"
  fi
  stage "all done"
  touch $work/DONE
  exit 0
fi

: "${OUT:?run this on the device machine, where \$OUT is set}"
t0=$(date +%s)
# A second job on the same warm machine: RESTART=1 on its first call ends the last one
# and clears its files (otherwise a call joins the job already there).
if [ -n "${RESTART:-}" ] && [ -f $work/pid ]; then
  kill -- -"$(cat $work/pid)" 2>/dev/null; rm -rf $work /tmp/runs
fi
mkdir -p $work/parts
# Warp's compiled kernels from an earlier machine (a call's warp_kernels.tgz, carried as
# .warp/kernels.tgz): a fresh machine compiles them for minutes otherwise. Restored only
# before Warp first runs here (it makes the cache directory), and before the pieces
# that let it run.
kcache=${WARP_CACHE_PARENT:-$HOME/.cache}
if [ -f .warp/kernels.tgz ] && [ ! -d "$kcache/warp" ]; then
  mkdir -p "$kcache" && tar xzf .warp/kernels.tgz -C "$kcache" && echo "restored Warp's kernels"
fi
for f in .warp/part_aa .warp/part_ab .warp/part_ac .warp/SHA256; do
  # Copied whole, then renamed: the work never reads a piece half-written.
  [ -f "$f" ] && [ ! -f "$work/parts/${f#.warp/}" ] && cp "$f" "$work/parts/.tmp" \
    && mv "$work/parts/.tmp" "$work/parts/${f#.warp/}" && echo "kept $f"
done
if [ ! -f $work/started ]; then
  [ -d .wheels ] || { echo "the first call carries .wheels"; exit 2; }
  pip install -q --no-deps --target /tmp/site .wheels/*.whl > /tmp/pip.log 2>&1 \
    || { tail -5 /tmp/pip.log; exit 1; }
  rm -rf /tmp/warp_repo && mkdir /tmp/warp_repo && cp -r $(ls -A | grep -v '^\.warp$') /tmp/warp_repo/
  setsid nohup bash /tmp/warp_repo/bench/gpu_warp.sh --work > $work/warp.log 2>&1 < /dev/null &
  echo $! > $work/pid
  touch $work/started
  echo "started the work in its own session (its settings are this call's)"
fi
alive() { kill -0 "$(cat $work/pid)" 2>/dev/null; }
deadline=$(( t0 + ${WAIT_S:-540} ))
while [ ! -f $work/DONE ] && [ ! -f $work/FAILED ] && alive && [ $(date +%s) -lt $deadline ]; do
  sleep 5
done
[ -f $work/DONE ] || [ -f $work/FAILED ] || alive || echo "the work ended without DONE or FAILED" \
  "(killed?): its log follows" > $work/FAILED
tail -c 7000 $work/warp.log
cp $work/warp.log $work/*.json $work/trace.tgz $work/out/state.tgz $work/out/paper.log $OUT/ \
  2>/dev/null
# The study's records as they are now, in gpu_paper.sh's layout (its own archive is
# written only when a stage ends, and a stage cut by the machine's going back writes none).
[ -d /tmp/runs/paper ] && tar czf $OUT/paper_gpu.tgz -C /tmp/runs --exclude=checkpoints \
  --exclude=trajectories.npz --exclude=videos paper 2>/dev/null
[ -f $work/FAILED ] && cp $work/FAILED $OUT/ && cat $work/FAILED
[ -f $work/DONE ] && touch $OUT/DONE
# Warp's kernels as they stand, for the next machine: when under 15 MB and a place is
# left of what a call brings back (8 files, 64 MiB together; the results come first).
if [ -d "$kcache/warp" ] && [ $(ls $OUT | wc -l) -lt 8 ] && [ ! -f $work/kernels_too_big ] \
    && tar czf $work/.kernels.tgz -C "$kcache" warp 2>/dev/null; then
  ksize=$(stat -c %s $work/.kernels.tgz)
  if [ $ksize -ge 15000000 ]; then
    echo "Warp's kernels: $ksize bytes, too many to bring back" | tee $work/kernels_too_big
  elif [ $(( $(du -sb $OUT | cut -f1) + ksize )) -ge 62000000 ]; then
    echo "Warp's kernels: no room left in this call's files"
  else
    mv $work/.kernels.tgz $OUT/warp_kernels.tgz
  fi
fi
ls -la $OUT
