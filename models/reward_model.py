"""The preference reward model: a per-step Flax MLP, its two losses, and the RewardFn.

The study trained an MLP classifier whose sigmoid output ``p`` is the probability that a
trajectory ``tau = ((o_1, a_1), ..., (o_k, a_k))`` was preferred over the one it was
paired with, and used ``r = log(p / (1 - p))`` (its Eq. 3) as the reward. Here the
network scores each step, ``s_t = f(o_t, a_t)``, and the trajectory's logit is the
*mean* of its step scores, so

    logit(tau) = (1/k) sum_t s_t,     p(tau) = sigmoid(logit(tau)),
    log(p / (1 - p)) = logit(tau) = (1/k) sum_t s_t,

i.e. the paper's trajectory reward decomposes exactly into per-step rewards ``s_t``
that SAC can use. Why the mean (``RewardModelConfig.aggregation``):

* the logit does not grow with the horizon, so the sigmoid is not saturated at
  initialisation for long episodes and the same model applies to clips of another
  length;
* the per-step reward scale stays the same whatever ``k`` is;
* for a fixed horizon it differs from the sum (Christiano et al. 2017) only by the
  constant factor ``k``, which the reward normalisation below removes anyway, so the
  learned ordering of trajectories and the policy SAC finds are the same.

Two training modes use the same network (``train.reward``):

* ``classifier`` (the paper): every labelled trajectory gets the boolean "preferred
  over its pair" and ``sigmoid(logit)`` is fit with binary cross-entropy;
* ``bradley_terry`` (Christiano et al. 2017): ``P(a > b) = sigmoid(R_a - R_b)``.

An ensemble is a stacked parameter pytree with a leading member axis, evaluated with
``jax.vmap``; each member's step score is standardised with its own mean and standard
deviation over the training data before the members are averaged (Christiano et al.:
"independently normalizing each of these predictors and then averaging").

:class:`LearnedReward` is the env's ``RewardFn`` (docs/INTERFACES.md): everything that
can change between two reward functions of one architecture (MLP weights, normalisation
statistics, the blend weights with the hand-coded reward, the hand-coded reward's own
weights) is in its params pytree, so a jitted env step never retraces when the reward is
switched.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Literal, Protocol

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

Array = jax.Array
PyTree = Any
Aggregation = Literal["mean", "sum"]
Mode = Literal["classifier", "bradley_terry"]

ACTIVATIONS: Mapping[str, Callable[[Array], Array]] = {
    "relu": nn.relu,
    "silu": nn.silu,
    "tanh": jnp.tanh,
    "gelu": nn.gelu,
    "elu": nn.elu,
}
AGGREGATIONS = ("mean", "sum")
MODES = ("classifier", "bradley_terry")
_STD_FLOOR = 1e-6


class RewardModelError(ValueError):
    """A reward-model config, input or checkpoint that cannot be used; says why."""


@dataclasses.dataclass(frozen=True)
class RewardModelConfig:
    """The architecture of the per-step preference MLP (what a checkpoint must match).

    ``aggregation='mean'`` is the default and the project keeps to it (see the module
    docstring); ``'sum'`` is there to reproduce Christiano et al. exactly.
    ``input_clip`` bounds the standardised inputs so states far outside the labelled
    data (which a policy optimising the learned reward will find) cannot drive the MLP
    into arbitrary extrapolation. ``use_next_obs`` also feeds the step's observation
    change ``o_{t+1} - o_t`` (``RewardContext.next_obs``), so a step's score can see what
    that step achieved (e.g. the cup's progress to the goal) instead of inferring it
    from the state alone. It is still a function of the trajectory the paper's classifier
    saw (its ``o_{t+1}`` is the next element); ``False`` is the literal ``(o_t, a_t)``
    step input. Defaults are the measured best (docs/REWARD_MODEL.md): ReLU, 5 members,
    next-observation input.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)
    activation: str = "relu"
    aggregation: str = "mean"
    ensemble: int = 5
    input_clip: float = 10.0
    use_next_obs: bool = True

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise RewardModelError(
                f"unknown activation {self.activation!r} (known: {', '.join(ACTIVATIONS)})")
        if self.aggregation not in AGGREGATIONS:
            raise RewardModelError(
                f"aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")
        if int(self.ensemble) < 1:
            raise RewardModelError(f"ensemble must be >= 1, got {self.ensemble}")
        if any(int(h) < 1 for h in self.hidden_sizes):
            raise RewardModelError(f"hidden sizes must be positive, got {self.hidden_sizes}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (what checkpoints store)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RewardModelConfig:
        """Inverse of :meth:`to_json`; refuses unknown keys so a newer file is not misread."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise RewardModelError(f"unknown reward-model config keys: {', '.join(unknown)}")
        kw = dict(d)
        if "hidden_sizes" in kw:
            kw["hidden_sizes"] = tuple(kw["hidden_sizes"])
        return cls(**kw)


class StepMLP(nn.Module):
    """Scores one (normalised observation, normalised action) step: ``[..., F] -> [...]``.

    The output layer starts at zero so an untrained model says p = 0.5 for everything
    (no preference) instead of a random one.
    """

    hidden_sizes: Sequence[int]
    activation: str = "relu"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        act = ACTIVATIONS[self.activation]
        for h in self.hidden_sizes:
            x = act(nn.Dense(h)(x))
        return nn.Dense(1, kernel_init=nn.initializers.zeros)(x)[..., 0]


@struct.dataclass
class NormStats:
    """Statistics of the training data stored with the model (all arrays, so data).

    ``obs_*``/``act_*``/``dobs_*`` (observation change, used with ``use_next_obs``)
    standardise the MLP's inputs; ``score_mean``/``score_std`` ``[M]``
    standardise each ensemble member's step score over the dataset's steps;
    ``out_scale``/``out_shift`` then map the member average onto the per-step
    statistics of the hand-coded reward, so SAC hyperparameters tuned for that reward
    carry over (identity when those statistics are not known).
    """

    obs_mean: Array
    obs_std: Array
    act_mean: Array
    act_std: Array
    dobs_mean: Array
    dobs_std: Array
    score_mean: Array
    score_std: Array
    out_shift: Array
    out_scale: Array

    @classmethod
    def identity(cls, obs_size: int, action_size: int, ensemble: int = 1) -> NormStats:
        """No-op statistics, the starting point before any data is seen."""
        f = jnp.float32
        return cls(
            obs_mean=jnp.zeros((obs_size,), f), obs_std=jnp.ones((obs_size,), f),
            act_mean=jnp.zeros((action_size,), f), act_std=jnp.ones((action_size,), f),
            dobs_mean=jnp.zeros((obs_size,), f), dobs_std=jnp.ones((obs_size,), f),
            score_mean=jnp.zeros((ensemble,), f), score_std=jnp.ones((ensemble,), f),
            out_shift=jnp.zeros((), f), out_scale=jnp.ones((), f))

    def to_dict(self) -> dict[str, Array]:
        """Plain dict of the fields (what checkpoints store)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def input_stats(obs: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    """Per-feature mean/std of steps' inputs: obs ``[N, T+1, D]``, actions ``[N, T, A]``.

    Observations before each action (``obs[:, :-1]``), the actions, and the observation
    changes ``obs[:, 1:] - obs[:, :-1]``. Constant features (std below 1e-6: e.g. a
    goal that never moves in a dataset) get std 1 so they are centred, not blown up.
    """
    full = np.asarray(obs, np.float64)
    o = full[:, :-1].reshape(-1, full.shape[-1])
    do = np.diff(full, axis=1).reshape(-1, full.shape[-1])
    a = np.asarray(actions, np.float64).reshape(-1, actions.shape[-1])

    def ms(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m, s = x.mean(0), x.std(0)
        return m.astype(np.float32), np.where(s < _STD_FLOOR, 1.0, s).astype(np.float32)

    om, os_ = ms(o)
    am, as_ = ms(a)
    dm, ds = ms(do)
    return {"obs_mean": om, "obs_std": os_, "act_mean": am, "act_std": as_,
            "dobs_mean": dm, "dobs_std": ds}


# ----------------------------------------------------------------------------- scoring


def init_mlp(config: RewardModelConfig, obs_size: int, action_size: int,
             rng: Array) -> PyTree:
    """Fresh MLP params stacked over ``config.ensemble`` members (leading axis M)."""
    net = StepMLP(config.hidden_sizes, config.activation)
    n_in = obs_size * (2 if config.use_next_obs else 1) + action_size
    x = jnp.zeros((n_in,), jnp.float32)
    keys = jax.random.split(rng, config.ensemble)
    return jax.vmap(lambda k: net.init(k, x)["params"])(keys)


def member_step_scores(config: RewardModelConfig, mlp: PyTree, norm: NormStats,
                       obs: Array, action: Array, next_obs: Array) -> Array:
    """Raw step scores ``s_t`` of every member: ``[..., D], [..., A], [..., D] -> [M, ...]``.

    ``obs`` is the observation before the action and ``next_obs`` the one after (read
    only with ``config.use_next_obs``), as in ``RewardContext``.
    """
    net = StepMLP(config.hidden_sizes, config.activation)
    parts = [(obs - norm.obs_mean) / norm.obs_std, (action - norm.act_mean) / norm.act_std]
    if config.use_next_obs:
        parts.append((next_obs - obs - norm.dobs_mean) / norm.dobs_std)
    x = jnp.clip(jnp.concatenate(parts, axis=-1), -config.input_clip, config.input_clip)
    return jax.vmap(lambda p: net.apply({"params": p}, x))(mlp)


def trajectory_step_scores(config: RewardModelConfig, mlp: PyTree, norm: NormStats,
                           obs: Array, actions: Array) -> Array:
    """Step scores of trajectories in the dataset layout: obs ``[..., T+1, D]``, actions
    ``[..., T, A]`` -> ``[M, ..., T]`` (step t sees ``obs[t]``, ``actions[t]``, ``obs[t+1]``)."""
    return member_step_scores(config, mlp, norm, obs[..., :-1, :], actions, obs[..., 1:, :])


def aggregate(config: RewardModelConfig, step_scores: Array, axis: int = -1) -> Array:
    """Trajectory logit from step scores along the time ``axis`` (mean or sum)."""
    if config.aggregation == "mean":
        return jnp.mean(step_scores, axis=axis)
    return jnp.sum(step_scores, axis=axis)


def member_trajectory_logits(config: RewardModelConfig, mlp: PyTree, norm: NormStats,
                             obs: Array, actions: Array) -> Array:
    """Raw trajectory logits per member: obs ``[..., T+1, D]`` (the dataset's layout, the
    state after reset first), actions ``[..., T, A]`` -> ``[M, ...]``."""
    return aggregate(config, trajectory_step_scores(config, mlp, norm, obs, actions))


def standardise_members(norm: NormStats, member_values: Array) -> Array:
    """``(s_m - mean_m) / std_m`` for values with the member axis first ``[M, ...]``."""
    extra = (1,) * (member_values.ndim - 1)
    return ((member_values - norm.score_mean.reshape(-1, *extra))
            / norm.score_std.reshape(-1, *extra))


def normalised_step_reward(config: RewardModelConfig, mlp: PyTree, norm: NormStats,
                           obs: Array, action: Array, next_obs: Array) -> Array:
    """The learned per-step reward SAC sees: ``[..., D], [..., A], [..., D] -> [...]``.

    Each member's score standardised by its own dataset statistics, averaged over
    members, then mapped by ``out_scale``/``out_shift``. A positive affine map of
    ``s_t`` per member, so for one member the ordering of trajectories (and the
    paper's ``log(p/(1-p))`` up to scale and shift) is unchanged.
    """
    z = standardise_members(norm, member_step_scores(config, mlp, norm, obs, action, next_obs))
    return jnp.mean(z, axis=0) * norm.out_scale + norm.out_shift


def ensemble_trajectory_logit(config: RewardModelConfig, norm: NormStats,
                              member_logits: Array, horizon: int) -> Array:
    """Aggregate of the normalised step rewards from raw member logits ``[M, ...]``.

    For ``mean`` the aggregate of ``(s - mu)/sigma`` is ``(logit - mu)/sigma``; for
    ``sum`` the shift is ``T mu``. This is the trajectory return (up to the final
    affine map) that SAC optimises, so held-out accuracy is measured on it.
    """
    c = 1.0 if config.aggregation == "mean" else float(horizon)
    extra = (1,) * (member_logits.ndim - 1)
    z = ((member_logits - c * norm.score_mean.reshape(-1, *extra))
         / norm.score_std.reshape(-1, *extra))
    return jnp.mean(z, axis=0)


# ----------------------------------------------------------------------------- losses


def classifier_loss(logit_left: Array, logit_right: Array, target: Array) -> Array:
    """The paper's per-trajectory BCE, per labelled pair (broadcasts).

    ``target`` = P(left preferred): 1, 0, or 0.5 for an included tie. The pair's two
    trajectories carry the booleans ``target`` and ``1 - target``; the loss is the mean
    BCE of ``sigmoid(logit)`` over the two, i.e. the per-preference average.
    """
    return 0.5 * (optax.sigmoid_binary_cross_entropy(logit_left, target)
                  + optax.sigmoid_binary_cross_entropy(logit_right, 1.0 - target))


def bradley_terry_loss(logit_left: Array, logit_right: Array, target: Array) -> Array:
    """Christiano et al. 2017: BCE of ``P(left > right) = sigmoid(R_l - R_r)`` vs ``target``."""
    return optax.sigmoid_binary_cross_entropy(logit_left - logit_right, target)


LOSSES: Mapping[str, Callable[[Array, Array, Array], Array]] = {
    "classifier": classifier_loss,
    "bradley_terry": bradley_terry_loss,
}


def pair_correct(logit_left: Array, logit_right: Array, target: Array) -> Array:
    """Credit for predicting the preferred side of a strict pair: 1, 0, or 0.5 if equal.

    Ties in the prediction get half credit so an untrained (constant) model scores
    exactly chance. Meaningless for tie targets; callers mask those out.
    """
    diff = logit_left - logit_right
    want = target > 0.5
    return jnp.where(diff == 0, 0.5, jnp.where((diff > 0) == want, 1.0, 0.0))


# ----------------------------------------------------------------------------- the RewardFn


class RewardContextLike(Protocol):
    """The fields of ``mjx_stretch.rewards.RewardContext`` this module reads."""

    obs: Array
    action: Array
    next_obs: Array


class RewardFnLike(Protocol):
    """``mjx_stretch.rewards.RewardFn`` (docs/INTERFACES.md)."""

    def init_params(self) -> PyTree: ...

    def __call__(self, params: PyTree, ctx: Any) -> tuple[Array, dict[str, Array]]: ...


@struct.dataclass
class LearnedRewardParams:
    """Everything that distinguishes one reward of a given architecture from another.

    ``hand_weight * hand_reward + learned_weight * learned`` is the env's reward, so
    (1, 0) is the hand-coded reward, (0, 1) the learned one, anything else a blend —
    all the same jitted program.
    """

    mlp: PyTree
    norm: NormStats
    hand_weight: Array
    learned_weight: Array
    hand: PyTree


def _as_f32(x: Any) -> Any:
    """Float leaves as strong-typed float32 arrays (a Python float would be weak-typed
    under jit and force a retrace when replaced by an array)."""
    arr = jnp.asarray(x)
    if jnp.issubdtype(arr.dtype, jnp.floating):
        return jnp.asarray(arr, jnp.float32)
    return arr


def canonical(tree: PyTree) -> PyTree:
    """``tree`` with every float leaf a float32 array: one abstract signature for jit."""
    return jax.tree.map(_as_f32, tree)


def _default_hand() -> RewardFnLike:
    from mjx_stretch.rewards import HandCodedReward  # lazy: the env package is optional here

    return HandCodedReward()


@dataclasses.dataclass(frozen=True)
class LearnedReward:
    """``RewardFn``: ``hand_weight * hand-coded + learned_weight * normalised learned``.

    Static (part of the program): the architecture ``config``, the sizes and the
    hand-coded reward object. Data (``LearnedRewardParams``): weights, statistics and
    blend. ``__call__`` is a few small matmuls per env, no Python per step.

    Terms reported: the hand-coded reward's own terms (unweighted, as that reward
    reports them), ``'hand'`` (its total) and ``'learned'`` (the normalised learned
    reward before ``learned_weight``).
    """

    config: RewardModelConfig
    obs_size: int
    action_size: int = 6
    hand: RewardFnLike = dataclasses.field(default_factory=_default_hand)
    hand_weight: float = 0.0
    learned_weight: float = 1.0
    seed: int = 0

    def init_params(self) -> LearnedRewardParams:
        """Untrained MLP (outputs 0), identity statistics, the default blend."""
        mlp = init_mlp(self.config, self.obs_size, self.action_size,
                       jax.random.PRNGKey(self.seed))
        norm = NormStats.identity(self.obs_size, self.action_size, self.config.ensemble)
        return self.make_params(mlp, norm)

    def make_params(self, mlp: PyTree, norm: NormStats, hand_weight: float | None = None,
                    learned_weight: float | None = None,
                    hand_params: PyTree | None = None) -> LearnedRewardParams:
        """Params from trained weights and statistics, with float32 leaves throughout."""
        hw = self.hand_weight if hand_weight is None else hand_weight
        lw = self.learned_weight if learned_weight is None else learned_weight
        hp = self.hand.init_params() if hand_params is None else hand_params
        return canonical(LearnedRewardParams(
            mlp=mlp, norm=norm, hand_weight=hw, learned_weight=lw, hand=hp))

    def __call__(self, params: LearnedRewardParams,
                 ctx: Any) -> tuple[Array, dict[str, Array]]:
        learned = normalised_step_reward(self.config, params.mlp, params.norm,
                                         ctx.obs, ctx.action, ctx.next_obs)
        hand_reward, hand_terms = self.hand(params.hand, ctx)
        reward = params.hand_weight * hand_reward + params.learned_weight * learned
        terms = dict(hand_terms)
        terms["hand"] = hand_reward
        terms["learned"] = learned
        return reward, terms

    def trajectory_logits(self, params: LearnedRewardParams, obs: Array,
                          actions: Array) -> Array:
        """Ensemble trajectory logit (normalised, before the final affine map).

        ``obs [..., T+1, D]`` (dataset layout), ``actions [..., T, A]`` -> ``[...]``;
        the higher of two is the predicted preferred trajectory.
        """
        raw = member_trajectory_logits(self.config, params.mlp, params.norm, obs, actions)
        return ensemble_trajectory_logit(self.config, params.norm, raw, actions.shape[-2])


def with_blend(params: LearnedRewardParams, hand_weight: float,
               learned_weight: float) -> LearnedRewardParams:
    """The same reward with another blend (new data for a jitted step, no retrace)."""
    return params.replace(hand_weight=jnp.asarray(hand_weight, jnp.float32),
                          learned_weight=jnp.asarray(learned_weight, jnp.float32))


hand_coded_only = functools.partial(with_blend, hand_weight=1.0, learned_weight=0.0)
learned_only = functools.partial(with_blend, hand_weight=0.0, learned_weight=1.0)
