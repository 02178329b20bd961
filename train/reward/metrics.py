"""What training measures: the members' per-epoch losses and accuracies, the
cross-validated (out-of-fold) and ensemble held-out metrics, the label-noise ceiling,
the held-out evaluation of a trained reward on other labels, and the accuracy curve
(the paper's Fig. 5)."""

from __future__ import annotations

import functools
import os
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from common import io
from models.reward_model import (
    LOSSES,
    LearnedReward,
    LearnedRewardParams,
    NormStats,
    RewardModelConfig,
    ensemble_trajectory_logit,
    member_scores_and_weights,
    trajectory_features,
)
from train.labels import PreferenceLabel
from train.reward.data import PairTable, _check_arrays, _check_obs_size, pair_table

Array = jax.Array


# ----------------------------------------------------------------------------- epoch metrics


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


# ----------------------------------------------------------------------------- evaluation


def _trajectory_moments(cfg: RewardModelConfig, mlp: Any, norm: NormStats,
                        features: Array) -> tuple[Array, Array, Array]:
    """Per member and trajectory from raw features ``[N, T, F]``: logit, mean step score,
    mean squared step score, each ``[M, N]``."""

    def one(f: Array) -> tuple[Array, Array, Array]:
        s, c = member_scores_and_weights(cfg, mlp, norm, f)  # [M, T]
        return jnp.sum(c * s, axis=-1), s.mean(-1), jnp.square(s).mean(-1)

    out = jax.lax.map(one, features, batch_size=64)
    return tuple(o.T for o in out)  # type: ignore[return-value]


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


def evaluate_preferences(reward: LearnedReward, params: LearnedRewardParams, obs: np.ndarray,
                         actions: np.ndarray, traj_ids: Sequence[str],
                         labels: Sequence[PreferenceLabel], mode: str = "classifier",
                         include_ties: bool = False,
                         arrays: Mapping[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Held-out metrics of a trained reward on other labels (e.g. a new labelling).

    Same definitions as training's ``val_*`` metrics: pair accuracy on strict answers
    with the normalised ensemble logit, the mean loss of ``mode``. ``arrays``: the
    dataset's other arrays, where the model's inputs need them.
    """
    obs = np.asarray(obs, np.float32)
    actions = np.asarray(actions, np.float32)
    _check_arrays(obs, actions, traj_ids)
    _check_obs_size(reward, obs.shape[-1], "the evaluation data")
    table = pair_table(labels, traj_ids, include_ties)
    horizon = obs.shape[1] - 1
    feats = trajectory_features(reward.config, obs, actions, arrays)
    logits, _, _ = jax.jit(functools.partial(_trajectory_moments, reward.config))(
        params.mlp, params.norm, feats)
    return pair_metrics(reward.config, mode, params.norm, np.asarray(logits), table,
                        np.arange(len(table)), horizon)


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
