"""The training loop: `train_reward_model` (whole epochs as one jitted call, early
stopping per ensemble member, the reward's normalisation) and its `TrainResult`."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from common.stats import wilson_interval
from models.reward_model import (
    CONTEXT_ARRAYS,
    LOSSES,
    LearnedReward,
    LearnedRewardParams,
    NormStats,
    RewardFnLike,
    RewardModelConfig,
    head_params,
    init_mlp,
    input_stats,
    member_scores_and_weights,
    member_step_scores,
    standardise_members,
    step_weight,
    trajectory_features,
)
from train.labels import PreferenceLabel
from train.reward.config import RewardTrainConfig
from train.reward.data import PairTable, _check_arrays, member_masks, pair_table, split_pairs
from train.reward.metrics import (
    _trajectory_moments,
    member_evaluation,
    oracle_accuracy,
    out_of_fold_metrics,
    pair_metrics,
)

Array = jax.Array


# ----------------------------------------------------------------------------- jitted pieces


def _ensemble_moments(cfg: RewardModelConfig, mlp: Any, norm: NormStats,
                      features: Array) -> tuple[Array, Array]:
    """Mean and mean square, over all steps, of the member-averaged standardised score
    times the env's step weight (what the env pays before the output map)."""
    horizon = features.shape[-2]
    w = step_weight(cfg, jnp.arange(horizon, dtype=jnp.float32), jnp.float32(horizon))

    def one(f: Array) -> tuple[Array, Array]:
        z = standardise_members(norm, member_step_scores(cfg, mlp, norm, f)).mean(0) * w
        return z.mean(), jnp.square(z).mean()

    m1, m2 = jax.lax.map(one, features, batch_size=64)
    return m1.mean(), m2.mean()


def _kernel_mask(params: Any) -> Any:
    """Weight decay on Dense kernels only (biases are not regularised)."""
    return jax.tree_util.tree_map_with_path(
        lambda path, _: getattr(path[-1], "key", None) == "kernel", params)


def input_penalty(cfg: RewardModelConfig, mlp: Any) -> Array:
    """Each member's group lasso on its inputs ``[M]``: the sum over input features of
    the L2 norm of the feature's first-layer weights. It drives whole inputs to zero, so
    a rule about a few quantities is not explained by many that correlate with them."""
    kernel = head_params(cfg, mlp)["Dense_0"]["kernel"]  # [M, F, H]
    return jnp.sum(jnp.sqrt(jnp.sum(jnp.square(kernel), axis=-1) + 1e-12), axis=-1)


def _make_epoch(cfg: RewardModelConfig, mode: str, optimizer: optax.GradientTransformation,
                n_train: int, batch_size: int, sparsity: float = 0.0) -> Callable[..., Any]:
    """One jitted training epoch: shuffle, then ``lax.scan`` over minibatches of pairs."""
    loss_pair = LOSSES[mode]
    batch_size = min(batch_size, n_train)
    n_batches = math.ceil(n_train / batch_size)
    pad = n_batches * batch_size - n_train

    def batch_loss(mlp: Any, norm: NormStats, features: Array, left: Array,
                   right: Array, target: Array, w: Array) -> Array:
        b = left.shape[0]
        idx = jnp.concatenate([left, right])
        s, c = member_scores_and_weights(cfg, mlp, norm, features[idx])  # [M, 2B, T]
        logits = jnp.sum(c * s, axis=-1)
        per = loss_pair(logits[:, :b], logits[:, b:], target[None, :])  # [M, B]
        member = jnp.sum(w * per, axis=1) / jnp.maximum(jnp.sum(w, axis=1), 1e-6)
        if sparsity:
            member = member + sparsity * input_penalty(cfg, mlp)
        return jnp.sum(member)  # members are independent: the sum's gradient is each's own

    @jax.jit
    def epoch(mlp: Any, opt_state: Any, key: Array, norm: NormStats, features: Array,
              left: Array, right: Array, target: Array,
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
                p, norm, features, left[r], right[r], target[r], w)
            upd, o = optimizer.update(g, o, p)
            return (optax.apply_updates(p, upd), o), loss

        (mlp, opt_state), losses = jax.lax.scan(step, (mlp, opt_state), perm)
        return mlp, opt_state, losses.mean() / weights.shape[0]

    return epoch


# ----------------------------------------------------------------------------- normalisation


def _score_norm(norm: NormStats, m1: np.ndarray, m2: np.ndarray) -> NormStats:
    """``norm`` with per-member step-score mean/std from per-trajectory moments [M, N]."""
    mean = m1.mean(axis=1)
    std = np.sqrt(np.maximum(m2.mean(axis=1) - mean**2, 0.0))
    std = np.where(std < 1e-6, 1.0, std)
    return norm.replace(score_mean=jnp.asarray(mean, jnp.float32),
                        score_std=jnp.asarray(std, jnp.float32))


# ----------------------------------------------------------------------------- training


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """A trained reward: the RewardFn, its params, and what training measured."""

    reward: LearnedReward
    params: LearnedRewardParams
    metrics: dict[str, Any]
    history: dict[str, list[float]]
    config: RewardTrainConfig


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
    arrays: Mapping[str, np.ndarray] | None = None,
    warm_start: Any = None,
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
      arrays: the dataset's other arrays (``cup_pos``, ``gripper_pos``, ... in the
        dataset layout), read where ``config.model.inputs`` need them (``INPUT_ARRAYS``).
      warm_start: MLP params of this architecture (``LearnedRewardParams.mlp``) to start
        from instead of a fresh init: refits on a growing label set (train.online).

    Raises:
      RewardModelError: unusable arrays or labels (missing trajectories, only ties,
        too few pairs to split), each naming the cause.
    """
    if config.sparsity_grid:
        return _choose_sparsity(
            obs, actions, traj_ids, labels, config, hand=hand, hand_stats=hand_stats,
            test_labels=test_labels, oracle_scores=oracle_scores, log=log, arrays=arrays,
            warm_start=warm_start)
    t_start = time.perf_counter()
    say = log or (lambda _msg: None)
    obs = np.asarray(obs, np.float32)
    actions = np.asarray(actions, np.float32)
    _check_arrays(obs, actions, traj_ids)
    cfg = config.model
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
    heldout: PairTable | None = None
    if config.heldout_fraction > 0:
        n_strict = len({p for p, s in zip(table.pair_ids, table.strict, strict=True) if s})
        if n_strict >= 2 * max(config.min_pairs, 2):  # enough to hold out and still fit
            keep_rows, held_rows = split_pairs(table, config.heldout_fraction,
                                               config.seed + 7919, config.min_pairs)
            heldout, table = table.take(held_rows), table.take(keep_rows)
        else:
            say(f"only {n_strict} strict pairs: none held out, so the accuracy reported is "
                "out-of-fold (optimistic: members early-stop on it); label more pairs")
    train_w, val_w = member_masks(table, config, cfg.ensemble)
    cv = config.folds >= 2
    train_rows = np.flatnonzero((train_w > 0).any(axis=0))  # rows some member trains on
    val_rows = np.flatnonzero((val_w > 0).any(axis=0))
    test_table = None
    if test_labels is not None:
        test_table = pair_table(test_labels, traj_ids, config.include_ties, "test labels")

    stats_rows = np.flatnonzero(finite)
    # Every step's features, built from the same RewardContext the env step passes.
    feats = np.asarray(trajectory_features(cfg, obs, actions, _finite_arrays(arrays, finite)))
    norm = NormStats.identity(feats.shape[-1], cfg.ensemble).replace(
        **{k: jnp.asarray(v) for k, v in
           input_stats(cfg, feats[stats_rows], d, a_size).items()})
    feat_j = jnp.asarray(feats)

    key = jax.random.PRNGKey(config.seed)
    key, k_init = jax.random.split(key)
    mlp = init_mlp(cfg, d, a_size, k_init) if warm_start is None else warm_start
    optimizer = optax.adamw(config.learning_rate, weight_decay=config.weight_decay,
                            mask=_kernel_mask)
    opt_state = optimizer.init(mlp)

    epoch_fn = _make_epoch(cfg, config.mode, optimizer, len(train_rows), config.batch_size,
                           config.input_sparsity)
    moments_fn = jax.jit(functools.partial(_trajectory_moments, cfg))
    data = (norm, feat_j, jnp.asarray(table.left), jnp.asarray(table.right),
            jnp.asarray(table.target), jnp.asarray(train_rows, jnp.int32),
            jnp.asarray(train_w))

    def evaluate(p: Any) -> tuple[NormStats, np.ndarray]:
        logits, m1, m2 = (np.asarray(x) for x in moments_fn(p, norm, feat_j))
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
    norm = _output_map(cfg, mlp, norm, feat_j[stats_rows],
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
    if heldout is not None:
        splits.append(("heldout", heldout, np.arange(len(heldout))))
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
    if heldout is not None and "heldout_accuracy" in metrics:
        k_held = int(round(metrics["heldout_accuracy"] * metrics["heldout_n_strict"]))
        metrics["heldout_accuracy_ci95"] = list(wilson_interval(
            k_held, metrics["heldout_n_strict"]))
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


def _choose_sparsity(obs: np.ndarray, actions: np.ndarray, traj_ids: Sequence[str],
                     labels: Sequence[PreferenceLabel], config: RewardTrainConfig,
                     **kw: Any) -> TrainResult:
    """One fit per ``config.sparsity_grid`` value; the lowest validation loss wins.

    Validation is out-of-fold (each member's own held-back fold) or the shared split, so
    neither the held-out pairs nor ``test_labels`` take part in the choice.
    """
    say = kw.get("log") or (lambda _msg: None)
    fits: dict[float, TrainResult] = {}
    for value in config.sparsity_grid:
        say(f"input_sparsity {value:g} (choosing from {list(config.sparsity_grid)})")
        one = dataclasses.replace(config, input_sparsity=float(value), sparsity_grid=())
        fits[float(value)] = train_reward_model(obs, actions, traj_ids, labels, one, **kw)
    losses = {v: float(r.metrics.get("val_loss", np.inf)) for v, r in fits.items()}
    chosen = min(losses, key=lambda v: (losses[v], v))
    best = fits[chosen]
    metrics = {**best.metrics, "input_sparsity": chosen,
               "sparsity_val_loss": {f"{v:g}": loss for v, loss in losses.items()},
               "train_seconds": sum(r.metrics["train_seconds"] for r in fits.values())}
    say(f"input_sparsity {chosen:g} chosen (validation loss "
        + ", ".join(f"{v:g}: {loss:.4f}" for v, loss in losses.items()) + ")")
    return dataclasses.replace(best, metrics=metrics,
                               config=dataclasses.replace(best.config,
                                                          sparsity_grid=config.sparsity_grid))


def _finite_arrays(arrays: Mapping[str, np.ndarray] | None,
                   finite: np.ndarray) -> dict[str, np.ndarray] | None:
    """The dataset's other arrays with trajectories that are not finite zeroed, as the
    observations and actions are (their labels are dropped; they only must not be NaN)."""
    if arrays is None:
        return None
    out = {}
    for k, v in arrays.items():
        if k not in CONTEXT_ARRAYS:
            continue
        v = np.asarray(v)
        if v.ndim and len(v) == len(finite) and np.issubdtype(v.dtype, np.floating):
            v = np.where(finite.reshape(-1, *(1,) * (v.ndim - 1)), np.nan_to_num(v), 0.0)
        out[k] = v
    return out


def _select_members(take_new: Array, new: Any, old: Any) -> Any:
    """Per ensemble member (leading axis), ``new`` where ``take_new`` else ``old``."""
    return jax.tree.map(
        lambda a, b: jnp.where(take_new.reshape(-1, *(1,) * (a.ndim - 1)), a, b), new, old)


def _output_map(cfg: RewardModelConfig, mlp: Any, norm: NormStats, features: Array,
                target: tuple[float, float] | None) -> NormStats:
    """Final affine map so the learned step reward has the target mean/std over the data.

    The member average of standardised scores has mean 0 but std <= 1 (members disagree),
    so its std is measured once more and divided out.
    """
    m1, m2 = jax.jit(functools.partial(_ensemble_moments, cfg))(mlp, norm, features)
    std = float(np.sqrt(max(float(m2) - float(m1) ** 2, 0.0)))
    std = std if std > 1e-6 else 1.0
    t_mean, t_std = target if target is not None else (0.0, 1.0)
    scale = t_std / std
    return norm.replace(out_scale=jnp.asarray(scale, jnp.float32),
                        out_shift=jnp.asarray(t_mean - float(m1) * scale, jnp.float32))


def _default_hand() -> RewardFnLike:
    from mjx_stretch.rewards import HandCodedReward

    return HandCodedReward()
