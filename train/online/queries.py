"""Which pairs to ask about: candidate pairs of the current policy's episodes, scored
by the reward ensemble, and the selection rules (uniform, disagreement, entropy).

Every rule sees the same candidates and picks the same number, so the rules differ in
nothing but which pairs they ask about (B-Pref's comparison, Lee et al. 2021):

* ``uniform``: a seeded random choice of the candidates (Christiano et al.'s baseline).
* ``disagreement``: the largest spread of the ensemble members' preference
  probabilities, ``std_m P_m(a > b)`` (Christiano et al. 2017: "the variance of the
  predictors' estimates"; B-Pref's "disagreement").
* ``entropy``: the largest entropy of the ensemble-mean probability,
  ``H(mean_m P_m(a > b))``: pairs the model as a whole finds closest to a coin toss
  (B-Pref's "entropy").

``P_m(a > b) = sigmoid(l_m(a) - l_m(b))`` with ``l_m`` member m's raw trajectory logit
(the quantity its loss was fit on; for the classifier mode the same difference
orders the pair). Ties in a score (an untrained ensemble scores every pair 0) are
broken at random, so a rule with nothing to go on is uniform.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

SELECTIONS = ("uniform", "disagreement", "entropy")


def candidate_pairs(n_episodes: int, n_candidates: int, rng: np.random.Generator
                    ) -> np.ndarray:
    """``[C, 2]`` distinct unordered pairs of ``range(n_episodes)`` (no self-pairs), drawn
    uniformly without replacement; all of them if fewer exist than asked for."""
    if n_episodes < 2:
        raise ValueError(f"need at least 2 episodes to pair, got {n_episodes}")
    i, j = np.triu_indices(n_episodes, k=1)
    pick = rng.permutation(len(i))[:n_candidates]
    return np.stack([i[pick], j[pick]], axis=1)


def pair_probabilities(member_logits: np.ndarray, pairs: np.ndarray) -> np.ndarray:
    """``P_m(left > right)`` ``[M, C]`` from member logits ``[M, N]`` and pairs ``[C, 2]``."""
    logits = np.asarray(member_logits, np.float64)
    diff = logits[:, pairs[:, 0]] - logits[:, pairs[:, 1]]
    return 0.5 * (1.0 + np.tanh(0.5 * diff))  # sigmoid, without overflow


def disagreement(probs: np.ndarray) -> np.ndarray:
    """Std over members of each pair's preference probability: ``[M, C] -> [C]``."""
    return np.asarray(probs, np.float64).std(axis=0)


def entropy(probs: np.ndarray) -> np.ndarray:
    """Binary entropy (nats) of the member-mean probability: ``[M, C] -> [C]``."""
    p = np.clip(np.asarray(probs, np.float64).mean(axis=0), 1e-12, 1.0 - 1e-12)
    return -(p * np.log(p) + (1.0 - p) * np.log(1.0 - p))


SCORES: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "disagreement": disagreement, "entropy": entropy,
}


def select(method: str, probs: np.ndarray, k: int, rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the ``k`` candidates ``method`` asks about (best first) and every
    candidate's score (``uniform``: zeros).

    ``probs`` ``[M, C]`` from `pair_probabilities`. Random tie-breaking: the order
    among equal scores is a seeded permutation.
    """
    if method not in SELECTIONS:
        raise ValueError(f"unknown selection {method!r} (known: {', '.join(SELECTIONS)})")
    n = probs.shape[1]
    score = np.zeros(n) if method == "uniform" else SCORES[method](probs)
    order = np.lexsort((rng.permutation(n), -score))  # by score, then the random key
    return order[:min(k, n)], score


def pairs_in_round(round_index: int, per_round: int, decay: float, budget_left: int) -> int:
    """Pairs asked in round ``round_index`` (0-based): ``round(per_round / (1 + decay *
    round_index))``, at least 1, never past the budget left. ``decay=0`` is a constant
    rate; ``decay > 0`` asks more while the policy (and so the reward's blind spots)
    changes fast, as Christiano et al. lowered their rate over training."""
    want = max(1, int(round(per_round / (1.0 + decay * round_index))))
    return max(0, min(want, budget_left))


def summary(score: np.ndarray, chosen: np.ndarray) -> dict[str, Any]:
    """What a round's choice looked like: the chosen pairs' mean score against all."""
    return {"score_chosen": float(score[chosen].mean()) if len(chosen) else None,
            "score_candidates": float(score.mean()) if len(score) else None}
