"""Assess a trained policy the way the paper did, and with the measures it lacked.

For one SAC run directory: task success over N episodes (jitted batch evaluation,
Wilson 95% interval), "humanness" on the 1-5 scale from the simulated rater pool (the
paper's Table II; 23-24 people there), the raters' noise-free score, and the behaviour
measures of `eval.behaviour` (tilt, lifted or slid, path, jerk, time to place).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from eval.behaviour import episode_measures, summarise_measures
from mjx_stretch.env import CupPlacementEnv, EnvConfig


@dataclasses.dataclass(frozen=True)
class AssessConfig:
    n_episodes: int = 1000  # success rate
    n_behaviour: int = 200  # rollouts scored for humanness and behaviour
    n_rated: int = 24  # ratings per policy, as the paper's ~24 people
    seed: int = 12345  # fresh episodes, distinct from training seeds
    video_episodes: int = 4

    def __post_init__(self) -> None:
        if min(self.n_episodes, self.n_behaviour, self.n_rated) < 1:
            raise ValueError("AssessConfig: n_episodes, n_behaviour and n_rated must be >= 1")
        if self.n_rated > self.n_behaviour:
            raise ValueError("AssessConfig: n_rated must not exceed n_behaviour")


def behaviour_dataset(sac_run: str | Path | None, env_config: EnvConfig, n: int, seed: int,
                      out: str | Path = "") -> Any:
    """The policy's own noise-free rollouts in the dataset format (``None``: scripted)."""
    from train.collect import CollectConfig, collect

    if sac_run is None:
        fracs = {"frac_random": 0.0, "frac_scripted": 1.0, "frac_sac": 0.0, "frac_push": 0.0}
        extra: dict[str, Any] = {"scripted_noise": (0.0, 0.0), "scripted_rho": (0.0, 0.0)}
    else:
        fracs = {"frac_random": 0.0, "frac_scripted": 0.0, "frac_sac": 1.0, "frac_push": 0.0}
        extra = {"sac_run": str(sac_run), "sac_noise": (0.0, 0.0), "sac_rho": (0.0, 0.0),
                 "sac_deterministic": True}
    cfg = CollectConfig(out=str(out) or "behaviour", n_trajectories=n, seed=seed,
                        batch_size=min(n, 500), env=env_config, **fracs, **extra)
    return collect(cfg, log=lambda _: None)


def humanness(ds: Any, n_rated: int, seed: int) -> dict[str, Any]:
    """Simulated 1-5 ratings of the first ``n_rated`` rollouts, one rater each."""
    from train.raters import default_pool, rate_trajectories, score_dataset

    scores = score_dataset(ds)
    pool = default_pool(float(ds.manifest["env_config"]["control_dt"]))
    ratings = rate_trajectories(scores, ds.ids[:n_rated], pool, seed=seed)
    values = np.array([r.rating for r in ratings], float)
    return {
        "ratings": values.astype(int).tolist(),
        "mean": float(values.mean()),
        "sd": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
        "n": len(values),
        "score_mean": float(scores.total.mean()),
        "score_terms": {k: float(v.mean()) for k, v in scores.terms.items()},
    }


def assess_policy(sac_run: str | Path | None, env_config: EnvConfig = EnvConfig(),
                  config: AssessConfig = AssessConfig(),
                  video_path: str | Path | None = None) -> dict[str, Any]:
    """Success, humanness and behaviour of a SAC run (or of the scripted controller)."""
    from eval.evaluate import evaluate_policy

    out: dict[str, Any] = {"policy": str(sac_run) if sac_run else "scripted"}
    if sac_run is not None:
        from train.sac import load_policy

        policy_fn, params, _ = load_policy(sac_run)
        env = CupPlacementEnv(env_config)  # success does not depend on the reward
        res = evaluate_policy(env, policy_fn, params, config.n_episodes, deterministic=True,
                              seed=config.seed, video_path=video_path,
                              video_episodes=config.video_episodes)
        out["success"] = res.to_dict()
    ds = behaviour_dataset(sac_run, env_config, config.n_behaviour, config.seed)
    if sac_run is None:
        final = np.asarray(ds.arrays["success"])[:, -1] > 0.5
        from eval.stats import wilson_interval

        k = int(final.sum())
        out["success"] = {"n_episodes": len(final), "success_rate": k / len(final),
                          "success_ci95": list(wilson_interval(k, len(final)))}
    dt = float(env_config.control_dt)
    out["behaviour"] = summarise_measures(episode_measures(ds.arrays, control_dt=dt))
    out["humanness"] = humanness(ds, config.n_rated, config.seed)
    out["behaviour_dataset"] = ds
    return out
