"""Batched rollouts: one jitted ``vmap`` over episodes of a ``lax.scan`` over time."""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jp
from brax.envs.base import Env, State

# policy(state, rng) -> action, for one (unbatched) env state.
StatePolicy = Callable[[State, jax.Array], jax.Array]


def rollout(env: Env, policy: StatePolicy, rng: jax.Array, n_episodes: int,
            episode_length: int | None = None) -> dict[str, jax.Array]:
    """Run ``n_episodes`` fixed-horizon episodes; return per-step arrays.

    Returns ``obs [B, T+1, D]``, ``actions [B, T, A]``, ``reward [B, T]``, every
    ``state.metrics`` entry as ``[B, T]`` and, for envs with ``trajectory_features``,
    every feature as ``[B, T+1, ...]`` (index 0 is the reset state).
    Not jitted itself: wrap it in ``jax.jit`` with static sizes, or call the
    jitted `make_rollout_fn`.
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    horizon = episode_length or env.config.episode_length  # type: ignore[attr-defined]
    feats_fn = getattr(env, "trajectory_features", None)

    def one(key: jax.Array) -> dict[str, jax.Array]:
        k_reset, k_act = jax.random.split(key)
        s0 = env.reset(k_reset)

        def body(s: State, k: jax.Array) -> tuple[State, dict[str, jax.Array]]:
            a = policy(s, k)
            s2 = env.step(s, a)
            out = {"obs": s2.obs, "actions": jp.clip(a, -1, 1), "reward": s2.reward,
                   "done": s2.done, **{f"metrics/{k}": v for k, v in s2.metrics.items()}}
            if feats_fn is not None:
                out.update({f"features/{k}": v for k, v in feats_fn(s2).items()})
            return s2, out

        _, traj = jax.lax.scan(body, s0, jax.random.split(k_act, horizon))
        traj["obs"] = jp.concatenate([s0.obs[None], traj["obs"]])
        if feats_fn is not None:
            f0 = feats_fn(s0)
            for k, v in f0.items():
                traj[f"features/{k}"] = jp.concatenate([v[None], traj[f"features/{k}"]])
        return traj

    return jax.vmap(one)(jax.random.split(rng, n_episodes))


def make_rollout_fn(env: Env, policy: StatePolicy, n_episodes: int,
                    episode_length: int | None = None) -> Callable[[jax.Array], dict]:
    """A jitted ``rng -> rollout`` for fixed sizes (compiles once)."""
    return jax.jit(lambda rng: rollout(env, policy, rng, n_episodes, episode_length))
