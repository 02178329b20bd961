"""A tiny pure-JAX brax env for tests and quick CPU checks of the SAC loop.

`PointMassEnv` is a 2-D point that moves by its (clipped) action towards a random
target.  It is deliberately not the cup task, so a test that SAC learns it shows the
loop works with any brax env, and it compiles in a second or two on a CPU.  It
follows the same reward-params protocol as the cup env (`reward_params`,
`with_reward_params`, `reward/<term>` and `success` metrics,
`trajectory_features`), so the training and evaluation code paths that depend on
that protocol are exercised without MuJoCo.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State


@dataclasses.dataclass(frozen=True)
class PointMassConfig:
    """Shape of the toy task."""

    episode_length: int = 25
    speed: float = 0.2  # distance moved per step at |action| = 1
    success_radius: float = 0.15  # success: closer than this to the target
    arena: float = 1.0  # start and target drawn uniformly in [-arena, arena]^2
    # Test hook: after this many steps of an env's life (across auto-resets) the
    # reward turns NaN; -1 never.  Lets a test reach a NaN loss deterministically.
    nan_reward_after: int = -1


def _default_reward_params() -> dict[str, jax.Array]:
    return {"dist": jnp.float32(1.0), "action": jnp.float32(0.05), "success": jnp.float32(0.0)}


class PointMassEnv(Env):
    """Reach a random 2-D target; obs = [pos, target - pos]; action = velocity in [-1,1]^2."""

    def __init__(
        self, config: PointMassConfig = PointMassConfig(), reward_params: Any = None
    ) -> None:
        self.config = config
        self._reward_params = _default_reward_params() if reward_params is None else reward_params

    # -- reward-params protocol ------------------------------------------------
    @property
    def reward_params(self) -> Any:
        return self._reward_params

    def with_reward_params(self, params: Any) -> PointMassEnv:
        """A copy bound to new reward weights (used inside jitted code)."""
        return PointMassEnv(self.config, params)

    # -- brax Env ---------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return 4

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "jax"

    def _obs(self, pos: jax.Array, target: jax.Array) -> jax.Array:
        return jnp.concatenate([pos, target - pos])

    def _metrics(self, pos: jax.Array, target: jax.Array, terms: dict[str, jax.Array]) -> dict:
        dist = jnp.linalg.norm(target - pos)
        metrics = {f"reward/{k}": v for k, v in terms.items()}
        metrics["success"] = (dist < self.config.success_radius).astype(jnp.float32)
        metrics["dist"] = dist
        return metrics

    def reset(self, rng: jax.Array) -> State:
        k_pos, k_target = jax.random.split(rng)
        a = self.config.arena
        pos = jax.random.uniform(k_pos, (2,), minval=-a, maxval=a)
        target = jax.random.uniform(k_target, (2,), minval=-a, maxval=a)
        zero = jnp.zeros(())
        terms = {"dist": zero, "action": zero, "success": zero}
        return State(
            pipeline_state={"pos": pos, "target": target},
            obs=self._obs(pos, target),
            reward=zero,
            done=zero,
            metrics=self._metrics(pos, target, terms),
            info={"life_steps": jnp.zeros((), jnp.int32)},
        )

    def step(self, state: State, action: jax.Array) -> State:
        action = jnp.clip(action, -1.0, 1.0)
        pos, target = state.pipeline_state["pos"], state.pipeline_state["target"]
        a = self.config.arena
        pos = jnp.clip(pos + self.config.speed * action, -1.5 * a, 1.5 * a)
        dist = jnp.linalg.norm(target - pos)
        success = (dist < self.config.success_radius).astype(jnp.float32)
        p = self._reward_params
        terms = {
            "dist": -p["dist"] * dist,
            "action": -p["action"] * jnp.sum(action**2),
            "success": p["success"] * success,
        }
        reward = sum(terms.values())
        life = state.info["life_steps"] + 1
        if self.config.nan_reward_after >= 0:
            reward = jnp.where(life > self.config.nan_reward_after, jnp.nan, reward)
        info = dict(state.info)
        info["life_steps"] = life
        # Keep keys wrappers added (brax's EvalWrapper puts 'reward' in metrics).
        metrics = {**state.metrics, **self._metrics(pos, target, terms)}
        return state.replace(
            pipeline_state={"pos": pos, "target": target},
            obs=self._obs(pos, target),
            reward=reward,
            metrics=metrics,
            info=info,
        )

    def trajectory_features(self, state: State) -> dict[str, jax.Array]:
        """Same role as the cup env's: what datasets and videos read (unbatched)."""
        pos = state.pipeline_state["pos"]
        return {
            "qpos": pos,
            "goal_pos": state.pipeline_state["target"],
            "success": state.metrics["success"],
        }
