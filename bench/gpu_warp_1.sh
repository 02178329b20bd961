#!/usr/bin/env bash
# Warp bench, call 1 of 2 (the same warm machine for both; each call < 10 min).
#   carry: [".wheels", ".warp/part_aa"]
# warp-lang 1.18.0 (a trimmed copy of the wheel: no examples, tests or warp-clang.so,
# so Warp runs on CUDA only) is 82.5 MB as .tar.xz, more than one call may carry next to
# the GPU wheels, so it travels in three pieces under .warp/ (git-ignored):
#   split -b 36M warp_min.tar.xz .warp/part_       (part_aa here; part_ab, part_ac: call 2)
# This call keeps part_aa in /tmp/warp_parts/, installs the GPU wheels into /tmp/site,
# checks the driver, and runs the JAX half of bench.warp_physics (the same machine's
# baseline: scripted controller, held cup, env steps/s at 1k-64k envs).
# Writes to $OUT: warp_jax.json, warp_1.txt.
set -u
mkdir -p /tmp/warp_parts
cp .warp/part_aa /tmp/warp_parts/ && echo "kept /tmp/warp_parts/part_aa ($(stat -c %s /tmp/warp_parts/part_aa) bytes)"
pip install -q --no-deps --target /tmp/site .wheels/*.whl 2>&1 | grep -v WARN | head -3
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
{
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader
# PyPI's warp-lang 1.18.0 is built with CUDA Toolkit 13.4 and needs an R580 or newer
# driver (its METADATA); CUDA 12 drivers need a +cu12 wheel from Warp's GitHub releases.
drv=$(nvidia-smi --query-gpu=driver_version --format=csv,noheader | head -1 | cut -d. -f1)
if [ "${drv:-0}" -ge 580 ]; then echo "driver $drv: new enough for warp-lang 1.18.0 (needs R580+)"
else echo "driver $drv: TOO OLD for warp-lang 1.18.0 (needs R580+, CUDA 13.x); call 2 will fail"; fi
python -c "import jax; print('jax', jax.__version__, jax.devices())"
timeout $((560 - SECONDS)) python -m bench.warp_physics --impls=jax \
  --batches=${BATCHES:-1024,4096,16384,65536} --scripted_episodes=${EPISODES:-1000} \
  --out="$OUT/warp_jax.json" 2>&1 | grep -v -i "import warp\|import mujoco_warp"
} 2>&1 | tee "$OUT/warp_1.txt"
