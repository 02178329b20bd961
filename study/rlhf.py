"""``make train-rlhf``: dataset -> labels -> reward model -> SAC on it -> evaluation.

    python -m study.rlhf --preset=cpu|gpu --run_root=runs [--n_pairs=50|500]
        [--variant=paper|finetune] [--baseline_run=runs/baseline-...]
        [--labels=datasets/NAME/people/labels] [--dataset=datasets/NAME]
        [--rounds=2] [--stages=collect,label,reward,sac,eval] [--run_dir=runs/rlhf-...]

Stages, each also runnable alone on an existing run directory (``--run_dir`` and
``--stages=...``); a finished stage (`study.layout`: its DONE.json) is skipped, so a
killed run continues:

1. **collect** trajectories of a stochastic policy (`train.collect`; the paper: a
   stochastic policy, each trajectory shown once, in random pairs);
2. **label** them with the simulated rater pool (`train.label_sim`), unless
   ``--labels`` names people's labels from the labelling page;
3. **reward**: train the preference classifier (`train.reward`);
4. **sac**: SAC with the learned reward fused into the env step;
5. **eval**: success over 1000 episodes, simulated humanness, behaviour measures
   (`eval.assess`).

Variants: ``paper`` trains SAC from scratch on the learned reward alone (the study's
method); ``finetune`` starts from ``--baseline_run``'s policy and critic and trains on
``hand_weight * hand-coded + learned_weight * learned`` (the authors' first proposed
fix). ``--rounds=K`` (the second fix) repeats collect-label-reward-sac K times, each
round collecting from the previous round's policy and training the reward model on
all labels so far. ``oracle`` (B-Pref's upper bound, a diagnostic) skips collection,
labels and reward model: SAC trains on the raters' hidden score itself
(`train.oracle.OracleReward`), from scratch or, with ``--baseline_run``, as
fine-tuning of the baseline; if even it does not lift the cup, the limit is on the
RL side.

Every SAC run reports the raters' score (of the labelling pool's weights) as the
never-paid reward term ``gold`` and watches it for overoptimisation (``--watch_gold``).
``--label.pool=train/pools/reweighted.json`` (or ``bpref``) labels with another pool.
"""

from __future__ import annotations

import dataclasses
import json
import math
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
from train import run_dir as rd
from train import sac
from train.collect import PRESETS as COLLECT_PRESETS
from train.collect import CollectConfig
from train.label_sim import PRESETS as LABEL_PRESETS
from train.label_sim import LabelSimConfig
from train.reward import PRESETS as REWARD_PRESETS
from train.reward import RewardTrainConfig

STAGES = ("collect", "label", "reward", "sac", "eval")
VARIANTS = ("paper", "finetune", "oracle")


@dataclasses.dataclass(frozen=True)
class RLHFConfig:
    """One RLHF run: how many preferences, which variant, and every stage's config."""

    n_pairs: int = 50  # the paper: 50 pairs (100 preferences) and 500 (1000)
    n_trajectories: int = 0  # 0: two per pair, each trajectory shown once
    dataset: str = ""  # reuse an existing dataset instead of collecting
    labels: str = ""  # people's labels (labelling page export); empty: simulated raters
    variant: str = "paper"
    baseline_run: str = ""  # finetune: the baseline SAC run to start from
    hand_weight: float = 0.0  # reward = hand_weight * hand-coded + learned_weight * learned
    learned_weight: float = 1.0
    rounds: int = 1
    # Report the raters' hidden score as the reward term "gold" (never paid, never
    # learned from) and warn when the learned return rises while it falls.
    watch_gold: bool = True
    oracle_scale: float = 100.0  # oracle: reward = scale x per-step score (~1 a step)
    # Potential-based shaping towards the cup (mjx_stretch.rewards.ReachShaping), in
    # reward units: reaching the cup from the start pays about half of it. 0 is off.
    shaping: float = 0.0
    stages: tuple[str, ...] = STAGES
    seed: int = 0
    eval_episodes: int = 1000
    rated_episodes: int = 24
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    collect: CollectConfig = dataclasses.field(default_factory=CollectConfig)
    label: LabelSimConfig = dataclasses.field(default_factory=LabelSimConfig)
    reward: RewardTrainConfig = dataclasses.field(default_factory=RewardTrainConfig)
    sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)

    def __post_init__(self) -> None:
        if self.n_pairs < 1:
            raise cli.ConfigError(f"--n_pairs must be >= 1, got {self.n_pairs}")
        if self.n_trajectories and self.n_trajectories < 2:
            raise cli.ConfigError("--n_trajectories must be 0 (two per pair) or >= 2")
        if self.variant not in VARIANTS:
            raise cli.ConfigError(f"--variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.variant == "finetune" and not self.baseline_run and "sac" in self.stages:
            raise cli.ConfigError("--variant=finetune needs --baseline_run=<baseline SAC run>")
        if self.variant == "oracle" and (self.rounds != 1 or self.labels or self.dataset):
            raise cli.ConfigError("--variant=oracle trains on the raters' score itself: no "
                                  "--rounds, --labels or --dataset")
        if not self.oracle_scale > 0:
            raise cli.ConfigError("--oracle_scale must be > 0")
        if not (math.isfinite(self.shaping) and self.shaping >= 0):
            raise cli.ConfigError(f"--shaping must be a finite weight >= 0, got {self.shaping}")
        unknown = [s for s in self.stages if s not in STAGES]
        if unknown:
            raise cli.ConfigError(f"--stages: unknown stage(s) {unknown} (known: {STAGES})")
        if self.rounds < 1:
            raise cli.ConfigError("--rounds must be >= 1")
        if self.hand_weight == 0 and self.learned_weight == 0:
            raise cli.ConfigError("--hand_weight and --learned_weight cannot both be 0")

    @property
    def trajectories(self) -> int:
        return self.n_trajectories or 2 * self.n_pairs


def cpu_config() -> RLHFConfig:
    """Minutes on two CPU cores: a small SAC, 1000 evaluation episodes cut to 128; each
    stage's own CPU preset."""
    return RLHFConfig(sac=sac.PRESETS["cpu"](), collect=COLLECT_PRESETS["cpu"](),
                      label=LABEL_PRESETS["cpu"](), reward=REWARD_PRESETS["cpu"](),
                      eval_episodes=128, rated_episodes=24)


def gpu_config() -> RLHFConfig:
    """Each stage's own GPU preset."""
    return RLHFConfig(sac=sac.PRESETS["gpu"](), collect=COLLECT_PRESETS["gpu"](),
                      label=LABEL_PRESETS["gpu"](), reward=REWARD_PRESETS["gpu"]())


PRESETS = {"cpu": cpu_config, "gpu": gpu_config}
_PASSTHROUGH = ("run_root", "run_dir")


# ------------------------------------------------------------------------------ stages
def _log(msg: str) -> None:
    print(f"[rlhf] {msg}", flush=True)


def stage_collect(cfg: RLHFConfig, round_dir: Path, round_idx: int,
                  previous_policy: Path | None, programs: dict[str, Any] | None = None
                  ) -> Path:
    """Trajectories of a stochastic policy into ``round_dir/dataset`` (or the given one).

    ``programs`` keeps the compiled collection rollout for the next call (another run
    of the same env config collects without compiling again).
    """
    from train.collect import collect, make_rollout
    from train.dataset import save_dataset

    if cfg.dataset and round_idx == 0:
        return Path(cfg.dataset)
    out = round_dir / layout.DATASET
    if layout.is_done(out):
        _log(f"collect: {out} finished before, kept")
        return out
    ccfg = dataclasses.replace(cfg.collect, out=str(out), n_trajectories=cfg.trajectories,
                               seed=cfg.seed + 1000 * round_idx, env=cfg.env)
    if previous_policy is not None:
        # Iterative rounds: most data from the current policy, with noise, so the next
        # reward model learns to rank what this policy does.
        ccfg = dataclasses.replace(ccfg, frac_sac=0.6, frac_scripted=0.25, frac_random=0.05,
                                   frac_push=0.10, sac_run=str(previous_policy))
    rollout = None
    if programs is not None and ccfg.frac_sac == 0:  # SAC sources: compiled per run
        key = ("collect", cfg.env)
        if key not in programs:
            programs[key] = make_rollout(CupPlacementEnv(cfg.env))
        rollout = programs[key]
    ds = collect(ccfg, log=_log, rollout=rollout)
    # A dataset without DONE.json is a killed stage's: replaced whole (same seeds).
    save_dataset(ds, out, overwrite=out.exists())
    layout.mark_done(out, trajectories=ds.n)
    _log(f"collect: {ds.n} trajectories -> {out}")
    return out


def stage_label(cfg: RLHFConfig, dataset: Path, round_idx: int) -> Path:
    """Simulated labels (or people's, when ``--labels`` is given)."""
    from train.label_sim import run as label_run

    if cfg.labels and round_idx == 0:
        return Path(cfg.labels)
    out = layout.sim_labels(dataset, cfg.seed + round_idx)
    if layout.is_done(out.parent) and layout.done_info(out.parent).get("file") == out.name:
        _log(f"label: {out} finished before, kept")
        return out
    lcfg = dataclasses.replace(cfg.label, dataset=str(dataset), n_pairs=cfg.n_pairs,
                               seed=cfg.seed + round_idx, pair_seed=cfg.seed + round_idx,
                               out=str(out), overwrite=True)
    summary = label_run(lcfg, log=_log)
    layout.mark_done(out.parent, file=out.name, labels=summary.get("n_labels"))
    _log(f"label: {summary.get('n_labels', '?')} labels -> {out}")
    return out


def reward_config(cfg: RLHFConfig) -> RewardTrainConfig:
    """The reward trainer's config: the paper's variant fits the paper's classifier
    (each trajectory "preferred or not", every input kept); the others ``cfg.reward``."""
    if cfg.variant == "paper":
        return dataclasses.replace(cfg.reward, mode="classifier", input_sparsity=0.0,
                                   sparsity_grid=())
    return cfg.reward


def stage_reward(cfg: RLHFConfig, datasets: Sequence[Path], labels: Sequence[Path],
                 out: Path) -> Path:
    """Train the preference reward on every round's data and labels so far."""
    import numpy as np

    from train.dataset import load_dataset
    from train.labels import read_labels
    from train.reward import hand_step_stats, save_reward_model, train_reward_model

    if layout.is_done(out):
        _log(f"reward: {out} finished before, kept")
        return out
    from train.raters import score_dataset

    score = gold_score(cfg)
    ids, all_labels, rounds, oracle = [], [], [], []
    for r, (dpath, lpath) in enumerate(zip(datasets, labels, strict=True)):
        ds = load_dataset(dpath)
        # Round r's ids t00007 / p00003 become t{r}00007 / p{r}00003: unique across
        # rounds and still valid ids.
        renum = (lambda i, r=r: i[0] + str(r * 100000 + int(i[1:]))) if r else (lambda i: i)
        ids += [renum(t) for t in ds.ids]
        for lab in read_labels(lpath):
            all_labels.append(dataclasses.replace(
                lab, pair_id=renum(lab.pair_id), left=renum(lab.left), right=renum(lab.right)))
        rounds.append(ds.arrays)
        oracle.append(score_dataset(ds, score).total)  # for the raters' ceiling on held-out pairs
    stats = hand_step_stats(rounds[0])
    # Every array the rounds share: obs and actions, and those input groups may read.
    arrays = {k: np.concatenate([a[k] for a in rounds]) for k in rounds[0]
              if all(k in a for a in rounds)}
    result = train_reward_model(arrays["obs"], arrays["actions"], ids,
                                all_labels, reward_config(cfg), hand_stats=stats,
                                oracle_scores=np.concatenate(oracle), log=_log, arrays=arrays)
    save_reward_model(out, result)
    m = result.metrics
    layout.mark_done(out, heldout_accuracy=m.get("heldout_accuracy"),
                     val_accuracy=m.get("val_accuracy"))
    _log(f"reward: held-out accuracy {m.get('heldout_accuracy', float('nan')):.3f} "
         f"(out-of-fold {m.get('val_accuracy', float('nan')):.3f}) -> {out}")
    return out


def gold_score(cfg: RLHFConfig) -> Any:
    """The score the labelling pool judges by (its file's weights, --label.score_file
    or --label.score): what "gold" means for this run."""
    from train.label_sim import pool_and_score

    return pool_and_score(cfg.label, float(cfg.env.control_dt))[1]


def _watched(cfg: RLHFConfig, reward: Any, params: Any, pay: float = 0.0,
             watch: bool | None = None) -> CupPlacementEnv:
    """The cup env paying ``reward`` (+ ``pay`` x the raters' score) + ``cfg.shaping``'s
    reach shaping, reporting that score as ``gold`` if ``watch`` (default
    ``cfg.watch_gold``): every env of one study alike, so they share one program."""
    from mjx_stretch.rewards import ReachShaping

    if cfg.watch_gold if watch is None else watch:
        from train.oracle import with_gold

        reward, params = with_gold(reward, params, gold_score(cfg), cfg.env.control_dt,
                                   pay=pay)
    shaped = ReachShaping(reward, gamma=cfg.sac.discounting, weight=cfg.shaping)
    params = {**shaped.init_params(), "base": params}
    return CupPlacementEnv(cfg.env, reward_fn=shaped, reward_params=params)


def learned_env(cfg: RLHFConfig, reward_model: Path) -> CupPlacementEnv:
    """The cup env with the trained preference reward fused into its step."""
    from mjx_stretch.rewards import HandCodedReward
    from train.reward import load_reward_model

    reward, params = load_reward_model(
        reward_model, hand=HandCodedReward(cfg.env.reward),
        obs_size=CupPlacementEnv(cfg.env).observation_size, action_size=6,
        hand_weight=cfg.hand_weight, learned_weight=cfg.learned_weight)
    return _watched(cfg, reward, params)


def oracle_env(cfg: RLHFConfig) -> CupPlacementEnv:
    """The cup env paying ``oracle_scale`` x the raters' hidden score, step by step (the
    diagnostic): the learned runs' reward with its blend at zero and gold paid, so the
    oracle runs the learned runs' compiled program."""
    from models.reward_model import with_blend

    reward = _hand_as_learned(cfg)
    return _watched(cfg, reward, with_blend(reward.init_params(), 0.0, 0.0),
                    pay=cfg.oracle_scale, watch=True)


def _hand_as_learned(cfg: RLHFConfig) -> Any:
    """The study's reward class: a `LearnedReward` of ``cfg.reward.model`` blended (1, 0)."""
    from mjx_stretch.rewards import HandCodedReward
    from models.reward_model import LearnedReward

    obs_size = CupPlacementEnv(cfg.env).observation_size
    return LearnedReward(cfg.reward.model, obs_size=obs_size, action_size=6,
                         hand=HandCodedReward(cfg.env.reward), hand_weight=1.0,
                         learned_weight=0.0)


def hand_coded_as_learned(cfg: RLHFConfig) -> CupPlacementEnv:
    """The hand-coded reward dressed as a `LearnedReward` (blend 1 / 0, untrained MLP).

    Same reward values as the plain env, but the same reward-function class and
    parameter shapes as every learned reward of architecture ``cfg.reward.model``: a SAC
    trainer built on it also trains on any learned reward without compiling again.
    """
    reward = _hand_as_learned(cfg)
    return _watched(cfg, reward, reward.init_params())


def stage_sac(cfg: RLHFConfig, reward_model: Path, out: Path,
              init_from: Path | None, trainer: Any = None) -> tuple[Path, Any]:
    """SAC on the learned reward, or the oracle's (from scratch, or fine-tuning
    ``init_from``)."""
    if layout.is_done(out):
        _log(f"sac: {out} finished before, kept")
        return out, trainer
    oracle = cfg.variant == "oracle"
    env = oracle_env(cfg) if oracle else learned_env(cfg, reward_model)
    trainer = trainer or sac.make_trainer(env, cfg.sac, guide=guide_policy(env))
    resume = (out / rd.CONFIG_FILE).exists() and (out / rd.CHECKPOINT_DIR).is_dir()
    result = sac.train(env, cfg.sac, out, resume=resume, trainer=trainer,
                       init_from=init_from, watch_term="gold" if cfg.watch_gold else None,
                       extra_config={"reward_model": "oracle" if oracle else str(reward_model),
                                     "hand_weight": cfg.hand_weight,
                                     "learned_weight": cfg.learned_weight,
                                     "shaping": cfg.shaping,
                                     "init_from": str(init_from) if init_from else None})
    layout.mark_done(out, env_steps=result.env_steps)
    return out, trainer


def stage_eval(cfg: RLHFConfig, policy_run: Path, out: Path) -> dict[str, Any]:
    """Success over ``eval_episodes``, humanness and behaviour -> ``out``/assessment.json."""
    from eval.assess import AssessConfig, assess_policy

    if layout.is_done(out):
        _log(f"eval: {out} finished before, kept")
        return json.loads((out / layout.ASSESSMENT_FILE).read_text())
    # A run labelled by another pool is also rated by it.
    acfg = AssessConfig(n_episodes=cfg.eval_episodes, n_rated=cfg.rated_episodes,
                        n_trials=min(20, cfg.eval_episodes),
                        extra_pools=() if cfg.label.pool == "default" else (cfg.label.pool,))
    result = assess_policy(policy_run, cfg.env, acfg)
    io.write_json(out / layout.ASSESSMENT_FILE, result)
    layout.mark_done(out)
    s, h = result["success"], result["humanness"]
    _log(f"eval: success {s['success_rate']:.1%} over {s['n_episodes']} episodes, "
         f"humanness {h['mean']:.2f} (sd {h['sd']:.2f}, n={h['n']}) -> {out}")
    return result


# ------------------------------------------------------------------------------ driver
def preflight(cfg: RLHFConfig) -> None:
    """Every stage's inputs, checked before the first stage runs: a missing dataset,
    label directory or fine-tune source must not surface after collection, labelling
    and reward training."""
    for name in ("dataset", "labels"):
        path = getattr(cfg, name)
        if path and not Path(path).exists():
            raise cli.ConfigError(f"--{name}={path}: no such file or directory")
    if "sac" in cfg.stages:
        try:
            cfg.sac.validate(len(jax.devices()))
        except ValueError as e:
            raise cli.ConfigError(str(e)) from None
        sac.check_memory(CupPlacementEnv(cfg.env), cfg.sac)
    if cfg.variant in ("finetune", "oracle") and cfg.baseline_run and "sac" in cfg.stages:
        sac.check_source_run(Path(cfg.baseline_run), cfg.sac, CupPlacementEnv(cfg.env))
    if cfg.watch_gold or cfg.variant == "oracle":
        gold_score(cfg)  # a bad pool or score file fails here, not after collection


def run(cfg: RLHFConfig, run_dir: Path, trainer: Any = None,
        programs: dict[str, Any] | None = None) -> tuple[dict[str, Any], Any]:
    """All configured stages and rounds in ``run_dir``.

    Returns the final eval (empty if not run) and the SAC trainer, whose compiled
    programs another run with the same SAC config and reward architecture reuses;
    ``programs`` likewise carries compiled collection rollouts between runs.
    """
    preflight(cfg)
    run_dir.mkdir(parents=True, exist_ok=True)
    io.write_json(run_dir / layout.RLHF_CONFIG_FILE, cli.to_dict(cfg))
    datasets: list[Path] = []
    labels: list[Path] = []
    policy: Path | None = None
    init = Path(cfg.baseline_run) if cfg.variant in ("finetune", "oracle") and \
        cfg.baseline_run else None
    # The oracle needs no data: its reward is the raters' score itself.
    stages = tuple(s for s in cfg.stages if cfg.variant != "oracle" or s in ("sac", "eval"))
    cfg = dataclasses.replace(cfg, stages=stages)
    result: dict[str, Any] = {}
    for r in range(cfg.rounds):
        rdir = layout.round_dir(run_dir, r, cfg.rounds)
        rdir.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        if "collect" in cfg.stages or cfg.dataset or (rdir / layout.DATASET).exists():
            datasets.append(stage_collect(cfg, rdir, r, policy, programs))
        if "label" in cfg.stages or cfg.labels or datasets:
            labels.append(stage_label(cfg, datasets[-1], r) if "label" in cfg.stages
                          else Path(cfg.labels or datasets[-1] / layout.LABELS))
        model = rdir / layout.REWARD_MODEL
        if "reward" in cfg.stages:
            stage_reward(cfg, datasets, labels, model)
        sac_dir = rdir / layout.SAC
        if "sac" in cfg.stages:
            _, trainer = stage_sac(cfg, model, sac_dir, policy or init, trainer)
        if sac_dir.exists():
            policy = sac_dir
        if "eval" in cfg.stages and policy is not None:
            result = stage_eval(cfg, policy, rdir / layout.EVAL)
        _log(f"round {r}: {time.perf_counter() - t0:.0f} s")
    return result, trainer


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    cfg, extra = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS,
                                  "cpu", passthrough=_PASSTHROUGH)
    if extra.get("run_dir"):
        run_dir = Path(extra["run_dir"])
    else:
        from train import distributed as dist

        run_dir = dist.shared_run_dir(extra.get("run_root", "runs"),
                                      f"rlhf-{cfg.n_pairs}-{cfg.variant}")
    _log(f"run directory {run_dir}")
    return run(cfg, run_dir)[0]


if __name__ == "__main__":
    cli.run_main(main, "study.rlhf", (rd.RunDirError, FileNotFoundError, sac.TooLargeError))
