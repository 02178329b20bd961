"""Random pairing of trajectories, as in the paper.

    python -m train.pairs --dataset=datasets/NAME [--n_pairs=N] [--seed=0]

writes the dataset's ``pairs.json`` (the pairs a labelling team shows people), without
simulated labels; an existing, different pairing is refused (labels refer to it).

The paper shows people random pairs of trajectories from the dataset, each trajectory
in exactly one pair, so N trajectories give N/2 pairs and every answer produces one
"preferred" and one "not preferred" trajectory (the paper counts 50 pairs as 100
preferences). Disjoint pairs also keep the labels independent: no trajectory's
quality leaks into two comparisons.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Sequence

import numpy as np

from common.cli import ConfigError, parse_config
from train.dataset import DatasetError, Pair, pair_id, read_manifest, save_pairs


def random_pairs(ids: Sequence[str], n_pairs: int | None = None, seed: int = 0) -> list[Pair]:
    """Shuffle ``ids`` (seeded) and pair neighbours; each id appears in at most one pair.

    ``n_pairs`` defaults to ``len(ids) // 2`` (an odd one out is left unpaired).
    Which trajectory is ``a`` and which is ``b`` is random too, so ``a`` carries no
    information. The same ``ids`` and ``seed`` always give the same pairs.
    """
    ids = list(ids)
    if len(set(ids)) != len(ids):
        raise ValueError("trajectory ids must be unique to pair them")
    most = len(ids) // 2
    n_pairs = most if n_pairs is None else n_pairs
    if not 0 <= n_pairs <= most:
        raise ValueError(f"cannot make {n_pairs} disjoint pairs from {len(ids)} trajectories "
                         f"(at most {most}); collect at least {2 * n_pairs}")
    order = np.random.default_rng(seed).permutation(len(ids))
    return [Pair(pair_id(i), ids[order[2 * i]], ids[order[2 * i + 1]]) for i in range(n_pairs)]


@dataclasses.dataclass(frozen=True)
class PairsConfig:
    """Options of ``python -m train.pairs``."""

    dataset: str = ""
    n_pairs: int | None = None  # default: every trajectory in one pair
    seed: int = 0


def main(argv: Sequence[str] | None = None) -> int:
    cfg, _ = parse_config(sys.argv[1:] if argv is None else argv, {"default": PairsConfig},
                          "default")
    if not cfg.dataset:
        raise ConfigError("--dataset=datasets/NAME is required")
    ids = read_manifest(cfg.dataset)["ids"]
    try:
        pairs = random_pairs(ids, cfg.n_pairs, seed=cfg.seed)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    path = save_pairs(cfg.dataset, pairs, meta={"seed": cfg.seed, "method": "random disjoint"})
    print(f"train.pairs: {len(pairs)} pairs of {len(ids)} trajectories -> {path}")
    return 0


if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.pairs", (DatasetError,))
