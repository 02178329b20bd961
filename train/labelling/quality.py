"""Quality control for a crowd: gold items with known answers, agreement, and the rule
that drops careless labellers before training.

``<dataset>/gold.json`` (written by ``python -m train.labelling gold`` from an expert's
label file, or by hand)::

    {"pairs": {"p00003": "t00007", ...},     # pair id -> the better trajectory
     "ratings": {"t00011": [1, 2], ...}}     # trajectory id -> the ratings that pass

Gold pairs are ordinary pairs of ``pairs.json``, so every labeller meets them in their
queue; gold ratings are the attention check of the ratings page (an obviously broken or
obviously perfect video).  `quality_report` gives per labeller the agreement with gold
and with the other labellers; `careless` is the documented rule (docs/LABELLING.md): a
labeller who answered at least ``min_gold`` gold items and agreed with fewer than
``min_agreement`` of them is dropped from the export, their own files untouched.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import io
from train import labels as L

GOLD_FILE = "gold.json"
MIN_GOLD = 3
MIN_AGREEMENT = 0.75


def load_gold(dataset_root: str | Path) -> dict[str, dict[str, Any]]:
    path = Path(dataset_root) / GOLD_FILE
    if not path.exists():
        return {"pairs": {}, "ratings": {}}
    try:
        data = json.loads(path.read_text())
        pairs = {str(k): str(v) for k, v in data.get("pairs", {}).items()}
        ratings = {str(k): (int(v[0]), int(v[1])) for k, v in data.get("ratings", {}).items()}
    except (ValueError, TypeError, IndexError, AttributeError) as e:
        raise ValueError(f"{path} is not a gold file ({e}); see docs/LABELLING.md") from None
    return {"pairs": pairs, "ratings": ratings}


def gold_from_labels(labels: Sequence[L.PreferenceLabel]) -> dict[str, str]:
    """An expert's clear answers (not ties or skips, latest per pair) as gold pairs."""
    out = {}
    for lab in L.latest_per_pair(list(labels)):
        if lab.label in ("left", "right"):
            out[lab.pair_id] = lab.left if lab.label == "left" else lab.right
    return out


def write_gold(dataset_root: str | Path, pairs: dict[str, str],
               ratings: dict[str, tuple[int, int]] | None = None) -> Path:
    return io.write_json(Path(dataset_root) / GOLD_FILE,
                         {"pairs": pairs, "ratings": {k: list(v) for k, v in
                                                      (ratings or {}).items()}})


def _choice(lab: L.PreferenceLabel) -> str | None:
    """The trajectory a label prefers (None for a tie or a skip)."""
    return lab.left if lab.label == "left" else lab.right if lab.label == "right" else None


def quality_report(prefs: Sequence[L.PreferenceLabel], ratings: Sequence[L.Rating],
                   gold: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per labeller: answers, gold answered and agreed (pairs: a tie on a gold pair is a
    miss, a skip is not counted; ratings: inside the gold range), and agreement with the
    other labellers' majority on the non-gold pairs they share."""
    latest = L.latest_per_pair(list(prefs))
    by_pair: dict[str, dict[str, str]] = defaultdict(dict)
    for lab in latest:
        if lab.label != "skip":
            by_pair[lab.pair_id][lab.labeller] = _choice(lab) or "tie"
    report: dict[str, dict[str, Any]] = defaultdict(lambda: {
        "answers": 0, "gold_pairs": 0, "gold_pairs_agreed": 0, "gold_ratings": 0,
        "gold_ratings_agreed": 0, "peer_pairs": 0, "peer_agreed": 0})
    for lab in latest:
        r = report[lab.labeller]
        r["answers"] += 1
        if lab.pair_id in gold["pairs"] and lab.label != "skip":
            r["gold_pairs"] += 1
            r["gold_pairs_agreed"] += int(_choice(lab) == gold["pairs"][lab.pair_id])
    for pair_id, answers in by_pair.items():
        if pair_id in gold["pairs"]:
            continue
        for who, mine in answers.items():
            others = Counter(v for k, v in answers.items() if k != who)
            if not others:
                continue
            (top, n), *rest = others.most_common()
            if rest and rest[0][1] == n:
                continue  # the others are split: no majority to agree with
            report[who]["peer_pairs"] += 1
            report[who]["peer_agreed"] += int(mine == top)
    last: dict[tuple[str, str], L.Rating] = {}
    for rt in ratings:
        last[(rt.labeller, rt.traj_id)] = rt
    for (who, traj), rt in last.items():
        r = report[who]
        r["answers"] += 1
        if traj in gold["ratings"]:
            lo, hi = gold["ratings"][traj]
            r["gold_ratings"] += 1
            r["gold_ratings_agreed"] += int(lo <= rt.rating <= hi)
    for r in report.values():
        for kind in ("gold_pairs", "gold_ratings"):
            r[f"{kind}_agreement"] = r[f"{kind}_agreed"] / r[kind] if r[kind] else None
        r["peer_agreement"] = r["peer_agreed"] / r["peer_pairs"] if r["peer_pairs"] else None
    return dict(report)


def careless(report: dict[str, dict[str, Any]], min_gold: int = MIN_GOLD,
             min_agreement: float = MIN_AGREEMENT) -> dict[str, str]:
    """labeller -> why they are dropped (the rule of the module docstring)."""
    out = {}
    for who, r in sorted(report.items()):
        for kind, what in (("gold_pairs", "gold pairs"), ("gold_ratings", "attention checks")):
            if r[kind] >= min_gold and r[f"{kind}_agreement"] < min_agreement:
                out[who] = (f"agreed with {r[f'{kind}_agreed']} of {r[kind]} {what} "
                            f"(< {min_agreement:.0%})")
    return out
