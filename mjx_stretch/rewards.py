"""Reward functions for the cup task, called by the env with their own parameters.

The env never bakes a reward into its step: it builds a `RewardContext` of what just
happened and calls ``reward_fn(params, ctx)``.  Because ``params`` is a pytree passed
in as data, a jitted step that takes it as an argument runs a new reward (another
learned model, or the switch from hand-coded to learned) without tracing again.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jp

PyTree = Any


class RewardContext(NamedTuple):
    """What one control step did, as a reward function sees it (unbatched).

    Besides the step itself it carries the episode's memory that per-step forms of
    trajectory-level judgements need: the previous action (action-rate and jerk costs),
    the step's index and the horizon (progress, "how it ends"), the episode's start
    (distances normalised by where the cup began) and the gripper's last positions
    (jerk).  `context_from_arrays` builds the same fields from a stored trajectory, so
    a reward trained offline and evaluated in the env step sees identical inputs.
    """

    obs: jax.Array  # observation before the action
    action: jax.Array  # the action taken, clipped to [-1, 1]
    next_obs: jax.Array  # observation after the step
    gripper_pos: jax.Array  # point between the fingertips, after the step
    cup_pos: jax.Array  # cup centre, after the step
    goal_pos: jax.Array  # goal marker centre (on the floor)
    cup_up: jax.Array  # cup's z axis in world coordinates, after the step
    grasped: jax.Array  # 0/1: both fingers touch the cup, after the step
    success: jax.Array  # 0/1: the paper's success test after the step
    prev_action: jax.Array  # the previous step's action; zeros on an episode's first
    step: jax.Array  # index of this step in its episode, 0-based (float)
    horizon: jax.Array  # steps in an episode (float); step == horizon - 1 is the last
    start_cup_pos: jax.Array  # cup centre at reset
    start_gripper_pos: jax.Array  # gripper at reset
    cup_pos_before: jax.Array  # cup centre before the step
    cup_up_before: jax.Array  # cup's z axis before the step
    gripper_hist: jax.Array  # [3, 3] gripper at steps t-2, t-1, t (before the action);
    #                          the reset position stands in before the episode began


def context_shapes(obs_size: int, action_size: int) -> dict[str, tuple[int, ...]]:
    """Shapes of one step's `RewardContext` fields (what a dummy context needs)."""
    v3 = (3,)
    return {"obs": (obs_size,), "action": (action_size,), "next_obs": (obs_size,),
            "gripper_pos": v3, "cup_pos": v3, "goal_pos": v3, "cup_up": v3,
            "grasped": (), "success": (), "prev_action": (action_size,), "step": (),
            "horizon": (), "start_cup_pos": v3, "start_gripper_pos": v3,
            "cup_pos_before": v3, "cup_up_before": v3, "gripper_hist": (3, 3)}


def dummy_context(obs_size: int, action_size: int) -> RewardContext:
    """A context of zeros (for tracing a reward's output structure)."""
    return RewardContext(**{k: jp.zeros(s) for k, s in context_shapes(
        obs_size, action_size).items()})


def context_from_arrays(arrays: Mapping[str, Any]) -> RewardContext:
    """Every step's `RewardContext` of stored trajectories, time axis before the field's.

    ``arrays`` in the dataset layout (train/dataset.py): ``obs``, ``cup_pos``,
    ``cup_up``, ``gripper_pos`` ``[..., T+1, .]`` (index 0 the reset state),
    ``grasped [..., T+1]``, ``actions [..., T, A]``, ``success [..., T]``,
    ``goal_pos [..., 3]``.  Returns fields of shape ``[..., T, ...]``: step ``t`` is
    what the env's step ``t`` passed to its reward, so rewards computed from a dataset
    equal those the env paid.
    """
    a = {k: jp.asarray(v, jp.float32) for k, v in arrays.items()
         if k in ("obs", "actions", "cup_pos", "cup_up", "gripper_pos", "goal_pos",
                  "grasped", "success")}
    actions = jp.clip(jp.nan_to_num(a["actions"]), -1.0, 1.0)
    t = actions.shape[-2]
    lead = actions.shape[:-2]
    grip = a["gripper_pos"]
    first = lambda x: x[..., :1, :]  # noqa: E731
    # Gripper at t-2 and t-1 for every step t, the reset position before the start.
    padded = jp.concatenate([first(grip), first(grip), grip], axis=-2)     # [..., T+3, 3]
    hist = jp.stack([padded[..., 0:t, :], padded[..., 1:t + 1, :], padded[..., 2:t + 2, :]],
                    axis=-2)                                               # [..., T, 3, 3]
    tile = lambda x: jp.broadcast_to(x[..., None, :], (*lead, t, x.shape[-1]))  # noqa: E731
    return RewardContext(
        obs=a["obs"][..., :-1, :], action=actions, next_obs=a["obs"][..., 1:, :],
        gripper_pos=grip[..., 1:, :], cup_pos=a["cup_pos"][..., 1:, :],
        goal_pos=tile(a["goal_pos"]), cup_up=a["cup_up"][..., 1:, :],
        grasped=a["grasped"][..., 1:], success=a["success"],
        prev_action=jp.concatenate([jp.zeros_like(actions[..., :1, :]),
                                    actions[..., :-1, :]], axis=-2),
        step=jp.broadcast_to(jp.arange(t, dtype=jp.float32), (*lead, t)),
        horizon=jp.full((*lead, t), float(t), jp.float32),
        start_cup_pos=tile(a["cup_pos"][..., 0, :]),
        start_gripper_pos=tile(grip[..., 0, :]),
        cup_pos_before=a["cup_pos"][..., :-1, :], cup_up_before=a["cup_up"][..., :-1, :],
        gripper_hist=hist)


class RewardFn(Protocol):
    """A reward: ``init_params()`` once, then ``__call__(params, ctx)`` every step."""

    def init_params(self) -> PyTree: ...

    def __call__(
        self, params: PyTree, ctx: RewardContext
    ) -> tuple[jax.Array, dict[str, jax.Array]]: ...


@dataclasses.dataclass(frozen=True)
class HandCodedRewardConfig:
    """Weights of the paper's hand-coded distance reward (Assistive Gym style).

    r = -reach * |gripper - cup| - goal * |cup base - goal|
        + grip * holding * (1 - success) - step + success_bonus * success
    """

    reach: float = 1.0
    goal: float = 3.0
    grip: float = 0.25
    step: float = 0.05
    success_bonus: float = 2.0
    cup_half_height: float = 0.05  # to find the cup's base from its centre

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or v != v:
                raise ValueError(f"HandCodedRewardConfig.{f.name} must be a number, got {v!r}")
        if self.cup_half_height <= 0:
            raise ValueError("HandCodedRewardConfig.cup_half_height must be > 0")


def cup_base(cup_pos: jax.Array, cup_up: jax.Array, half_height: float | jax.Array) -> jax.Array:
    """Centre of the cup's bottom face."""
    return cup_pos - cup_up * half_height


def reach_distance(ctx: RewardContext) -> jax.Array:
    return jp.linalg.norm(ctx.gripper_pos - ctx.cup_pos)


def goal_distance(ctx: RewardContext, half_height: float | jax.Array) -> jax.Array:
    return jp.linalg.norm(cup_base(ctx.cup_pos, ctx.cup_up, half_height) - ctx.goal_pos)


@dataclasses.dataclass(frozen=True)
class HandCodedReward:
    """The paper's control condition: a distance reward with every term reported."""

    config: HandCodedRewardConfig = HandCodedRewardConfig()

    def init_params(self) -> dict[str, jax.Array]:
        return {f.name: jp.float32(getattr(self.config, f.name))
                for f in dataclasses.fields(self.config)}

    def __call__(
        self, params: dict[str, jax.Array], ctx: RewardContext
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        terms = {
            "reach": -params["reach"] * reach_distance(ctx),
            "goal": -params["goal"] * goal_distance(ctx, params["cup_half_height"]),
            "grip": params["grip"] * ctx.grasped * (1.0 - ctx.success),
            "step": -params["step"] * jp.ones(()),
            "success": params["success_bonus"] * ctx.success,
        }
        return sum(terms.values()), terms


def reach_scale(ctx: RewardContext) -> jax.Array:
    """The episode's start reach + start cup-goal distance (the raters' travel
    normaliser), at least 0.1 m: one number per episode, so computed once per step."""
    f32 = lambda x: jp.nan_to_num(jp.asarray(x, jp.float32))  # noqa: E731
    start_cup = f32(ctx.start_cup_pos)
    scale = (jp.linalg.norm(f32(ctx.start_gripper_pos) - start_cup)
             + jp.linalg.norm(start_cup[:2] - f32(ctx.goal_pos)[:2]))
    return jp.maximum(scale, 0.1)


def reach_potential(gripper_pos: jax.Array, cup_pos: jax.Array, scale: jax.Array
                    ) -> jax.Array:
    """Phi = -|gripper - cup| / `reach_scale`: 0 touching the cup, about -1/2 at the
    start."""
    f32 = lambda x: jp.nan_to_num(jp.asarray(x, jp.float32))  # noqa: E731
    return -jp.linalg.norm(f32(gripper_pos) - f32(cup_pos)) / scale


@dataclasses.dataclass(frozen=True)
class ReachShaping:
    """``base``'s reward plus potential-based shaping towards the cup (Ng et al. 1999):
    ``F = weight * (gamma * Phi(s') - Phi(s))`` with Phi `reach_potential`.

    Why: a reward about how the cup is moved (the raters' score, a preference model)
    pays nothing until the cup moves, so SAC may never find the cup. A potential-based
    term guides exploration there without changing which policy is optimal (with
    ``gamma`` SAC's discount), unlike a hand-coded blend, which also rewards its own
    way of moving the cup. ``weight`` and ``gamma`` are params (data): 0 turns it off
    in the same compiled step. Reported as the term ``shaping``.
    """

    base: RewardFn
    gamma: float = 0.97
    weight: float = 0.0

    def init_params(self) -> dict[str, Any]:
        return {"base": self.base.init_params(), "weight": jp.float32(self.weight),
                "gamma": jp.float32(self.gamma)}

    def __call__(self, params: dict[str, Any], ctx: RewardContext
                 ) -> tuple[jax.Array, dict[str, jax.Array]]:
        reward, terms = self.base(params["base"], ctx)
        if "shaping" in terms:
            raise ValueError("the base reward already reports a term 'shaping'")
        scale = reach_scale(ctx)
        before = reach_potential(ctx.gripper_hist[..., 2, :], ctx.cup_pos_before, scale)
        after = reach_potential(ctx.gripper_pos, ctx.cup_pos, scale)
        shaping = params["weight"] * (params["gamma"] * after - before)
        return reward + shaping, {**terms, "shaping": shaping}

