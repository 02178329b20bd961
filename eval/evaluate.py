"""``python -m eval.evaluate``: a run directory's policy over N fresh episodes.

The paper evaluated 20 episodes; a success rate from 20 Bernoulli draws has a 95%
interval about +-20 points wide, too coarse to tell the conditions apart.  On an
accelerator 1000 episodes cost about as much as 20 when they run as one batch, so
the whole evaluation is a single ``lax.scan`` over the horizon of a ``vmap`` over
episodes, compiled once and reused for every checkpoint (and, through the
reward-params protocol, for every reward): `mjx_stretch.rollout.evaluate_policy`.

Command line::

    python -m eval.evaluate --run_dir=runs/baseline-cpu-... --n_episodes=1000 \
        [--deterministic=true] [--seed=0] [--video=episodes.mp4] [--out=eval.json]
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from common import cli, io
from mjx_stretch.rollout import EvalResult, evaluate_policy
from train import run_dir as rd
from train import sac


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Options of ``python -m eval.evaluate``."""

    run_dir: str = ""
    n_episodes: int = 1000
    deterministic: bool = True
    seed: int = 12345  # distinct from training seeds so eval episodes are fresh
    chunk_size: int | None = None
    video: str | None = None
    video_episodes: int = 4
    out: str | None = None  # default: <run_dir>/eval.json

    def __post_init__(self) -> None:
        # Checked here, before a checkpoint is loaded or anything compiles.
        if self.n_episodes <= 0:
            raise ValueError(f"--n_episodes must be positive, got {self.n_episodes}")
        if self.chunk_size is not None and self.chunk_size <= 0:
            raise ValueError(f"--chunk_size must be positive, got {self.chunk_size}")
        if self.video_episodes < 0:
            raise ValueError(f"--video_episodes cannot be negative, got {self.video_episodes}")


def main(argv: Sequence[str] | None = None) -> EvalResult:
    """Evaluate a run directory's latest checkpoint and write eval JSON."""
    cfg, _ = cli.parse_config(
        list(sys.argv[1:] if argv is None else argv), {"default": EvalConfig}, "default"
    )
    if not cfg.run_dir:
        raise cli.ConfigError("--run_dir is required")
    policy_fn, params, _ = sac.load_policy(cfg.run_dir)
    env = rd.make_env(rd.read_config(cfg.run_dir))
    result = evaluate_policy(
        env, policy_fn, params, cfg.n_episodes, cfg.deterministic, cfg.seed,
        chunk_size=cfg.chunk_size, video_path=cfg.video, video_episodes=cfg.video_episodes,
        mesh=jax.sharding.Mesh(np.array(jax.devices()), ("data",)),
    )
    out = Path(cfg.out) if cfg.out else Path(cfg.run_dir) / "eval.json"
    io.write_json(out, result.to_dict())
    lo, hi = result.success_ci95
    mode = "deterministic" if result.deterministic else "stochastic"
    print(
        f"[eval] {result.n_episodes} episodes ({mode}): "
        f"success {result.success_rate:.1%} (95% CI {lo:.1%}-{hi:.1%}), "
        f"return {result.mean_return:.3f} +- {result.std_return:.3f}  -> {out}",
        flush=True,
    )
    return result


if __name__ == "__main__":
    cli.run_main(main, "eval.evaluate", (rd.RunDirError, FileNotFoundError, ValueError))
