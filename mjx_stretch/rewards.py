"""Reward functions for the cup task, called by the env with their own parameters.

The env never bakes a reward into its step: it builds a `RewardContext` of what just
happened and calls ``reward_fn(params, ctx)``.  Because ``params`` is a pytree passed
in as data, a jitted step that takes it as an argument runs a new reward (another
learned model, or the switch from hand-coded to learned) without tracing again.
"""

from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple, Protocol

import jax
import jax.numpy as jp

PyTree = Any


class RewardContext(NamedTuple):
    """What one control step did, as a reward function sees it (unbatched)."""

    obs: jax.Array  # observation before the action
    action: jax.Array  # the action taken, clipped to [-1, 1]
    next_obs: jax.Array  # observation after the step
    gripper_pos: jax.Array  # point between the fingertips, after the step
    cup_pos: jax.Array  # cup centre
    goal_pos: jax.Array  # goal marker centre (on the floor)
    cup_up: jax.Array  # cup's z axis in world coordinates
    grasped: jax.Array  # 0/1: both fingers touch the cup
    success: jax.Array  # 0/1: the paper's success test after the step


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
