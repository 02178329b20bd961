"""Reward models against test personas: held-out accuracy vs the best single feature.

    python -m bench.reward_personas --dataset=datasets/personas
    python -m bench.reward_personas --dataset=datasets/personas --seeds=0,1 \
        --train.model.ensemble=3 \
        --variants="default; sum: --model.aggregation=sum; no_next: --model.use_next_obs=false"

The question (issue 16): a labelling team with its own rule — not the simulated raters'
score the model was designed around — labels pairs; does the reward model learn that
rule as well as the one feature the rule is mostly about? For each persona of
``train.personas`` and each training size (100, 300, 1000 preferences, two per pair as
the paper counts) and seed:

1. The dataset's trajectories are split once (seeded) into a training pool and
   ``heldout_trajectories`` held-out ones. Training pairs are a disjoint random pairing
   of the pool, held-out pairs one of the held-out trajectories; both go in the
   dataset's ``pairs.json`` (kept if identical, refused if a different pairing is there).
2. The persona labels every pair with its own noise (seeded per persona and seed) into
   label files in the documented format under ``<dataset>/personas/<persona>/s<seed>/``:
   ``train_n<size>.jsonl`` (a seeded subset of the training pairs, nested across sizes)
   and ``heldout.jsonl``.
3. Each reward-model variant trains exactly as ``python -m train.reward`` does (labels
   checked against ``pairs.json``, read back from the files, ``train_reward_model`` with
   the held-out file as ``test_labels``): no member fits or early-stops on a held-out
   pair. Held-out accuracy is the ensemble's (``test_accuracy``).
4. The best single feature (``train.personas.best_single_feature``: feature and sign with
   the best accuracy on the same training labels) is scored on the same held-out labels,
   and so is the persona's noise-free score (the ceiling: no learner does better).

Goals checked per variant: at ``goal_large`` preferences, every persona within
``feature_margin`` of the best feature and at ``ceiling_fraction`` of its ceiling; at
``goal_small``, above the best feature on at least half of the personas (means over
seeds). A variant is ``name: --field=value ...``, overrides of ``RewardTrainConfig``
(``--model.X=Y`` for the architecture) applied on top of ``--train.*``, so any option
the trainer has can be compared; variants are separated by ``;``.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import shlex
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import io
from common.cli import ConfigError, override, parse_config, split_argv, to_dict
from common.stats import wilson_interval
from train.dataset import DatasetError, Pair, TrajectoryDataset, load_dataset, load_pairs, pair_id
from train.labels import LabelFormatError, check_against_pairs, read_labels
from train.pairs import random_pairs
from train.personas import (
    PERSONAS,
    best_single_feature,
    expected_agreement,
    label_pairs,
    noise_free_agreement,
    pair_accuracy,
    persona_scores,
    strict_index,
    trajectory_features,
    write_labels,
)
from train.reward import RewardTrainConfig, hand_step_stats, train_reward_model


def _bench_train() -> RewardTrainConfig:
    # Every training label is fit (cross-validated early stopping among them): the
    # held-out pairs are the bench's own, so the trainer holds none out of its own.
    return RewardTrainConfig(heldout_fraction=0.0)


@dataclasses.dataclass(frozen=True)
class PersonaBenchConfig:
    """What to run; ``--train.*`` sets the trainer's base config, ``--variants`` compares."""

    dataset: str = "datasets/personas"
    personas: tuple[str, ...] = tuple(PERSONAS)
    sizes: tuple[int, ...] = (100, 300, 1000)  # preferences (2 per strict pair)
    seeds: tuple[int, ...] = (0, 1, 2)          # label noise, subsets, model init
    heldout_trajectories: int = 400             # never in a training pair
    split_seed: int = 0                          # which trajectories are held out; pairings
    # "name: --field=value ...; name2: ..." overrides of the trainer config; "default"
    # (no overrides) is the base config.
    variants: str = "default"
    train: RewardTrainConfig = dataclasses.field(default_factory=_bench_train)
    goal_large: int = 1000          # size at which the two "as good as" goals are checked
    goal_small: int = 100           # size at which "better than the feature" is checked
    feature_margin: float = 0.03    # within this of the best single feature
    ceiling_fraction: float = 0.95  # at least this fraction of the noise-free ceiling
    labels_dir: str = ""            # default <dataset>/personas
    # The trainer scores every trajectory it is given each epoch; unlabelled ones only
    # move the input statistics, so by default it gets the labelled and held-out ones
    # (true: every trajectory of the dataset, as `python -m train.reward` passes).
    all_trajectories: bool = False
    out: str = ""                   # JSON results (common.io.write_json); "" = none

    def __post_init__(self) -> None:
        unknown = sorted(set(self.personas) - set(PERSONAS))
        if unknown or not self.personas:
            raise ConfigError(f"--personas must be a comma list of {', '.join(PERSONAS)}, "
                              f"got {', '.join(self.personas) or 'none'}")
        if not self.sizes or min(self.sizes) < 2 or any(s % 2 for s in self.sizes):
            raise ConfigError(f"--sizes must be even numbers >= 2 (preferences, 2 a pair), "
                              f"got {self.sizes}")
        if not self.seeds:
            raise ConfigError("--seeds must name at least one seed")
        if self.heldout_trajectories < 2:
            raise ConfigError("--heldout_trajectories must be >= 2")
        parse_variants(self.variants, self.train)  # refuse a bad variant before any work


def parse_variants(spec: str, base: RewardTrainConfig) -> dict[str, RewardTrainConfig]:
    """``"a; b: --model.aggregation=sum --mode=bradley_terry"`` -> name -> config.

    Each variant's overrides go through ``common.cli.override`` on ``base``, so unknown
    fields and bad values are refused with the trainer's own messages.
    """
    out: dict[str, RewardTrainConfig] = {}
    for part in (p.strip() for p in spec.split(";")):
        if not part:
            continue
        name, _, args = part.partition(":")
        name = name.strip()
        if not name or not name.replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"--variants: bad variant name {name!r} in {part!r}")
        if name in out:
            raise ConfigError(f"--variants: {name!r} is given twice")
        values, rest = split_argv(shlex.split(args))
        if rest:
            raise ConfigError(f"--variants: {name}: expected --field=value, got {rest}")
        try:
            out[name] = override(base, values)
        except ValueError as e:
            raise ConfigError(f"--variants: {name}: {e}") from None
    if not out:
        raise ConfigError("--variants names no variant")
    return out


# ----------------------------------------------------------------------------- data setup


@dataclasses.dataclass(frozen=True)
class Setup:
    """The dataset, its split and pairings, what each persona sees and scores."""

    ds: TrajectoryDataset
    train_pairs: tuple[Pair, ...]
    heldout_pairs: tuple[Pair, ...]
    features: dict[str, np.ndarray]
    goal_radius: float
    control_dt: float


def make_setup(cfg: PersonaBenchConfig) -> Setup:
    """Load the dataset, split it and save (or reuse) the pairing in ``pairs.json``."""
    ds = load_dataset(cfg.dataset)
    need = max(cfg.sizes) // 2
    pool = ds.n - cfg.heldout_trajectories
    if pool // 2 < need:
        raise ConfigError(
            f"{cfg.dataset} has {ds.n} trajectories: {cfg.heldout_trajectories} held out "
            f"leave {pool}, {pool // 2} pairs, but --sizes needs {need} pairs; collect at "
            f"least {2 * need + cfg.heldout_trajectories}")
    order = np.random.default_rng([cfg.split_seed, 0x4E1D]).permutation(ds.n)
    ids = ds.ids
    held_ids = [ids[i] for i in sorted(order[: cfg.heldout_trajectories])]
    pool_ids = [ids[i] for i in sorted(order[cfg.heldout_trajectories:])]
    train = random_pairs(pool_ids, seed=cfg.split_seed)
    held = [Pair(pair_id(len(train) + i), p.a, p.b)
            for i, p in enumerate(random_pairs(held_ids, seed=cfg.split_seed + 1))]
    pairs = train + held
    root = Path(cfg.dataset)
    if (root / "pairs.json").exists() and load_pairs(root) != pairs:
        raise ConfigError(
            f"{root / 'pairs.json'} holds another pairing (labels may refer to it); run on a "
            f"dataset of its own, or the same --heldout_trajectories and --split_seed")
    from train.dataset import save_pairs

    save_pairs(root, pairs, meta={"method": "bench.reward_personas", "split_seed":
                                  cfg.split_seed, "heldout_from": pair_id(len(train))})
    env = ds.manifest.get("env_config", {})
    dt = float(env.get("control_dt", 0.1))
    radius = float(env.get("goal_radius", 0.06))
    return Setup(ds, tuple(train), tuple(held), trajectory_features(ds.arrays, radius, dt),
                 radius, dt)


def training_subset(pairs: Sequence[Pair], size: int, seed: int) -> list[Pair]:
    """``size`` preferences' worth of pairs: a seeded order, so smaller sizes nest."""
    order = np.random.default_rng([seed, 0x5B5E]).permutation(len(pairs))
    return [pairs[i] for i in sorted(order[: size // 2])]


# ----------------------------------------------------------------------------- one cell


def _label_seed(seed: int, persona: str, part: int) -> int:
    """Each persona's labelling noise of its own, training and held-out apart."""
    return int(np.random.SeedSequence([seed, *persona.encode(), part]).generate_state(1)[0])


def _strict_acc(labels: Sequence[Any], ids: Sequence[str], values: np.ndarray) -> float:
    left, right, want = strict_index(labels, ids)
    return pair_accuracy(values, left, right, want)


def run_persona(cfg: PersonaBenchConfig, setup: Setup, persona_name: str,
                variants: dict[str, RewardTrainConfig],
                log: Callable[[str], None]) -> list[dict[str, Any]]:
    """Every (seed, size, variant) row of one persona."""
    persona = PERSONAS[persona_name]
    ds, ids = setup.ds, setup.ds.ids
    scores = persona_scores(persona, ds.arrays, setup.goal_radius)
    index = {t: i for i, t in enumerate(ids)}
    pairs_map = {p.pair_id: (p.a, p.b) for p in setup.train_pairs + setup.heldout_pairs}
    pairs_file = str(Path(cfg.dataset) / "pairs.json")
    root = Path(cfg.labels_dir or Path(cfg.dataset) / "personas") / persona_name
    hand = hand_step_stats(ds.arrays)
    h_a = np.asarray([index[p.a] for p in setup.heldout_pairs])
    h_b = np.asarray([index[p.b] for p in setup.heldout_pairs])
    expected = expected_agreement(persona, scores[h_a], scores[h_b])
    rows = []
    for seed in cfg.seeds:
        # One labelling session per persona and seed; sizes are subsets of its answers.
        train_labels = label_pairs(persona, scores, ids, setup.train_pairs,
                                   seed=_label_seed(seed, persona_name, 0))
        held_labels = label_pairs(persona, scores, ids, setup.heldout_pairs,
                                  seed=_label_seed(seed, persona_name, 1))
        held_path = write_labels(root / f"s{seed}" / "heldout.jsonl", held_labels)
        by_pair = {lab.pair_id: lab for lab in train_labels}
        ceiling = noise_free_agreement(held_labels, ids, scores)
        for size in cfg.sizes:
            subset = training_subset(setup.train_pairs, size, seed)
            path = write_labels(root / f"s{seed}" / f"train_n{size}.jsonl",
                                [by_pair[p.pair_id] for p in subset])
            # What `python -m train.reward` does with --labels/--test_labels.
            check_against_pairs(path, pairs_map, pairs_file)
            check_against_pairs(held_path, pairs_map, pairs_file)
            labels, test = read_labels(path), read_labels(held_path)
            left, right, want = strict_index(labels, ids)
            rule = best_single_feature(setup.features, left, right, want)
            feat_acc = _strict_acc(test, ids, rule.sign * setup.features[rule.feature])
            primary_acc = max(_strict_acc(test, ids, s * setup.features[persona.primary])
                              for s in (1, -1))
            if cfg.all_trajectories:
                keep = np.arange(ds.n)
            else:
                keep = np.asarray(sorted({index[t] for lab in labels + test
                                          for t in (lab.left, lab.right)}))
            for vname, vcfg in variants.items():
                t0 = time.perf_counter()
                res = train_reward_model(
                    ds.arrays["obs"][keep], ds.arrays["actions"][keep],
                    [ids[i] for i in keep], labels, dataclasses.replace(vcfg, seed=int(seed)),
                    hand_stats=hand, test_labels=test, oracle_scores=scores[keep], log=None,
                    arrays={k: v[keep] for k, v in ds.arrays.items()})
                m = res.metrics
                n_test = int(m["test_n_strict"])
                acc = float(m["test_accuracy"])
                lo, hi = wilson_interval(round(acc * n_test), n_test)
                row = {
                    "persona": persona_name, "seed": int(seed), "size": int(size),
                    "variant": vname, "n_train_strict": int(len(left)),
                    "n_trajectories_given": int(len(keep)),
                    "heldout_accuracy": acc, "heldout_ci95": [lo, hi],
                    "heldout_n_strict": n_test,
                    "train_accuracy": m.get("train_accuracy"),
                    "val_accuracy": m.get("val_accuracy"),
                    "best_feature": rule.feature, "best_feature_sign": rule.sign,
                    "best_feature_train_accuracy": rule.train_accuracy,
                    "best_feature_heldout_accuracy": feat_acc,
                    "primary_feature_heldout_accuracy": primary_acc,
                    "ceiling": ceiling, "ceiling_trainer": m.get("test_oracle_accuracy"),
                    "expected_ceiling": expected,
                    "epochs_run": m["epochs_run"], "best_epoch": m["best_epoch"],
                    "seconds": time.perf_counter() - t0,
                    "label_file": str(path), "heldout_file": str(held_path),
                }
                rows.append(row)
                log(f"  {persona_name:10s} n={size:5d} seed={seed} {vname:10s} model "
                    f"{acc:.3f}  feature {feat_acc:.3f} ({rule.feature}"
                    f"{'+' if rule.sign > 0 else '-'})  ceiling {ceiling:.3f}  "
                    f"{row['seconds']:.1f}s")
    return rows


# ----------------------------------------------------------------------------- summary


def summarise(cfg: PersonaBenchConfig, rows: Sequence[dict[str, Any]],
              variants: Sequence[str]) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Means over seeds per (variant, persona, size) and the goal checks per variant."""
    cells = []
    for v in variants:
        for p in cfg.personas:
            for n in cfg.sizes:
                rs = [r for r in rows if (r["variant"], r["persona"], r["size"]) == (v, p, n)]
                if not rs:
                    continue
                acc = np.asarray([r["heldout_accuracy"] for r in rs])
                k = sum(round(r["heldout_accuracy"] * r["heldout_n_strict"]) for r in rs)
                total = sum(r["heldout_n_strict"] for r in rs)
                feats = sorted({f"{r['best_feature']}{'+' if r['best_feature_sign'] > 0 else '-'}"
                                for r in rs})
                cells.append({
                    "variant": v, "persona": p, "size": n, "seeds": len(rs),
                    "model": float(acc.mean()), "model_min": float(acc.min()),
                    "model_max": float(acc.max()),
                    # Pooled over seeds (same held-out trajectories, fresh label noise):
                    # narrower than the uncertainty about new trajectories.
                    "model_ci95_pooled": list(wilson_interval(k, total)),
                    "feature": float(np.mean([r["best_feature_heldout_accuracy"] for r in rs])),
                    "features": feats,
                    "primary": float(np.mean([r["primary_feature_heldout_accuracy"]
                                              for r in rs])),
                    "ceiling": float(np.mean([r["ceiling"] for r in rs])),
                    "expected_ceiling": float(rs[0]["expected_ceiling"]),
                    "seconds": float(np.sum([r["seconds"] for r in rs])),
                })
    goals: dict[str, Any] = {}
    for v in variants:
        def at(n: int, v: str = v) -> list[dict[str, Any]]:
            return [c for c in cells if c["variant"] == v and c["size"] == n]

        g: dict[str, Any] = {}
        large, small = at(cfg.goal_large), at(cfg.goal_small)
        if large:
            g["near_feature_at_large"] = {
                c["persona"]: c["model"] >= c["feature"] - cfg.feature_margin for c in large}
            g["near_ceiling_at_large"] = {
                c["persona"]: c["model"] >= cfg.ceiling_fraction * c["ceiling"] for c in large}
        if small:
            above = {c["persona"]: c["model"] > c["feature"] for c in small}
            g["above_feature_at_small"] = above
            g["above_feature_at_small_met"] = 2 * sum(above.values()) >= len(above)
        if large and small:
            g["all_met"] = (all(g["near_feature_at_large"].values())
                            and all(g["near_ceiling_at_large"].values())
                            and g["above_feature_at_small_met"])
        goals[v] = g
    return cells, goals


def format_table(cfg: PersonaBenchConfig, cells: Sequence[dict[str, Any]],
                 goals: dict[str, Any]) -> str:
    """The markdown table BENCHMARKS.md shows, one block per variant."""
    lines = []
    for v, g in goals.items():
        lines += [f"variant `{v}`", "",
                  "| persona | prefs | model held-out (seeds min-max) | best single feature "
                  "(chosen on training pairs) | feature held-out | ceiling | model - feature "
                  "| model / ceiling |", "|---|---|---|---|---|---|---|---|"]
        for c in (c for c in cells if c["variant"] == v):
            lines.append(
                f"| {c['persona']} | {c['size']} | {c['model']:.3f} ({c['model_min']:.3f}-"
                f"{c['model_max']:.3f}) | {', '.join(c['features'])} | {c['feature']:.3f} | "
                f"{c['ceiling']:.3f} | {100 * (c['model'] - c['feature']):+.1f} pts | "
                f"{c['model'] / c['ceiling']:.3f} |")
        parts = []
        if "near_feature_at_large" in g:
            nf, nc = g["near_feature_at_large"], g["near_ceiling_at_large"]
            parts.append(f"within {100 * cfg.feature_margin:.0f} pts of the feature at "
                         f"{cfg.goal_large}: {sum(nf.values())}/{len(nf)}")
            parts.append(f">= {cfg.ceiling_fraction:.0%} of ceiling at {cfg.goal_large}: "
                         f"{sum(nc.values())}/{len(nc)}")
        if "above_feature_at_small" in g:
            a = g["above_feature_at_small"]
            parts.append(f"above the feature at {cfg.goal_small}: {sum(a.values())}/{len(a)}")
        if "all_met" in g:
            parts.append(f"all goals {'met' if g['all_met'] else 'NOT met'}")
        lines += ["", "; ".join(parts), ""]
    return "\n".join(lines)


def machine() -> dict[str, Any]:
    """What ran it (BENCHMARKS.md names the machine of every number)."""
    import jax

    return {"jax": jax.__version__, "backend": jax.default_backend(),
            "devices": [str(d) for d in jax.devices()], "cpu_count": os.cpu_count(),
            "platform": platform.platform(), "python": platform.python_version()}


def run(cfg: PersonaBenchConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """The whole benchmark; returns (and with ``out`` writes) the results."""
    t0 = time.perf_counter()
    variants = parse_variants(cfg.variants, cfg.train)
    setup = make_setup(cfg)
    log(f"reward_personas: {setup.ds.n} trajectories x {setup.ds.horizon} steps; "
        f"{len(setup.train_pairs)} training pairs, {len(setup.heldout_pairs)} held-out pairs; "
        f"{len(cfg.personas)} personas x {len(cfg.sizes)} sizes x {len(cfg.seeds)} seeds x "
        f"{len(variants)} variants")
    rows: list[dict[str, Any]] = []
    for p in cfg.personas:
        rows += run_persona(cfg, setup, p, variants, log)
    cells, goals = summarise(cfg, rows, list(variants))
    table = format_table(cfg, cells, goals)
    log("")
    log(table)
    src = setup.ds.policy_sources
    result = {
        "config": to_dict(cfg), "variants": {k: to_dict(v) for k, v in variants.items()},
        "machine": machine(), "seconds": time.perf_counter() - t0,
        "dataset": {"path": cfg.dataset, "n": setup.ds.n, "horizon": setup.ds.horizon,
                    "sources": {s: src.count(s) for s in sorted(set(src))},
                    "train_pairs": len(setup.train_pairs),
                    "heldout_pairs": len(setup.heldout_pairs)},
        "personas": {p: dataclasses.asdict(PERSONAS[p]) | {"score": PERSONAS[p].score.__name__}
                     for p in cfg.personas},
        "cells": cells, "goals": goals, "rows": rows, "table": table,
    }
    if cfg.out:
        io.write_json(cfg.out, result)
        log(f"wrote {cfg.out}")
    return result


def main(argv: Sequence[str] | None = None) -> int:
    cfg, _ = parse_config(sys.argv[1:] if argv is None else argv,
                          {"default": PersonaBenchConfig}, "default")
    run(cfg)
    return 0


if __name__ == "__main__":
    from common import cli as _cli
    from models.reward_model import RewardModelError

    _cli.run_main(main, "bench.reward_personas",
                  (DatasetError, LabelFormatError, RewardModelError, FileNotFoundError))
