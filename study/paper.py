"""``make paper``: the whole study in one command, and its report.

    python -m study.paper --preset=cpu|gpu --run_root=runs [--name=paper]
        [--baseline_run=runs/...]   # reuse a trained baseline
        [--policies=baseline,rlhf_large]   # train only these in this call

1. the baseline: SAC on the hand-coded reward (`study.baseline`);
2. the paper's RLHF: preference classifiers on 50 and 500 simulated pairs (100 and
   1000 preferences), SAC from scratch on each learned reward (`study.rlhf`);
3. ours: RLHF as fine-tuning of the baseline on hand-coded + learned reward, with a
   second round of preferences on the fine-tuned policy's own behaviour;
4. the diagnostic upper bound (B-Pref's oracle): SAC on the raters' hidden score
   itself, from scratch (``oracle``) and as fine-tuning of the baseline
   (``oracle_ft``); every SAC run watches that score as ``gold`` for overoptimisation;
   ``--pools=reweighted,bpref`` re-runs ``--pool_variant`` (labels, reward model, SAC;
   an online variant asks its pairs of that pool) against other simulated pools, rated
   by them;
5. Table III's label budgets: ``<family>_p<n>`` in ``--policies`` trains that family
   (``study.layout.BUDGET_FAMILIES``: the paper's, ours, ours in rounds, online with
   uniform, disagreement or entropy pairs, online from the clone) at n pairs, so
   every variant can be compared at equal budgets (the GPU preset: 50, 150, 500);
6. evaluation of every policy (and of the scripted controller, as a humanlike
   reference): success over the paper's 20 trials and over 1000, two-proportion
   z-tests against the baseline, simulated humanness with Student and Welch t-tests,
   behaviour measures;
7. ``report.md`` and ``report.html`` in the run directory, with each table beside the
   paper's numbers, the figures, the configs and the versions.

This module runs the stages (and keeps each policy's assessment); the tables are
`study.tables`, the report and its media `study.report`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import cli, io
from mjx_stretch.env import EnvConfig
from mjx_stretch.scripted import guide_policy
from study import layout
from study.report import render_media, versions, write_report
from train import run_dir as rd
from train import sac
from train.online import PRESETS as online_presets
from train.online import OnlineConfig, from_clone
from train.online.loop import CLONE_DIR
from train.online.loop import SUMMARY_FILE as ONLINE_SUMMARY

# The 100-preference run goes last: it matters least, so a run cut short by a time
# limit loses it first. Ours needs the baseline (and reuses rlhf_large's labels), and
# so does the oracle's fine-tuning.
TRAIN_ORDER = ("baseline", "rlhf_large", "ours", "ours_rounds", "oracle", "oracle_ft",
               "rlhf_small", "online_uniform", "online_disagreement", "online_entropy",
               "online_clone")
# Online preference learning (train.online) by query rule, at the large label budget.
# online_clone starts from an offline clone of the scripted controller and keeps its
# demonstrations (PaperConfig.online_clone).
ONLINE = {"online_uniform": "uniform", "online_disagreement": "disagreement",
          "online_entropy": "entropy",
          "online_clone": "disagreement"}
# How each policy is made: (pairs field of PaperConfig or None, study.rlhf variant,
# fine-tunes the baseline).
RECIPES = {"rlhf_large": ("large_pairs", "paper", False),
           "rlhf_small": ("small_pairs", "paper", False),
           "ours": ("large_pairs", "finetune", True),
           "ours_rounds": ("large_pairs", "finetune", True),
           "oracle": (None, "oracle", False), "oracle_ft": (None, "oracle", True)}


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    name: str = "paper"
    baseline_run: str = ""  # reuse a trained baseline run directory
    # What this call trains and assesses, trained in the order of TRAIN_ORDER whatever
    # the order here. A study can be split over several calls (machines with a time
    # limit per command) that share one run root: a later call keeps what exists.
    # ``<family>_p<n>`` names a run at another label budget (see `recipe_of`); those
    # train after the rest.
    # online_clone is the GPU preset's (its offline clone costs CPU minutes of
    # compilation and pretraining): add it here to train it elsewhere.
    policies: str = ("baseline,rlhf_large,ours,ours_rounds,oracle,oracle_ft,rlhf_small,"
                     "online_uniform,online_disagreement,online_entropy")
    small_pairs: int = 50  # the paper's 100 preferences
    large_pairs: int = 500  # the paper's 1000 preferences
    trials: int = 20  # the paper's evaluation
    eval_episodes: int = 1000
    render: bool = True  # frame strips and videos (needs MUJOCO_GL=egl)
    video_episodes: int = 4  # episodes tiled in each policy's video (of the 4 kept)
    include_scripted: bool = True  # assess the scripted controller as a reference
    render_only: bool = False  # add strips/videos to a finished run, rewrite the report
    # Runs trained at once, each in a process of its own (`study.parallel`; logs in
    # <root>/logs/). On one GPU a run at 1024 envs leaves the card idle between its
    # small kernels, which another run fills; on a CPU the runs share the cores, so 1.
    jobs: int = 1
    # Train and assess this one run of the call's plan (a name of `plan`) and stop
    # before the report: what each --jobs worker is asked to do.
    only: str = ""
    # Ratings per policy (the paper's panel was ~24 people: Table II shows the first 24
    # beside the whole panel, which the GPU preset makes 200 so differences can show).
    rated_episodes: int = 24
    ours_hand_weight: float = 1.0
    ours_learned_weight: float = 1.0
    ours_rounds: int = 1  # ours' rounds, each asking its whole budget again
    # ours_rounds (Table III's "rounds"): its label budget split over this many rounds
    # of collect-label-reward-fine-tune, each round's episodes mostly from the policy
    # of the round before, so it compares with ours at equal labels (each round
    # fine-tunes for finetune_sac's steps: it trains this many times as long).
    split_rounds: int = 2
    oracle_scale: float = 100.0  # the oracle's reward: this x the per-step score
    # The oracle's reach shaping (study.rlhf.RLHFConfig.shaping), in its reward units:
    # the score pays nothing until the cup moves, and SAC on it alone never found the
    # cup (BENCHMARKS.md, "The oracle"); potential-based, so the optimum is the score's.
    oracle_shaping: float = 100.0
    # Ours' reach shaping (same units as its hand-coded blend): with ours_hand_weight=0,
    # the learned reward alone decides how the cup is moved.
    ours_shaping: float = 0.0
    # Other simulated pools (names, train/pools/ stems or files) that re-run
    # pool_variant from its labels on, and that rate every policy beside the default.
    pools: str = ""
    pool_variant: str = "ours"
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    baseline_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    rlhf_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    finetune_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    # The oracle from scratch (its fine-tuning runs finetune_sac).
    oracle_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    collect_batch: int = 50
    # The online runs' config (train.online); each run sets its out, selection, the
    # study's env and the label budget (large_pairs pairs, as rlhf_large and ours).
    online: OnlineConfig = dataclasses.field(default_factory=online_presets["cpu"])
    # The online run from the clone (`from_clone`): the same fields, its own sizes.
    online_clone: OnlineConfig = dataclasses.field(
        default_factory=lambda: from_clone(online_presets["cpu"](), pretrain_updates=2_000,
                                           pretrain_episodes=32))

    def __post_init__(self) -> None:
        if max(self.trials, self.rated_episodes) > self.eval_episodes:
            raise cli.ConfigError("--trials and --rated_episodes must not exceed "
                                  "--eval_episodes")
        for name in ("oracle_shaping", "ours_shaping"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise cli.ConfigError(f"--{name} must be a finite weight >= 0, got {value}")
        if self.jobs < 1:
            raise cli.ConfigError(f"--jobs must be >= 1, got {self.jobs}")
        if self.only and self.only not in (names := [s.name for s in plan(self)]):
            raise cli.ConfigError(f"--only={self.only}: not a run of this call's plan "
                                  f"({', '.join(names)})")
        if self.only and self.render_only:
            raise cli.ConfigError("--only trains a run and --render_only trains none: "
                                  "give one")
        if not 1 <= self.video_episodes <= 4:
            raise cli.ConfigError("--video_episodes must be 1 to 4 (the episodes kept)")
        if min(self.small_pairs, self.large_pairs, self.trials, self.rated_episodes) < 1:
            raise cli.ConfigError("pair counts, --trials and --rated_episodes must be >= 1")
        if self.split_rounds < 1:
            raise cli.ConfigError(f"--split_rounds must be >= 1, got "
                                  f"{self.split_rounds}")
        unknown = {p for p in self.policy_list
                   if p not in TRAIN_ORDER and not layout.budget_run(p)}
        if unknown or not self.policy_list:
            raise cli.ConfigError(f"--policies must be a comma list of {TRAIN_ORDER} and "
                                  f"<family>_p<pairs> with a family of "
                                  f"{layout.BUDGET_FAMILIES}, got {self.policies!r}")
        for p in self.policy_list:
            base, pairs = recipe_of(p)
            if pairs is None:
                continue
            same = (paper_run_at(self, pairs) if base == "rlhf_large" else
                    base if pairs == self.large_pairs else p)
            if same != p:
                raise cli.ConfigError(f"--policies: {p} is {same} (its label budget); "
                                      "name that instead")
        rounds_runs = [p for p in self.policy_list if recipe_of(p)[0] == "ours_rounds"]
        if rounds_runs and self.ours_rounds != 1:
            raise cli.ConfigError(f"--policies: {rounds_runs[0]} compares with ours at equal "
                                  f"labels, but --ours_rounds={self.ours_rounds} has ours ask "
                                  "its whole budget every round: give --ours_rounds=1")
        for p in rounds_runs:
            budget = recipe_of(p)[1] or self.large_pairs
            if budget % self.split_rounds:
                raise cli.ConfigError(f"--policies: {p} splits {budget} pairs over "
                                      f"--split_rounds={self.split_rounds} rounds: "
                                      "give a budget they divide")
        if self.pool_variant not in (*RECIPES, *ONLINE):
            raise cli.ConfigError(f"--pool_variant must be one of "
                                  f"{(*RECIPES, *ONLINE)}, got {self.pool_variant!r}")
        online = [p for p in self.policy_list if recipe_of(p)[0] in ONLINE]
        if online:
            self.online_config(online[0], Path("."))  # its errors, before training
        from train.raters import NAMED_POOLS, pool_file

        for pool in self.pool_list:
            if pool not in NAMED_POOLS and pool_file(pool) is None:
                raise cli.ConfigError(f"--pools: no pool {pool!r} (named pools "
                                      f"{sorted(NAMED_POOLS)}, train/pools/ stems, files)")

    @property
    def policy_list(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.policies.split(",") if p.strip())

    @property
    def pool_list(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.pools.split(",") if p.strip())

    def online_config(self, name: str, root: Path) -> OnlineConfig:
        """The config of online run ``name`` (a key of `ONLINE`, a budget run of one, or
        a re-run of an online pool_variant against another pool) under ``root``."""
        pool = self.pool_runs().get(name)
        base, pairs = (self.pool_variant, None) if pool else recipe_of(name)
        src = self.online_clone if base == "online_clone" else self.online
        return dataclasses.replace(src, out=str(root / name),
                                   selection=ONLINE[base], env=self.env,
                                   label_budget=pairs or self.large_pairs,
                                   pool=pool or src.pool)

    def budget_runs(self) -> tuple[str, ...]:
        """The budget runs of ``policies``, by family then budget."""
        order = list(layout.BUDGET_FAMILIES)
        runs = {p: b for p in self.policy_list if (b := layout.budget_run(p))}
        return tuple(sorted(runs, key=lambda p: (order.index(runs[p][0]), runs[p][1])))

    def pool_runs(self) -> dict[str, str]:
        """Run name -> pool of each re-run against another pool."""
        from eval.assess import pool_name

        return {f"{self.pool_variant}_pool_{pool_name(p)}": p for p in self.pool_list}


def cpu_config() -> PaperConfig:
    """The whole study at toy sizes within minutes on two CPU cores: every stage runs
    and is reported, the numbers mean little. The physics is most of the cost there
    (a few ms a control step), so every count of env steps is cut to the least that
    still exercises its stage."""
    tiny = dataclasses.replace(sac.cpu_preset(), num_timesteps=4_096, num_evals=2,
                               eval_episodes=8, min_replay_size=512)
    one_epoch = dataclasses.replace(tiny, num_timesteps=2_048, num_evals=1)
    online = dataclasses.replace(online_presets["cpu"](), sac=tiny, query_every=2_048,
                                 pairs_per_round=16, query_episodes=16, final_episodes=16)
    return PaperConfig(
        env=EnvConfig(episode_length=80), small_pairs=10, large_pairs=30,
        eval_episodes=32, rated_episodes=12, trials=20, video_episodes=1,
        # Batches that divide both datasets (20 and 60 trajectories): none is padded.
        collect_batch=20,
        # Epochs as long as tiny's (2,048 steps): one compiled program for every run.
        baseline_sac=dataclasses.replace(tiny, num_timesteps=8_192, num_evals=4),
        # The RLHF runs one epoch each: the study's stages, not their learning curves.
        rlhf_sac=one_epoch, finetune_sac=one_epoch, oracle_sac=one_epoch, ours_rounds=1,
        # Two rounds of 16 pairs (the budget, large_pairs, cuts the second).
        online=online,
        online_clone=from_clone(online, pretrain_updates=1_000, pretrain_episodes=16),
        # Re-runs against other pools are two more RLHF runs: the GPU preset's; the
        # pipeline test covers one at toy size.
        pools="",
    )


def gpu_config() -> PaperConfig:
    """One H100: the real study. Every SAC run has 489 steps an epoch of 1024 envs, so
    all of them share one compiled program (`shared_trainer`); each has a set length, so
    all start from SAC's fixed-length GPU preset (the highest step rate)."""
    # One checkpoint a run (the latest), so a run directory travels in a few MB.
    base = dataclasses.replace(sac.gpu_fixed_length_preset(), checkpoint_replay=False,
                               checkpoint_every=1, keep_checkpoints=1)
    online = online_presets["gpu"]()
    return PaperConfig(
        baseline_sac=dataclasses.replace(base, num_timesteps=3_500_000, num_evals=7),
        rlhf_sac=dataclasses.replace(base, num_timesteps=1_500_000, num_evals=3),
        finetune_sac=dataclasses.replace(base, num_timesteps=1_000_000, num_evals=2),
        # The upper bound trains as long as the baseline it is compared with. Neither
        # the score alone, the guide alone nor the Q-filtered clone term taught it to
        # carry (BENCHMARKS.md, "The oracle"). Its actor starts as an offline clone of
        # the noise-free scripted controller (3 rounds, DAgger after the first), whose
        # labelled states the clone term keeps sampling, unfiltered, beside SAC's
        # loss, with the guide's label at every stored state (a clone refitted on the
        # replay alone forgot what it had learned); for its first 0.5M steps the actor
        # only clones, so the critic has learned the clone's returns before its
        # gradients reach the actor. Half its episodes
        # start under the guide, hand-overs up to a whole episode long to the end, so
        # the replay keeps carries (BENCHMARKS.md, "The clone before RL").
        oracle_sac=dataclasses.replace(base, num_timesteps=3_500_000, num_evals=7,
                                       guide_fraction=0.5, guide_until=100_000_000,
                                       guide_noise=0.0, bc_weight=1.0, bc_q_filter=False,
                                       bc_relabel=True, bc_only_until=500_000,
                                       pretrain_updates=24_000, pretrain_rounds=3,
                                       pretrain_episodes=1024, pretrain_noise=0.0,
                                       init_alpha=0.1),
        collect_batch=100, ours_rounds=1, rated_episodes=200, pools="reweighted,bpref",
        # The pools re-run the variant rated highest so far (BENCHMARKS.md, "The clone
        # before RL"): is it tuned to one rater?
        pool_variant="online_clone",
        online=online,
        # 1000 preferences in 10 rounds of 50 pairs from the clone; the clone alone
        # places the cup, so it trains half as long as the other online runs.
        online_clone=online_presets["gpu_clone"](),
        # Table III at 100, 300 and 1000 preferences (50, 150 and 500 pairs).
        policies=PaperConfig.policies + ",online_clone," + ",".join(
            [f"{f}_p{n}" for n in (50, 150) for f in layout.BUDGET_FAMILIES
             if (f, n) != ("rlhf", 50)]),
    )


PRESETS = {"cpu": cpu_config, "gpu": gpu_config}


def paper_run_at(cfg: PaperConfig, pairs: int) -> str:
    """The paper's method at ``pairs`` pairs: the run whose labels ours at that budget
    starts from."""
    return {cfg.large_pairs: "rlhf_large", cfg.small_pairs: "rlhf_small"}.get(
        pairs, f"rlhf_p{pairs}")


def recipe_of(name: str) -> tuple[str, int | None]:
    """The TRAIN_ORDER policy ``name`` is made like, and its label budget in pairs when
    it is a budget run (``ours_p150``: ("ours", 150)); else (``name``, None)."""
    budget = layout.budget_run(name)
    return (layout.BUDGET_FAMILIES[budget[0]][-1], budget[1]) if budget else (name, None)


def _log(msg: str) -> None:
    print(f"[paper] {msg}", flush=True)


# ------------------------------------------------------------------------------ running
def shared_trainer(cfg: PaperConfig) -> Any:
    """One compiled SAC program for the baseline and every RLHF run.

    The baseline trains on the hand-coded reward expressed as a learned reward with
    blend (1, 0); every RLHF run swaps in its own reward params. Valid when the SAC
    configs differ only in schedule (see `train.sac.reschedule`); else ``None``.
    """
    from study import rlhf

    env = rlhf.hand_coded_as_learned(rlhf.RLHFConfig(env=cfg.env))
    try:
        trainer = sac.make_trainer(env, cfg.rlhf_sac, guide=guide_policy(env))
        for other in (cfg.baseline_sac, cfg.finetune_sac):
            sac.check_trainer_fits(sac.reschedule(trainer, env, other), env, other)
    except ValueError as e:
        _log(f"SAC configs differ beyond their schedule, one program each ({e})")
        return None
    return trainer


def train_baseline(cfg: PaperConfig, root: Path, preset: str, trainer: Any) -> Path:
    from study import baseline, rlhf

    out = root / layout.BASELINE
    if layout.is_done(out):
        _log(f"baseline: {out} finished before, kept")
        return out
    if cfg.baseline_run:
        return Path(cfg.baseline_run)
    # No evaluation of its own: the assessor evaluates it on every policy's episodes.
    bcfg = baseline.BaselineConfig(sac=cfg.baseline_sac, env=cfg.env, eval_episodes=0)
    # The shared trainer's env is the hand-coded reward as a (1, 0) learned blend,
    # reporting the raters' score as "gold" as every RLHF run's does.
    env = trainer.env if trainer else rlhf.hand_coded_as_learned(rlhf.RLHFConfig(env=cfg.env))
    baseline.run(bcfg, out, preset=preset, resume=(out / rd.CONFIG_FILE).exists(),
                 env=env, trainer=trainer, watch_term="gold")
    layout.mark_done(out)
    return out


def run_rlhf(cfg: PaperConfig, root: Path, name: str, baseline: Path, trainer: Any = None,
             programs: dict[str, Any] | None = None, recipe: str | None = None,
             pool: str = "", pairs: int | None = None) -> tuple[Path, Any]:
    """Train policy ``name`` by `RECIPES` [``recipe``] (default: its own) on ``pairs``
    pairs (default: the recipe's); ``pool`` labels (and defines gold) with another
    simulated pool."""
    from study import rlhf

    out = root / name
    recipe = recipe or name
    pairs_field, variant, from_baseline = RECIPES[recipe]
    is_ours = variant == "finetune"
    n_pairs = pairs or (getattr(cfg, pairs_field) if pairs_field else 1)
    rounds = cfg.ours_rounds if is_ours else 1
    if recipe == "ours_rounds":  # the budget split over its rounds
        rounds = cfg.split_rounds
        n_pairs //= rounds
    label = rlhf.LabelSimConfig() if not pool else rlhf.LabelSimConfig(pool=pool)
    rcfg = rlhf.RLHFConfig(
        n_pairs=n_pairs, variant=variant,
        baseline_run=str(baseline) if from_baseline else "",
        hand_weight=cfg.ours_hand_weight if is_ours else 0.0,
        learned_weight=cfg.ours_learned_weight if is_ours else 1.0,
        rounds=rounds, env=cfg.env,
        eval_episodes=cfg.eval_episodes,
        rated_episodes=cfg.rated_episodes, oracle_scale=cfg.oracle_scale,
        shaping=(cfg.oracle_shaping if variant == "oracle" else cfg.ours_shaping if is_ours
                 else 0.0),
        collect=dataclasses.replace(rlhf.CollectConfig(), batch_size=cfg.collect_batch),
        label=label, sac=sac_config(cfg, recipe),
        stages=("collect", "label", "reward", "sac"),
    )
    same = reused_dataset(cfg, root, recipe, n_pairs, pool)
    if same is not None:
        rcfg = dataclasses.replace(rcfg, dataset=str(same), labels=str(
            layout.sim_labels(same, rcfg.seed)))
    _log(f"{name}: " + ("the raters' score as reward" if variant == "oracle" else
                        f"{n_pairs} pairs" + (f" a round, {rounds} rounds" if rounds > 1
                                              else "")) + f", variant {variant}"
         + (", from the baseline" if from_baseline else "") + (f", pool {pool}" if pool
                                                                else ""))
    _, trainer = rlhf.run(rcfg, out, trainer, programs)
    return out, trainer


def label_source(cfg: PaperConfig, recipe: str, pairs: int | None = None,
                 pool: str = "") -> str | None:
    """The run whose labelled trajectories round 0 of a ``recipe`` run on ``pairs``
    pairs (default the large budget) reuses, if any: ours sees the very preferences the
    paper's model at its budget saw (only what it does with them differs). ours_rounds
    asks its own, fewer a round, even where its round's pairs equal another budget's; a
    re-run against another pool asks its pool. The one rule for what a run waits for
    (`prerequisites`) and what a resumed study redoes with it (`bench.paper_resume`)."""
    if recipe == "ours" and not pool:
        return paper_run_at(cfg, pairs or cfg.large_pairs)
    return None


def reused_dataset(cfg: PaperConfig, root: Path, recipe: str, n_pairs: int,
                   pool: str = "") -> Path | None:
    """The labelled dataset under ``root`` that round 0 of such a run reuses: its
    `label_source`'s, once labelled (else the run asks its own)."""
    source = label_source(cfg, recipe, n_pairs, pool)
    if source is None:
        return None
    same = root / source / layout.DATASET
    return same if layout.is_done(same / layout.LABELS) else None


def run_online(cfg: PaperConfig, root: Path, name: str,
               programs: dict[Any, Any] | None = None) -> Path:
    """Train online policy ``name`` (`ONLINE`) into ``root/name``; its final policy is
    ``root/name/sac``. An unfinished one (online runs do not resume) is set aside.
    ``programs``: compiled programs shared with the call's other online runs."""
    from train.online.loop import run_online as online_loop

    out = root / name
    if layout.is_done(out):
        _log(f"{name}: {out} finished before, kept")
        return out
    if out.exists():
        aside = out.with_name(f"{name}.unfinished-{io.stamp()}")
        out.rename(aside)
        _log(f"{name}: an unfinished run was set aside as {aside}; starting over")
    ocfg = cfg.online_config(name, root)
    _log(f"{name}: online, {ocfg.label_budget} pairs chosen {ocfg.selection}, "
         f"{ocfg.num_epochs} rounds at most")
    online_loop(ocfg, log=_log, programs=programs)
    layout.mark_done(out)
    return out


def sac_config(cfg: PaperConfig, recipe: str) -> sac.SACConfig:
    """The SAC config a policy of `RECIPES` trains with."""
    _, variant, from_baseline = RECIPES[recipe]
    return (cfg.finetune_sac if from_baseline else cfg.oracle_sac if variant == "oracle"
            else cfg.rlhf_sac)


def labels_used(run: Path) -> int:
    """Preferences an RLHF run asked for (all rounds; 0 for the oracle and baseline)."""
    online = run / ONLINE_SUMMARY
    if online.exists():
        return int(json.loads(online.read_text())["pairs_asked"])
    path = run / layout.RLHF_CONFIG_FILE
    if not path.exists():
        return 0
    c = json.loads(path.read_text())
    if c.get("variant") == "oracle":
        return 0
    return int(c["n_pairs"]) * int(c["rounds"]) * int(c.get("label", {}).get(
        "labels_per_pair", 1))


def fits(trainer: Any, cfg: PaperConfig, sac_cfg: sac.SACConfig) -> Any:
    """``trainer`` if it can run ``sac_cfg`` (same programs), else None."""
    if trainer is None:
        return None
    try:
        sac.check_trainer_fits(sac.reschedule(trainer, trainer.env, sac_cfg), trainer.env,
                               sac_cfg)
    except ValueError:
        return None
    return trainer


def existing_baseline(cfg: PaperConfig, root: Path, needed: bool) -> Path:
    """The baseline of an earlier call (or ``--baseline_run``) when this one trains none."""
    if cfg.baseline_run:
        return Path(cfg.baseline_run)
    out = root / layout.BASELINE
    if needed and not layout.is_done(out):
        raise cli.ConfigError(f"ours fine-tunes the baseline, and {out} holds no finished "
                              "baseline: add baseline to --policies or give --baseline_run")
    return out


def record_call(root: Path, preset: str, call: dict[str, Any] | None) -> dict[str, Any]:
    """Append this call's wall-clock and machine to ``timing.json``; the study's
    wall-clock is the sum over the calls that trained (a report-only call adds none)."""
    path = root / layout.TIMING_FILE
    calls = json.loads(path.read_text())["calls"] if path.exists() else []
    timing = {"preset": preset, "wall_s": sum(c["wall_s"] for c in calls), "calls": calls}
    if call is not None:
        calls.append(call)
        timing["wall_s"] += call["wall_s"]
        io.write_json(path, timing)
    return timing


def final_policy(run: Path) -> Path:
    """The SAC directory of an RLHF run (its configured last round, so a run between
    rounds is not taken for finished) or the baseline itself."""
    config = run / layout.RLHF_CONFIG_FILE
    if config.exists():
        rounds = int(json.loads(config.read_text()).get("rounds", 1))
        return layout.round_dir(run, rounds - 1, rounds) / layout.SAC
    return run / layout.SAC if (run / layout.SAC).exists() else run


def assessable(run: Path) -> bool:
    """Whether a run's policy is trained and here to assess: a study's records travel
    without most checkpoints, so a trained run may have none."""
    final = final_policy(run)
    return layout.is_done(final) and (final / rd.CHECKPOINT_DIR).is_dir()


def assess(assessor: Any, policies: dict[str, Path | None], root: Path,
           pools: dict[str, str] | None = None) -> dict[str, Any]:
    """Assess policies (kept in ``assess/<name>/``), in the order given; keep 4
    episodes of each for the frame strips and videos. Each records the preferences
    it was trained from (``labels_used``) and, for a re-run against another pool
    (``pools``: run name -> pool), that pool's name (``pool``)."""
    from eval.assess import pool_name

    results: dict[str, Any] = {}
    for name, run in policies.items():
        stage = layout.assessment(root, name)
        if layout.is_done(stage):
            results[name] = json.loads((stage / layout.ASSESSMENT_FILE).read_text())
            continue
        res, ds = assessor.assess(run)
        episodes = root / layout.MEDIA / f"{name}_episodes.npz"
        io.atomic_write(episodes, lambda tmp, ds=ds: np.savez_compressed(
            tmp, qpos=ds.arrays["qpos"][:4], goal_pos=ds.arrays["goal_pos"][:4]))
        res["episodes"] = str(episodes.relative_to(root))
        if run is not None:
            res["labels_used"] = labels_used(root / name)
        if name in (pools or {}):
            res["pool"] = pool_name(pools[name])
        io.write_json(stage / layout.ASSESSMENT_FILE, res)
        layout.mark_done(stage)
        results[name] = res
        _log(f"assess {name}: success {res['success']['success_rate']:.1%} over "
             f"{res['success']['n_episodes']}, humanness {res['humanness']['mean']:.2f}")
    return results


@dataclasses.dataclass(frozen=True)
class Step:
    """One run a call trains: ``name``, made like the TRAIN_ORDER policy ``recipe``,
    labelled by ``pool`` (a re-run against another pool) at ``pairs`` pairs (a budget
    run; None: the recipe's own)."""
    name: str
    recipe: str
    pool: str = ""
    pairs: int | None = None


def from_baseline(recipe: str) -> bool:
    """Whether a policy made by ``recipe`` fine-tunes the baseline."""
    return recipe in RECIPES and RECIPES[recipe][2]


def plan(cfg: PaperConfig) -> list[Step]:
    """The runs of ``cfg.policies`` in the order a call trains them: the baseline, the
    rest of TRAIN_ORDER with the online runs last, each re-run against another pool
    after its variant, then the budget runs (a call cut short by a time limit loses
    them first)."""
    wanted = cfg.policy_list
    todo = [Step(p, p) for p in TRAIN_ORDER[1:] if p in wanted] + [
        Step(name, cfg.pool_variant, pool) for name, pool in cfg.pool_runs().items()
        if cfg.pool_variant in wanted]
    todo = sorted(todo, key=lambda s: s.recipe in ONLINE)
    for p in cfg.budget_runs():
        recipe, pairs = recipe_of(p)
        todo.append(Step(p, recipe, "", pairs))
    return [Step(layout.BASELINE, layout.BASELINE)] * ("baseline" in wanted) + todo


def prerequisites(cfg: PaperConfig, steps: Sequence[Step]) -> dict[str, tuple[str, ...]]:
    """What each step needs finished first, among ``steps``: a fine-tune needs the
    baseline, and ours at a budget the paper's run at that budget (whose preferences
    its round 0 reuses, `run_rlhf`; ours_rounds asks fewer a round, so its own)."""
    names = {s.name for s in steps}
    out: dict[str, tuple[str, ...]] = {}
    for s in steps:
        needs = [layout.BASELINE] if from_baseline(s.recipe) else []
        if source := label_source(cfg, s.recipe, s.pairs, s.pool):
            needs.append(source)
        out[s.name] = tuple(n for n in needs if n in names and n != s.name)
    return out


def train_steps(cfg: PaperConfig, root: Path, preset: str, steps: Sequence[Step],
                runs: dict[str, Path], assessor: Any) -> None:
    """Train and assess ``steps`` one after another in this process, sharing compiled
    programs; each is assessed as soon as it exists."""
    pool_runs = cfg.pool_runs()
    baseline = runs["baseline"]
    shared = trainer = (shared_trainer(cfg) if any(s.recipe not in ONLINE for s in steps)
                        else None)
    programs: dict[str, Any] = {}
    for step in steps:
        name, recipe = step.name, step.recipe
        if name == layout.BASELINE:
            runs["baseline"] = baseline = train_baseline(cfg, root, preset, trainer)
            assess(assessor, {"baseline": baseline}, root)
            continue
        if recipe in ONLINE:
            if name == "online_clone" and not layout.is_done(root / name):
                # A new online_clone makes a new clone: its old assessment goes.
                shutil.rmtree(layout.assessment(root, layout.CLONE), ignore_errors=True)
            run_online(cfg, root, name, programs)
        else:
            # Every run (the oracle's too: a learned reward blended to zero, gold
            # paid) has the same reward class and params: one program. A fine-tune
            # without a shared program (another SAC config) compiles its own; the
            # paper's runs keep the one they were given.
            given = shared if from_baseline(recipe) else trainer
            _, t = run_rlhf(cfg, root, name, baseline,
                            fits(given, cfg, sac_config(cfg, recipe)), programs, recipe,
                            step.pool, step.pairs)
            # A run with its own SAC config (the oracle's clone term) keeps its
            # program to itself: the paper's runs after it keep the shared one.
            if not from_baseline(recipe) and (trainer is None or fits(t, cfg, cfg.rlhf_sac)):
                trainer = t
        assess(assessor, {name: final_policy(runs[name])}, root, pool_runs)
        if name == "online_clone" and (runs[layout.CLONE] / rd.CHECKPOINT_DIR).exists():
            assess(assessor, {layout.CLONE: runs[layout.CLONE]}, root)


def train_parallel(cfg: PaperConfig, argv: Sequence[str], root: Path,
                   steps: Sequence[Step]) -> list[str]:
    """Train ``steps`` ``cfg.jobs`` at a time, each by this command in a worker process
    restricted to it (``--only``); a finished one is not started again. Returns the
    runs that failed (or were not started for a failed prerequisite)."""
    from study import parallel

    todo = [s for s in steps if not layout.is_done(layout.assessment(root, s.name))]
    logs = root / layout.LOGS
    # Workers never preallocate: each would take most of the GPU's memory.
    env = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false", **os.environ}

    def start(name: str) -> Any:
        command = [sys.executable, "-m", "study.paper", *argv, f"--only={name}", "--jobs=1"]
        return parallel.start_process(command, logs / f"{name}.log", env)

    def ended(name: str, outcome: Any) -> None:
        log = logs / f"{name}.log"
        lines = log.read_text(errors="replace").splitlines() if log.exists() else []
        if outcome.status == 0:
            said = [x for x in lines if x.startswith("[paper] assess")]
            _log(f"{name}: finished in {outcome.seconds:.0f} s"
                 + (f" ({said[-1][len('[paper] '):]})" if said else ""))
        elif outcome.status == parallel.NOT_STARTED:
            _log(f"{name}: not started, {outcome.why}")
        else:
            _log(f"{name}: failed (exit status {outcome.status}) after "
                 f"{outcome.seconds:.0f} s; the end of {log}:\n" + "\n".join(lines[-15:]))

    _log(f"{len(todo)} runs, {cfg.jobs} at a time, each logged in {logs}/")
    outcomes = parallel.run([s.name for s in todo], prerequisites(cfg, todo), cfg.jobs,
                            start, _log, ended)
    return sorted(n for n, o in outcomes.items() if o.status)


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    values, _ = cli.split_argv(argv)
    preset = values.get("preset", "cpu")
    cfg, extra = cli.parse_config(argv, PRESETS, "cpu", passthrough=("run_root",))
    root = Path(extra.get("run_root", "runs")) / cfg.name
    root.mkdir(parents=True, exist_ok=True)
    _log(f"run directory {root} (re-running continues where it stopped)")
    t0 = time.perf_counter()
    pool_runs = cfg.pool_runs()
    # Budget runs of an earlier call are reported too.
    earlier = sorted(d.name for d in root.iterdir() if d.is_dir() and layout.budget_run(d.name))
    budget = cfg.budget_runs() + tuple(n for n in earlier if n not in cfg.budget_runs())
    runs = {name: root / name for name in (*TRAIN_ORDER, *pool_runs, *budget)}
    # online_clone's clone before RL and preferences, assessed beside it as a control.
    runs[layout.CLONE] = root / "online_clone" / CLONE_DIR
    wanted = cfg.policy_list
    from eval.assess import AssessConfig, Assessor

    assessor = Assessor(cfg.env, AssessConfig(n_episodes=cfg.eval_episodes,
                                              n_trials=cfg.trials, n_rated=cfg.rated_episodes,
                                              extra_pools=cfg.pool_list))
    # Each policy is assessed as soon as it exists, so a run cut short still reports
    # what it finished (re-running, or --render_only, completes the report).
    failed: list[str] = []
    if not cfg.render_only:
        steps = plan(cfg)
        if cfg.only:
            steps = [s for s in steps if s.name == cfg.only]
        if not any(s.name == layout.BASELINE for s in steps):
            runs["baseline"] = existing_baseline(
                cfg, root, needed=any(from_baseline(s.recipe) for s in steps))
        if cfg.jobs > 1 and not cfg.only:
            failed = train_parallel(cfg, argv, root, steps)
        else:
            train_steps(cfg, root, preset, steps, runs, assessor)
    if cfg.only:
        return {}
    finals = {name: final_policy(run) for name, run in runs.items()}
    policies: dict[str, Path | None] = {
        name: final for name, final in finals.items()
        if layout.is_done(layout.assessment(root, name)) or layout.is_done(final)}
    if cfg.render_only:
        # Records travel without most checkpoints: a run trained but not assessed (a
        # call cut in its assessment) whose checkpoint is not here waits for a study call.
        unassessed = [n for n in policies if not layout.is_done(layout.assessment(root, n))
                      and not assessable(runs[n])]
        for name in unassessed:
            _log(f"{name}: trained, not assessed, no checkpoint here; left out (a study "
                 "call where it has one assesses it)")
            del policies[name]
    if cfg.include_scripted:
        policies["scripted"] = None
    results = assess(assessor, policies, root, pool_runs)
    vers = versions()
    timing = record_call(root, preset, None if cfg.render_only else {
        "wall_s": time.perf_counter() - t0, "policies": list(wanted), "jobs": cfg.jobs,
        "versions": vers})
    wall = timing["wall_s"]
    if cfg.render or cfg.render_only:
        render_media(cfg, root, results)
    md_path, html_path = write_report(root, cfg, results, runs, wall, preset,
                                      trained_on=timing["calls"], vers=vers)
    _log(f"report: {md_path} and {html_path} ({wall / 60:.1f} min)")
    if failed:
        from study.parallel import RunsFailed

        raise RunsFailed(f"{len(failed)} run(s) did not finish: {', '.join(failed)} (their "
                         f"logs: {root / layout.LOGS}/; the report has the others)")
    return results


if __name__ == "__main__":
    from study.parallel import RunsFailed

    cli.run_main(main, "study.paper", (rd.RunDirError, FileNotFoundError, RunsFailed))
