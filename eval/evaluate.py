"""Jitted batch evaluation of a policy: N episodes in one vmapped rollout.

The paper evaluated 20 episodes; a success rate from 20 Bernoulli draws has a 95%
interval about +-20 points wide, too coarse to tell the conditions apart.  On an
accelerator 1000 episodes cost about as much as 20 when they run as one batch, so
the whole evaluation is a single ``lax.scan`` over the horizon of a ``vmap`` over
episodes, compiled once and reused for every checkpoint (and, through the
reward-params protocol, for every reward).

Command line::

    python -m eval.evaluate --run_dir=runs/baseline-cpu-... --n_episodes=1000 \
        [--deterministic=true] [--seed=0] [--video=episodes.mp4] [--out=eval.json]
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from eval.stats import wilson_interval  # re-exported: ev.wilson_interval

PyTree = Any
PolicyFn = Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]
RolloutFn = Callable[[PyTree, PyTree, jax.Array], dict[str, Any]]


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


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """Options of ``python -m eval.evaluate``."""

    run_dir: str = ""
    n_episodes: int = 1000
    deterministic: bool = True
    seed: int = 12345  # distinct from training seeds so eval episodes are fresh
    chunk_size: int | None = None
    video: str | None = None
    video_episodes: int = 4
    out: str | None = None  # default: <run_dir>/eval.json

    def __post_init__(self) -> None:
        # Checked here, before a checkpoint is loaded or anything compiles.
        if self.n_episodes <= 0:
            raise ValueError(f"--n_episodes must be positive, got {self.n_episodes}")
        if self.chunk_size is not None and self.chunk_size <= 0:
            raise ValueError(f"--chunk_size must be positive, got {self.chunk_size}")
        if self.video_episodes < 0:
            raise ValueError(f"--video_episodes cannot be negative, got {self.video_episodes}")


def main(argv: Sequence[str] | None = None) -> EvalResult:
    """Evaluate a run directory's latest checkpoint and write eval JSON."""
    from train import cli, sac  # here, not at the top: train.sac imports us
    from train import run_dir as rd

    cfg, _ = cli.parse_config(
        list(sys.argv[1:] if argv is None else argv), {"default": EvalConfig}, "default"
    )
    if not cfg.run_dir:
        raise cli.ConfigError("--run_dir is required")
    policy_fn, params, _ = sac.load_policy(cfg.run_dir)
    env = rd.make_env(rd.read_config(cfg.run_dir))
    result = evaluate_policy(
        env, policy_fn, params, cfg.n_episodes, cfg.deterministic, cfg.seed,
        chunk_size=cfg.chunk_size, video_path=cfg.video, video_episodes=cfg.video_episodes,
        mesh=jax.sharding.Mesh(np.array(jax.devices()), ("data",)),
    )
    out = Path(cfg.out) if cfg.out else Path(cfg.run_dir) / "eval.json"
    rd.write_json_atomic(out, result.to_dict())
    lo, hi = result.success_ci95
    mode = "deterministic" if result.deterministic else "stochastic"
    print(
        f"[eval] {result.n_episodes} episodes ({mode}): "
        f"success {result.success_rate:.1%} (95% CI {lo:.1%}-{hi:.1%}), "
        f"return {result.mean_return:.3f} +- {result.std_return:.3f}  -> {out}",
        flush=True,
    )
    return result


if __name__ == "__main__":
    from train import cli as _cli
    from train import run_dir as _rd

    _cli.run_main(main, "eval.evaluate", (_rd.RunDirError, FileNotFoundError, ValueError))
