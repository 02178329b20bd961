"""The command line, ``python -m train.reward --dataset=... --out=...`` (`main`)."""

from __future__ import annotations

import sys
from collections.abc import Sequence
from pathlib import Path

from common.cli import ConfigError, parse_config
from models.reward_model import RewardModelError
from train.reward.config import PRESETS
from train.reward.data import hand_step_stats
from train.reward.loop import train_reward_model
from train.reward.model_file import save_reward_model


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.reward --dataset=... --out=...``; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        config, _ = parse_config(argv, PRESETS)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not config.dataset:
        print("error: --dataset=datasets/NAME is required", file=sys.stderr)
        return 2
    from train.dataset import DatasetError, load_dataset, load_pairs
    from train.labels import LabelFormatError, check_against_pairs, latest_per_pair, read_labels

    try:
        ds = load_dataset(config.dataset)
        labels_path = config.labels or str(Path(config.dataset) / "labels")
        if (Path(config.dataset) / "pairs.json").exists():
            pairs = {p.pair_id: (p.a, p.b) for p in load_pairs(config.dataset)}
            check_against_pairs(labels_path, pairs, str(Path(config.dataset) / "pairs.json"))
        labels = read_labels(labels_path)
        test = read_labels(config.test_labels) if config.test_labels else None
        out = config.out or str(Path("runs") / "reward_models" / Path(config.dataset).name)
        result = train_reward_model(
            ds.arrays["obs"], ds.arrays["actions"], ds.ids, labels, config,
            hand_stats=hand_step_stats(ds.arrays), test_labels=test, arrays=ds.arrays)
        path = save_reward_model(out, result)
    except (DatasetError, LabelFormatError, RewardModelError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    m = result.metrics
    print(f"saved {path}")
    c = m.get("labels", {})
    revised = len(labels) - len(latest_per_pair(labels))
    print(f"  labels             {len(labels)} records: {revised} superseded by a later "
          f"answer, {c.get('skipped', 0)} skips, {c.get('ties', 0)} ties"
          f"{' (dropped)' if c.get('ties_dropped') else ''}; {c.get('used', 0)} used")
    if "heldout_accuracy" in m:  # the honest one: pairs no member was fit or stopped on
        lo, hi = m["heldout_accuracy_ci95"]
        print(f"  held-out accuracy  {m['heldout_accuracy']:.4f} (95% CI {lo:.3f}-{hi:.3f}) on "
              f"{m['heldout_n_strict']} pairs no member was fit or early-stopped on")
    else:
        print("  held-out accuracy  none (too few pairs to hold any out; validation below is "
              "optimistic)")
    for k in ("train_accuracy", "val_accuracy", "val_traj_accuracy", "test_accuracy",
              "best_epoch", "epochs_run", "train_seconds"):
        if k in m:
            print(f"  {k:18s} {m[k]:.4f}" if isinstance(m[k], float) else f"  {k:18s} {m[k]}")
    return 0
