"""The cup env on MJX's Warp backend against its JAX backend: speed and correctness.

    python -m bench.warp_physics --impls=jax,warp --batches=1024,4096,16384,65536 \\
        --out=warp.json                    # a CUDA GPU with warp-lang (bench/gpu_warp.sh)
    python -m bench.warp_physics --impls=jax --batches=8 --steps=5 --scripted_episodes=8
                                           # the JAX half, seconds on a CPU

Per backend and batch size: control steps/s of the whole env step (random actions,
``jit`` of a ``lax.scan``, timed on the second call; compilation reported apart).
Per backend: the scripted controller's success over ``scripted_episodes`` episodes
(the correctness check: same seeds, so the same starts, for both backends), how
far the cups end from where the JAX backend leaves them, and a cup held in the
closed gripper through standing, turning in place and turning the wrist (`held`:
slip from the grasp point, grips still holding).  ``--noslip=N`` adds a Warp row with
``opt.noslip_iterations=N`` (see below): whether noslip keeps the cup in a turn.
``--lock_off=true`` adds a throughput row per backend with the grasp lock never
engaging (mjx_stretch/MODEL.md): what the lock costs.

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
  capacity summed over *all* envs of the batch, and those fields stay unbatched: on
  the CPU (full warp-lang wheel) ``jax.vmap(env.reset)`` and ``jax.vmap(env.step)``
  trace with them coming out without an env axis.  Merges must leave them alone:
  MJX's ``Data.where`` does (the env's instability guard uses it), and so does brax
  0.14.2's AutoResetWrapper, whose ``where_done`` returns the current value of any
  leaf whose first axis is not the batch's (``naconmax`` never equals the batch with
  more than one contact an env), so SAC through brax's wrappers may run on Warp as
  it is (`bench.sac_sweep --env_impl=warp` tries it).  Here reset and step are vmapped
  with explicit per-leaf axes (`vmap_states`: batched fields on axis 0,
  ``DATA_NON_VMAP`` ones unbatched), so nothing depends on that.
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
from mjx_stretch.rollout import batch_axes


@dataclasses.dataclass(frozen=True)
class WarpBenchConfig:
    """Options of the Warp-vs-JAX bench."""

    impls: tuple[str, ...] = ("jax", "warp")  # backends to run, in order
    batches: tuple[int, ...] = (1024, 4096, 16384, 65536)  # envs per batch for throughput
    steps: int = 50  # control steps per timed scan
    scripted_episodes: int = 1000  # episodes of the scripted controller per backend (0: off)
    noslip: int = 0  # > 0: also a Warp row with opt.noslip_iterations = this
    noslip_batches: tuple[int, ...] = (16384,)  # throughput batches of the noslip row
    # Also a row per backend with the grasp lock never engaging, at noslip_batches: on
    # Warp the weld's rows exist only while it holds; the JAX backend always builds them,
    # masked. Random actions seldom grip, so this prices the weld's presence.
    lock_off: bool = False
    held_seeds: int = 64  # held-cup scenario: grips per motion (0: off)
    held_s: float = 10.0  # seconds of each motion after the grip settles
    held_motions: tuple[str, ...] = ("still", "turn", "wrist")  # mjx_stretch.fidelity.MOTIONS
    naconmax_per_env: int = 32  # Warp contact capacity per env (times the batch)
    njmax: int = 128  # Warp constraint rows per env
    seed: int = 0
    out: str = ""  # JSON path (optional; rewritten after every row)


PRESETS = {"default": WarpBenchConfig}


def make_env(impl: str, batch: int, bench: WarpBenchConfig, noslip: int = 0,
             lock: bool = True) -> CupPlacementEnv:
    cfg = EnvConfig(impl=impl, warp_naconmax=batch * bench.naconmax_per_env if impl == "warp"
                    else 0, warp_njmax=bench.njmax if impl == "warp" else 0)
    env = CupPlacementEnv(cfg)
    if not lock:
        env._grasp_lock = lambda data, targets: data  # bench-only: the lock never engages
    if noslip:
        # Bench-only: the env has no noslip option because its JAX backend ignores it.
        env.mj_model.opt.noslip_iterations = noslip
        env = env.with_model(env.mj_model)
    return env


def vmap_states(fn: Any, state: Any, impl: str, returns_state: bool) -> Any:
    """``vmap(fn)(states, *args)`` with per-leaf axes for the states (`batch_axes`), the
    other arguments and a non-state result on axis 0.  The states go through as a list
    of leaves: an axes tree of ints does not rebuild MJX's Data as the same pytree."""
    treedef = jax.tree.structure(state)
    axes = batch_axes(state, impl)

    def inner(leaves: list, *args: Any) -> Any:
        out = fn(jax.tree.unflatten(treedef, leaves), *args)
        return jax.tree.leaves(out) if returns_state else out

    def call(states: Any, *args: Any) -> Any:
        out = jax.vmap(inner, in_axes=(axes, *[0] * len(args)),
                       out_axes=axes if returns_state else 0)(jax.tree.leaves(states), *args)
        return jax.tree.unflatten(treedef, out) if returns_state else out

    return call


def batched_starts(start: Any, impl: str) -> Any:
    """``keys -> states`` of ``vmap(start)`` whose Warp fields without an env axis are
    unbatched (taken once where vmap broadcast them, as it may)."""
    single = jax.eval_shape(start, jax.random.PRNGKey(0))

    def starts(keys: jax.Array) -> Any:
        states = jax.vmap(start)(keys)
        leaves = [x if a == 0 or x.ndim == one.ndim else x[0] for x, a, one in zip(
            jax.tree.leaves(states), batch_axes(states, impl), jax.tree.leaves(single),
            strict=True)]
        return jax.tree.unflatten(jax.tree.structure(states), leaves)

    return starts


def batched_reset(env: CupPlacementEnv, impl: str) -> Any:
    return batched_starts(env.reset, impl)


def time_steps(env: CupPlacementEnv, impl: str, batch: int, steps: int, seed: int) -> dict:
    reset = batched_reset(env, impl)

    def run(key: jax.Array) -> jax.Array:
        k_reset, k_act = jax.random.split(key)
        s = reset(jax.random.split(k_reset, batch))
        step = vmap_states(env.step, s, impl, returns_state=True)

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
        step = vmap_states(env.step, s, impl, returns_state=True)
        act = vmap_states(lambda st: ctl.act(st), s, impl, returns_state=False)
        cup = vmap_states(lambda st: env.trajectory_features(st)["cup_pos"], s, impl, False)

        def body(s: Any, _: Any) -> tuple[Any, None]:
            return step(s, act(s)), None

        s, _ = jax.lax.scan(body, s, None, length=T)
        return s.metrics["success"], s.metrics["unstable"], cup(s)

    t0 = time.perf_counter()
    success, unstable, cup = jax.device_get(jax.jit(run)(jax.random.PRNGKey(seed)))
    from common.stats import wilson_interval

    k = int(np.sum(success > 0.5))
    return {"episodes": n, "successes": k, "success_rate": k / n,
            "success_ci95": list(wilson_interval(k, n)), "unstable": int(np.sum(unstable > 0.5)),
            "wall_s": time.perf_counter() - t0, "cup_final": np.asarray(cup).tolist()}


def held(env: CupPlacementEnv, impl: str, seeds: int, hold_s: float,
         motions: Sequence[str]) -> dict[str, dict]:
    """A cup held in the closed gripper (`mjx_stretch.fidelity.held_start`) through each
    motion for ``hold_s`` after the grip settles: how far it slips from the grasp point
    (the change of their distance, which turning does not change by itself), and how
    many grips still hold at the end.  Turning is where the JAX backend loses the cup."""
    from mjx_stretch import fidelity as F

    settle = round(F.GRIP_SETTLE_S / env.config.control_dt)
    steps = round(hold_s / env.config.control_dt)
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    starts = batched_starts(lambda k: F.held_start(env, k), impl)

    @jax.jit
    def run(keys: jax.Array, acts: jax.Array) -> tuple[jax.Array, jax.Array]:
        s = starts(keys)
        step = vmap_states(env.step, s, impl, returns_state=True)
        # Holding: both pads still on the cup (the grasped metric counts a locked cup).
        feat = vmap_states(lambda st: (
            env.trajectory_features(st)["cup_pos"]
            - st.pipeline_state.site_xpos[env._grasp_site],
            env._touching(st.pipeline_state)), s, impl, returns_state=False)

        def body(s: Any, a: jax.Array) -> tuple[Any, tuple[jax.Array, jax.Array]]:
            s = step(s, jnp.broadcast_to(a, (seeds, a.shape[0])))
            return s, feat(s)

        _, (rel, touching) = jax.lax.scan(body, s, acts)
        return jnp.linalg.norm(rel, axis=-1), touching

    out = {}
    for motion in motions:  # one program: the motions are data of one shape
        acts = jnp.asarray([F.MOTIONS["still"]] * settle + [F.MOTIONS[motion]] * steps,
                           jnp.float32)
        dist, touching = (np.asarray(x) for x in run(keys, acts))  # [T, seeds]
        slip = 1000.0 * np.abs(dist[settle:] - dist[settle - 1:settle]).max(0)
        out[motion] = {"seeds": seeds, "hold_s": hold_s,
                       "worst_slip_mm": float(slip.max()),
                       "median_slip_mm": float(np.median(slip)),
                       "holding_at_end": int((touching[-1] > 0.5).sum())}
    return out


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
                              "scripted": {}, "held": {}}

    def save() -> None:
        if bench.out:
            io.write_json(bench.out, result, indent=1)

    variants = []
    for impl in bench.impls:  # noslip right after plain Warp: both are what is new
        variants.append((impl, 0))
        if impl == "warp" and bench.noslip:
            variants.append((impl, bench.noslip))
    # Per backend: correctness first (scripted, held cup), then speed, so a time limit
    # that cuts a call takes the largest batches, not the answers.
    for impl, noslip in variants:
        name = impl + (f"+noslip{noslip}" if noslip else "")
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
                print(f"# scripted, {name}: {s['success_rate']:.1%} of {n} "
                      f"(95% CI {s['success_ci95'][0]:.1%}-{s['success_ci95'][1]:.1%}), "
                      f"{s['unstable']} unstable", flush=True)
            save()
        if bench.held_seeds:
            try:
                h = held(make_env(impl, bench.held_seeds, bench, noslip), impl,
                         bench.held_seeds, bench.held_s, bench.held_motions)
            except Exception as e:  # noqa: BLE001
                h = {"error": f"{type(e).__name__}: {str(e)[:400]}"}
            result["held"][name] = h
            for motion, r in h.items():
                print(f"# held cup, {name}, {motion}: " + (
                    f"slips {r['worst_slip_mm']:.1f} mm at worst ({r['median_slip_mm']:.1f} "
                    f"median), {r['holding_at_end']}/{r['seeds']} holding after "
                    f"{r['hold_s']:.0f} s" if isinstance(r, dict) else f"error: {r}"), flush=True)
            save()
        for b in (bench.noslip_batches if noslip else bench.batches):
            try:
                r = time_steps(make_env(impl, b, bench, noslip), impl, b, bench.steps, bench.seed)
            except Exception as e:  # noqa: BLE001 - a backend that fails is a result here
                r = {"batch": b, "error": f"{type(e).__name__}: {str(e)[:400]}"}
                print(f"# {name}, batch {b:,}: error: {r['error']}", flush=True)
                rows.append({"impl": name, **r})
                save()
                break  # a larger batch would fail the same way
            rows.append({"impl": name, **r})
            print(f"# {name}, batch {b:,}: {r['control_steps_per_s']:,.0f} control steps/s "
                  f"({r['physics_steps_per_s']:,.0f} physics), compile {r['compile_s']:.1f} s",
                  flush=True)
            save()
    # Same seeds, so the same starts: where each backend leaves the cups (the JSON keeps
    # every episode's final cup position, so runs of other calls compare too).
    ref = result["scripted"].get("jax", {}).get("cup_final")
    for name, s in result["scripted"].items():
        if ref is None or name == "jax" or "cup_final" not in s:
            continue
        d = np.linalg.norm(np.asarray(s["cup_final"]) - np.asarray(ref), axis=-1)
        s["cup_final_vs_jax_m"] = {"median": float(np.median(d)),
                                   "p90": float(np.quantile(d, 0.9)), "max": float(d.max())}
        print(f"# scripted, {name}: cups end {np.median(d) * 1000:.1f} mm (median), "
              f"{np.quantile(d, 0.9) * 1000:.1f} mm (p90) from where JAX leaves them",
              flush=True)
    save()
    if bench.lock_off:
        for impl in bench.impls:
            for b in bench.noslip_batches:
                r = time_steps(make_env(impl, b, bench, lock=False), impl, b, bench.steps,
                               bench.seed)
                rows.append({"impl": f"{impl}+lock_off", **r})
                print(f"# {impl}, lock off, batch {b:,}: {r['control_steps_per_s']:,.0f} "
                      "control steps/s", flush=True)
                save()
    return result


if __name__ == "__main__":
    cli.run_main(main, "bench.warp_physics")
