"""Train the preference reward model; save and load it with orbax.

    python -m train.reward_train --dataset=datasets/NAME [--labels=datasets/NAME/labels]
        --out=runs/.../reward_model [--mode=classifier|bradley_terry] [--ensemble=3]
        [--include_ties=false] [--test_labels=...] [--hidden_sizes=64,64] ...

What it does, and why:

* **Labels -> pairs.** Each labeller's last answer per pair is kept (a person may change
  their mind), skips are dropped, ties ("indistinguishable") are dropped unless
  ``include_ties`` (then their target is 0.5, B-Pref's "equally preferable"). The paper
  dropped them and found that better.
* **Split by pair, seeded.** All answers about one pair go to the same side, so a pair
  labelled by several raters cannot leak from training into validation. With an
  ensemble (default 5 members) the split is cross-validation: member m validates on
  fold m and trains on the rest, so the ensemble uses every label and every label gets
  an out-of-fold prediction (the held-out accuracy is over all labels, not a 20 %
  slice: with the paper's 50 pairs a single split validates on 10 pairs).
* **Whole epochs are one jitted call** (``lax.scan`` over shuffled minibatches of pairs);
  Python only decides early stopping between epochs.
* **Early stopping on validation loss** (per ensemble member, best weights kept),
  decoupled weight decay (``optax.adamw`` on kernels: L2 that does not fight Adam's
  per-parameter scaling), and an optional bootstrap resample per member.
* **Held-out accuracy on pairs**: for each strict held-out pair, is the trajectory with
  the higher logit the one the labeller preferred? (Out-of-fold member with
  cross-validation, the normalised ensemble, i.e. the ordering SAC's return follows,
  with one split; ``test_*`` metrics always use the ensemble.) The classifier mode also
  reports the paper's per-trajectory accuracy (``sigmoid(logit) > 0.5`` vs the boolean).
* **Reward normalisation** (``NormStats``): each member's step score is standardised
  over all steps of the dataset, the member average is then mapped onto the mean/std
  of the hand-coded reward's per-step total over the same steps (when the dataset
  stores it), so SAC's hyperparameters carry over from the baseline.

A checkpoint directory holds ``reward_model.json`` (format version, architecture,
sizes, the training config), ``params/`` (orbax: MLP weights + normalisation stats),
``metrics.json`` (results and the per-epoch curves) and ``accuracy.png`` (the paper's
Fig. 5). :func:`load_reward_model` checks all of it and says what is wrong.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from common import io
from common.cli import ConfigError, parse_config, to_dict
from models.reward_model import (
    LOSSES,
    MODES,
    LearnedReward,
    LearnedRewardParams,
    NormStats,
    RewardFnLike,
    RewardModelConfig,
    RewardModelError,
    aggregate,
    ensemble_trajectory_logit,
    init_mlp,
    input_stats,
    standardise_members,
    trajectory_step_scores,
)
from train.labels import PreferenceLabel, latest_per_pair

Array = jax.Array
# 2: ensemble members, next-observation input and its normaliser (dobs_*).
FORMAT_VERSION = 2
MODEL_JSON = "reward_model.json"
PARAMS_DIR = "params"
METRICS_JSON = "metrics.json"
CURVE_PNG = "accuracy.png"


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class RewardTrainConfig:
    """Everything that made a reward model (saved with it). Paths are for the CLI.

    Architecture fields (``hidden_sizes`` .. ``use_next_obs``) are those of
    :class:`models.reward_model.RewardModelConfig`, flat here so the command line reads
    ``--ensemble=3`` rather than ``--model.ensemble=3``.
    """

    dataset: str = ""
    labels: str = ""  # default: <dataset>/labels
    out: str = ""  # default: runs/reward_models/<dataset name>
    test_labels: str = ""  # optional extra held-out labels, reported as test_*
    mode: str = "classifier"  # classifier (the paper) | bradley_terry (Christiano et al.)
    include_ties: bool = False
    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    aggregation: str = "mean"
    ensemble: int = 5
    input_clip: float = 10.0
    use_next_obs: bool = True
    bootstrap: bool = False  # resample each member's training pairs (Christiano et al.)
    val_fraction: float = 0.2  # used by one shared split (ensemble 1 or cross_validate=false)
    cross_validate: bool = True  # ensemble > 1: member m validates on fold m of `ensemble`
    min_pairs: int = 4  # fewer strict pairs than this cannot be split meaningfully
    seed: int = 0
    learning_rate: float = 1e-3
    weight_decay: float = 1e-2
    batch_size: int = 32  # pairs per minibatch
    max_epochs: int = 300
    patience: int = 30
    match_hand_scale: bool = True  # map the learned reward onto the hand-coded reward's stats

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {self.mode!r}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"--val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("batch_size", "max_epochs", "patience", "min_pairs", "ensemble"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.learning_rate <= 0 or self.weight_decay < 0:
            raise ConfigError("--learning_rate must be > 0 and --weight_decay >= 0")
        try:
            self.model_config()
        except RewardModelError as e:
            raise ConfigError(str(e)) from None

    @property
    def folds(self) -> int:
        """Number of cross-validation folds (0: one shared train/validation split)."""
        return self.ensemble if self.cross_validate and self.ensemble >= 2 else 0

    def model_config(self) -> RewardModelConfig:
        """The architecture part, as stored with the model."""
        return RewardModelConfig(hidden_sizes=tuple(self.hidden_sizes),
                                 activation=self.activation, aggregation=self.aggregation,
                                 ensemble=self.ensemble, input_clip=self.input_clip,
                                 use_next_obs=self.use_next_obs)


PRESETS: dict[str, Callable[[], RewardTrainConfig]] = {
    # The model is tiny either way; the presets differ in how long training may run.
    "cpu": RewardTrainConfig,
    "gpu": lambda: RewardTrainConfig(max_epochs=500, patience=50),
}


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


def member_evaluation(cfg: RewardModelConfig, mode: str, norm: NormStats,
                      member_logits: np.ndarray, table: PairTable, train_w: np.ndarray,
                      val_w: np.ndarray, cv: bool, horizon: int) -> dict[str, Any]:
    """Per-epoch losses and accuracies from raw member logits ``[M, N]``.

    ``member_val_loss [M]`` drives early stopping. Accuracy is on strict rows: with one
    shared split, of the normalised ensemble (what SAC optimises); with folds, each row
    judged by the member that did not train on it (out-of-fold), and training accuracy
    the members' mean on their own training rows.
    """
    li, ri, tg = table.left, table.right, table.target
    loss = np.asarray(LOSSES[mode](jnp.asarray(member_logits[:, li]),
                                   jnp.asarray(member_logits[:, ri]), jnp.asarray(tg)[None]))
    tb = (train_w > 0).astype(np.float64)
    m_train = (tb * loss).sum(1) / np.maximum(tb.sum(1), 1)
    m_val = (val_w * loss).sum(1) / np.maximum(val_w.sum(1), 1)
    strict = table.strict.astype(np.float64)
    out: dict[str, Any] = {"train_loss": float(m_train.mean()), "val_loss": float(m_val.mean()),
                           "member_val_loss": m_val}
    if cv:
        correct = _credit(member_logits[:, li] - member_logits[:, ri], tg > 0.5)
        out["train_accuracy"] = float((tb * correct * strict).sum() / (tb * strict).sum())
        out["val_accuracy"] = float((val_w * correct * strict).sum() / (val_w * strict).sum())
    else:
        ens = np.asarray(ensemble_trajectory_logit(cfg, norm, jnp.asarray(member_logits),
                                                   horizon))
        correct = _credit(ens[li] - ens[ri], tg > 0.5)
        # One shared split: the ensemble is scored on every row some member trains on
        # (with --bootstrap each member samples its own), as the final metrics are.
        tr, va = tb.any(0) * strict, val_w[0] * strict
        out["train_accuracy"] = float((tr * correct).sum() / max(tr.sum(), 1))
        out["val_accuracy"] = float((va * correct).sum() / max(va.sum(), 1))
    return out


def out_of_fold_metrics(mode: str, member_logits: np.ndarray, table: PairTable,
                        val_w: np.ndarray) -> dict[str, Any]:
    """Cross-validated held-out metrics: each row scored by the member of its fold."""
    fold = np.argmax(val_w, axis=0)
    cols = np.arange(len(table))
    ll = member_logits[fold, table.left]
    lr = member_logits[fold, table.right]
    strict = table.strict
    want = table.target[strict] > 0.5
    loss = np.asarray(LOSSES[mode](jnp.asarray(ll), jnp.asarray(lr), jnp.asarray(table.target)))
    out: dict[str, Any] = {
        "loss": float(loss.mean()), "n_pairs": int(len(cols)), "n_strict": int(strict.sum()),
        "accuracy": float(_credit(ll[strict] - lr[strict], want).mean()),
        "member_accuracy": [
            float(_credit(ll[strict & (fold == m)] - lr[strict & (fold == m)],
                          table.target[strict & (fold == m)] > 0.5).mean())
            for m in range(val_w.shape[0])]}
    if mode == "classifier":
        hits = np.concatenate([(ll[strict] > 0) == want, (lr[strict] > 0) == ~want])
        out["traj_accuracy"] = float(hits.mean())
    return out


# ----------------------------------------------------------------------------- jitted pieces


def _trajectory_moments(cfg: RewardModelConfig, mlp: Any, norm: NormStats, obs: Array,
                        actions: Array) -> tuple[Array, Array, Array]:
    """Per member and trajectory: logit, mean step score, mean squared step score [M, N]."""

    def one(xs: tuple[Array, Array]) -> tuple[Array, Array, Array]:
        s = trajectory_step_scores(cfg, mlp, norm, xs[0], xs[1])  # [M, T]
        return aggregate(cfg, s), s.mean(-1), jnp.square(s).mean(-1)

    out = jax.lax.map(one, (obs, actions), batch_size=64)
    return tuple(o.T for o in out)  # type: ignore[return-value]


def _ensemble_moments(cfg: RewardModelConfig, mlp: Any, norm: NormStats, obs: Array,
                      actions: Array) -> tuple[Array, Array]:
    """Mean and mean square, over all steps, of the member-averaged standardised score."""

    def one(xs: tuple[Array, Array]) -> tuple[Array, Array]:
        z = standardise_members(norm, trajectory_step_scores(cfg, mlp, norm, xs[0], xs[1]))
        z = z.mean(0)
        return z.mean(), jnp.square(z).mean()

    m1, m2 = jax.lax.map(one, (obs, actions), batch_size=64)
    return m1.mean(), m2.mean()


def _kernel_mask(params: Any) -> Any:
    """Weight decay on Dense kernels only (biases are not regularised)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params)


def _make_epoch(cfg: RewardModelConfig, mode: str, optimizer: optax.GradientTransformation,
                n_train: int, batch_size: int) -> Callable[..., Any]:
    """One jitted training epoch: shuffle, then ``lax.scan`` over minibatches of pairs."""
    loss_pair = LOSSES[mode]
    batch_size = min(batch_size, n_train)
    n_batches = math.ceil(n_train / batch_size)
    pad = n_batches * batch_size - n_train

    def batch_loss(mlp: Any, norm: NormStats, obs: Array, actions: Array, left: Array,
                   right: Array, target: Array, w: Array) -> Array:
        b = left.shape[0]
        idx = jnp.concatenate([left, right])
        s = trajectory_step_scores(cfg, mlp, norm, obs[idx], actions[idx])  # [M, 2B, T]
        logits = aggregate(cfg, s)
        per = loss_pair(logits[:, :b], logits[:, b:], target[None, :])  # [M, B]
        member = jnp.sum(w * per, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1e-6)
        return jnp.sum(member)  # members are independent: the sum's gradient is each's own

    @jax.jit
    def epoch(mlp: Any, opt_state: Any, key: Array, norm: NormStats, obs: Array,
              actions: Array, left: Array, right: Array, target: Array,
              train_rows: Array, weights: Array) -> tuple[Any, Any, Array]:
        perm = jax.random.permutation(key, train_rows)
        perm = jnp.concatenate([perm, -jnp.ones((pad,), perm.dtype)])
        perm = perm.reshape(n_batches, batch_size)

        def step(carry: tuple[Any, Any], rows: Array) -> tuple[tuple[Any, Any], Array]:
            p, o = carry
            valid = rows >= 0
            r = jnp.where(valid, rows, 0)
            w = weights[:, r] * valid[None, :]
            loss, g = jax.value_and_grad(batch_loss)(
                p, norm, obs, actions, left[r], right[r], target[r], w)
            upd, o = optimizer.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (mlp, opt_state), losses = jax.lax.scan(step, (mlp, opt_state), perm)
        return mlp, opt_state, losses.mean() / weights.shape[0]

    return epoch


# ----------------------------------------------------------------------------- evaluation


def _score_norm(norm: NormStats, m1: np.ndarray, m2: np.ndarray) -> NormStats:
    """``norm`` with per-member step-score mean/std from per-trajectory moments [M, N]."""
    mean = m1.mean(axis=1)
    std = np.sqrt(np.maximum(m2.mean(axis=1) - mean**2, 0.0))
    std = np.where(std < 1e-6, 1.0, std)
    return norm.replace(score_mean=jnp.asarray(mean, jnp.float32),
                        score_std=jnp.asarray(std, jnp.float32))


def pair_metrics(cfg: RewardModelConfig, mode: str, norm: NormStats, member_logits: np.ndarray,
                 table: PairTable, rows: np.ndarray, horizon: int) -> dict[str, float]:
    """Loss and accuracy of labelled ``rows`` from raw member logits ``[M, N]``.

    ``accuracy`` uses the normalised ensemble logit (what SAC optimises); ``loss`` is the
    mean over members of each member's own training loss; ``member_accuracy`` lists each
    member alone; the classifier adds the paper's per-trajectory ``traj_accuracy``.
    """
    if len(rows) == 0:
        return {}
    li, ri, tgt = table.left[rows], table.right[rows], table.target[rows]
    ml = jnp.asarray(member_logits)
    loss = LOSSES[mode](ml[:, li], ml[:, ri], jnp.asarray(tgt)[None])
    out: dict[str, Any] = {"loss": float(loss.mean()), "n_pairs": int(len(rows))}
    strict = tgt != 0.5
    out["n_strict"] = int(strict.sum())
    if strict.any():
        ens = np.asarray(ensemble_trajectory_logit(cfg, norm, ml, horizon))
        want = tgt[strict] > 0.5
        out["accuracy"] = float(_credit(ens[li[strict]] - ens[ri[strict]], want).mean())
        out["member_accuracy"] = [
            float(_credit(member_logits[m, li[strict]] - member_logits[m, ri[strict]],
                          want).mean()) for m in range(member_logits.shape[0])]
        if mode == "classifier":
            raw = member_logits.mean(axis=0)
            hits = np.concatenate([(raw[li[strict]] > 0) == want, (raw[ri[strict]] > 0) == ~want])
            out["traj_accuracy"] = float(hits.mean())
    return out


def _credit(diff: np.ndarray, want: np.ndarray) -> np.ndarray:
    return np.where(diff == 0, 0.5, ((diff > 0) == want).astype(np.float64))


def oracle_accuracy(table: PairTable, rows: np.ndarray, scores: np.ndarray) -> float | None:
    """Accuracy on ``rows`` of a predictor that knows a per-trajectory ``scores`` array.

    With the raters' noise-free score (never shown to the learner) this is the ceiling
    the labels themselves allow: no model can agree with noisy raters more often than
    the quantity they were noisily judging does (for symmetric noise).
    """
    strict = table.target[rows] != 0.5
    if not strict.any():
        return None
    r = rows[strict]
    return float(_credit(scores[table.left[r]] - scores[table.right[r]],
                         table.target[r] > 0.5).mean())


# ----------------------------------------------------------------------------- training


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """A trained reward: the RewardFn, its params, and what training measured."""

    reward: LearnedReward
    params: LearnedRewardParams
    metrics: dict[str, Any]
    history: dict[str, list[float]]
    config: RewardTrainConfig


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


def train_reward_model(
    obs: np.ndarray,
    actions: np.ndarray,
    traj_ids: Sequence[str],
    labels: Sequence[PreferenceLabel],
    config: RewardTrainConfig = RewardTrainConfig(),
    *,
    hand: RewardFnLike | None = None,
    hand_stats: tuple[float, float] | None = None,
    test_labels: Sequence[PreferenceLabel] | None = None,
    oracle_scores: np.ndarray | None = None,
    log: Callable[[str], None] | None = print,
) -> TrainResult:
    """Fit the preference MLP (``config.mode``) and build its ``LearnedReward``.

    Args:
      obs: ``[N, T+1, D]`` dataset observations (step t's input is ``obs[:, t]``).
      actions: ``[N, T, A]``.
      traj_ids: the N ids the labels refer to.
      labels: preference records (``train.labels.read_labels``).
      config: training config; ``config.dataset/labels/out`` are not read here.
      hand: the hand-coded RewardFn to blend with (default ``HandCodedReward()``).
      hand_stats: per-step (mean, std) of the hand-coded reward over the dataset; the
        learned reward is mapped onto them if ``config.match_hand_scale``.
      test_labels: optional further held-out labels (e.g. an independent labelling).
      oracle_scores: optional ``[N]`` noise-free preference score per trajectory, to
        report the label-noise ceiling (``*_oracle_accuracy``).
      log: progress printer (None for silence).

    Raises:
      RewardModelError: unusable arrays or labels (missing trajectories, only ties,
        too few pairs to split), each naming the cause.
    """
    t_start = time.perf_counter()
    say = log or (lambda _msg: None)
    obs = np.asarray(obs, np.float32)
    actions = np.asarray(actions, np.float32)
    _check_arrays(obs, actions, traj_ids)
    cfg = config.model_config()
    n, t1, d = obs.shape
    horizon, a_size = t1 - 1, actions.shape[-1]

    table = pair_table(labels, traj_ids, config.include_ties)
    finite = np.isfinite(obs).all(axis=(1, 2)) & np.isfinite(actions).all(axis=(1, 2))
    if not finite.all():
        keep = finite[table.left] & finite[table.right]
        say(f"dropping {int((~keep).sum())} labels of {int((~finite).sum())} trajectories "
            f"with non-finite observations or actions")
        table = table.take(np.flatnonzero(keep))
        obs = np.where(finite[:, None, None], obs, 0.0)
        actions = np.where(finite[:, None, None], actions, 0.0)
    train_w, val_w = member_masks(table, config, cfg.ensemble)
    cv = config.folds >= 2
    train_rows = np.flatnonzero((train_w > 0).any(axis=0))  # rows some member trains on
    val_rows = np.flatnonzero((val_w > 0).any(axis=0))
    test_table = None
    if test_labels is not None:
        test_table = pair_table(test_labels, traj_ids, config.include_ties, "test labels")

    stats_rows = np.flatnonzero(finite)
    norm = NormStats.identity(d, a_size, cfg.ensemble).replace(
        **{k: jnp.asarray(v) for k, v in
           input_stats(obs[stats_rows], actions[stats_rows]).items()})
    obs_j = jnp.asarray(obs)
    act_j = jnp.asarray(actions)

    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    mlp = init_mlp(cfg, d, a_size, k_init)
    optimizer = optax.adamw(config.learning_rate, weight_decay=config.weight_decay,
                            mask=_kernel_mask)
    opt_state = optimizer.init(mlp)

    epoch_fn = _make_epoch(cfg, config.mode, optimizer, len(train_rows), config.batch_size)
    moments_fn = jax.jit(functools.partial(_trajectory_moments, cfg))
    data = (norm, obs_j, act_j, jnp.asarray(table.left), jnp.asarray(table.right),
            jnp.asarray(table.target), jnp.asarray(train_rows, jnp.int32),
            jnp.asarray(train_w))

    def evaluate(p: Any) -> tuple[NormStats, np.ndarray]:
        logits, m1, m2 = (np.asarray(x) for x in moments_fn(p, norm, obs_j, act_j))
        return _score_norm(norm, m1[:, stats_rows], m2[:, stats_rows]), logits

    history: dict[str, list[float]] = {k: [] for k in (
        "epoch", "train_loss", "val_loss", "train_accuracy", "val_accuracy")}
    best_loss = np.full((cfg.ensemble,), np.inf)
    best = mlp
    best_epoch = 0
    since = 0
    n_epochs = 0
    say(f"reward model: {config.mode}, {len(table)} label rows "
        + (f"in {config.folds} folds" if cv else
           f"({len(train_rows)} train / {len(val_rows)} val)")
        + f", {n} trajectories x {horizon} steps, obs {d}, ensemble {cfg.ensemble}")
    epoch_times: list[float] = []
    t_loop = time.perf_counter()
    for epoch in range(1, config.max_epochs + 1):
        t0 = time.perf_counter()
        key, k = jax.random.split(key)
        mlp, opt_state, _ = epoch_fn(mlp, opt_state, k, *data)
        nrm, logits = evaluate(mlp)  # to host: also waits for the epoch to finish
        epoch_times.append(time.perf_counter() - t0)
        ev = member_evaluation(cfg, config.mode, nrm, logits, table, train_w, val_w, cv,
                               horizon)
        history["epoch"].append(float(epoch))
        for k_ in ("train_loss", "val_loss", "train_accuracy", "val_accuracy"):
            history[k_].append(float(ev[k_]))
        improved = ev["member_val_loss"] < best_loss - 1e-5
        if improved.any():
            best = _select_members(jnp.asarray(improved), mlp, best)
            best_loss = np.where(improved, ev["member_val_loss"], best_loss)
            best_epoch, since = epoch, 0
        else:
            since += 1
        n_epochs = epoch
        if epoch == 1 or epoch % 25 == 0:
            say(f"  epoch {epoch:4d}  train loss {ev['train_loss']:.4f} acc "
                f"{ev['train_accuracy']:.3f}  val loss {ev['val_loss']:.4f} acc "
                f"{ev['val_accuracy']:.3f}")
        if since >= config.patience:
            break

    mlp = best
    norm, logits = evaluate(mlp)
    norm = _output_map(cfg, mlp, norm, obs_j[stats_rows], act_j[stats_rows],
                       hand_stats if config.match_hand_scale else None)
    hand = hand if hand is not None else _default_hand()
    reward = LearnedReward(cfg, obs_size=d, action_size=a_size, hand=hand)
    params = reward.make_params(mlp, norm)

    metrics: dict[str, Any] = {
        "mode": config.mode, "n_trajectories": n, "horizon": horizon, "obs_size": d,
        "action_size": a_size, "labels": dict(table.counts),
        # The paper counts a strict pair as two preferences (one per trajectory).
        "n_pairs": len(set(table.pair_ids)), "n_preferences": 2 * int(table.strict.sum()),
        "cv_folds": config.folds,
        "train_rows": int(len(train_rows)), "val_rows": int(len(val_rows)),
        "epochs_run": n_epochs, "best_epoch": best_epoch,
        "stopped_early": n_epochs < config.max_epochs,
        "score_mean": np.asarray(norm.score_mean).tolist(),
        "score_std": np.asarray(norm.score_std).tolist(),
        "out_shift": float(norm.out_shift), "out_scale": float(norm.out_scale),
        "hand_stats": None if hand_stats is None else list(hand_stats),
    }
    splits: list[tuple[str, PairTable, np.ndarray]] = [("train", table, train_rows)]
    if not cv:
        splits.append(("val", table, val_rows))
    if test_table is not None:
        splits.append(("test", test_table, np.arange(len(test_table))))
        metrics["test_labels"] = dict(test_table.counts)
    for name, tab, rows in splits:
        for k_, v in pair_metrics(cfg, config.mode, norm, logits, tab, rows, horizon).items():
            metrics[f"{name}_{k_}"] = v
    if cv:
        for k_, v in out_of_fold_metrics(config.mode, logits, table, val_w).items():
            metrics[f"val_{k_}"] = v
    if oracle_scores is not None:
        for name, tab, rows in splits + ([("val", table, val_rows)] if cv else []):
            metrics[f"{name}_oracle_accuracy"] = oracle_accuracy(
                tab, rows, np.asarray(oracle_scores, np.float64))
    metrics["train_seconds"] = time.perf_counter() - t_start
    metrics["loop_seconds"] = time.perf_counter() - t_loop
    # The first epoch includes compiling the epoch and evaluation programs.
    metrics["first_epoch_seconds"] = epoch_times[0]
    metrics["epoch_seconds"] = (float(np.median(epoch_times[1:])) if len(epoch_times) > 1
                                else epoch_times[0])
    say(f"done: {n_epochs} epochs (best {best_epoch}), "
        f"{'out-of-fold' if cv else 'val'} accuracy "
        f"{metrics.get('val_accuracy', float('nan')):.3f}"
        + (f", test accuracy {metrics['test_accuracy']:.3f}" if "test_accuracy" in metrics
           else "") + f", {metrics['train_seconds']:.1f}s")
    return TrainResult(reward=reward, params=params, metrics=metrics, history=history,
                       config=config)


def _select_members(take_new: Array, new: Any, old: Any) -> Any:
    """Per ensemble member (leading axis), ``new`` where ``take_new`` else ``old``."""
    return jax.tree.map(
        lambda a, b: jnp.where(take_new.reshape(-1, *(1,) * (a.ndim - 1)), a, b), new, old)


def _output_map(cfg: RewardModelConfig, mlp: Any, norm: NormStats, obs: Array, actions: Array,
                target: tuple[float, float] | None) -> NormStats:
    """Final affine map so the learned step reward has the target mean/std over the data.

    The member average of standardised scores has mean 0 but std <= 1 (members disagree),
    so its std is measured once more and divided out.
    """
    m1, m2 = jax.jit(functools.partial(_ensemble_moments, cfg))(mlp, norm, obs, actions)
    std = float(np.sqrt(max(float(m2) - float(m1) ** 2, 0.0)))
    std = std if std > 1e-6 else 1.0
    t_mean, t_std = target if target is not None else (0.0, 1.0)
    scale = t_std / std
    return norm.replace(out_scale=jnp.asarray(scale, jnp.float32),
                        out_shift=jnp.asarray(t_mean - float(m1) * scale, jnp.float32))


def _default_hand() -> RewardFnLike:
    from mjx_stretch.rewards import HandCodedReward

    return HandCodedReward()


def evaluate_preferences(reward: LearnedReward, params: LearnedRewardParams, obs: np.ndarray,
                         actions: np.ndarray, traj_ids: Sequence[str],
                         labels: Sequence[PreferenceLabel], mode: str = "classifier",
                         include_ties: bool = False) -> dict[str, Any]:
    """Held-out metrics of a trained reward on other labels (e.g. a new labelling).

    Same definitions as training's ``val_*`` metrics: pair accuracy on strict answers
    with the normalised ensemble logit, the mean loss of ``mode``.
    """
    obs = np.asarray(obs, np.float32)
    actions = np.asarray(actions, np.float32)
    _check_arrays(obs, actions, traj_ids)
    _check_obs_size(reward, obs.shape[-1], "the evaluation data")
    table = pair_table(labels, traj_ids, include_ties)
    horizon = obs.shape[1] - 1
    logits, _, _ = jax.jit(functools.partial(_trajectory_moments, reward.config))(
        params.mlp, params.norm, jnp.asarray(obs), jnp.asarray(actions))
    return pair_metrics(reward.config, mode, params.norm, np.asarray(logits), table,
                        np.arange(len(table)), horizon)


# ----------------------------------------------------------------------------- save / load


def save_reward_model(out: str | os.PathLike[str], result: TrainResult,
                      plot: bool = True) -> Path:
    """Write a checkpoint directory (replacing one there) and return its path.

    Written to a temporary sibling first and renamed into place, so an interrupted
    save never leaves a half checkpoint under ``out``.
    """
    import orbax.checkpoint as ocp

    out = Path(out).absolute()
    reward, params = result.reward, result.params
    meta = {
        "format_version": FORMAT_VERSION, "kind": "preference_reward_model",
        "model": reward.config.to_json(), "obs_size": reward.obs_size,
        "action_size": reward.action_size, "mode": result.config.mode,
        "horizon": result.metrics.get("horizon"), "train_config": to_dict(result.config),
    }

    def fill(tmp: Path) -> None:
        io.write_json(tmp / MODEL_JSON, meta)
        io.write_json(tmp / METRICS_JSON, {**result.metrics, "history": result.history})
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(tmp / PARAMS_DIR, {"mlp": params.mlp, "norm": params.norm.to_dict()})
        ckpt.wait_until_finished()
        ckpt.close()
        if plot:
            plot_accuracy_curve(result.history, tmp / CURVE_PNG, best_epoch=result.metrics.get(
                "best_epoch"), title=f"reward model ({result.config.mode})")

    io.publish_dir(out, fill, replace=True)
    return out


def _check_obs_size(reward: LearnedReward, obs_size: int | None, what: str) -> None:
    if obs_size is not None and int(obs_size) != reward.obs_size:
        raise RewardModelError(
            f"the reward model was trained on observations of size {reward.obs_size}, but "
            f"{what} has observations of size {obs_size}; retrain it on data from this env")


def load_reward_model(path: str | os.PathLike[str], hand: RewardFnLike | None = None,
                      obs_size: int | None = None, action_size: int | None = None,
                      hand_weight: float = 0.0,
                      learned_weight: float = 1.0) -> tuple[LearnedReward, LearnedRewardParams]:
    """Load a checkpoint as ``(LearnedReward, params)`` ready for the env.

    ``obs_size``/``action_size`` (e.g. ``env.observation_size``) are checked against what
    the model was trained on. Raises :class:`RewardModelError` for a missing or corrupt
    checkpoint and for mismatched shapes, naming the file and the cause.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not path.is_dir():
        raise RewardModelError(f"no reward model at {path}: directory does not exist")
    mpath = path / MODEL_JSON
    if not mpath.is_file():
        raise RewardModelError(f"{mpath}: missing; not a reward-model checkpoint, or its "
                               f"save was interrupted")
    try:
        meta = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RewardModelError(f"{mpath}: not valid JSON ({e}); the file is corrupt") from None
    if not isinstance(meta, dict) or meta.get("format_version") != FORMAT_VERSION:
        got = meta.get("format_version") if isinstance(meta, dict) else meta
        raise RewardModelError(f"{mpath}: expected format_version {FORMAT_VERSION}, got {got!r}")
    try:
        cfg = RewardModelConfig.from_json(meta["model"])
        d, a = int(meta["obs_size"]), int(meta["action_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise RewardModelError(f"{mpath}: bad model description ({e})") from None
    reward = LearnedReward(cfg, obs_size=d, action_size=a,
                           hand=hand if hand is not None else _default_hand(),
                           hand_weight=hand_weight, learned_weight=learned_weight)
    _check_obs_size(reward, obs_size, "the env")
    if action_size is not None and int(action_size) != a:
        raise RewardModelError(f"the reward model was trained on actions of size {a}, but the "
                               f"env's action size is {action_size}")
    ppath = path / PARAMS_DIR
    if not ppath.is_dir():
        raise RewardModelError(f"{ppath}: missing; the checkpoint is incomplete")
    want = reward.init_params()
    expect = {"mlp": want.mlp, "norm": want.norm.to_dict()}
    ckpt = ocp.StandardCheckpointer()
    try:
        saved = _saved_shapes(ckpt, ppath)
        if saved is not None:  # name an architecture mismatch before reading arrays
            _check_tree(saved, expect, str(ppath))
        # Restore into this machine's arrays: without a target orbax recreates the saving
        # machine's shardings, and a model trained on a GPU would not load on a CPU.
        raw = ckpt.restore(ppath, jax.tree.map(ocp.utils.to_shape_dtype_struct, expect))
    except RewardModelError:
        raise
    except Exception as e:  # orbax raises many types for damaged or mismatched files
        raise RewardModelError(f"{ppath}: cannot restore the weights "
                               f"({type(e).__name__}: {str(e)[:300]}); corrupt checkpoint")\
            from None
    finally:
        ckpt.close()
    # Through numpy: orbax returns arrays *committed* to a device, and committed-ness is
    # part of jit's cache key, so those would compile the env step a second time.
    got = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float32), raw)
    params = reward.make_params(got["mlp"], NormStats(**got["norm"]))
    return reward, params


def _saved_shapes(ckpt: Any, path: Path) -> Any:
    """The saved tree with `jax.ShapeDtypeStruct` leaves, from orbax's metadata (no
    arrays read); None where this orbax cannot say."""
    try:
        meta = ckpt.metadata(path)
    except Exception:
        return None
    meta = getattr(meta, "item_metadata", meta)  # StepMetadata in newer orbax
    meta = getattr(meta, "tree", meta)
    try:
        return jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype), meta,
                            is_leaf=lambda m: hasattr(m, "shape"))
    except (AttributeError, TypeError):
        return None


def _check_tree(raw: Any, expect: Any, where: str) -> None:
    """Same structure and leaf shapes (leaves with ``.shape``), or an error naming the
    first difference."""
    flat_raw = {jax.tree_util.keystr(k): v for k, v in
                jax.tree_util.tree_flatten_with_path(raw)[0]}
    flat_exp = {jax.tree_util.keystr(k): v for k, v in
                jax.tree_util.tree_flatten_with_path(expect)[0]}
    if set(flat_raw) != set(flat_exp):
        extra = sorted(set(flat_raw) - set(flat_exp))
        lack = sorted(set(flat_exp) - set(flat_raw))
        raise RewardModelError(f"{where}: weights do not match reward_model.json's architecture "
                               f"(missing {lack[:5]}, unexpected {extra[:5]})")
    for k, v in flat_exp.items():
        got = tuple(flat_raw[k].shape)
        if got != tuple(np.shape(v)):
            raise RewardModelError(
                f"{where}: {k} has shape {got}, the architecture in "
                f"reward_model.json needs {tuple(np.shape(v))}")


# ----------------------------------------------------------------------------- the curve


def plot_accuracy_curve(history: Mapping[str, Sequence[float]], path: str | os.PathLike[str],
                        best_epoch: int | None = None, title: str = "reward model") -> None:
    """Train and validation pair accuracy (and loss) per epoch: the paper's Fig. 5."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = history["epoch"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(9, 3.4))
    ax1.plot(ep, history["train_accuracy"], label="train")
    ax1.plot(ep, history["val_accuracy"], label="validation")
    ax1.axhline(0.5, color="grey", lw=0.8, ls=":")
    ax1.set(xlabel="epoch", ylabel="pair accuracy", title=title, ylim=(0.0, 1.02))
    ax2.plot(ep, history["train_loss"], label="train")
    ax2.plot(ep, history["val_loss"], label="validation")
    ax2.set(xlabel="epoch", ylabel="loss")
    for ax in (ax1, ax2):
        if best_epoch:
            ax.axvline(best_epoch, color="k", lw=0.8, ls="--", label="kept")
        ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        io.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


# ----------------------------------------------------------------------------- synthetic data


@dataclasses.dataclass(frozen=True)
class SyntheticPreferences:
    """Trajectories with a known hidden per-step score and Bradley-Terry-noisy labels."""

    obs: np.ndarray  # [N, T+1, D]
    actions: np.ndarray  # [N, T, A]
    traj_ids: tuple[str, ...]
    labels: tuple[PreferenceLabel, ...]
    true_return: np.ndarray  # [N] mean hidden step score


def synthetic_preferences(n_pairs: int, horizon: int = 20, obs_size: int = 8,
                          action_size: int = 6, seed: int = 0, beta: float = 4.0,
                          tie_fraction: float = 0.1, skip_fraction: float = 0.0,
                          first_id: int = 0) -> SyntheticPreferences:
    """``2 n_pairs`` random trajectories in disjoint random pairs, labelled by a noisy rater.

    Dynamics: ``o' = 0.9 o + 0.3 B a + noise``. Hidden step score (unknown to the model):
    ``h(o, a) = w . tanh(o) + 0.5 (v . o) a_0 - 0.2 |a|^2`` (nonlinear in the state,
    interacting with the action). The rater prefers left with probability
    ``sigmoid(beta * dH / std(dH))`` where H is the trajectory's mean score, answers tie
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
    h = np.tanh(o) @ w + 0.5 * (o @ v) * actions[..., 0] - 0.2 * np.square(actions).sum(-1)
    ret = h.mean(axis=1)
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


# ----------------------------------------------------------------------------- CLI


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m train.reward_train --dataset=... --out=...``; returns the exit code."""
    argv = sys.argv[1:] if argv is None else argv
    try:
        config, _ = parse_config(argv, PRESETS)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not config.dataset:
        print("error: --dataset=datasets/NAME is required", file=sys.stderr)
        return 2
    from train.dataset import DatasetError, load_dataset
    from train.labels import LabelFormatError, read_labels

    try:
        ds = load_dataset(config.dataset)
        labels_path = config.labels or str(Path(config.dataset) / "labels")
        labels = read_labels(labels_path)
        test = read_labels(config.test_labels) if config.test_labels else None
        out = config.out or str(Path("runs") / "reward_models" / Path(config.dataset).name)
        result = train_reward_model(
            ds.arrays["obs"], ds.arrays["actions"], ds.ids, labels, config,
            hand_stats=hand_step_stats(ds.arrays), test_labels=test)
        path = save_reward_model(out, result)
    except (DatasetError, LabelFormatError, RewardModelError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    m = result.metrics
    print(f"saved {path}")
    for k in ("train_accuracy", "val_accuracy", "val_traj_accuracy", "test_accuracy",
              "best_epoch", "epochs_run", "train_seconds"):
        if k in m:
            print(f"  {k:18s} {m[k]:.4f}" if isinstance(m[k], float) else f"  {k:18s} {m[k]}")
    return 0


if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.reward_train", (FileNotFoundError,))
