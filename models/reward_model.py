"""The preference reward model: a per-step Flax MLP (optionally with a segment
transformer that weights the steps), its two losses, and the RewardFn.

The study trained an MLP classifier whose sigmoid output ``p`` is the probability that a
trajectory ``tau = ((o_1, a_1), ..., (o_k, a_k))`` was preferred over the one it was
paired with, and used ``r = log(p / (1 - p))`` (its Eq. 3) as the reward. Here a network
scores each step, ``s_t = f(x_t)`` with ``x_t`` the step's features (``INPUTS``: by
default ``o_t, a_t, o_{t+1} - o_t``; the previous action, progress, the last-step flag
... on request), all read from the env's ``RewardContext``, so a stored trajectory
(``mjx_stretch.rewards.context_from_arrays``) and the env step give identical inputs.
The trajectory's logit is a weighted sum of step scores,

    logit(tau) = sum_t c_t s_t,     p(tau) = sigmoid(logit(tau)) = log-odds^-1,

with ``c_t = 1/k`` (the mean, the default), ``1`` (the sum, Christiano et al. 2017),
``gamma^(k-1-t)`` normalised (discounted: the end counts most), or, with the ``segment``
architecture, weights a small transformer computes from the whole segment (Preference
Transformer, Kim et al. 2023). The paper's trajectory reward then decomposes into
per-step rewards SAC can use. Why the mean by default:

* the logit does not grow with the horizon, so the sigmoid is not saturated at
  initialisation for long episodes and the same model applies to clips of another
  length;
* the per-step reward scale stays the same whatever ``k`` is;
* for a fixed horizon it differs from the sum only by the constant factor ``k``, which
  the reward normalisation below removes anyway, so the learned ordering of
  trajectories and the policy SAC finds are the same.

Inside the env step only the per-step MLP runs (``LearnedReward.__call__``): a segment
model's transformer needs the whole segment and is used to fit ``s_t`` offline.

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
Aggregation = Literal["mean", "sum", "discounted"]
Mode = Literal["classifier", "bradley_terry"]

ACTIVATIONS: Mapping[str, Callable[[Array], Array]] = {
    "relu": nn.relu,
    "silu": nn.silu,
    "tanh": jnp.tanh,
    "gelu": nn.gelu,
    "elu": nn.elu,
}
AGGREGATIONS = ("mean", "sum", "discounted")
ARCHITECTURES = ("mlp", "segment")
MODES = ("classifier", "bradley_terry")
_STD_FLOOR = 1e-6


class RewardModelError(ValueError):
    """A reward-model config, input or checkpoint that cannot be used; says why."""


@dataclasses.dataclass(frozen=True)
class RewardModelConfig:
    """The architecture of the preference reward model (what a checkpoint must match).

    A step's score ``s_t`` is a small MLP of the step's features, named groups read
    from the env's ``RewardContext`` (``INPUTS``); the trajectory's logit is a weighted
    sum ``sum_t c_t s_t`` whose weights ``c_t`` come from ``aggregation`` and, with
    ``architecture='segment'``, from a small transformer over the whole segment. Only
    the per-step MLP runs inside the env step. Defaults are the measured best
    (docs/REWARD_MODEL.md): ReLU, 5 members, mean of steps seeing obs, action, the
    observation change, the previous action and its change, progress, the last step and
    the scene (cup-goal distance, tilt, speeds, ...) along the way and at the end.
    """

    hidden_sizes: tuple[int, ...] = (64, 64)  # the per-step MLP's hidden layers
    activation: str = "relu"  # one of ACTIVATIONS
    # How step scores make the trajectory logit: mean (1/T each), sum (Christiano et
    # al.), or discounted (gamma^(T-1-t), normalised to sum to 1: the end counts most).
    aggregation: str = "mean"
    gamma: float = 0.98  # read only by aggregation='discounted'; 1 is the mean
    ensemble: int = 5  # independently trained members, averaged after standardising
    # Bound on the standardised inputs, so states far outside the labelled data (which a
    # policy optimising the learned reward will find) cannot drive extrapolation.
    input_clip: float = 10.0
    # Feature groups of a step, in this order (INPUTS says what each is). The default:
    # what a viewer judges, as it goes, as it ends and against the task's size, with
    # the time and the command change, not the raw observation (bench.reward_personas
    # and the pool bench: a rule about one visible quantity is learned from far fewer
    # labels when that quantity is one input; docs/REWARD_MODEL.md). A judgement of
    # something the scene leaves out needs the raw groups (obs, action, dobs, ...).
    inputs: tuple[str, ...] = ("scene", "scene_final", "relative", "progress", "last",
                               "daction")
    # mlp: the trajectory logit is the aggregation of the step scores. segment: a
    # transformer over the segment's steps re-weights them (Preference Transformer).
    architecture: str = "mlp"
    segment_width: int = 32  # the transformer's model width (segment only)
    segment_layers: int = 1  # transformer blocks (segment only)
    segment_heads: int = 2  # attention heads; must divide segment_width (segment only)

    def __post_init__(self) -> None:
        if self.activation not in ACTIVATIONS:
            raise RewardModelError(
                f"unknown activation {self.activation!r} (known: {', '.join(ACTIVATIONS)})")
        if self.aggregation not in AGGREGATIONS:
            raise RewardModelError(
                f"aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")
        if not 0.0 < float(self.gamma) <= 1.0:
            raise RewardModelError(f"gamma must be in (0, 1], got {self.gamma}")
        if int(self.ensemble) < 1:
            raise RewardModelError(f"ensemble must be >= 1, got {self.ensemble}")
        if any(int(h) < 1 for h in self.hidden_sizes):
            raise RewardModelError(f"hidden sizes must be positive, got {self.hidden_sizes}")
        inputs = tuple(str(g) for g in self.inputs)
        unknown = [g for g in inputs if g not in INPUTS]
        if unknown or not inputs or len(set(inputs)) != len(inputs):
            why = (f"unknown {', '.join(map(repr, unknown))}" if unknown
                   else "none given" if not inputs else "a group named twice")
            raise RewardModelError(f"inputs: {why} (known: {', '.join(INPUTS)})")
        if self.architecture not in ARCHITECTURES:
            raise RewardModelError(
                f"architecture must be one of {ARCHITECTURES}, got {self.architecture!r}")
        w, n_l, n_h = int(self.segment_width), int(self.segment_layers), int(self.segment_heads)
        if w < 1 or n_l < 1 or n_h < 1 or w % n_h:
            raise RewardModelError(
                f"segment_width, segment_layers, segment_heads must be positive with the "
                f"heads dividing the width, got {w}, {n_l}, {n_h}")
        object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
        object.__setattr__(self, "inputs", inputs)

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict (what checkpoints store)."""
        d = dataclasses.asdict(self)
        d["hidden_sizes"] = list(self.hidden_sizes)
        d["inputs"] = list(self.inputs)
        return d

    @classmethod
    def from_json(cls, d: Mapping[str, Any]) -> RewardModelConfig:
        """Inverse of :meth:`to_json`; refuses unknown keys so a newer file is not misread.

        A file written before ``inputs`` existed says ``use_next_obs``: true is
        ``(obs, action, dobs)``, false ``(obs, action)``, the same model either way.
        """
        kw = dict(d)
        if "use_next_obs" in kw and "inputs" not in kw:
            kw["inputs"] = ("obs", "action", "dobs") if kw.pop("use_next_obs") else (
                "obs", "action")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(kw) - known)
        if unknown:
            raise RewardModelError(f"unknown reward-model config keys: {', '.join(unknown)}")
        for k in ("hidden_sizes", "inputs"):
            if k in kw:
                kw[k] = tuple(kw[k])
        return cls(**kw)


# ----------------------------------------------------------------------------- step inputs

# The feature groups a step's score can see, each a function of the env's RewardContext
# (batched or not), so the env step and a stored trajectory give identical features.
INPUTS: Mapping[str, str] = {
    "obs": "observation before the action [D]",
    "action": "the action taken [A]",
    "dobs": "observation change o_{t+1} - o_t, what the step achieved [D]",
    "prev_action": "the previous step's action, zeros on the first step [A]",
    "daction": "action change a_t - a_{t-1}: an action-rate cost is a per-step function [A]",
    "progress": "step / horizon, in [0, 1) [1]",
    "last": "1 on the episode's last step, else 0: r_t = ... + last_t g(s_T) says how it "
            "ends [1]",
    "final": "the state the episode ends in, o_{t+1} on its last step, zeros before: "
             "a rule about how it ends is a function of this group alone [D]",
    "start": "cup and gripper displacement from where the episode began [6]",
    "jerk": "gripper jerk, third difference of its positions g_{t+1}-3g_t+3g_{t-1}-g_{t-2} "
            "[3]",
    "scene": "what a viewer of the video sees, as numbers (`SCENE_FEATURES`): cup-goal "
             "distance, tilt, placed, held, lift, cup and gripper speed, command change "
             "and size; a judgement of one of these is a weight on one input [9]",
    "relative": "the scene's motions against the task's size (`RELATIVE_FEATURES`): the "
                "cup's progress, its motion and its motion on the floor over its start "
                "distance to the marker, the gripper's motion over reach plus carry, and "
                "1 on the step the cup tips over [5]",
    "scene_final": "the scene's distance, tilt, placed, held and lift on the last step, "
                   "zeros before: how it ends, one input each [5]",
}
# The `scene` group's columns, in order, and the subset `scene_final` repeats.
SCENE_FEATURES = ("cup_goal_distance", "cup_tilt", "placed", "held", "cup_lift",
                  "cup_speed", "gripper_speed", "command_change", "command_size")
SCENE_FINAL_FEATURES = SCENE_FEATURES[:5]
RELATIVE_FEATURES = ("cup_progress", "cup_motion", "cup_floor_motion", "gripper_motion",
                     "cup_tips")
# Floor on a start distance used to normalise (m): a cup starting on the marker.
MIN_TASK_DISTANCE = 0.05
# A cup less than this above its start height (m) is on the floor; one whose axis has
# cos(tilt) below TIPPED_COS (tilt > 60 deg) has tipped over.
FLOOR_MARGIN = 0.015
TIPPED_COS = 0.5
# What one step shows from the observations and actions alone (a dataset with no other
# arrays, e.g. a synthetic one, can feed these).
STEP_INPUTS = ("obs", "action", "dobs", "prev_action", "daction", "progress", "last")
# Groups already bounded in [0, 1] are not standardised: the rare `last` indicator would
# become ~sqrt(T) and be clipped.
BOUNDED_INPUTS = ("progress", "last")
# Groups that are zero but on the last step take their statistics from last steps, so
# the end state is standardised as end states vary, not shrunk by the zeros.
LAST_STEP_INPUTS = ("final", "scene_final")
# Dataset arrays (train/dataset.py layout) `context_from_arrays` reads besides obs and
# actions, and those each group needs.
CONTEXT_ARRAYS = ("cup_pos", "cup_up", "gripper_pos", "goal_pos", "grasped", "success")
INPUT_ARRAYS: Mapping[str, tuple[str, ...]] = {
    "start": ("cup_pos", "gripper_pos"), "jerk": ("gripper_pos",),
    "scene": CONTEXT_ARRAYS, "scene_final": CONTEXT_ARRAYS, "relative": CONTEXT_ARRAYS}


def input_sizes(inputs: Sequence[str], obs_size: int, action_size: int) -> dict[str, int]:
    """Width of each feature group, in order."""
    size = {"obs": obs_size, "action": action_size, "dobs": obs_size,
            "prev_action": action_size, "daction": action_size, "progress": 1, "last": 1,
            "final": obs_size, "start": 6, "jerk": 3,
            "scene": len(SCENE_FEATURES), "scene_final": len(SCENE_FINAL_FEATURES),
            "relative": len(RELATIVE_FEATURES)}
    return {g: size[g] for g in inputs}


def n_features(config: RewardModelConfig, obs_size: int, action_size: int) -> int:
    """Width of a step's feature vector."""
    return sum(input_sizes(config.inputs, obs_size, action_size).values())


def step_features(inputs: Sequence[str], ctx: Any) -> Array:
    """A step's raw features ``[..., F]`` from a ``RewardContext`` (any leading dims)."""
    last = (ctx.step >= ctx.horizon - 1).astype(jnp.float32)[..., None]

    def group(g: str) -> Array:
        if g == "obs":
            return ctx.obs
        if g == "action":
            return ctx.action
        if g == "dobs":
            return ctx.next_obs - ctx.obs
        if g == "prev_action":
            return ctx.prev_action
        if g == "daction":
            return ctx.action - ctx.prev_action
        if g == "progress":
            return (ctx.step / ctx.horizon)[..., None]
        if g == "last":
            return last
        if g == "final":
            return ctx.next_obs * last
        if g == "start":
            return jnp.concatenate([ctx.cup_pos - ctx.start_cup_pos,
                                    ctx.gripper_pos - ctx.start_gripper_pos], axis=-1)
        if g == "scene":
            return scene_features(ctx)
        if g == "relative":
            return relative_features(ctx)
        if g == "scene_final":
            return scene_features(ctx)[..., :len(SCENE_FINAL_FEATURES)] * last
        h = ctx.gripper_hist  # jerk; rows: gripper at t-2, t-1, t
        return ctx.gripper_pos - 3 * h[..., 2, :] + 3 * h[..., 1, :] - h[..., 0, :]

    return jnp.concatenate([jnp.asarray(group(g), jnp.float32) for g in inputs], axis=-1)


def scene_features(ctx: Any) -> Array:
    """`SCENE_FEATURES` of a step ``[..., 9]``: the quantities a person judging the video
    would name, each one column, so a rule about one of them is a weight on one input
    (a linear reward over trajectory features, as in Sadigh et al. 2017).

    Distance is horizontal, cup centre to marker; tilt ``1 - cos`` of the cup's axis to
    the vertical; lift the cup's height over its start; speeds are distances moved in
    the step; the command change is the mean squared change of the action (0 on the
    first step, which has no previous command) and the size its mean square.
    """
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    dist = jnp.linalg.norm(ctx.cup_pos[..., :2] - ctx.goal_pos[..., :2], axis=-1)
    tilt = 1.0 - ctx.cup_up[..., 2]
    lift = ctx.cup_pos[..., 2] - ctx.start_cup_pos[..., 2]
    cup_speed = jnp.linalg.norm(ctx.cup_pos - ctx.cup_pos_before, axis=-1)
    grip_speed = jnp.linalg.norm(ctx.gripper_pos - ctx.gripper_hist[..., 2, :], axis=-1)
    change = (jnp.mean(jnp.square(ctx.action - ctx.prev_action), axis=-1)
              * (ctx.step > 0).astype(jnp.float32))
    size = jnp.mean(jnp.square(ctx.action), axis=-1)
    cols = (dist, tilt, ctx.success, ctx.grasped, lift, cup_speed, grip_speed, change, size)
    return jnp.stack([f32(c) for c in cols], axis=-1)


def relative_features(ctx: Any) -> Array:
    """`RELATIVE_FEATURES` of a step ``[..., 5]``: how much of the task a step did, as a
    viewer judges a motion against the distances the scene set (the cup's start distance
    to the marker, the gripper's to the cup), not in metres, and whether the cup tipped
    over on this step (`FLOOR_MARGIN`, `TIPPED_COS`).
    """
    flat = lambda a, b: jnp.linalg.norm(a[..., :2] - b[..., :2], axis=-1)  # noqa: E731
    d0 = jnp.maximum(flat(ctx.start_cup_pos, ctx.goal_pos), MIN_TASK_DISTANCE)
    reach = flat(ctx.start_gripper_pos, ctx.start_cup_pos)
    progress = (flat(ctx.cup_pos_before, ctx.goal_pos) - flat(ctx.cup_pos, ctx.goal_pos)) / d0
    on_floor = (ctx.cup_pos[..., 2] - ctx.start_cup_pos[..., 2] < FLOOR_MARGIN).astype(
        jnp.float32)
    motion = flat(ctx.cup_pos, ctx.cup_pos_before) / d0
    grip = jnp.linalg.norm(ctx.gripper_pos - ctx.gripper_hist[..., 2, :], axis=-1)
    tips = ((ctx.cup_up_before[..., 2] >= TIPPED_COS) & (ctx.cup_up[..., 2] < TIPPED_COS)
            ).astype(jnp.float32)
    return jnp.stack([progress, motion, on_floor * motion, grip / (reach + d0), tips],
                     axis=-1).astype(jnp.float32)


def _context_arrays(inputs: Sequence[str], obs: Any, actions: Any,
                    arrays: Mapping[str, Any] | None) -> dict[str, Any]:
    """What `context_from_arrays` reads: the given arrays, zeros for those no input reads."""
    have = {k: v for k, v in (arrays or {}).items() if k in CONTEXT_ARRAYS}
    have["obs"], have["actions"] = obs, actions
    need = sorted({a for g in inputs for a in INPUT_ARRAYS.get(g, ())} - set(have))
    if need:
        groups = [g for g in inputs if set(INPUT_ARRAYS.get(g, ())) & set(need)]
        raise RewardModelError(
            f"the reward model's inputs {', '.join(groups)} need the dataset arrays "
            f"{', '.join(need)}, which were not given (pass the dataset's arrays)")
    lead_t1 = tuple(np.shape(obs)[:-1])
    zeros = {"cup_pos": lead_t1 + (3,), "cup_up": lead_t1 + (3,),
             "gripper_pos": lead_t1 + (3,), "grasped": lead_t1,
             "success": tuple(np.shape(actions)[:-1]), "goal_pos": lead_t1[:-1] + (3,)}
    for k, shape in zeros.items():
        have.setdefault(k, np.zeros(shape, np.float32))
    return {k: jnp.asarray(v, jnp.float32) for k, v in have.items()}


def dataset_context(inputs: Sequence[str], obs: Any, actions: Any,
                    arrays: Mapping[str, Any] | None = None) -> Any:
    """Every step's ``RewardContext`` of stored trajectories (``context_from_arrays``).

    ``obs [..., T+1, D]``, ``actions [..., T, A]``; ``arrays`` the dataset's other arrays
    (``cup_pos``, ``gripper_pos``, ...). Arrays no input group reads may be absent (a
    dataset of observations only) and are zeros here. Raises :class:`RewardModelError`
    when a group needs an array that is not given.
    """
    from mjx_stretch.rewards import context_from_arrays

    return context_from_arrays(_context_arrays(inputs, obs, actions, arrays))


@functools.partial(jax.jit, static_argnums=0)
def _features_of(inputs: tuple[str, ...], arrays: dict[str, Array]) -> Array:
    """`step_features` of `context_from_arrays`, compiled once per inputs and shapes."""
    from mjx_stretch.rewards import context_from_arrays

    return step_features(inputs, context_from_arrays(arrays))


def trajectory_features(config: RewardModelConfig, obs: Any, actions: Any,
                        arrays: Mapping[str, Any] | None = None) -> Array:
    """Raw step features of stored trajectories, ``[..., T, F]`` (what the env step sees);
    ``dataset_context`` says which ``arrays`` are needed."""
    return _features_of(config.inputs, _context_arrays(config.inputs, obs, actions, arrays))


# ----------------------------------------------------------------------------- networks


class StepMLP(nn.Module):
    """Scores one step from its normalised features: ``[..., F] -> [...]``.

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


class SegmentWeights(nn.Module):
    """Importance logits of a segment's steps: ``[..., T, F] -> [..., T]`` (Kim et al. 2023).

    Pre-norm transformer blocks (bidirectional self-attention: the weights are used
    offline only, on whole segments) over step embeddings that also see the position
    ``t / T`` and a last-step flag, so "how it ends" can get the weight. The output
    layer starts at zero: an untrained model weights the steps as the aggregation does.
    """

    width: int = 32
    layers: int = 1
    heads: int = 2

    @nn.compact
    def __call__(self, x: Array) -> Array:
        t = x.shape[-2]
        pos = jnp.arange(t, dtype=jnp.float32) / t
        extra = jnp.stack([pos, (jnp.arange(t) == t - 1).astype(jnp.float32)], axis=-1)
        extra = jnp.broadcast_to(extra, (*x.shape[:-1], 2))
        h = nn.Dense(self.width)(jnp.concatenate([x, extra], axis=-1))
        for _ in range(self.layers):
            h = h + nn.MultiHeadDotProductAttention(
                num_heads=self.heads, qkv_features=self.width,
                deterministic=True)(nn.LayerNorm()(h))  # self-attention: keys = queries
            y = nn.gelu(nn.Dense(2 * self.width)(nn.LayerNorm()(h)))
            h = h + nn.Dense(self.width)(y)
        return nn.Dense(1, kernel_init=nn.initializers.zeros)(nn.LayerNorm()(h))[..., 0]


def _head(config: RewardModelConfig) -> StepMLP:
    return StepMLP(config.hidden_sizes, config.activation)


def _weights_net(config: RewardModelConfig) -> SegmentWeights:
    return SegmentWeights(config.segment_width, config.segment_layers, config.segment_heads)


def head_params(config: RewardModelConfig, params: PyTree) -> PyTree:
    """The per-step MLP's params (what the env step evaluates) from the model's params."""
    return params["head"] if config.architecture == "segment" else params


@struct.dataclass
class NormStats:
    """Statistics of the training data stored with the model (all arrays, so data).

    ``in_mean``/``in_std`` ``[F]`` standardise each step feature (groups in
    ``BOUNDED_INPUTS`` keep 0/1); ``score_mean``/``score_std`` ``[M]`` standardise
    each ensemble member's step score over the dataset's steps; ``out_scale``/
    ``out_shift`` then map the member average onto the per-step statistics of the
    hand-coded reward, so SAC hyperparameters tuned for that reward carry over
    (identity when those statistics are not known).
    """

    in_mean: Array
    in_std: Array
    score_mean: Array
    score_std: Array
    out_shift: Array
    out_scale: Array

    @classmethod
    def identity(cls, n_in: int, ensemble: int = 1) -> NormStats:
        """No-op statistics, the starting point before any data is seen."""
        f = jnp.float32
        return cls(in_mean=jnp.zeros((n_in,), f), in_std=jnp.ones((n_in,), f),
                   score_mean=jnp.zeros((ensemble,), f), score_std=jnp.ones((ensemble,), f),
                   out_shift=jnp.zeros((), f), out_scale=jnp.ones((), f))

    def to_dict(self) -> dict[str, Array]:
        """Plain dict of the fields (what checkpoints store)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def input_stats(config: RewardModelConfig, features: np.ndarray, obs_size: int,
                action_size: int) -> dict[str, np.ndarray]:
    """Per-feature mean/std over every step of raw features ``[..., T, F]``.

    Constant features (std below 1e-6: e.g. a goal that never moves in a dataset) get
    std 1 so they are centred, not blown up; bounded groups keep mean 0, std 1; the
    groups of ``LAST_STEP_INPUTS``, zero but on the last step, take theirs from last steps.
    """
    steps = np.asarray(features, np.float64)
    x = steps.reshape(-1, steps.shape[-1])
    m, s = x.mean(0), x.std(0)
    i = 0
    for g, n in input_sizes(config.inputs, obs_size, action_size).items():
        if g in BOUNDED_INPUTS:
            m[i:i + n], s[i:i + n] = 0.0, 1.0
        elif g in LAST_STEP_INPUTS:
            last = steps[..., -1, i:i + n].reshape(-1, n)
            m[i:i + n], s[i:i + n] = last.mean(0), last.std(0)
        i += n
    s = np.where(s < _STD_FLOOR, 1.0, s)
    return {"in_mean": m.astype(np.float32), "in_std": s.astype(np.float32)}


# ----------------------------------------------------------------------------- scoring


def init_mlp(config: RewardModelConfig, obs_size: int, action_size: int,
             rng: Array) -> PyTree:
    """Fresh model params stacked over ``config.ensemble`` members (leading axis M).

    ``mlp``: the per-step MLP's params; ``segment``: ``{"head": those, "weights": the
    transformer's}``.
    """
    n_in = n_features(config, obs_size, action_size)
    x = jnp.zeros((n_in,), jnp.float32)
    keys = jax.random.split(rng, config.ensemble)

    def one(k: Array) -> PyTree:
        k_head, k_w = jax.random.split(k)
        if config.architecture != "segment":
            return _head(config).init(k, x)["params"]
        seg = jnp.zeros((2, n_in), jnp.float32)
        return {"head": _head(config).init(k_head, x)["params"],
                "weights": _weights_net(config).init(k_w, seg)["params"]}

    # One compiled program: op by op, a transformer's init compiles dozens of kernels.
    return jax.jit(jax.vmap(one))(keys)


def normalise_inputs(config: RewardModelConfig, norm: NormStats, features: Array) -> Array:
    """Standardised, clipped features ``[..., F]`` (the networks' input)."""
    return jnp.clip((features - norm.in_mean) / norm.in_std,
                    -config.input_clip, config.input_clip)


def member_step_scores(config: RewardModelConfig, params: PyTree, norm: NormStats,
                       features: Array) -> Array:
    """Raw step scores ``s_t`` of every member from raw features: ``[..., F] -> [M, ...]``."""
    x = normalise_inputs(config, norm, features)
    head = head_params(config, params)
    return jax.vmap(lambda p: _head(config).apply({"params": p}, x))(head)


def aggregation_weights(config: RewardModelConfig, horizon: int) -> Array:
    """The aggregation's step weights ``c_t`` ``[T]``: ``1/T``, ``1``, or
    ``gamma^(T-1-t) / sum_k gamma^k`` (discounted: weighted to the end, summing to 1)."""
    t = jnp.arange(horizon, dtype=jnp.float32)
    if config.aggregation == "mean":
        return jnp.full((horizon,), 1.0 / horizon, jnp.float32)
    if config.aggregation == "sum":
        return jnp.ones((horizon,), jnp.float32)
    w = jnp.power(jnp.float32(config.gamma), horizon - 1 - t)
    return w / jnp.sum(w)


def weight_total(config: RewardModelConfig, horizon: int) -> float:
    """``sum_t c_t``: T for the sum, 1 otherwise (segment weights keep it)."""
    return float(horizon) if config.aggregation == "sum" else 1.0


def step_weight(config: RewardModelConfig, step: Array, horizon: Array) -> Array | float:
    """The env's weight on step ``step`` of ``horizon``: ``T c_t / sum_t c_t``.

    So the episode return of the env's reward is ``T / sum_t c_t`` times the trajectory
    logit the model was trained on: the ordering of episodes that SAC's return follows is
    the model's. 1 for the mean and the sum; the segment architecture's learned weights
    need the whole segment, so the env uses the aggregation's.
    """
    if config.aggregation != "discounted":
        return 1.0
    g = jnp.float32(config.gamma)
    total = horizon if config.gamma == 1.0 else (1.0 - jnp.power(g, horizon)) / (1.0 - g)
    return horizon * jnp.power(g, horizon - 1.0 - step) / total


def member_scores_and_weights(config: RewardModelConfig, params: PyTree, norm: NormStats,
                              features: Array) -> tuple[Array, Array]:
    """Step scores and trajectory weights of whole segments: features ``[..., T, F]`` ->
    ``s, c`` both ``[M, ..., T]``; the member's logit is ``sum_t c_t s_t``.

    ``mlp``: ``c`` is the aggregation's. ``segment``: ``c = softmax_t(a_t + log c0_t) *
    sum c0`` with ``a`` the transformer's importance logits and ``c0`` the aggregation's
    weights, so the weights keep the aggregation's total (the standardisation below
    still applies) and an untrained transformer (``a = 0``) is the plain aggregation.
    """
    x = normalise_inputs(config, norm, features)
    horizon = features.shape[-2]
    c0 = aggregation_weights(config, horizon)

    def one(p: PyTree) -> tuple[Array, Array]:
        s = _head(config).apply({"params": head_params(config, p)}, x)
        if config.architecture != "segment":
            return s, jnp.broadcast_to(c0, s.shape)
        a = _weights_net(config).apply({"params": p["weights"]}, x)
        c = jax.nn.softmax(a + jnp.log(c0), axis=-1) * weight_total(config, horizon)
        return s, c

    return jax.vmap(one)(params)


def member_trajectory_logits(config: RewardModelConfig, params: PyTree, norm: NormStats,
                             features: Array) -> Array:
    """Raw trajectory logits per member from raw features ``[..., T, F]`` -> ``[M, ...]``."""
    s, c = member_scores_and_weights(config, params, norm, features)
    return jnp.sum(c * s, axis=-1)


def standardise_members(norm: NormStats, member_values: Array) -> Array:
    """``(s_m - mean_m) / std_m`` for values with the member axis first ``[M, ...]``."""
    extra = (1,) * (member_values.ndim - 1)
    return ((member_values - norm.score_mean.reshape(-1, *extra))
            / norm.score_std.reshape(-1, *extra))


def normalised_step_reward(config: RewardModelConfig, params: PyTree, norm: NormStats,
                           features: Array, step: Array, horizon: Array) -> Array:
    """The learned per-step reward SAC sees, from raw features ``[..., F] -> [...]``.

    Each member's score standardised by its own dataset statistics, averaged over
    members, weighted by the aggregation's ``step_weight``, then mapped by
    ``out_scale``/``out_shift``. For the mean and the sum a positive affine map of
    ``s_t`` per member, so for one member the ordering of trajectories (and the
    paper's ``log(p/(1-p))`` up to scale and shift) is unchanged.
    """
    z = standardise_members(norm, member_step_scores(config, params, norm, features))
    w = step_weight(config, step, horizon)
    return jnp.mean(z, axis=0) * w * norm.out_scale + norm.out_shift


def ensemble_trajectory_logit(config: RewardModelConfig, norm: NormStats,
                              member_logits: Array, horizon: int) -> Array:
    """Weighted sum of the normalised step scores from raw member logits ``[M, ...]``.

    ``sum_t c_t (s_t - mu)/sigma = (logit - mu sum_t c_t)/sigma``. This orders
    trajectories as the return of the env's reward does (``step_weight``), so held-out
    accuracy is measured on it.
    """
    c = weight_total(config, horizon)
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
    """The fields of ``mjx_stretch.rewards.RewardContext`` every model reads (the
    ``start`` and ``jerk`` inputs also read the cup and gripper positions)."""

    obs: Array
    action: Array
    next_obs: Array
    prev_action: Array
    step: Array
    horizon: Array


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
        norm = NormStats.identity(n_features(self.config, self.obs_size, self.action_size),
                                  self.config.ensemble)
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
        # Only the per-step MLP runs here (a segment model's transformer weights steps
        # offline and needs the whole segment), so the env step costs a small MLP.
        learned = normalised_step_reward(self.config, params.mlp, params.norm,
                                         step_features(self.config.inputs, ctx), ctx.step,
                                         ctx.horizon)
        hand_reward, hand_terms = self.hand(params.hand, ctx)
        reward = params.hand_weight * hand_reward + params.learned_weight * learned
        terms = dict(hand_terms)
        terms["hand"] = hand_reward
        terms["learned"] = learned
        return reward, terms

    def trajectory_logits(self, params: LearnedRewardParams, obs: Array, actions: Array,
                          arrays: Mapping[str, Any] | None = None) -> Array:
        """Ensemble trajectory logit (normalised, before the final affine map).

        ``obs [..., T+1, D]`` (dataset layout), ``actions [..., T, A]``, ``arrays`` the
        dataset's other arrays where the inputs need them -> ``[...]``; the higher of two
        is the predicted preferred trajectory.
        """
        feats = trajectory_features(self.config, obs, actions, arrays)
        raw = member_trajectory_logits(self.config, params.mlp, params.norm, feats)
        return ensemble_trajectory_logit(self.config, params.norm, raw, actions.shape[-2])


def with_blend(params: LearnedRewardParams, hand_weight: float,
               learned_weight: float) -> LearnedRewardParams:
    """The same reward with another blend (new data for a jitted step, no retrace)."""
    return params.replace(hand_weight=jnp.asarray(hand_weight, jnp.float32),
                          learned_weight=jnp.asarray(learned_weight, jnp.float32))


hand_coded_only = functools.partial(with_blend, hand_weight=1.0, learned_weight=0.0)
learned_only = functools.partial(with_blend, hand_weight=0.0, learned_weight=1.0)
