#!/usr/bin/env bash
# One device call: `make paper PRESET=gpu` without rendering (no EGL there), under a
# wall-clock cap; the run directory, less checkpoints and trajectory arrays, comes
# back as $OUT/paper_gpu.tgz.  Render and write the report on a CPU machine with
#   python -m eval.paper --preset=gpu --run_root=<unpacked root> --render_only=true
set -u
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=${MUJOCO_GL:-disable}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
start=$(date +%s)
timeout ${PAPER_S:-540} python -m eval.paper --preset=gpu --run_root=/tmp/runs --render=false \
  ${PAPER_ARGS:-} 2>&1 | grep -v -i warp | grep -v "^\[rlhf\]   epoch" | tail -70
echo "paper wall: $(( $(date +%s) - start )) s"
cd /tmp/runs && tar czf $OUT/paper_gpu.tgz --exclude=checkpoints --exclude=trajectories.npz \
  --exclude=videos paper && ls -la $OUT
# The baseline's checkpoint too, so a later call can fine-tune from it (left out by the
# device tool if it exceeds 16 MB).
tar czf $OUT/baseline_run.tgz -C /tmp/runs/paper baseline 2>/dev/null && ls -la $OUT/baseline_run.tgz
