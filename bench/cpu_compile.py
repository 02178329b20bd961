"""What one MJX program costs to lower, compile and run on this machine's CPU.

    python -m bench.cpu_compile --label=default
    XLA_FLAGS=--xla_cpu_use_fusion_emitters=true python -m bench.cpu_compile --label=on

A scripted-controller rollout (``--envs`` envs x ``--steps`` control steps) is lowered,
compiled with no compilation cache and run twice; one line of seconds is printed.
Run it once per XLA setting, one process at a time (results/cpu_fusion_emitters/).
"""

from __future__ import annotations

import dataclasses
import os
import sys
import time
from collections.abc import Sequence

from common import cli


@dataclasses.dataclass(frozen=True)
class CompileBenchConfig:
    """What to compile; ``label`` names the printed line."""

    label: str = "run"
    envs: int = 8  # envs of the rollout
    steps: int = 20  # control steps an episode

    def __post_init__(self) -> None:
        if min(self.envs, self.steps) < 1:
            raise cli.ConfigError("--envs and --steps must be positive")


PRESETS = {"cpu": CompileBenchConfig}


def main(argv: Sequence[str] | None = None) -> dict[str, float]:
    bench, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS)
    import jax

    from mjx_stretch.env import CupPlacementEnv, EnvConfig
    from mjx_stretch.rollout import make_rollout_fn
    from mjx_stretch.scripted import ScriptedController

    env = CupPlacementEnv(EnvConfig(episode_length=bench.steps))
    ctl = ScriptedController(env)
    fn = jax.jit(make_rollout_fn(env, lambda s, k: ctl.act(s), bench.envs))
    t0 = time.perf_counter()
    lowered = fn.lower(jax.random.PRNGKey(0))
    t1 = time.perf_counter()
    compiled = lowered.compile()
    t2 = time.perf_counter()
    jax.block_until_ready(compiled(jax.random.PRNGKey(0)))
    t3 = time.perf_counter()
    jax.block_until_ready(compiled(jax.random.PRNGKey(1)))
    t4 = time.perf_counter()
    out = {"lower_s": t1 - t0, "compile_s": t2 - t1, "run1_s": t3 - t2, "run2_s": t4 - t3}
    print(f"{bench.label}: lower {out['lower_s']:.1f} s, compile {out['compile_s']:.1f} s, "
          f"run1 {out['run1_s']:.2f} s, run2 {out['run2_s']:.2f} s "
          f"(XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r})", flush=True)
    return out


if __name__ == "__main__":
    # Compile from scratch: a cached program would time nothing (set before run_main
    # turns the cache on).
    os.environ.setdefault("STRETCH_COMPILE_CACHE", "0")
    cli.run_main(main, "bench.cpu_compile")
