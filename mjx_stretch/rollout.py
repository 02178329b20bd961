"""Rollouts of a policy in any brax env, and what they measure.

Two shapes of the same loop (a ``vmap`` over episodes of a ``lax.scan`` over time):
`rollout` keeps every step (videos, the raters, tests); `make_rollout` reduces
on the fly to what evaluation needs (return, reward terms, success and the other
metrics at the last counted step), so 1000 episodes cost no more memory than one
batch.  Training-time evaluation (train.sac), `evaluate_policy` and the
eval.evaluate command all run `make_rollout`; success is `summarize`'s alone.

The reward-params protocol (docs/INTERFACES.md) lives here too: an env whose
reward params are data of the compiled step, rebound inside a trace.
"""

from __future__ import annotations

import dataclasses
import importlib
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from brax.envs.base import Env, State

from common.stats import wilson_interval

PyTree = Any
PolicyFn = Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]
RolloutFn = Callable[[PyTree, PyTree, jax.Array], dict[str, Any]]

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
            out = {"obs": s2.obs, "actions": jnp.clip(a, -1, 1), "reward": s2.reward,
                   "done": s2.done, **{f"metrics/{k}": v for k, v in s2.metrics.items()}}
            if feats_fn is not None:
                out.update({f"features/{k}": v for k, v in feats_fn(s2).items()})
            return s2, out

        _, traj = jax.lax.scan(body, s0, jax.random.split(k_act, horizon))
        traj["obs"] = jnp.concatenate([s0.obs[None], traj["obs"]])
        if feats_fn is not None:
            f0 = feats_fn(s0)
            for k, v in f0.items():
                traj[f"features/{k}"] = jnp.concatenate([v[None], traj[f"features/{k}"]])
        return traj

    return jax.vmap(one)(jax.random.split(rng, n_episodes))


def make_rollout_fn(env: Env, policy: StatePolicy, n_episodes: int,
                    episode_length: int | None = None) -> Callable[[jax.Array], dict]:
    """A jitted ``rng -> rollout`` for fixed sizes (compiles once)."""
    return jax.jit(lambda rng: rollout(env, policy, rng, n_episodes, episode_length))


# --------------------------------------------------------------------------------------
# The reward-params protocol (docs/INTERFACES.md), shared with train.sac
# --------------------------------------------------------------------------------------
def has_reward_params(env: Any) -> bool:
    """Whether ``env`` follows the reward-params protocol (rebindable reward)."""
    return hasattr(env, "with_reward_params") and hasattr(env, "reward_params")


def reward_params_of(env: Any) -> PyTree:
    """The env's current reward params, or None for envs without the protocol."""
    return env.reward_params if has_reward_params(env) else None


def bind_reward_params(env: Any, reward_params: PyTree) -> Any:
    """``env`` rebound to ``reward_params`` (call inside a trace: params stay data)."""
    if reward_params is None or not has_reward_params(env):
        return env
    return env.with_reward_params(reward_params)


def resolve_episode_length(env: Any, episode_length: int | None) -> int:
    """An explicit length, else the env config's ``episode_length``."""
    if episode_length is not None:
        return int(episode_length)
    cfg = getattr(env, "config", None)
    if cfg is not None and getattr(cfg, "episode_length", None) is not None:
        return int(cfg.episode_length)
    raise ValueError(
        f"{type(env).__name__} has no config.episode_length; pass episode_length explicitly"
    )


@dataclasses.dataclass(frozen=True)
class EvalResult:
    """Summary of N evaluation episodes (JSON-ready through ``to_dict``)."""

    n_episodes: int
    deterministic: bool
    seed: int
    episode_length: int
    success_rate: float  # fraction of episodes whose `success` metric is 1 at the final step
    success_ci95: tuple[float, float]  # Wilson 95% interval of success_rate
    mean_return: float
    std_return: float
    reward_terms: dict[str, float]  # mean over episodes of each reward/<term> summed over time
    final_metrics: dict[str, float]  # mean over episodes of every other metric at the final step
    wall_s: float = 0.0
    video_path: str | None = None

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["success_ci95"] = list(self.success_ci95)
        return d


def summarize(
    out: dict[str, Any], *, deterministic: bool, seed: int, episode_length: int
) -> EvalResult:
    """Host-side reduction of a rollout's per-episode arrays to an `EvalResult`."""
    returns = np.asarray(out["returns"], np.float64)
    n = int(returns.shape[0])
    final = {k: np.asarray(v, np.float64) for k, v in out["final"].items()}
    if "success" in final:
        succ = float(np.sum(final["success"] > 0.5))
        rate = succ / n
        ci = wilson_interval(succ, n)
    else:
        rate, ci = float("nan"), (float("nan"), float("nan"))
    return EvalResult(
        n_episodes=n,
        deterministic=deterministic,
        seed=seed,
        episode_length=episode_length,
        success_rate=rate,
        success_ci95=ci,
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        reward_terms={k: float(np.mean(v)) for k, v in sorted(out["terms"].items())},
        final_metrics={k: float(v.mean()) for k, v in sorted(final.items()) if k != "success"},
    )


# --------------------------------------------------------------------------------------
# The rollout
# --------------------------------------------------------------------------------------
def make_rollout(
    env: Any,
    policy_fn: PolicyFn,
    n_episodes: int,
    episode_length: int,
    deterministic: bool,
    n_record: int = 0,
    mesh: jax.sharding.Mesh | None = None,
) -> RolloutFn:
    """A pure ``rollout(params, reward_params, key) -> per-episode arrays``.

    Episodes run the unwrapped env for exactly ``episode_length`` steps (the cup
    task has a fixed horizon; ``done`` only flags unstable physics, after which an
    episode stops counting).  Returned: ``returns [N]``, ``terms`` (each
    ``reward/<term>`` summed over the episode), ``final`` (every other metric at
    the last counted step) and, if ``n_record > 0``, ``video``: the first episodes'
    ``qpos [n_record, T+1, nq]`` and ``goal_pos`` from ``env.trajectory_features``.
    With a mesh the episode batch is sharded over its 'data' axis.
    """
    sharding = None
    if mesh is not None and n_episodes % mesh.devices.size == 0:
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("data"))

    def constrain(tree: PyTree) -> PyTree:
        if sharding is None:
            return tree
        return jax.tree.map(
            lambda x: jax.lax.with_sharding_constraint(x, sharding)
            if x.ndim and x.shape[0] == n_episodes else x,
            tree,
        )

    def record(e: Any, state: Any) -> dict[str, jax.Array]:
        head = jax.tree.map(lambda x: x[:n_record], state)
        feats = jax.vmap(e.trajectory_features)(head)
        return {k: feats[k] for k in ("qpos", "goal_pos") if k in feats}

    def rollout(params: PyTree, reward_params: PyTree, key: jax.Array) -> dict[str, Any]:
        e = bind_reward_params(env, reward_params)
        k_reset, k_act = jax.random.split(key)
        state = constrain(jax.vmap(e.reset)(jax.random.split(k_reset, n_episodes)))
        as_f32 = lambda x: jnp.asarray(x, jnp.float32)
        term_keys = sorted(k for k in state.metrics if k.startswith("reward/"))
        final_keys = sorted(k for k in state.metrics if not k.startswith("reward/"))
        ones = jnp.ones((n_episodes,), jnp.float32)
        carry0 = (
            state,
            jnp.zeros_like(ones),  # return so far
            ones,  # still active (not terminated by unstable physics)
            {k: jnp.zeros_like(ones) for k in term_keys},
            {k: as_f32(state.metrics[k]) for k in final_keys},
        )

        def body(carry: tuple, k: jax.Array) -> tuple[tuple, Any]:
            state, ret, active, sums, final = carry
            action = policy_fn(params, state.obs, k, deterministic)
            nstate = constrain(jax.vmap(e.step)(state, action))
            ret = ret + active * as_f32(nstate.reward)
            sums = {m: s + active * as_f32(nstate.metrics[m]) for m, s in sums.items()}
            final = {
                m: jnp.where(active > 0, as_f32(nstate.metrics[m]), f) for m, f in final.items()
            }
            active = active * (1.0 - as_f32(nstate.done))
            rec = record(e, nstate) if n_record else None
            return (nstate, ret, active, sums, final), rec

        keys = jax.random.split(k_act, episode_length)
        (_, ret, _, sums, final), recs = jax.lax.scan(body, carry0, keys)
        out: dict[str, Any] = {"returns": ret, "terms": sums, "final": final}
        if n_record:  # [n_record, T+1, ...], index 0 the reset state
            out["video"] = jax.tree.map(
                lambda first, rest: jnp.swapaxes(jnp.concatenate([first[None], rest]), 0, 1),
                record(e, state), recs)
        return out

    return rollout


def evaluate_policy(
    env: Any,
    policy_fn: PolicyFn,
    params: PyTree,
    n_episodes: int = 1000,
    deterministic: bool = True,
    seed: int = 0,
    *,
    reward_params: PyTree = None,
    episode_length: int | None = None,
    chunk_size: int | None = None,
    video_path: str | Path | None = None,
    video_episodes: int = 4,
    mesh: jax.sharding.Mesh | None = None,
) -> EvalResult:
    """Evaluate ``policy_fn`` on ``n_episodes`` fresh episodes of ``env``.

    ``reward_params`` defaults to the env's own.  ``chunk_size`` bounds how many
    episodes run at once (memory); chunks reuse one compiled rollout, the last one
    padded.  ``video_path`` renders the first ``video_episodes`` episodes through
    ``mjx_stretch.render`` (the env must provide ``trajectory_features``).
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be positive, got {n_episodes}")
    horizon = resolve_episode_length(env, episode_length)
    if reward_params is None:
        reward_params = reward_params_of(env)
    chunk = min(n_episodes, chunk_size or n_episodes)
    n_record = min(video_episodes, chunk) if video_path else 0
    if n_record and not hasattr(env, "trajectory_features"):
        raise ValueError(f"{type(env).__name__} has no trajectory_features; cannot record video")
    fn = jax.jit(make_rollout(env, policy_fn, chunk, horizon, deterministic, n_record, mesh))
    t0 = time.perf_counter()
    merged, video = run_rollouts(fn, params, reward_params, n_episodes, seed)
    result = summarize(merged, deterministic=deterministic, seed=seed, episode_length=horizon)
    result = dataclasses.replace(result, wall_s=time.perf_counter() - t0)
    if video_path and video is not None:
        render_video(video, Path(video_path), env)
        result = dataclasses.replace(result, video_path=str(video_path))
    return result


def run_rollouts(
    fn: RolloutFn, params: PyTree, reward_params: PyTree, n_episodes: int, seed: int
) -> tuple[dict[str, Any], dict[str, np.ndarray] | None]:
    """Run a compiled fixed-size rollout as often as needed for ``n_episodes``.

    Chunk ``i`` uses ``fold_in(PRNGKey(seed), i)``; the last chunk's extra episodes
    are dropped.  Reusing one compiled rollout this way is what lets training,
    the final evaluation and a random-policy reference share a single program.
    Returns the merged per-episode arrays and the first chunk's video features.
    """
    key = jax.random.PRNGKey(seed)
    parts: list[dict[str, Any]] = []
    video = None
    done = 0
    i = 0
    while done < n_episodes:
        out = jax.device_get(fn(params, reward_params, jax.random.fold_in(key, i)))
        v = out.pop("video", None)
        video = v if video is None else video
        parts.append(out)
        done += int(np.shape(out["returns"])[0])
        i += 1
    merged = jax.tree.map(lambda *xs: np.concatenate(xs)[:n_episodes], *parts)
    return merged, video


def render_video(features: dict[str, np.ndarray], path: Path, env: Any) -> Path:
    """Render recorded episodes (``qpos [N, T+1, nq]``, ``goal_pos``) as one tiled mp4.

    Uses ``mjx_stretch.render`` (MuJoCo's CPU renderer replaying qpos), so it needs
    the cup env's model; imported here so evaluation works without a renderer.
    """
    try:
        render = importlib.import_module("mjx_stretch.render")
    except ImportError as e:
        raise RuntimeError(f"cannot write video {path}: mjx_stretch.render unavailable ({e})") \
            from e
    if "goal_pos" not in features:
        raise RuntimeError(f"cannot write video {path}: env features have no goal_pos")
    qpos = np.asarray(features["qpos"])
    goal = np.asarray(features["goal_pos"])[:, 0]
    frames = render.tile(render.render_trajectories(qpos, goal, env.config))
    fps = 1.0 / float(getattr(env.config, "control_dt", 0.1))
    return Path(render.write_video(path, frames, fps=fps))
