"""``make video``: rollouts of the scripted controller rendered to one mp4.

    python -m mjx_stretch.video --out=runs/videos/scripted.mp4 --n_episodes=4 --noise_std=0
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import numpy as np

from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.render import render_trajectories, tile, write_video
from mjx_stretch.rollout import make_rollout_fn
from mjx_stretch.scripted import ScriptedController


def main(argv: list[str] | None = None) -> Path:
    from common.cli import override, split_argv

    values, rest = split_argv(sys.argv[1:] if argv is None else argv)
    if rest:
        raise SystemExit(f"unexpected arguments: {rest}")
    out = Path(values.pop("out", "runs/videos/scripted.mp4"))
    n = int(values.pop("n_episodes", "4"))
    noise = float(values.pop("noise_std", "0.0"))
    seed = int(values.pop("seed", "0"))
    env_cfg = override(EnvConfig(), {k.removeprefix("env."): v for k, v in values.items()})
    env = CupPlacementEnv(env_cfg)
    ctl = ScriptedController(env)
    traj = make_rollout_fn(env, lambda s, k: ctl.act(s, k, noise), n)(jax.random.PRNGKey(seed))
    qpos = np.asarray(traj["features/qpos"])
    goal = np.asarray(traj["features/goal_pos"][:, 0])
    success = np.asarray(traj["metrics/success"][:, -1])
    frames = tile(render_trajectories(qpos, goal, env_cfg))
    write_video(out, frames, fps=1.0 / env_cfg.control_dt)
    print(f"wrote {out}: {n} episodes, success {success.mean():.0%}")
    return out


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
