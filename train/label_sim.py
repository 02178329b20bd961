"""Label a dataset's pairs with simulated raters (the stand-in for Mechanical Turk).

    python -m train.label_sim --dataset=datasets/pref500 --n_pairs=500
    python -m train.label_sim --dataset=datasets/pref50 --n_pairs=50 --labels_per_pair=3
    python -m train.label_sim --dataset=datasets/pref50 --n_pairs=50 \
        --pool=train/pools/reweighted.json    # or --pool=bpref, --score_file=w.json

1. Loads and validates the dataset.
2. Uses its ``pairs.json``, or makes one (random disjoint pairs of all trajectories,
   seeded by ``--pair_seed``) if there is none; the first ``n_pairs`` pairs are labelled.
3. Scores every trajectory with the hidden "what people prefer" model and lets the
   rater pool answer (train.raters; docs/RATERS.md).
4. Writes ``labels/sim_s<seed>.jsonl`` (the same records people's answers produce) and
   the simulation's ground truth under ``eval/`` — scores and the pool's agreement
   ceiling — which training code must never read.
"""

from __future__ import annotations

import dataclasses
import sys
from collections import Counter
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common import io
from common.cli import ConfigError, parse_config, to_dict
from train.dataset import DatasetError, load_dataset, load_pairs, save_pairs
from train.labels import append_records, read_labels
from train.pairs import random_pairs
from train.raters import (
    NAMED_POOLS,
    POOL_DIR,
    ScoreConfig,
    expected_agreement,
    label_agreement,
    label_pairs,
    load_score,
    pool_file,
    pool_to_json,
    resolve_pool,
    score_dataset,
)


@dataclasses.dataclass(frozen=True)
class LabelSimConfig:
    """Which dataset, how many pairs, which raters, which seed."""

    dataset: str = "datasets/pref500"
    n_pairs: int = 500
    seed: int = 0               # rater assignment and answer noise
    pair_seed: int = 0          # the pairing, if pairs.json has to be made
    labels_per_pair: int = 1    # distinct raters per pair (the paper: one worker per pair)
    # "default", "bpref" (one rater per B-Pref teacher), "oracle", a file of
    # train/pools/ by its stem ("reweighted"), or a JSON pool file: a list of
    # RaterParams, or {"score": {ScoreConfig fields}, "raters": [...] | "default"}
    pool: str = "default"
    score_file: str = ""        # JSON of ScoreConfig fields; replaces --score.* when set
    out: str = ""               # label file; default <dataset>/labels/sim_s<seed>.jsonl
    overwrite: bool = False
    skip_existing: bool = False # an existing label file is kept (nothing relabelled)
    score: ScoreConfig = ScoreConfig()

    def __post_init__(self) -> None:
        if self.n_pairs < 1 or self.labels_per_pair < 1:
            raise ConfigError("n_pairs and labels_per_pair must be >= 1")
        if self.score_file and not Path(self.score_file).is_file():
            raise ConfigError(f"--score_file={self.score_file}: no such file")
        if self.pool not in NAMED_POOLS and pool_file(self.pool) is None:
            raise ConfigError(f"--pool={self.pool}: no such pool ({', '.join(NAMED_POOLS)}, "
                              f"a file of {POOL_DIR} by its stem, or a JSON file)")


PRESETS: dict[str, Callable[[], LabelSimConfig]] = {
    "cpu": LabelSimConfig,   # labelling costs no compute: the presets are the same
    "gpu": LabelSimConfig,
}


def pool_and_score(cfg: LabelSimConfig, control_dt: float
                   ) -> tuple[tuple[Any, ...], ScoreConfig]:
    """The raters and the score they judge by: ``--score_file`` if given, else the pool
    file's own score weights, else ``--score.*``. Both a score file and a pool file
    with its own score is ambiguous and refused."""
    try:
        pool, pool_score = resolve_pool(cfg.pool, control_dt)
        file_score = load_score(cfg.score_file) if cfg.score_file else None
    except (OSError, ValueError, TypeError) as e:
        raise ConfigError(str(e)) from None
    if pool_score is not None and file_score is not None:
        raise ConfigError(f"--pool={cfg.pool} carries its own score weights; leave "
                          "--score_file out (or use a pool file without 'score')")
    return pool, file_score or pool_score or cfg.score


def run(cfg: LabelSimConfig, log: Callable[[str], None] = print) -> dict[str, Any]:
    """Label the dataset as configured; returns the summary that is also saved."""
    root = Path(cfg.dataset)
    out = Path(cfg.out) if cfg.out else root / "labels" / f"sim_s{cfg.seed}.jsonl"
    if out.exists() and cfg.skip_existing and not cfg.overwrite:
        log(f"label_sim: {out} exists; kept (--skip_existing)")
        return {"label_file": str(out), "skipped": True}
    ds = load_dataset(root)
    if (root / "pairs.json").exists():
        pairs = load_pairs(root)
    else:
        pairs = random_pairs(ds.ids, seed=cfg.pair_seed)
        save_pairs(root, pairs, meta={"seed": cfg.pair_seed, "method": "random disjoint"})
        log(f"label_sim: made {len(pairs)} random pairs -> {root / 'pairs.json'}")
    if cfg.n_pairs > len(pairs):
        raise ConfigError(f"--n_pairs={cfg.n_pairs} but {root / 'pairs.json'} has only "
                          f"{len(pairs)} pairs ({ds.n} trajectories); collect at least "
                          f"{2 * cfg.n_pairs} trajectories")
    pairs = pairs[: cfg.n_pairs]
    dt = float(ds.manifest["env_config"].get("control_dt", cfg.score.control_dt))
    pool, score = pool_and_score(cfg, dt)
    scores = score_dataset(ds, score)
    labels = label_pairs(scores, pairs, pool, seed=cfg.seed, labels_per_pair=cfg.labels_per_pair)

    if out.exists() and not cfg.overwrite:
        raise ConfigError(f"{out} exists; pass --overwrite=true to replace it (or --seed=...)")
    def write(tmp: Path) -> None:
        append_records(tmp, labels)
        read_labels(tmp)  # what was written reads back

    io.atomic_write(out, write)

    counts = Counter(lab.label for lab in labels)
    ceiling = expected_agreement(scores, pairs, pool)
    summary = {
        "dataset": str(root), "label_file": str(out), "n_pairs": len(pairs),
        "n_labels": len(labels), "preferences_paper_count": 2 * len(pairs),
        "counts": dict(counts), "agreement_ceiling": ceiling["ceiling"],
        "empirical_agreement": label_agreement(labels, scores),
        "per_rater": ceiling["per_rater"], "pool": pool_to_json(pool),
        "score": to_dict(score),
        "config": to_dict(cfg),
    }
    eval_dir = root / "eval"
    io.write_json(eval_dir / f"sim_agreement_s{cfg.seed}.json", summary)
    io.write_json(eval_dir / "rater_scores.json", {
        "note": "simulation ground truth: for evaluation only, never for training",
        "score_config": to_dict(score), "scores": scores.by_id(),
        "terms": {k: {t: float(x) for t, x in zip(scores.ids, v, strict=True)}
                  for k, v in scores.terms.items()}})
    log(f"label_sim: {len(labels)} labels for {len(pairs)} pairs -> {out}")
    log(f"  answers: {dict(counts)}; pool agreement ceiling (expected) "
        f"{ceiling['ceiling']:.3f}, on these labels "
        f"{summary['empirical_agreement']['agreement']:.3f}")
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    try:
        cfg, _ = parse_config(sys.argv[1:] if argv is None else argv, PRESETS)
        run(cfg)
    except (ConfigError, DatasetError, ValueError) as e:
        print(f"train.label_sim: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.label_sim", (FileNotFoundError,))
