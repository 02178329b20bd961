"""The reward model's options on synthetic raters with a known judgement.

    python -m bench.reward_options_bench [--pairs=300] [--seeds=3] [--out=FILE]

Two synthetic raters (`train.reward.synthetic_preferences`): ``mean`` judges a
trajectory by the mean of a hidden per-step score (what the default model assumes);
``last_step`` judges only how it ends, the last step's progress along a hidden direction
(non-Markovian over the steps: no mean of step scores can single out the last one).
Each option (``OPTIONS``: ``RewardModelConfig`` overrides) is trained by Bradley-Terry on
``pairs`` labelled pairs and scored on 300 further pairs of the same trajectories'
generator; the table gives the test pair accuracy, mean +- std over seeds, beside the
raters' noise-free ceiling. A sanity check of what each option can express, not the
choice of defaults (that is the personas benchmark's, on the env's data).
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from bench.reward_model_bench import NoHand
from common import io
from common.cli import ConfigError, parse_config
from models.reward_model import STEP_INPUTS, RewardModelConfig
from train.reward import RewardTrainConfig, synthetic_preferences, train_reward_model

OPTIONS: dict[str, dict[str, Any]] = {
    "mlp_mean (default)": {},
    "mlp_discounted": {"aggregation": "discounted", "gamma": 0.8},
    "mlp_inputs": {"inputs": ("obs", "action", "dobs", "daction", "progress", "last")},
    "segment": {"architecture": "segment"},
}


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Sizes of the synthetic experiment (small enough for a CPU)."""

    pairs: int = 300  # labelled training pairs
    test_pairs: int = 300  # further pairs scored
    horizon: int = 10
    obs_size: int = 6
    beta: float = 8.0  # rater's sharpness (higher: less label noise)
    seeds: int = 3
    judges: tuple[str, ...] = ("mean", "last_step")
    hidden_sizes: tuple[int, ...] = (32, 32)
    learning_rate: float = 3e-3
    max_epochs: int = 60
    patience: int = 30
    out: str = ""  # write the results as JSON here


def run(cfg: BenchConfig) -> list[dict[str, Any]]:
    """One row per (judge, option, seed)."""
    rows = []
    for judge in cfg.judges:
        for seed in range(cfg.seeds):
            d = synthetic_preferences(cfg.pairs + cfg.test_pairs, horizon=cfg.horizon,
                                      obs_size=cfg.obs_size, seed=seed, beta=cfg.beta,
                                      tie_fraction=0.0, judge=judge)
            for name, kw in OPTIONS.items():
                # Synthetic data has observations and actions only.
                model = RewardModelConfig(hidden_sizes=cfg.hidden_sizes, ensemble=1,
                                          **{"inputs": STEP_INPUTS, **kw})
                tc = RewardTrainConfig(mode="bradley_terry", model=model,
                                       learning_rate=cfg.learning_rate,
                                       max_epochs=cfg.max_epochs, patience=cfg.patience)
                r = train_reward_model(d.obs, d.actions, d.traj_ids, d.labels[:cfg.pairs], tc,
                                       hand=NoHand(), test_labels=d.labels[cfg.pairs:],
                                       oracle_scores=d.true_return, log=None)
                m = r.metrics
                rows.append({"judge": judge, "option": name, "seed": seed,
                             "test_accuracy": m["test_accuracy"],
                             "test_ceiling": m["test_oracle_accuracy"],
                             "best_epoch": m["best_epoch"], "train_s": m["train_seconds"]})
                print(f"{judge:9s} seed {seed} {name:20s} test {m['test_accuracy']:.3f} "
                      f"(ceiling {m['test_oracle_accuracy']:.3f})", flush=True)
    return rows


def summary(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Mean and std over seeds per (judge, option)."""
    out = []
    for judge in dict.fromkeys(r["judge"] for r in rows):
        for name in OPTIONS:
            acc = [r["test_accuracy"] for r in rows if r["judge"] == judge
                   and r["option"] == name]
            ceil = [r["test_ceiling"] for r in rows if r["judge"] == judge
                    and r["option"] == name]
            out.append({"judge": judge, "option": name, "test_mean": float(np.mean(acc)),
                        "test_std": float(np.std(acc)), "ceiling": float(np.mean(ceil)),
                        "per_seed": acc})
    print("| judge | option | test accuracy | per seed | ceiling |")
    print("|---|---|---|---|---|")
    for s in out:
        print(f"| {s['judge']} | {s['option']} | {s['test_mean']:.3f} ± {s['test_std']:.3f} | "
              f"{', '.join(f'{a:.3f}' for a in s['per_seed'])} | {s['ceiling']:.3f} |")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        cfg, _ = parse_config(argv, {"default": BenchConfig}, default_preset="default")
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), "
          f"jax {jax.__version__}")
    rows = run(cfg)
    result = {"device": jax.devices()[0].device_kind, "jax": jax.__version__,
              "config": dataclasses.asdict(cfg), "options": OPTIONS, "rows": rows,
              "summary": summary(rows)}
    if cfg.out:
        io.write_json(cfg.out, result)
    return 0


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    sys.exit(main())
