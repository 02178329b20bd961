"""Rollouts of a policy in any brax env, and what they measure.

One loop, `scan_episodes`, steps a batch of episodes together; each rollout is that
loop with its own policy step and record: `make_rollout` reduces the steps to what
evaluation needs (return, reward terms, the final metrics), so the training-time
evaluation (train.sac), `evaluate_policy` and the eval.evaluate command share one
compiled program; `train.collect` records the dataset layout; `rollout` keeps every
step.  `episode_success` is the one definition of success.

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


def batch_axes(tree: Any, impl: str) -> list[int | None]:
    """The vmap axis of each leaf (``jax.tree.leaves`` order) of a tree holding env
    states: 0, or None for the Warp backend's fields with no env axis
    (``DATA_NON_VMAP``: its contact buffer, shared by the whole batch and sized by
    ``EnvConfig.warp_naconmax``).  Anything that batches, merges or sizes env states on
    Warp must leave those fields alone."""
    paths = [p for p, _ in jax.tree_util.tree_leaves_with_path(tree)]
    if impl != "warp":
        return [0] * len(paths)
    from mujoco.mjx._src.types import tree_path_to_attr_str
    from mujoco.mjx.warp.types import DATA_NON_VMAP

    def axis(path: Any) -> int | None:
        names = [getattr(p, "name", None) for p in path]
        if "pipeline_state" not in names:
            return 0
        sub = tuple(path[names.index("pipeline_state") + 1:])
        try:
            return None if tree_path_to_attr_str(sub) in DATA_NON_VMAP else 0
        except (AssertionError, NotImplementedError):
            return 0

    return [axis(p) for p in paths]


def scan_episodes(
    env: Env,
    state: State,
    keys: jax.Array,
    policy_step: Callable[[Any, State, jax.Array], tuple[Any, jax.Array]],
    record: Callable[[State, jax.Array], dict[str, jax.Array]],
    carry: Any = None,
    constrain: Callable[[State], State] = lambda s: s,
) -> tuple[State, dict[str, jax.Array]]:
    """The one rollout loop: a batch of episodes stepped together for ``len(keys)`` steps.

    ``state`` is a batch of env states (``vmap(env.reset)``); ``policy_step(carry,
    state, key) -> (carry, actions)`` acts for the whole batch (its carry holds what a
    policy keeps between steps, e.g. correlated noise); ``record(next_state, actions)``
    picks what to keep of each step; ``constrain`` places each new batch of states
    (a sharding constraint on several devices).  Returns the last states and the records,
    ``[T, B, ...]``.  Every rollout here (evaluation, collection, videos) is this loop.
    """
    step = jax.vmap(env.step)

    def body(c: tuple[State, Any], k: jax.Array) -> tuple[tuple[State, Any], dict]:
        s, pc = c
        pc, action = policy_step(pc, s, k)
        nxt = constrain(step(s, action))
        return (nxt, pc), record(nxt, action)

    (last, _), recs = jax.lax.scan(body, (state, carry), keys)
    return last, recs


def counted_steps(done: jax.Array) -> jax.Array:
    """``[.., T]`` 1.0 for the steps that count: up to and including the first step
    flagged done (unstable physics ends an episode), 0.0 after it."""
    done = jnp.asarray(done, jnp.float32)
    alive_after = jnp.cumprod(1.0 - done, axis=-1)
    return jnp.concatenate([jnp.ones_like(done[..., :1]), alive_after[..., :-1]], axis=-1)


def final_value(values: jax.Array, done: jax.Array) -> jax.Array:
    """Each episode's value at its last counted step (`counted_steps`)."""
    last = jnp.sum(counted_steps(done), axis=-1).astype(jnp.int32) - 1
    return jnp.take_along_axis(values, last[..., None], axis=-1)[..., 0]


def episode_success(success: Any, done: Any) -> np.ndarray:
    """Whether each episode ended in success: its ``success`` metric at the last
    counted step above one half.  The one definition of success, for evaluation,
    training-time evaluation and assessment."""
    return np.asarray(final_value(jnp.asarray(success, jnp.float32), done)) > 0.5


def episode_keys(rng: jax.Array, n_episodes: int) -> tuple[jax.Array, jax.Array]:
    """`rollout`'s keys: each episode's reset key and its action-key seed, [B, 2] each
    (a test can rebuild an episode's start from them)."""
    k_reset, k_act = jax.vmap(jax.random.split, out_axes=1)(jax.random.split(rng, n_episodes))
    return k_reset, k_act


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
    k_reset, k_act = episode_keys(rng, n_episodes)
    s0 = jax.vmap(env.reset)(k_reset)
    step_keys = jnp.swapaxes(jax.vmap(lambda k: jax.random.split(k, horizon))(k_act), 0, 1)

    def record(s2: State, a: jax.Array) -> dict[str, jax.Array]:
        out = {"obs": s2.obs, "actions": jnp.clip(a, -1, 1), "reward": s2.reward,
               "done": s2.done, **{f"metrics/{k}": v for k, v in s2.metrics.items()}}
        if feats_fn is not None:
            out.update({f"features/{k}": v for k, v in jax.vmap(feats_fn)(s2).items()})
        return out

    _, recs = scan_episodes(env, s0, step_keys,
                            lambda c, s, k: (c, jax.vmap(policy)(s, k)), record)
    traj = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), recs)
    traj["obs"] = jnp.concatenate([s0.obs[:, None], traj["obs"]], axis=1)
    if feats_fn is not None:
        for k, v in jax.vmap(feats_fn)(s0).items():
            traj[f"features/{k}"] = jnp.concatenate([v[:, None], traj[f"features/{k}"]],
                                                    axis=1)
    return traj


def dataset_arrays(traj: dict[str, Any]) -> dict[str, Any]:
    """A `rollout` in the dataset layout (train/dataset.py) that `context_from_arrays`
    reads: ``obs``, ``actions`` and the features, ``success [B, T]`` (after each step),
    ``goal_pos [B, 3]``."""
    f = {k.split("/", 1)[1]: v for k, v in traj.items() if k.startswith("features/")}
    return dict(obs=traj["obs"], actions=traj["actions"], cup_pos=f["cup_pos"],
                cup_up=f["cup_up"], gripper_pos=f["gripper_pos"], grasped=f["grasped"],
                success=f["success"][:, 1:], goal_pos=f["goal_pos"][:, 0])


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
    if "success" in out:
        succ = float(np.sum(episode_success(out["success"], out["done"])))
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

    def video(e: Any, state: Any) -> dict[str, jax.Array]:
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

        def act(c: Any, s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            return c, policy_fn(params, s.obs, k, deterministic)

        def record(nstate: Any, action: jax.Array) -> dict[str, Any]:
            rec = {"reward": as_f32(nstate.reward), "done": as_f32(nstate.done),
                   **{m: as_f32(nstate.metrics[m]) for m in term_keys + final_keys}}
            if n_record:
                rec["video"] = video(e, nstate)
            return rec

        keys = jax.random.split(k_act, episode_length)
        _, recs = scan_episodes(e, state, keys, act, record, constrain=constrain)
        per_step = {k: v.T for k, v in recs.items() if k != "video"}  # [N, T]
        counted = counted_steps(per_step["done"])
        out: dict[str, Any] = {
            "returns": jnp.sum(counted * per_step["reward"], axis=-1),
            "terms": {m: jnp.sum(counted * per_step[m], axis=-1) for m in term_keys},
            "final": {m: final_value(per_step[m], per_step["done"]) for m in final_keys},
            "done": per_step["done"],
        }
        if "success" in state.metrics:
            out["success"] = per_step["success"]
        if n_record:  # [n_record, T+1, ...], index 0 the reset state
            out["video"] = jax.tree.map(
                lambda first, rest: jnp.swapaxes(jnp.concatenate([first[None], rest]), 0, 1),
                video(e, state), recs["video"])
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
