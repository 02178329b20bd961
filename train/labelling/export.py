"""``export``: every person's answers merged into the files the reward model reads."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import io
from common.cli import ConfigError
from train import labels as L
from train.labelling import quality as Q
from train.labelling.config import ExportConfig
from train.labelling.dataset import load_label_dataset
from train.labelling.store import PEOPLE_DIR, LabelStore


class ExportError(ValueError):
    """Labels that cannot be exported as they stand (wrong dataset, bad destination)."""


def _refuse_inside(out: Path, store: LabelStore, dataset_root: Path) -> None:
    """Not into a folder that is read as labels: the store's (each answer would count
    twice) nor the simulated raters' (people's and simulated labels would mix)."""
    parent = out.resolve().parent
    for folder in (store.root / "labels", store.root / "ratings", dataset_root / "labels",
                   dataset_root / "ratings"):
        if parent == folder.resolve():
            raise ExportError(f"--out {out} is inside {folder}, which is read as labels "
                              "(answers would count twice or mix with the simulated "
                              "raters'); write it elsewhere")


def _latest_ratings(ratings: Sequence[L.Rating]) -> list[L.Rating]:
    last: dict[tuple[str, str], int] = {}
    for i, r in enumerate(ratings):
        last[(r.traj_id, r.labeller)] = i
    return [ratings[i] for i in sorted(last.values())]


def export_labels(config: ExportConfig) -> dict[str, int]:
    """Merge every person's answers into the files the reward model reads.

    Each record is checked against the dataset (a pair that is not in it, or sides that
    are not its trajectories, means the wrong ``--dataset``). By default only the latest
    answer per labeller and item is kept, as ``train.labels.latest_per_pair`` does. The
    output is re-read with ``train.labels`` before this returns.
    """
    if not config.dataset:
        raise ConfigError("--dataset=datasets/NAME is required")
    if not config.out and not config.ratings_out:
        raise ConfigError("give --out=FILE.jsonl (preferences) and/or --ratings_out=FILE.jsonl")
    ds = load_label_dataset(config.dataset, mode=None)
    store = LabelStore(config.store or ds.root / PEOPLE_DIR)
    counts: dict[str, Any] = {}
    for given in (config.out, config.ratings_out):
        if given:
            _refuse_inside(Path(given), store, ds.root)
    prefs: list[L.PreferenceLabel] = []
    for f in store.human_files("preference"):
        for lab in L.read_labels(f):
            pair = ds.pair(lab.pair_id)
            if pair is None or {lab.left, lab.right} != {pair.a, pair.b}:
                raise ExportError(f"{f}: {lab.pair_id} ({lab.left}/{lab.right}) is not a "
                                  f"pair of {ds.root}; wrong --dataset?")
            prefs.append(lab)
    ratings: list[L.Rating] = []
    for f in store.human_files("rating"):
        for r in L.read_ratings(f):
            if not ds.has_traj(r.traj_id):
                raise ExportError(f"{f}: {r.traj_id} is not a trajectory of {ds.root}; "
                                  f"wrong --dataset?")
            ratings.append(r)
    try:
        gold = Q.load_gold(ds.root)
    except ValueError as e:
        raise ExportError(str(e)) from None
    report = Q.quality_report(prefs, ratings, gold)
    dropped = (Q.careless(report, config.min_gold, config.min_agreement)
               if config.drop_careless else {})
    prefs = [p for p in prefs if p.labeller not in dropped]
    ratings = [r for r in ratings if r.labeller not in dropped]
    quality = Path(config.out or config.ratings_out).with_suffix(".quality.json")
    io.write_json(quality, {"gold_pairs": len(gold["pairs"]),
                            "gold_ratings": len(gold["ratings"]),
                            "rule": {"min_gold": config.min_gold,
                                     "min_agreement": config.min_agreement,
                                     "applied": config.drop_careless},
                            "dropped": dropped, "labellers": report})
    counts["quality"] = str(quality)
    counts["dropped"] = dropped
    if config.out:
        out = Path(config.out)
        if not config.all_answers:
            prefs = L.latest_per_pair(prefs)
        io.write_jsonl(out, [r.to_json() for r in prefs], sort_keys=False)
        if len(L.read_labels(out)) != len(prefs):
            raise ExportError(f"{out}: read back a different number of labels")
        counts["preferences"] = len(prefs)
        counts["preference_labellers"] = len({p.labeller for p in prefs})
    if config.ratings_out:
        rout = Path(config.ratings_out)
        if not config.all_answers:
            ratings = _latest_ratings(ratings)
        io.write_jsonl(rout, [r.to_json() for r in ratings], sort_keys=False)
        if len(L.read_ratings(rout)) != len(ratings):
            raise ExportError(f"{rout}: read back a different number of ratings")
        counts["ratings"] = len(ratings)
        counts["rating_labellers"] = len({r.labeller for r in ratings})
    return counts
