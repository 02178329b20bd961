"""Random pairing of trajectories, as in the paper.

The paper shows people random pairs of trajectories from the dataset, each trajectory
in exactly one pair, so N trajectories give N/2 pairs and every answer produces one
"preferred" and one "not preferred" trajectory (the paper counts 50 pairs as 100
preferences). Disjoint pairs also keep the labels independent: no trajectory's
quality leaks into two comparisons.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from train.dataset import Pair, pair_id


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
