"""Labels -> pairs: the table of labelled pairs of a dataset's trajectories, the seeded
split by pair (one train/validation split, or cross-validation folds) and each
member's rows, the checks on the arrays, the hand-coded reward's per-step statistics
and synthetic preferences with a known hidden score."""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence

import numpy as np

from common import io
from models.reward_model import LearnedReward, RewardModelError
from train.labels import PreferenceLabel, latest_per_pair
from train.reward.config import RewardTrainConfig

# ----------------------------------------------------------------------------- labels -> pairs


@dataclasses.dataclass(frozen=True)
class PairTable:
    """Labelled pairs as index arrays into the trajectory axis (host numpy).

    ``target`` is P(left preferred): 1, 0, or 0.5 (an included tie). One row per kept
    answer; several raters of one pair give several rows with the same ``pair_ids``.
    """

    left: np.ndarray  # int32 [P]
    right: np.ndarray  # int32 [P]
    target: np.ndarray  # float32 [P]
    pair_ids: tuple[str, ...]
    counts: Mapping[str, int]  # answered / skipped / ties / ties_dropped / used

    def __len__(self) -> int:
        return len(self.target)

    @property
    def strict(self) -> np.ndarray:
        """Mask of rows with a strict answer (left or right)."""
        return self.target != 0.5

    def take(self, rows: np.ndarray) -> PairTable:
        rows = np.asarray(rows, np.int64)
        return PairTable(self.left[rows], self.right[rows], self.target[rows],
                         tuple(self.pair_ids[i] for i in rows), self.counts)


def pair_table(labels: Sequence[PreferenceLabel], traj_ids: Sequence[str],
               include_ties: bool = False, what: str = "labels",
               require_strict: bool = True) -> PairTable:
    """Turn label records into index arrays, refusing labels that cannot be used.

    Raises :class:`RewardModelError` when labels name trajectories the dataset lacks
    (a ``--labels`` for another dataset), or when no strict answer is left (only ties
    or skips: nothing to learn a preference from).
    """
    index = {t: i for i, t in enumerate(traj_ids)}
    labels = latest_per_pair(list(labels))
    missing = [(lab.pair_id, t) for lab in labels for t in (lab.left, lab.right)
               if t not in index]
    if missing:
        ids = sorted({t for _, t in missing})
        raise RewardModelError(
            f"{what} refer to {len(ids)} trajectories that are not in the dataset (e.g. "
            f"{missing[0][1]} in pair {missing[0][0]}; all: {', '.join(ids[:10])}"
            f"{' ...' if len(ids) > 10 else ''}); are these labels for another dataset?")
    answered = [lab for lab in labels if lab.mu is not None]
    ties = [lab for lab in answered if lab.label == "tie"]
    kept = [lab for lab in answered if include_ties or lab.label != "tie"]
    counts = {"records": len(labels), "skipped": len(labels) - len(answered),
              "ties": len(ties), "ties_dropped": 0 if include_ties else len(ties),
              "used": len(kept), "strict": len(answered) - len(ties)}
    if require_strict and counts["strict"] == 0:
        why = (f"all {len(answered)} answered {what} are ties ('indistinguishable')"
               if answered else f"the {len(labels)} {what} have no answered pair (all skips)"
               if labels else f"there are no {what}")
        raise RewardModelError(f"{why}; a preference model needs left/right answers")
    return PairTable(
        left=np.asarray([index[lab.left] for lab in kept], np.int32),
        right=np.asarray([index[lab.right] for lab in kept], np.int32),
        target=np.asarray([lab.mu for lab in kept], np.float32),
        pair_ids=tuple(lab.pair_id for lab in kept), counts=counts)


def split_pairs(table: PairTable, val_fraction: float, seed: int,
                min_pairs: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation rows, split by pair id; both sides get a strict pair.

    Raises :class:`RewardModelError` if there are too few strict pairs to hold any out.
    """
    strict_pairs = sorted({p for p, s in zip(table.pair_ids, table.strict, strict=True) if s})
    need = max(int(min_pairs), 2)
    if len(strict_pairs) < need:
        raise RewardModelError(
            f"only {len(strict_pairs)} labelled pairs with a strict (left/right) answer; need "
            f"at least {need} to split into training and validation (val_fraction="
            f"{val_fraction}); label more pairs")
    groups = sorted(set(table.pair_ids))
    rng = np.random.default_rng(seed)
    # Shuffle strict and tie-only groups separately so the validation side is guaranteed
    # strict pairs to measure accuracy on, and ties are spread proportionally.
    strict_set = set(strict_pairs)
    tie_only = [g for g in groups if g not in strict_set]
    s_perm = [strict_pairs[i] for i in rng.permutation(len(strict_pairs))]
    t_perm = [tie_only[i] for i in rng.permutation(len(tie_only))]
    n_val_s = min(max(1, round(val_fraction * len(s_perm))), len(s_perm) - 1)
    n_val_t = round(val_fraction * len(t_perm))
    val_groups = set(s_perm[:n_val_s]) | set(t_perm[:n_val_t])
    is_val = np.asarray([p in val_groups for p in table.pair_ids])
    return np.flatnonzero(~is_val), np.flatnonzero(is_val)


def fold_pairs(table: PairTable, k: int, seed: int, min_pairs: int = 4) -> np.ndarray:
    """Seeded fold index ``[P]`` in ``0..k-1`` per row, by pair id; every fold has strict pairs.

    Raises :class:`RewardModelError` if there are fewer strict pairs than folds (or than
    ``min_pairs``).
    """
    strict_pairs = sorted({p for p, s in zip(table.pair_ids, table.strict, strict=True) if s})
    need = max(int(min_pairs), int(k), 2)
    if len(strict_pairs) < need:
        raise RewardModelError(
            f"only {len(strict_pairs)} labelled pairs with a strict (left/right) answer; need "
            f"at least {need} for {k}-fold cross-validation; label more pairs")
    strict_set = set(strict_pairs)
    tie_only = sorted(set(table.pair_ids) - strict_set)
    rng = np.random.default_rng(seed)
    order = ([strict_pairs[i] for i in rng.permutation(len(strict_pairs))]
             + [tie_only[i] for i in rng.permutation(len(tie_only))])
    fold_of = {p: i % k for i, p in enumerate(order)}
    return np.asarray([fold_of[p] for p in table.pair_ids], np.int64)


def member_masks(table: PairTable, config: RewardTrainConfig,
                 ensemble: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-member training weights and validation masks, both ``[M, P]``.

    One split: every member validates on the same held-out pairs. Cross-validation
    (``ensemble = k`` members, ``cross_validate``): member m validates on fold m and
    trains on the others, so the ensemble uses every
    label and each label has an out-of-fold prediction. ``bootstrap`` (ensembles only)
    replaces a member's training rows by a resample with replacement (counts as weights).
    """
    if config.folds:
        fold = fold_pairs(table, config.folds, config.seed, config.min_pairs)
        val = np.stack([fold == m for m in range(ensemble)]).astype(np.float32)
        train = 1.0 - val
    else:
        tr, va = split_pairs(table, config.val_fraction, config.seed, config.min_pairs)
        val = np.zeros((ensemble, len(table)), np.float32)
        val[:, va] = 1.0
        train = np.zeros_like(val)
        train[:, tr] = 1.0
    if ensemble > 1 and config.bootstrap:
        rng = np.random.default_rng([config.seed, 0xB007])
        for m in range(ensemble):
            rows = np.flatnonzero(train[m])
            train[m] = 0.0
            train[m, rows] = np.bincount(rng.integers(0, len(rows), len(rows)),
                                         minlength=len(rows))
    return train.astype(np.float32), val


# ----------------------------------------------------------------------------- input checks


def _check_arrays(obs: np.ndarray, actions: np.ndarray, traj_ids: Sequence[str]) -> None:
    if obs.ndim != 3 or actions.ndim != 3:
        raise RewardModelError(
            f"expected obs [N, T+1, D] and actions [N, T, A], got {obs.shape} and "
            f"{actions.shape}")
    n, t1, _ = obs.shape
    if actions.shape[0] != n or actions.shape[1] != t1 - 1:
        raise RewardModelError(
            f"obs {obs.shape} and actions {actions.shape} disagree: want obs [N, T+1, D] "
            f"with actions [N, T, A]")
    if len(traj_ids) != n:
        raise RewardModelError(f"{len(traj_ids)} trajectory ids for {n} trajectories")


def _check_obs_size(reward: LearnedReward, obs_size: int | None, what: str) -> None:
    if obs_size is not None and int(obs_size) != reward.obs_size:
        raise RewardModelError(
            f"the reward model was trained on observations of size {reward.obs_size}, but "
            f"{what} has observations of size {obs_size}; retrain it on data from this env")


# ----------------------------------------------------------------------------- hand reward stats


def hand_step_stats(arrays: Mapping[str, np.ndarray]) -> tuple[float, float] | None:
    """Mean/std over all steps of the hand-coded reward's total, from ``reward_*`` arrays.

    The total is the sum of the stored terms (``HandCodedReward`` returns exactly that),
    excluding ``reward_learned``/``reward_hand`` written by a learned-reward rollout, where
    ``reward_hand`` is the total itself. None when the dataset stores no terms.
    """
    if "reward_hand" in arrays:
        total = np.asarray(arrays["reward_hand"], np.float64)
    else:
        terms = [np.asarray(v, np.float64) for k, v in arrays.items()
                 if k.startswith("reward_") and k not in ("reward_learned", "reward_hand")]
        if not terms:
            return None
        total = np.sum(terms, axis=0)
    total = total[np.isfinite(total)]
    if total.size == 0:
        return None
    return float(total.mean()), float(max(total.std(), 1e-6))


# ----------------------------------------------------------------------------- synthetic data


@dataclasses.dataclass(frozen=True)
class SyntheticPreferences:
    """Trajectories with a known hidden per-step score and Bradley-Terry-noisy labels."""

    obs: np.ndarray  # [N, T+1, D]
    actions: np.ndarray  # [N, T, A]
    traj_ids: tuple[str, ...]
    labels: tuple[PreferenceLabel, ...]
    true_return: np.ndarray  # [N] the hidden score the rater judged


def synthetic_preferences(n_pairs: int, horizon: int = 20, obs_size: int = 8,
                          action_size: int = 6, seed: int = 0, beta: float = 4.0,
                          tie_fraction: float = 0.1, skip_fraction: float = 0.0,
                          first_id: int = 0, judge: str = "mean") -> SyntheticPreferences:
    """``2 n_pairs`` random trajectories in disjoint random pairs, labelled by a noisy rater.

    Dynamics: ``o' = 0.9 o + 0.3 B a + noise``. Hidden step score (unknown to the model):
    ``h(o, a) = w . tanh(o) + 0.5 (v . o) a_0 - 0.2 |a|^2`` (nonlinear in the state,
    interacting with the action). The rater prefers left with probability
    ``sigmoid(beta * dH / std(dH))`` where H is the trajectory's mean score
    (``judge='mean'``) or, a judgement of only how it ends that no average of the steps
    can express, the last step's progress along the hidden direction ``w . (o_T -
    o_{T-1})`` (``judge='last_step'``). The rater answers tie
    for the ``tie_fraction`` closest pairs, and skips ``skip_fraction`` of pairs.
    """

    rng = np.random.default_rng(seed)
    n = 2 * n_pairs
    w = rng.normal(size=obs_size)
    v = rng.normal(size=obs_size) / np.sqrt(obs_size)
    b = rng.normal(size=(action_size, obs_size)) / np.sqrt(action_size)
    bias = rng.normal(0.0, 0.5, size=(n, action_size))  # each trajectory has a "style"
    obs = np.zeros((n, horizon + 1, obs_size))
    obs[:, 0] = rng.normal(size=(n, obs_size))
    actions = np.clip(bias[:, None] + rng.normal(0.0, 0.5, (n, horizon, action_size)), -1, 1)
    for t in range(horizon):
        obs[:, t + 1] = (0.9 * obs[:, t] + 0.3 * actions[:, t] @ b
                         + rng.normal(0, 0.1, (n, obs_size)))
    o = obs[:, :horizon]
    if judge not in ("mean", "last_step"):
        raise ValueError(f"judge must be 'mean' or 'last_step', got {judge!r}")
    h = np.tanh(o) @ w + 0.5 * (o @ v) * actions[..., 0] - 0.2 * np.square(actions).sum(-1)
    ret = h.mean(axis=1) if judge == "mean" else (obs[:, -1] - obs[:, -2]) @ w
    ids = tuple(f"t{first_id + i:05d}" for i in range(n))
    order = rng.permutation(n)
    left, right = order[:n_pairs], order[n_pairs:]
    dh = ret[left] - ret[right]
    scale = dh.std() + 1e-9
    p_left = 1.0 / (1.0 + np.exp(-beta * dh / scale))
    choice = np.where(rng.random(n_pairs) < p_left, "left", "right").astype(object)
    if tie_fraction > 0:
        choice[np.abs(dh) <= np.quantile(np.abs(dh), tie_fraction)] = "tie"
    choice[rng.random(n_pairs) < skip_fraction] = "skip"
    stamp = io.iso_ms()
    labels = tuple(
        PreferenceLabel(pair_id=f"p{first_id // 2 + i:05d}", left=ids[left[i]],
                        right=ids[right[i]], label=str(choice[i]), labeller="sim:synthetic",
                        source="sim", answered_at=stamp)
        for i in range(n_pairs))
    return SyntheticPreferences(obs=obs.astype(np.float32), actions=actions.astype(np.float32),
                                traj_ids=ids, labels=labels, true_return=ret)
