"""Time to result with JAX's persistent compilation cache, cold against warm.

    python -m bench.compile_cache [--preset=cpu] [--args="--sac.num_timesteps=4096"]
        [--out=results.json]

Runs ``python -m study.baseline`` twice in fresh processes on one new, empty cache
directory: the first run fills it (cold), the second finds every program (warm).
Reported per run, from the run's own metrics.jsonl: the compile time the loop
measured and of it the tracing and lowering in Python (what the cache cannot skip), the
time to the first evaluation (the step-0 record), the whole process's
wall-clock, and the cache's size.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import io


def _run(cache: Path, run_root: Path, preset: str, args: list[str]) -> dict:
    env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": str(cache)}
    t0 = time.perf_counter()
    out = subprocess.run([sys.executable, "-m", "study.baseline", f"--preset={preset}",
                          f"--run_root={run_root}", *args], env=env, capture_output=True,
                         text=True)
    wall = time.perf_counter() - t0
    if out.returncode:
        raise SystemExit(f"study.baseline failed ({out.returncode}):\n{out.stderr[-3000:]}")
    (run,) = [p for p in run_root.iterdir() if p.is_dir()]
    first = json.loads((run / "metrics.jsonl").read_text().splitlines()[0])
    last = json.loads((run / "eval.json").read_text())
    size = sum(f.stat().st_size for f in cache.rglob("*") if f.is_file())
    return {"compile_s": first.get("time/compile_s"), "lower_s": first.get("time/lower_s"),
            "first_eval_s": first["walltime"],
            "process_s": wall, "success": last.get("success_rate"),
            "cache_mb": size / 2**20}


def main(argv: list[str]) -> None:
    opts = dict(a[2:].split("=", 1) for a in argv if a.startswith("--") and "=" in a)
    preset, args = opts.get("preset", "cpu"), shlex.split(opts.get("args", ""))
    with tempfile.TemporaryDirectory() as tmp:
        cache = Path(tmp) / "cache"
        rows = {}
        for name in ("cold", "warm"):
            root = Path(tmp) / name
            root.mkdir()
            rows[name] = _run(cache, root, preset, args)
    import jax

    device = jax.devices()[0].device_kind
    print(f"device: {device}; study.baseline --preset={preset} {' '.join(args)}")
    print("| cache | compile s | of it tracing and lowering s | first evaluation s "
          "| process s | cache MB |")
    print("|---|---|---|---|---|---|")
    for name, r in rows.items():
        print(f"| {name} | {r['compile_s']:.1f} | {r.get('lower_s') or 0:.1f} | "
              f"{r['first_eval_s']:.1f} | {r['process_s']:.1f} | {r['cache_mb']:.0f} |")
    if "out" in opts:
        io.write_json(opts["out"], {"device": device, "preset": preset, "args": args,
                                    "runs": rows})


if __name__ == "__main__":
    main(sys.argv[1:])
