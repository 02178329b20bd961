"""Reward-model benchmarks: training time for 1000 preferences, and held-out accuracy.

    python -m bench.reward_model_bench                       # timing, synthetic data
    python -m bench.reward_model_bench --pairs=500 --horizon=100 --epochs=50
    python -m bench.reward_model_bench --dataset=datasets/NAME --seeds=3   # + accuracy

**Timing** trains on ``pairs`` synthetic pairs (1000 preferences by default) of the env's
horizon and observation size for a fixed number of epochs (no early stopping, so rows
are comparable) and reports compile time, the steady per-epoch time and the total, per
mode and ensemble size, on whatever device JAX picked.

**Accuracy** (``--dataset``) reproduces the paper's two models on a collected dataset
labelled by the default simulated rater pool: disjoint random pairs of the dataset, the
first 50 (100 preferences) and the first 500 (1000 preferences) for training (only
those trajectories are given to training), and ``test_pairs`` further pairs of other
trajectories as an independent held-out test labelled by the same pool. Each row
reports the validation accuracy (the held-out share of the training labels, what the
paper reported), the test accuracy, and the raters' agreement ceiling on the same test
labels (how often the noise-free score agrees with them: the most any model can
reach) together with the pool's expected ceiling.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from common import io
from common.cli import ConfigError, parse_config
from models.reward_model import RewardModelConfig
from train.reward import (
    RewardTrainConfig,
    evaluate_preferences,
    synthetic_preferences,
    train_reward_model,
)

PAPER = {50: 0.611, 500: 0.755}


def _env_sizes() -> tuple[int, int]:
    """The env's episode length and observation size (fallbacks if it cannot load)."""
    try:
        from mjx_stretch.env import OBS_SIZE, EnvConfig

        return EnvConfig().episode_length, OBS_SIZE
    except Exception:  # the env package is optional for this benchmark
        return 100, 36


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """What to time and, with ``dataset``, what to measure accuracy on."""

    pairs: int = 500
    horizon: int = 0  # 0: the env's episode length
    obs_size: int = 0  # 0: the env's observation size
    epochs: int = 50
    modes: tuple[str, ...] = ("classifier", "bradley_terry")
    # Values of the trainer's input_sparsity to compare (accuracy part), each mode with each.
    sparsities: tuple[float, ...] = (0.0, 0.03)
    ensembles: tuple[int, ...] = (1, 5)
    hidden_sizes: tuple[int, ...] = (64, 64)
    batch_size: int = 32
    inputs: tuple[str, ...] = ("obs", "action", "dobs")  # obs,action: the literal (o_t, a_t)
    dataset: str = ""  # also run the accuracy experiment on this dataset
    time: bool = True  # run the timing part (--time=false for accuracy only)
    sizes: tuple[int, ...] = (50, 500)
    test_pairs: int = 500
    seeds: int = 3
    pair_seed: int = 0
    label_seed: int = 0
    out: str = ""  # write the results as JSON here


def _fmt_row(cells: Sequence[Any], widths: Sequence[int]) -> str:
    return "| " + " | ".join(str(c).ljust(w) for c, w in zip(cells, widths, strict=True)) + " |"


def print_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> None:
    """A markdown table (pasteable into BENCHMARKS.md)."""
    widths = [max(len(str(h)), *(len(str(r[i])) for r in rows)) for i, h in enumerate(header)]
    print(_fmt_row(header, widths))
    print("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for r in rows:
        print(_fmt_row(r, widths))


def run_timing(cfg: BenchConfig) -> list[dict[str, Any]]:
    """Fixed-epoch training runs on synthetic data; one result dict per (mode, ensemble)."""
    horizon, obs_size = _env_sizes()
    horizon = cfg.horizon or horizon
    obs_size = cfg.obs_size or obs_size
    data = synthetic_preferences(cfg.pairs, horizon=horizon, obs_size=obs_size, seed=0,
                                 tie_fraction=0.0)
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); "
          f"{cfg.pairs} pairs = {2 * cfg.pairs} preferences, T={horizon}, obs {obs_size}, "
          f"MLP {cfg.hidden_sizes}, batch {cfg.batch_size} pairs, {cfg.epochs} epochs")
    results = []
    for mode in cfg.modes:
        for ens in cfg.ensembles:
            model = RewardModelConfig(hidden_sizes=cfg.hidden_sizes, ensemble=ens,
                                      inputs=cfg.inputs)
            tc = RewardTrainConfig(mode=mode, model=model, batch_size=cfg.batch_size,
                                   max_epochs=cfg.epochs, patience=cfg.epochs)
            r = train_reward_model(data.obs, data.actions, data.traj_ids, data.labels, tc,
                                   hand=NoHand(), log=None)
            m = r.metrics
            results.append({
                "mode": mode, "ensemble": ens, "epochs": m["epochs_run"],
                "compile_s": m["first_epoch_seconds"] - m["epoch_seconds"],
                "epoch_s": m["epoch_seconds"], "total_s": m["train_seconds"],
                "val_accuracy": m["val_accuracy"]})
    print_table(
        ["mode", "ensemble", "epochs", "compile s", "s / epoch", "total s", "val acc"],
        [[r["mode"], r["ensemble"], r["epochs"], f"{r['compile_s']:.2f}", f"{r['epoch_s']:.3f}",
          f"{r['total_s']:.1f}", f"{r['val_accuracy']:.3f}"] for r in results])
    return results


@dataclasses.dataclass(frozen=True)
class NoHand:
    """A zero hand-coded reward: synthetic data has no cup, and timing needs no env."""

    def init_params(self) -> dict[str, Any]:
        return {}

    def __call__(self, params: Any, ctx: Any) -> tuple[Any, dict[str, Any]]:
        return 0.0 * ctx.obs[..., 0], {}


def run_accuracy(cfg: BenchConfig) -> list[dict[str, Any]]:
    """The paper's two models (and Bradley-Terry) on a dataset, labelled by the pool."""
    from train.dataset import load_dataset
    from train.pairs import random_pairs
    from train.raters import default_pool, expected_agreement, label_pairs, score_dataset
    from train.reward import hand_step_stats, pair_table

    ds = load_dataset(cfg.dataset)
    n_train = max(cfg.sizes)
    need = 2 * (n_train + cfg.test_pairs)
    if ds.n < need:
        raise ConfigError(f"{cfg.dataset} has {ds.n} trajectories; {n_train} training and "
                          f"{cfg.test_pairs} test pairs need {need}")
    pairs = random_pairs(ds.ids, n_train + cfg.test_pairs, seed=cfg.pair_seed)
    dt = float(ds.manifest.get("env_config", {}).get("control_dt", 0.1))
    pool = default_pool(dt)
    scores = score_dataset(ds)
    labels = label_pairs(scores, pairs, pool, seed=cfg.label_seed)
    by_pair: dict[str, list[Any]] = {}
    for lab in labels:
        by_pair.setdefault(lab.pair_id, []).append(lab)
    test_pairs = pairs[n_train:]
    test_labels = [lab for p in test_pairs for lab in by_pair[p.pair_id]]
    test_ids = sorted({t for p in test_pairs for t in (p.a, p.b)})
    test = ds.subset(test_ids)
    test_table = pair_table(test_labels, test.ids)
    by_id = scores.by_id()
    oracle = np.asarray([by_id[t] for t in test.ids])
    ceiling_test = _oracle(test_table, oracle)
    traj_ceiling = _traj_oracle(test_table, oracle)
    expected = expected_agreement(scores, test_pairs, pool)["ceiling"]
    hand_stats = hand_step_stats(ds.arrays)
    print(f"dataset {cfg.dataset}: {ds.n} trajectories, T={ds.horizon}, obs "
          f"{ds.arrays['obs'].shape[-1]}; test: {len(test_pairs)} pairs, "
          f"{int(test_table.strict.sum())} strict labels; raters' ceiling on them "
          f"{ceiling_test:.3f} (pool expectation {expected:.3f}); per-trajectory ceiling "
          f"{traj_ceiling:.3f}")
    results = []
    variants = [(m, x) for m in cfg.modes for x in cfg.sparsities]  # (mode, input_sparsity)
    for n in cfg.sizes:
        for seed in range(cfg.seeds):
            # Seed 0 trains on the first n pairs; other seeds on another random n of the
            # training pool, so small-data rows also vary which pairs were labelled.
            pick = (np.arange(n) if seed == 0
                    else np.sort(np.random.default_rng([seed, n]).permutation(n_train)[:n]))
            tr_pairs = [pairs[i] for i in pick]
            tr_labels = [lab for p in tr_pairs for lab in by_pair[p.pair_id]]
            tr = ds.subset(sorted({t for p in tr_pairs for t in (p.a, p.b)}))
            tr_oracle = np.asarray([by_id[t] for t in tr.ids])
            for mode, lam in variants:
                for ens in cfg.ensembles:
                    model = RewardModelConfig(hidden_sizes=cfg.hidden_sizes, ensemble=ens,
                                              inputs=cfg.inputs)
                    tc = RewardTrainConfig(mode=mode, model=model, seed=seed,
                                           batch_size=cfg.batch_size, input_sparsity=lam)
                    t0 = time.perf_counter()
                    r = train_reward_model(tr.arrays["obs"], tr.arrays["actions"], tr.ids,
                                           tr_labels, tc, hand=NoHand(), hand_stats=hand_stats,
                                           oracle_scores=tr_oracle, log=None,
                                           arrays=tr.arrays)
                    ev = evaluate_preferences(r.reward, r.params, test.arrays["obs"],
                                              test.arrays["actions"], test.ids, test_labels,
                                              mode=mode, arrays=test.arrays)
                    m = r.metrics
                    results.append({
                        "pairs": n, "mode": mode, "input_sparsity": lam, "ensemble": ens,
                        "seed": seed, "val_accuracy": m["val_accuracy"], "val_n": m["val_n_strict"],
                        "val_ceiling": m["val_oracle_accuracy"],
                        "test_accuracy": ev["accuracy"], "test_ceiling": ceiling_test,
                        "expected_ceiling": expected, "best_epoch": m["best_epoch"],
                        "seconds": time.perf_counter() - t0,
                        "traj_accuracy": ev.get("traj_accuracy"), "traj_ceiling": traj_ceiling})
                    print(f"  {n} pairs {mode} l1={lam:g} x{ens} seed {seed}: val "
                          f"{m['val_accuracy']:.3f} test {ev['accuracy']:.3f}", flush=True)
    rows = []
    for n in cfg.sizes:
        for mode, lam in variants:
            for ens in cfg.ensembles:
                key = (n, mode, lam, ens)
                rs = [r for r in results
                      if (r["pairs"], r["mode"], r["input_sparsity"], r["ensemble"]) == key]
                va = np.asarray([r["val_accuracy"] for r in rs])
                te = np.asarray([r["test_accuracy"] for r in rs])
                tj = np.asarray([r["traj_accuracy"] for r in rs
                                 if r["traj_accuracy"] is not None], np.float64)
                rows.append([
                    f"{n} ({2 * n} prefs)", mode, f"{lam:g}", ens,
                    f"{PAPER.get(n, float('nan')):.3f}",
                    f"{va.mean():.3f} ± {va.std():.3f}", f"{te.mean():.3f} ± {te.std():.3f}",
                    f"{ceiling_test:.3f}", f"{(te.mean() - 0.5) / (ceiling_test - 0.5):.0%}",
                    f"{tj.mean():.3f} / {traj_ceiling:.3f}" if tj.size else "-"])
    print_table(["training pairs", "mode", "input sparsity", "ens", "paper", "val acc", "test acc",
                 "ceiling", "of the way to ceiling", "per-traj test acc / ceiling"], rows)
    return results


def _traj_oracle(table: Any, scores: np.ndarray) -> float:
    """Per-trajectory ceiling: call a trajectory "preferred" iff its noise-free score is
    above the median, scored against the labels' booleans (the paper's per-trajectory
    view). Below 0.75 even for noise-free labels: the partner is unknown."""
    strict = table.strict
    med = np.median(scores)
    want = table.target[strict] > 0.5
    hits = np.concatenate([(scores[table.left[strict]] > med) == want,
                           (scores[table.right[strict]] > med) == ~want])
    return float(hits.mean())


def _oracle(table: Any, scores: np.ndarray) -> float:
    from train.reward import oracle_accuracy

    value = oracle_accuracy(table, np.arange(len(table)), scores)
    return float("nan") if value is None else value


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, _ = parse_config(argv, {"default": BenchConfig}, default_preset="default")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    out: dict[str, Any] = {"device": jax.devices()[0].device_kind,
                           "config": dataclasses.asdict(cfg)}
    if cfg.time:
        out["timing"] = run_timing(cfg)
    if cfg.dataset:
        try:
            out["accuracy"] = run_accuracy(cfg)
        except ConfigError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
    if cfg.out:
        io.write_json(cfg.out, out)
    return 0


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    sys.exit(main())
