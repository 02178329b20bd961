"""Where a SAC training step's time goes, and the ceiling it puts on any SAC loop.

Three jitted scans of one epoch's training steps at the preset's sizes, each timed
after a warm-up call (compilation excluded):

- ``acting only``: the policy, one batched env step and brax's auto-reset (brax's
  ``acting.actor_step``, what every SAC loop must run per env step), nothing else.
  Its env steps/s is the ceiling of any SAC driver at these sizes, ours or brax's:
  the issue's "2x brax's env steps/s" needs twice brax's figure to be below it.
- ``ours, 1 update``: our whole training step (act, replay insert and sample,
  normalizer, SGD, metrics) with one gradient update a step;
- ``ours, U updates``: the same at the preset's ``grad_updates_per_step``.

From these: one gradient update costs ``(t(U) - t(1)) / (U - 1)``, and the rest of
our step (replay, normalizer, metrics) ``t(1) - t(acting) - one update``.

    python -m bench.sac_step_breakdown                  # cup env, GPU preset sizes
    python -m bench.sac_step_breakdown --preset=cpu     # a 2-core CPU: a few minutes
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from typing import Any

import jax
import jax.numpy as jnp
from brax.envs.wrappers import training as brax_wrappers
from brax.training import acting
from brax.training.agents.sac import networks as sac_networks

from bench import sac_throughput
from common import cli, io
from train import sac


@dataclasses.dataclass(frozen=True)
class BreakdownConfig:
    """Options: env, SAC sizes (``--preset``), repeats, where to write JSON."""

    sac: sac.SACConfig = dataclasses.field(default_factory=sac.gpu_preset)
    env: str = "cup"  # cup | toy
    repeats: int = 3  # timed epochs after the warm-up; the fastest is reported
    out: str = ""  # optional JSON path


PRESETS = {name: (lambda f=f: BreakdownConfig(sac=f())) for name, f in sac.PRESETS.items()}


def _fastest(fn: Callable[[Any], Any], carry: Any, repeats: int) -> tuple[float, Any]:
    """Seconds of the fastest of ``repeats`` calls of ``carry -> carry`` after a warm-up."""
    carry = jax.block_until_ready(fn(carry))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        carry = jax.block_until_ready(fn(carry))
        best = min(best, time.perf_counter() - t0)
    return best, carry


def time_acting(env: Any, cfg: sac.SACConfig, steps: int, repeats: int) -> float:
    """Seconds per training step of acting alone (policy + env step + auto-reset)."""
    trainer = sac.make_trainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(cfg.seed), None)
    wrapped = brax_wrappers.wrap(env, episode_length=trainer.config.episode_length)
    make_policy = sac_networks.make_inference_fn(trainer.networks)
    ts = state.training

    @jax.jit
    def act_epoch(carry: tuple[Any, jax.Array]) -> tuple[Any, jax.Array]:
        env_state, key = carry
        policy = make_policy((ts.normalizer, ts.policy_params), deterministic=False)

        def body(s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
            s, tr = acting.actor_step(wrapped, s, policy, k, extra_fields=("truncation",))
            return s, jnp.mean(tr.reward)

        key, sub = jax.random.split(key)
        env_state, _ = jax.lax.scan(body, env_state, jax.random.split(sub, steps))
        return env_state, key

    seconds, _ = _fastest(act_epoch, (state.env_state, jax.random.PRNGKey(1)), repeats)
    return seconds / steps


def time_ours(env: Any, cfg: sac.SACConfig, steps: int, repeats: int) -> float:
    """Seconds per training step of our whole jitted epoch (state donated, as in training)."""
    trainer = sac.make_trainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(cfg.seed), None)
    seconds, _ = _fastest(lambda s: trainer.epoch(s, None)[0], state, repeats)
    return seconds / steps


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    bench, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS, "gpu")
    env = sac_throughput.make_env(bench.env)
    # The throughput bench's sizing (replay full from its second epoch), so rows compare.
    cfg = sac_throughput.sac_config(sac_throughput.BenchConfig(sac=bench.sac, env=bench.env),
                                    env)
    steps = sac.steps_per_epoch(cfg)
    u = cfg.grad_updates_per_step
    E = cfg.num_envs
    dev = jax.devices()
    print(f"# device: {len(dev)} x {dev[0].device_kind} ({dev[0].platform}); env: {bench.env}; "
          f"num_envs={E} batch={cfg.batch_size} updates/step={u} hidden={cfg.hidden_sizes} "
          f"replay={cfg.max_replay_size:,}; {steps} steps a scan", flush=True)
    print(f"| {'step':<28} | {'ms/step':>8} | {'env steps/s':>12} |")
    print(f"|{'-' * 30}|{'-' * 10}|{'-' * 14}|", flush=True)
    rows: list[dict[str, Any]] = []

    def row(name: str, s: float) -> None:
        rows.append({"step": name, "ms_per_step": s * 1e3, "env_steps_per_s": E / s})
        print(f"| {name:<28} | {s * 1e3:>8.2f} | {E / s:>12,.0f} |", flush=True)

    t_act = time_acting(env, cfg, steps, bench.repeats)
    row("acting only (the ceiling)", t_act)
    t1 = time_ours(env, dataclasses.replace(cfg, grad_updates_per_step=1), steps, bench.repeats)
    row("ours, 1 update", t1)
    if u > 1:
        tu = time_ours(env, cfg, steps, bench.repeats)
        row(f"ours, {u} updates", tu)
        per_update = (tu - t1) / (u - 1)
        rest = t1 - t_act - per_update
        print(f"# one gradient update: {per_update * 1e3:.2f} ms; the rest of a step beyond "
              f"acting and updates (replay, normalizer, metrics): {rest * 1e3:.2f} ms; "
              f"at {u} updates acting is {t_act / tu:.0%} of a step", flush=True)
        rows.append({"per_update_ms": per_update * 1e3, "rest_ms": rest * 1e3})
    if bench.out:
        io.write_json(bench.out, {"device": dev[0].device_kind, "config": cfg, "rows": rows},
                      indent=1)
    return rows


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
