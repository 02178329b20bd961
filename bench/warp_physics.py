"""The cup env on MJX's Warp backend against its JAX backend: speed and correctness.

    python -m bench.warp_physics --impls=jax,warp --batches=1024,4096,16384,65536 \\
        --out=warp.json                    # a CUDA GPU with warp-lang (bench/gpu_warp_*.sh)
    python -m bench.warp_physics --impls=jax --batches=8 --steps=5 --scripted_episodes=8
                                           # the JAX half, seconds on a CPU

Per backend and batch size: control steps/s of the whole env step (random actions,
``jit`` of a ``lax.scan``, timed on the second call; compilation reported apart).
Per backend: the scripted controller's success over ``scripted_episodes`` episodes
(the correctness check: same seeds, so the same starts, for both backends) and how
far the cups end from where the JAX backend leaves them.  ``--noslip=N`` adds a
Warp row with ``opt.noslip_iterations=N`` (see below).

What MJX 3.17's Warp code (mujoco/mjx/warp/, third_party/mujoco_warp/) says about
this model (mjx_stretch/assets/stretch_cup.xml):

- Features: every one the model uses is there.  ``implicitfast``, elliptic cones,
  ``impratio`` (as ``impratio_invsqrt``), condim 3 and 4, the Newton solver,
  ``eulerdamp`` disabled, contact sensors with ``data="found"`` (only their linvel/
  angvel outputs are refused), mesh collisions through its convex (GJK/EPA) path.
  ``mujoco_warp.put_model`` raises NotImplementedError for anything it lacks, so the
  env failing to build is how a missing feature shows.
- noslip: mujoco_warp implements the noslip solver; it refuses it only for the
  ``discrete`` integrator, and this model's integrator is ``implicitfast``.  So
  ``model.opt.noslip_iterations > 0`` set before ``put_model`` turns it on under Warp.
  MJX's JAX backend has no noslip at all (no code reads the option: it is silently
  ignored), which is why the held cup still slips when the robot turns
  (mjx_stretch/MODEL.md).  ``--noslip`` measures its cost and the scripted success.
- Batching: ``mjx.step``/``mjx.forward`` under ``jax.vmap`` work, through
  ``jax.custom_batching.custom_vmap`` rules that hand the whole batch to Warp as
  ``nworld`` worlds; there is no ``nworld`` argument and no batched ``make_data``.
  ``make_data(impl='warp')`` builds one world from the ``MjModel`` (not the
  ``mjx.Model``).  But Warp's contact buffer and a few more fields
  (``warp.types.DATA_NON_VMAP``) have no env axis: ``naconmax`` is the contact
  capacity summed over *all* envs of the batch, and those fields must stay
  unbatched.  Plain ``jax.vmap(env.reset)`` broadcasts every output, contacts
  included, which the Warp step refuses ("does not match naconmax"), and
  ``jax.tree.map(where, ...)`` merges (brax's AutoResetWrapper) mix them; MJX says to
  use ``Data.where``.  The env's own guard now uses ``Data.where``; here reset and
  step are vmapped with per-field axes (`batch_axes`): batched fields on axis 0,
  ``DATA_NON_VMAP`` ones unbatched.  SAC training through brax's wrappers
  (train/sac) would need the same two changes in its vmap and auto-reset; this
  bench is the env and the scripted controller only.
- Capacities: ``njmax`` defaults to a guess from ``nv`` (64 rows for this model)
  where the JAX backend's elliptic contacts use 80 rows, so ``--njmax`` is set
  explicitly (128); ``--naconmax_per_env`` (32) times the batch is ``naconmax``
  (the JAX backend allocates 22 contacts an env).
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from common import cli, io
from mjx_stretch.env import CupPlacementEnv, EnvConfig


@dataclasses.dataclass(frozen=True)
class WarpBenchConfig:
    """Options of the Warp-vs-JAX bench."""

    impls: tuple[str, ...] = ("jax", "warp")  # backends to run, in order
    batches: tuple[int, ...] = (1024, 4096, 16384, 65536)  # envs per batch for throughput
    steps: int = 50  # control steps per timed scan
    scripted_episodes: int = 1000  # episodes of the scripted controller per backend (0: off)
    noslip: int = 0  # > 0: also a Warp row with opt.noslip_iterations = this
    naconmax_per_env: int = 32  # Warp contact capacity per env (times the batch)
    njmax: int = 128  # Warp constraint rows per env
    seed: int = 0
    out: str = ""  # JSON path (optional; rewritten after every row)


PRESETS = {"default": WarpBenchConfig}


def make_env(impl: str, batch: int, bench: WarpBenchConfig, noslip: int = 0) -> CupPlacementEnv:
    cfg = EnvConfig(impl=impl, warp_naconmax=batch * bench.naconmax_per_env if impl == "warp"
                    else 0, warp_njmax=bench.njmax if impl == "warp" else 0)
    env = CupPlacementEnv(cfg)
    if noslip:
        # Bench-only: the env has no noslip option because its JAX backend ignores it.
        from mujoco import mjx

        env.mj_model.opt.noslip_iterations = noslip
        env.mjx_model = mjx.put_model(env.mj_model, device=jax.local_devices()[0], impl=impl)
    return env


def batch_axes(tree: Any, impl: str) -> Any:
    """vmap axes for a tree holding ``mjx.Data``: 0, or None for Warp's fields that have
    no env axis (``DATA_NON_VMAP``, the shared contact buffer)."""
    if impl != "warp":
        return jax.tree.map(lambda _: 0, tree)
    from mujoco.mjx._src.types import tree_path_to_attr_str
    from mujoco.mjx.warp.types import DATA_NON_VMAP

    def axis(path: Any, _: Any) -> int | None:
        names = [p.name for p in path if isinstance(p, jax.tree_util.GetAttrKey)]
        if "pipeline_state" not in names:
            return 0
        sub = path[[getattr(p, "name", None) for p in path].index("pipeline_state") + 1:]
        try:
            return None if tree_path_to_attr_str(tuple(sub)) in DATA_NON_VMAP else 0
        except (AssertionError, NotImplementedError):
            return 0

    return jax.tree_util.tree_map_with_path(axis, tree)


def batched_reset(env: CupPlacementEnv, impl: str) -> Any:
    """``keys -> states`` with Warp's unbatched fields taken once (vmap broadcasts them)."""
    def reset(keys: jax.Array) -> Any:
        states = jax.vmap(env.reset)(keys)
        axes = batch_axes(states, impl)
        return jax.tree.map(lambda x, a: x if a == 0 else x[0], states, axes,
                            is_leaf=lambda x: x is None)

    return reset


def batched(fn: Any, state: Any, impl: str, *rest_axes: Any) -> Any:
    """``vmap(fn)`` over a batch of states with per-field axes, other args on axis 0."""
    axes = batch_axes(state, impl)
    return jax.vmap(fn, in_axes=(axes, *rest_axes))


def time_steps(env: CupPlacementEnv, impl: str, batch: int, steps: int, seed: int) -> dict:
    reset = batched_reset(env, impl)

    def run(key: jax.Array) -> jax.Array:
        k_reset, k_act = jax.random.split(key)
        s = reset(jax.random.split(k_reset, batch))
        axes = batch_axes(s, impl)
        step = jax.vmap(env.step, in_axes=(axes, 0), out_axes=axes)

        def body(s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            a = jax.random.uniform(k, (batch, env.action_size), minval=-1.0, maxval=1.0)
            s = step(s, a)
            return s, jnp.mean(s.reward)

        _, r = jax.lax.scan(body, s, jax.random.split(k_act, steps))
        return jnp.mean(r)

    fn = jax.jit(run)
    t0 = time.perf_counter()
    fn(jax.random.PRNGKey(seed)).block_until_ready()
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    out = float(fn(jax.random.PRNGKey(seed + 1)).block_until_ready())
    run_s = time.perf_counter() - t0
    sps = batch * steps / run_s
    return {"batch": batch, "steps": steps, "compile_s": compile_s, "run_s": run_s,
            "control_steps_per_s": sps, "physics_steps_per_s": sps * env.config.n_substeps,
            "mean_reward": out, "finite": bool(np.isfinite(out))}


def scripted(env: CupPlacementEnv, impl: str, n: int, seed: int) -> dict:
    """The scripted controller over ``n`` episodes: success and where the cups end."""
    from mjx_stretch.scripted import ScriptedController

    ctl = ScriptedController(env)
    reset = batched_reset(env, impl)
    T = env.config.episode_length

    def run(key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        s = reset(jax.random.split(key, n))
        axes = batch_axes(s, impl)
        step = jax.vmap(env.step, in_axes=(axes, 0), out_axes=axes)
        act = jax.vmap(lambda st: ctl.act(st), in_axes=(axes,))

        def body(s: Any, _: Any) -> tuple[Any, None]:
            return step(s, act(s)), None

        s, _ = jax.lax.scan(body, s, None, length=T)
        return (s.metrics["success"], s.metrics["unstable"],
                jax.vmap(lambda st: env.trajectory_features(st)["cup_pos"],
                         in_axes=(axes,))(s))

    t0 = time.perf_counter()
    success, unstable, cup = jax.device_get(jax.jit(run)(jax.random.PRNGKey(seed)))
    from common.stats import wilson_interval

    k = int(np.sum(success > 0.5))
    return {"episodes": n, "successes": k, "success_rate": k / n,
            "success_ci95": list(wilson_interval(k, n)), "unstable": int(np.sum(unstable > 0.5)),
            "wall_s": time.perf_counter() - t0, "cup_final": np.asarray(cup).tolist()}


def main(argv: Sequence[str] | None = None) -> dict:
    bench, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS,
                                "default")
    for impl in bench.impls:
        if impl not in ("jax", "warp"):
            raise cli.ConfigError(f"--impls: {impl!r} is not jax or warp")
    if any(b <= 0 for b in bench.batches) or bench.steps <= 0:
        raise cli.ConfigError("--batches and --steps must be positive")
    dev = jax.devices()
    print(f"# device: {dev[0].device_kind} ({dev[0].platform})", flush=True)
    rows: list[dict[str, Any]] = []
    result: dict[str, Any] = {"device": dev[0].device_kind, "bench": bench, "rows": rows,
                              "scripted": {}}

    def save() -> None:
        if bench.out:
            io.write_json(bench.out, result, indent=1)

    variants = [(impl, 0) for impl in bench.impls]
    if bench.noslip and "warp" in bench.impls:
        variants.append(("warp", bench.noslip))
    print("| backend | batch | compile s | control steps/s | physics steps/s |")
    print("|---|---|---|---|---|", flush=True)
    for impl, noslip in variants:
        name = impl + (f"+noslip{noslip}" if noslip else "")
        for b in bench.batches:
            try:
                r = time_steps(make_env(impl, b, bench, noslip), impl, b, bench.steps, bench.seed)
            except Exception as e:  # noqa: BLE001 - a backend that fails is a result here
                r = {"batch": b, "error": f"{type(e).__name__}: {str(e)[:400]}"}
                print(f"| {name} | {b:,} | error: {r['error']} |", flush=True)
                rows.append({"impl": name, **r})
                save()
                break  # a larger batch would fail the same way
            rows.append({"impl": name, **r})
            print(f"| {name} | {b:,} | {r['compile_s']:.1f} | {r['control_steps_per_s']:,.0f} | "
                  f"{r['physics_steps_per_s']:,.0f} |", flush=True)
            save()
        if bench.scripted_episodes:
            n = bench.scripted_episodes
            try:
                s = scripted(make_env(impl, n, bench, noslip), impl, n, bench.seed)
            except Exception as e:  # noqa: BLE001
                s = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
            result["scripted"][name] = s
            if "error" in s:
                print(f"# scripted, {name}: error: {s['error']}", flush=True)
            else:
                ref = result["scripted"].get("jax", {}).get("cup_final")
                if ref is not None and name != "jax":
                    d = np.linalg.norm(np.asarray(s["cup_final"]) - np.asarray(ref), axis=-1)
                    s["cup_final_vs_jax_m"] = {"median": float(np.median(d)),
                                               "p90": float(np.quantile(d, 0.9)),
                                               "max": float(d.max())}
                print(f"# scripted, {name}: {s['success_rate']:.1%} of {n} "
                      f"(95% CI {s['success_ci95'][0]:.1%}-{s['success_ci95'][1]:.1%}), "
                      f"{s['unstable']} unstable"
                      + (f"; cups end {s['cup_final_vs_jax_m']['median'] * 1000:.1f} mm "
                         f"(median) from the JAX backend's" if "cup_final_vs_jax_m" in s
                         else ""), flush=True)
            save()
    for s in result["scripted"].values():
        s.pop("cup_final", None)  # per-episode positions: compared above, not kept
    save()
    return result


if __name__ == "__main__":
    cli.run_main(main, "bench.warp_physics")
