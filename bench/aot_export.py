"""Would ahead-of-time export pay? SAC's epoch program traced anew against loaded.

    python -m bench.aot_export [--preset=cpu] [--env=cup|toy] [--out=aot.json]

A warm compilation cache skips XLA but not the tracing and lowering in Python
(`time/lower_s`). `jax.export` serialises a lowered program, so a later process
could load it instead of tracing. Each row is a fresh process on one new cache
directory: ``traced`` lowers the trainer's epoch program from Python and compiles it,
``loaded`` deserialises the exported program and compiles that; each runs twice, the
second on the cache the first filled (the warm rows are the comparison). The program
is the cup env's on the JAX backend (Warp's FFI calls are outside what export takes);
``--env=toy --preset=tiny`` runs in seconds (the test's check).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from common import io


def _child(mode: str, preset: str, env_name: str, blob: Path) -> dict[str, float]:
    """One measurement in this process: build the trainer, then lower and compile."""
    import jax
    from jax import export

    from bench.sac_throughput import make_env
    from common import cli
    from mjx_stretch import rollout as ro
    from train import sac

    cli.enable_compile_cache()
    t0 = time.perf_counter()
    env = make_env(env_name)
    trainer = sac.make_trainer(env, sac.PRESETS[preset]())
    params = ro.reward_params_of(env)
    flat, tree = jax.tree.flatten((trainer.abstract_state, params))
    t1 = time.perf_counter()
    if mode == "traced":
        lowered = trainer.epoch.lower(trainer.abstract_state, params)
    else:
        lowered = jax.jit(export.deserialize(bytearray(blob.read_bytes())).call).lower(*flat)
    t2 = time.perf_counter()
    lowered.compile()
    t3 = time.perf_counter()
    if mode == "traced" and not blob.exists():
        def flat_epoch(*leaves):
            return jax.tree.leaves(trainer.epoch(*jax.tree.unflatten(tree, leaves)))

        io.write_bytes(blob, bytes(export.export(jax.jit(flat_epoch))(*flat).serialize()))
    return {"trainer_s": t1 - t0, "lower_s": t2 - t1, "compile_s": t3 - t2}


def main(argv: Sequence[str]) -> None:
    opts = dict(a[2:].split("=", 1) for a in argv if a.startswith("--") and "=" in a)
    if "child" in opts:
        print(json.dumps(_child(opts["child"], opts["preset"], opts["env"], Path(opts["blob"]))))
        return
    preset, env_name = opts.get("preset", "cpu"), opts.get("env", "cup")
    if env_name not in ("cup", "toy"):
        raise SystemExit(f"bench.aot_export: --env must be cup or toy, got {env_name!r}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "JAX_COMPILATION_CACHE_DIR": f"{tmp}/cache"}
        for mode, cache in (("traced", "cold"), ("loaded", "cold"), ("traced", "warm"),
                            ("loaded", "warm")):
            out = subprocess.run(
                [sys.executable, "-m", "bench.aot_export", f"--child={mode}",
                 f"--preset={preset}", f"--env={env_name}", f"--blob={tmp}/epoch.exported"],
                env=env, capture_output=True, text=True)
            if out.returncode:
                raise SystemExit(f"bench.aot_export: the {mode} run failed:\n{out.stderr[-2000:]}")
            rows.append({"program": mode, "cache": cache,
                         **json.loads(out.stdout.strip().splitlines()[-1])})
        size = Path(f"{tmp}/epoch.exported").stat().st_size
    print(f"SAC's epoch program, {env_name} env, --preset={preset}; "
          f"exported: {size / 2**20:.1f} MiB")
    print("| program | cache | trainer built s | tracing and lowering s | compile s | both s |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['program']} | {r['cache']} | {r['trainer_s']:.1f} | {r['lower_s']:.1f} | "
              f"{r['compile_s']:.1f} | {r['lower_s'] + r['compile_s']:.1f} |")
    if "out" in opts:
        io.write_json(opts["out"], {"preset": preset, "env": env_name, "exported_bytes": size,
                                    "rows": rows})


if __name__ == "__main__":
    main(sys.argv[1:])
