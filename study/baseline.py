"""``make train-baseline``: SAC on the cup task with the hand-coded reward.

    python -m study.baseline --preset=cpu|gpu --run_root=runs [--sac.batch_size=512]
        [--env.episode_length=100] [--env.reward.goal=3.0] [--eval_episodes=1000]
        [--resume=runs/baseline-gpu-...]

Writes one run directory (see train/run_dir.py) and, at the end, ``eval.json``: the
final policy on ``eval_episodes`` fresh episodes (success rate with its Wilson 95%
interval, return, each reward term) next to a uniform-random policy on the same
episodes, both through the run's one compiled evaluation program.  ``--resume``
without ``--preset`` resumes with the preset the run was started with.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from common import cli, io
from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.scripted import guide_policy
from study import layout
from train import distributed as dist
from train import run_dir as rd
from train import sac


@dataclasses.dataclass(frozen=True)
class BaselineConfig:
    """The SAC run, the env it trains on, and the final evaluation."""

    sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    # Final evaluation (the paper ran 20); 0 skips it and eval.json, for a caller that
    # assesses the policy itself (`study.paper`).
    eval_episodes: int = 1000
    eval_seed: int = 2024  # fresh episodes, distinct from the training evals
    video_episodes: int = 0  # >0: also render that many episodes to <run>/eval.mp4

    def __post_init__(self) -> None:
        for name in ("eval_episodes", "video_episodes"):
            if getattr(self, name) < 0:
                raise cli.ConfigError(f"--{name} must be >= 0, got {getattr(self, name)}")
        if self.video_episodes and not self.eval_episodes:
            raise cli.ConfigError("--video_episodes needs the final evaluation "
                                  "(--eval_episodes > 0)")


def cpu_config() -> BaselineConfig:
    """CI-sized: about two minutes on two CPU cores, mostly XLA compilation."""
    return BaselineConfig(sac=sac.PRESETS["cpu"](), eval_episodes=128)


def gpu_config() -> BaselineConfig:
    """One H100: real training, 1000 evaluation episodes."""
    return BaselineConfig(sac=sac.PRESETS["gpu"](), eval_episodes=1000)


PRESETS = {"cpu": cpu_config, "gpu": gpu_config}
_PASSTHROUGH = ("run_root", "resume")


def recorded_config(run_dir: str | Path) -> tuple[BaselineConfig, str]:
    """The config and preset a baseline run was started with, from its config.json."""
    desc = rd.read_config(run_dir)
    extra = desc.get("extra", {})
    try:
        base = extra.get("baseline", {})
        cfg = BaselineConfig(
            sac=rd.dataclass_from_dict(sac.SACConfig, desc["sac"]),
            env=rd.dataclass_from_dict(EnvConfig, desc["env"]),
            eval_episodes=int(base.get("eval_episodes", BaselineConfig.eval_episodes)),
            eval_seed=int(base.get("eval_seed", BaselineConfig.eval_seed)))
    except (KeyError, TypeError, ValueError) as e:
        raise rd.RunDirError(f"{Path(run_dir) / rd.CONFIG_FILE} is not a baseline run's "
                             f"config: {e}") from None
    return cfg, str(extra.get("preset", "cpu"))


def parse_args(argv: Sequence[str]) -> tuple[BaselineConfig, dict[str, str]]:
    """Config from ``--preset`` + overrides; ``run_root``/``resume``/``preset`` in extras.

    ``--resume=DIR`` starts from the config the run recorded, so it needs no other
    option; an override given beside it is applied on top, and one that changes what
    the run computes is refused when training starts (`rd.ConfigMismatchError`).
    """
    values, _ = cli.split_argv(argv)
    if values.get("resume"):
        recorded, preset = recorded_config(values["resume"])
        given = values.get("preset", preset)
        if given != preset:
            raise cli.ConfigError(f"--preset={given}: {values['resume']} is a {preset!r} run "
                                  "(leave --preset out to resume it)")
        cfg, extra = cli.parse_config(argv, {preset: lambda: recorded}, preset,
                                      passthrough=_PASSTHROUGH)
    else:
        preset = values.get("preset", "cpu")
        cfg, extra = cli.parse_config(argv, PRESETS, "cpu", passthrough=_PASSTHROUGH)
    extra["preset"] = preset
    return cfg, extra


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    """Train, evaluate, write eval.json; returns its contents."""
    cfg, extra = parse_args(sys.argv[1:] if argv is None else argv)
    resume = extra.get("resume")
    # Refuse a config the loop cannot run before a run directory exists for it.
    cfg.sac.validate(len(jax.devices()))
    sac.check_memory(CupPlacementEnv(cfg.env), cfg.sac)
    # The same new directory on every process of a multi-host run (docs/MULTIHOST.md).
    run_path = Path(resume) if resume else dist.shared_run_dir(
        extra.get("run_root", "runs"), f"baseline-{extra['preset']}")
    return run(cfg, run_path, preset=extra["preset"], resume=bool(resume))


def run(cfg: BaselineConfig, run: Path, preset: str = "cpu", resume: bool = False,
        env: CupPlacementEnv | None = None, trainer: sac.Trainer | None = None,
        watch_term: str | None = None) -> dict[str, Any]:
    """Train into ``run`` (continuing it if ``resume``), evaluate, write eval.json.

    ``env`` may carry another reward function whose params make it the hand-coded
    reward (e.g. `study.rlhf.hand_coded_as_learned`), with a ``trainer`` built for it,
    so the baseline and the RLHF runs share one compiled program. ``watch_term``: a
    reward term ``env`` reports but does not pay, watched for overoptimisation
    (`train.sac.overoptimisation`).
    """
    env = env if env is not None else CupPlacementEnv(cfg.env)
    run = Path(run)
    extra = {"preset": preset}
    print(f"[baseline] run directory {run}", flush=True)
    trainer = trainer if trainer is not None else sac.make_trainer(
        env, cfg.sac, guide=guide_policy(env))
    t0 = time.perf_counter()
    result = sac.train(
        env, cfg.sac, run, resume=bool(resume), trainer=trainer, watch_term=watch_term,
        extra_config={"command": "study.baseline", "preset": extra["preset"],
                      "baseline": {"eval_episodes": cfg.eval_episodes,
                                   "eval_seed": cfg.eval_seed}},
    )
    run_info = {
        "run_dir": str(run),
        "env_steps": result.env_steps,
        "train_call_s": time.perf_counter() - t0,
        "walltime_s": result.metrics.get("walltime"),
        "preset": extra["preset"],
    }
    if cfg.eval_episodes == 0:
        return run_info
    rp = env.reward_params
    final = trainer.evaluation(result.params, rp, cfg.eval_episodes, cfg.eval_seed)
    rand = trainer.evaluation(result.params, rp, cfg.eval_episodes, cfg.eval_seed, random=True)
    out: dict[str, Any] = {**final.to_dict(), "random_policy": rand.to_dict(), **run_info}
    if cfg.video_episodes > 0:
        from mjx_stretch import rollout as ro

        vid = ro.evaluate_policy(
            env, result.policy_fn, result.params, cfg.video_episodes,
            cfg.sac.deterministic_eval, cfg.eval_seed, video_path=run / "eval.mp4",
            video_episodes=cfg.video_episodes)
        out["video_path"] = vid.video_path
    if dist.is_primary():
        io.write_json(run / layout.EVAL_FILE, out)
    lo, hi = final.success_ci95
    print(
        f"[baseline] {final.n_episodes} eval episodes: success {final.success_rate:.1%} "
        f"(95% CI {lo:.1%}-{hi:.1%}), return {final.mean_return:.2f} "
        f"(random policy: success {rand.success_rate:.1%}, return {rand.mean_return:.2f}) "
        f"-> {run / 'eval.json'}",
        flush=True,
    )
    return out


if __name__ == "__main__":
    cli.run_main(main, "study.baseline", (rd.RunDirError, FileNotFoundError, ValueError))
