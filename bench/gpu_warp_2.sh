#!/usr/bin/env bash
# Warp bench, call 2 of 2, on the machine call 1 (bench/gpu_warp_1.sh) left warm.
#   carry: [".warp/part_ab", ".warp/part_ac"]
# Reassembles warp-lang from call 1's /tmp/warp_parts/part_aa and these two pieces,
# checks its sha256, unpacks it into /tmp/site beside the GPU wheels call 1 installed,
# then runs bench.warp_physics on Warp, then Warp with NOSLIP noslip iterations: each
# first the scripted controller (1000 episodes, the starts of call 1's JAX run) and the
# held cup (standing, turning, wrist), then env steps/s at 1k-64k envs (noslip: 16k).
# JAX's rows are call 1's, same machine (IMPLS=warp,jax reruns them here).
# Writes to $OUT: warp.json, warp_2.txt.
set -u
SHA=14b0d58c4c6539af796cc2ed87d9b19aa543d2d7bc4c97bda571288a8f9a753f
{
if [ ! -f /tmp/warp_parts/part_aa ] || [ ! -d /tmp/site/mujoco ]; then
  echo "no /tmp/warp_parts/part_aa or /tmp/site: the machine is not the one call 1 left" \
       "warm; run bench/gpu_warp_1.sh again, then this"; exit 3
fi
cat /tmp/warp_parts/part_aa .warp/part_ab .warp/part_ac > /tmp/warp_min.tar.xz
echo "$SHA  /tmp/warp_min.tar.xz" | sha256sum -c - || { echo "warp tarball damaged"; exit 4; }
tar xJf /tmp/warp_min.tar.xz -C /tmp/site && rm /tmp/warp_min.tar.xz
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false MUJOCO_GL=disable
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
grep -m1 "CUDA Toolkit" /tmp/site/warp_lang-1.18.0.dist-info/METADATA
python -c "import warp as wp; wp.init(); print('warp', wp.__version__, 'devices', wp.get_cuda_devices())"
python -c "from mujoco.mjx import warp as w; print('mjx sees warp:', w.WARP_INSTALLED)"
timeout $((570 - SECONDS)) python -m bench.warp_physics --impls=${IMPLS:-warp} \
  --batches=${BATCHES:-1024,4096,16384,65536} --scripted_episodes=${EPISODES:-1000} \
  --noslip=${NOSLIP:-10} --out="$OUT/warp.json"
} 2>&1 | tee "$OUT/warp_2.txt"
