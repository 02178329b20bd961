#!/usr/bin/env bash
# One device call: `make paper PRESET=gpu` without rendering (no EGL there), under a
# wall-clock cap (PAPER_S seconds). What comes back in $OUT:
#   paper_gpu.tgz     the run directory less checkpoints, datasets' trajectory arrays
#                     and videos: enough for the report;
#   state.tgz         the checkpoints a later call on a fresh machine needs to go on:
#                     the baseline's (the fine-tunes start from it) and online_clone's
#                     clone (assessed after it). Finished runs need only their records,
#                     and a GPU-preset checkpoint is about 7 MiB: every run's would pass
#                     the 16 MiB a returned file may have.
# A study that does not fit one call: copy these files into .paper_state/ (git-ignored),
# carry it, and call again: the run root is rebuilt from them and what is left is
# trained (bench.paper_resume works out --policies and refuses one in PAPER_ARGS, so
# through bench/gpu_warp.sh: PAPER_GROUPS=all). Then, on a CPU
# machine, the report with strips and videos, as a results folder to commit at once
# (files outside the working tree do not outlive the machine):
#   python -m bench.land_paper --returned=FILES_AT[,FILES_AT...] --out=results/NAME
set -u
# A wrapper that installed them already (bench/gpu_clone_oracle.sh) sets SITE_READY.
[ -n "${SITE_READY:-}" ] || pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 \
  | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
mkdir -p /tmp/runs
policies=""
# Restored once, into a run root not yet there: a later group of the same work must
# not put old records back over what the first trained.
# It lands in the run root only once planned, so a call refused here restores again.
if ls .paper_state/*.tgz >/dev/null 2>&1 && [ ! -d /tmp/runs/paper ]; then
  rm -rf /tmp/runs_restored && mkdir /tmp/runs_restored
  for f in .paper_state/*.tgz; do tar xzf "$f" -C /tmp/runs_restored && echo "restored $f"; done
  # What the restored records cannot finish is removed and trained again; the line
  # starting --policies= is the call's (importing MJX without warp-lang prints a note).
  said=$(python -m bench.paper_resume --run_root=/tmp/runs_restored/paper ${PAPER_ARGS:-}) \
    || { rm -rf /tmp/runs_restored; exit 1; }
  echo "$said"
  mv /tmp/runs_restored/paper /tmp/runs/paper && rm -rf /tmp/runs_restored
  policies=$(echo "$said" | grep '^--policies=' | tail -1)
  [ "$policies" = "--policies=" ] && policies=""
fi
# Warp's banner and kernel-load lines (and MJX's note that warp-lang is absent), not errors.
WARP_NOISE='Failed to import (mujoco_)?warp|^Module .* load on device|^Warp [0-9.]+ initialized'
WARP_NOISE+='|^ +(CUDA Toolkit|Devices:|"cpu"|"cuda:[0-9]+"|Kernel cache:|/root/.cache/warp)'
start=$(date +%s)
timeout ${PAPER_S:-540} python -m study.paper --preset=gpu --run_root=/tmp/runs --render=false \
  $policies ${PAPER_ARGS:-} 2>&1 | grep --line-buffered -v -E "$WARP_NOISE" \
  | grep --line-buffered -v "^\[rlhf\]   epoch" | tee -a "$OUT/paper.log" | tail -70
rc=${PIPESTATUS[0]}  # the study's own (124: its time limit), not tail's
echo "paper wall: $(( $(date +%s) - start )) s, exit status $rc"
cd /tmp/runs || exit 1
# Archives are written under a temporary name and moved: whoever copies $OUT while this
# runs (bench/gpu_warp.sh) never takes a half-written one.
tar czf $OUT/.paper_gpu.tgz --exclude=checkpoints --exclude=trajectories.npz --exclude=videos \
  paper && mv $OUT/.paper_gpu.tgz $OUT/paper_gpu.tgz
# One archive for the state later calls need: $OUT brings back at most 8 files.
runs=""
for run in paper/baseline paper/online_clone/clone; do
  [ -d "$run/checkpoints" ] && runs="$runs $run/checkpoints $run/config.json"
done
[ -n "$runs" ] && tar czf "$OUT/.state.tgz" $runs && mv "$OUT/.state.tgz" "$OUT/state.tgz"
ls -la $OUT
exit $rc
