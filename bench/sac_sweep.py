"""Time to result of SAC settings at scale: wall-clock to 90% and 95% success.

    python -m bench.sac_sweep --runs="base;num_envs=4096:batch_size=8192:n_step=3" \\
        --budget_s=240 --out=sweep.json                               # GPU preset base
    python -m bench.sac_sweep --preset=tiny --env=toy --runs="n_step=1;n_step=3" \\
        --budget_s=60 --eval_episodes=64 --eval_every_steps=256      # seconds on a CPU

Each entry of ``--runs`` (entries separated by ``;``, fields within one by ``:``)
overrides the base `SACConfig` (``--preset``, then ``--sac.field=value``) with SAC
knobs of the FastTD3/FastSAC practice: ``num_envs``, ``batch_size``,
``grad_updates_per_step``, ``n_step``, ``critic_hidden_sizes``, ``network_dtype``.
Each run trains with the project's trainer (`train.sac.train`, no run directory) and
is evaluated every ``eval_every_steps`` env steps on ``eval_episodes`` deterministic
episodes (its compiled evaluation program, the one training uses).  The clock starts
before the trainer is built, so compilation, the evaluations and the step-0
evaluation are inside every time reported; ``train_s`` columns leave the evaluations
out.  A run stops at ``budget_s``, or ``confirm_evals`` evaluations after it first
reaches ``stop_at``, so "ended at or above 95%" is read off its last evaluation.

A run entry starting with ``brax:`` trains brax's own ``sac.train`` instead (the
``device_put_replicated`` shim of `bench.sac_throughput`, nothing else patched) on the
same settings and schedule, evaluated by brax's evaluator on ``eval_episodes``
episodes with success read at each episode's last step (`FinalSuccess`); brax has no
n-step returns, so ``n_step`` must be 1 there.  Its networks come from this project's
`make_networks`, so critic width and dtype mean the same in both.

Results: a table on stdout, a row per run as it ends, and ``--out`` JSON (rewritten
after every run, so a run killed by a time limit keeps the finished ones) with every
evaluation's time, steps and success.  ``--total_s`` bounds the whole sweep: a run
starts only while ``min_run_s`` is left and its budget is cut to what is left.
"""

from __future__ import annotations

import dataclasses
import gc
import math
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
from brax.envs.base import Wrapper

from common import cli, io
from mjx_stretch import rollout as ro
from train import sac


@dataclasses.dataclass(frozen=True)
class SweepConfig:
    """Options of a sweep; every field is ``--field=value`` on the command line."""

    sac: sac.SACConfig = dataclasses.field(default_factory=sac.gpu_preset)  # base of every run
    env: str = "cup"  # cup | toy
    # The cup env's MJX backend: jax, or warp (capacity per env of the larger of the
    # training and evaluation batches; brax's auto-reset leaves Warp's shared contact
    # buffer alone because its first axis is not the batch's).
    env_impl: str = "jax"
    warp_naconmax_per_env: int = 32
    warp_njmax: int = 128
    # Runs, ";"-separated; each ":"-separated SACConfig overrides, "brax:" first for brax.
    runs: str = ""
    budget_s: float = 240.0  # wall-clock cap per run, compilation included
    total_s: float = 0.0  # cap on the whole sweep (0: none)
    min_run_s: float = 60.0  # do not start a run with less than this left of total_s
    eval_every_steps: int = 1_000_000  # env steps between evaluations
    eval_episodes: int = 1000  # deterministic episodes per evaluation
    num_timesteps: int = 100_000_000  # a run's length if no budget or target stops it
    stop_at: float = 0.95  # success that ends a run (after confirm_evals more evaluations)
    confirm_evals: int = 1  # evaluations after first reaching stop_at
    targets: tuple[float, ...] = (0.90, 0.95)  # success levels to time
    out: str = ""  # JSON path (optional)


PRESETS = {name: (lambda f=f: SweepConfig(sac=f())) for name, f in sac.PRESETS.items()}

BRAX = "brax"


class _Stop(Exception):
    """Raised from a progress callback to end a run (budget spent or target confirmed)."""


def parse_runs(text: str, base: sac.SACConfig) -> list[tuple[str, str, sac.SACConfig]]:
    """``(name, implementation, config)`` of each run entry; a bad one is refused
    (`cli.ConfigError`) before anything is compiled."""
    out = []
    for entry in [e.strip() for e in text.split(";") if e.strip()] or ["base"]:
        fields = [f for f in entry.split(":") if f]
        impl = "ours"
        if fields and fields[0] == BRAX:
            impl, fields = BRAX, fields[1:]
        kv: dict[str, str] = {}
        for f in fields:
            if f == "base":
                continue
            if "=" not in f:
                raise cli.ConfigError(f"--runs: {f!r} in {entry!r} is not field=value")
            k, v = f.split("=", 1)
            kv[k.strip()] = v.strip()
        cfg = cli.override(base, kv)
        try:
            cfg.validate()
        except ValueError as e:
            raise cli.ConfigError(f"--runs: {entry!r}: {e}") from None
        if impl == BRAX and cfg.n_step != 1:
            raise cli.ConfigError(f"--runs: {entry!r}: brax's sac.train has no n-step returns")
        out.append((entry, impl, cfg))
    return out


def schedule(cfg: sac.SACConfig, sweep: SweepConfig) -> sac.SACConfig:
    """The run's config: long enough for the budget to end it, an evaluation every
    ``eval_every_steps``, no checkpoints."""
    num_evals = max(1, math.ceil(sweep.num_timesteps / sweep.eval_every_steps))
    return dataclasses.replace(
        cfg, num_timesteps=sweep.num_timesteps, num_evals=num_evals,
        eval_episodes=sweep.eval_episodes, deterministic_eval=True, checkpoint_every=10**9)


class _Clock:
    """One run's evaluations against the wall clock, and when to stop it."""

    def __init__(self, sweep: SweepConfig, budget_s: float) -> None:
        self.sweep, self.budget_s = sweep, budget_s
        self.t0 = time.perf_counter()
        self.eval_s = 0.0
        self.evals: list[dict[str, Any]] = []
        self.reached: dict[str, dict[str, float]] = {}
        self.after_stop_at = -1  # evaluations since first reaching stop_at (-1: not yet)
        self.stopped = "done"

    def record(self, step: int, success: float, eval_s: float, extra: dict[str, Any]) -> None:
        wall = time.perf_counter() - self.t0
        self.eval_s += eval_s
        self.evals.append({"step": int(step), "wall_s": wall, "train_s": wall - self.eval_s,
                           "success": success, **extra})
        for t in self.sweep.targets:
            key = f"{t:.2f}"
            if key not in self.reached and success >= t:
                self.reached[key] = {"wall_s": wall, "train_s": wall - self.eval_s,
                                     "step": int(step)}
        if self.after_stop_at >= 0:
            self.after_stop_at += 1
        elif success >= self.sweep.stop_at:
            self.after_stop_at = 0
        if self.after_stop_at >= self.sweep.confirm_evals:
            self.stopped = "target"
            raise _Stop
        if wall >= self.budget_s:
            self.stopped = "budget"
            raise _Stop


def run_ours(env: Any, cfg: sac.SACConfig, clock: _Clock) -> dict[str, Any]:
    """Train with the project's trainer; compile time measured on its own."""
    trainer = sac.make_trainer(env, cfg)
    # Compiled here to time it; train() then finds the programs compiled.
    compile_s = trainer.precompile(ro.reward_params_of(env))

    def progress(step: int, rec: dict[str, Any]) -> None:
        clock.record(step, float(rec["eval/success"]), float(rec.get("time/eval_s", 0.0)),
                     {"sps": rec.get("train/sps"), "success_lo": rec.get("eval/success_lo"),
                      "success_hi": rec.get("eval/success_hi")})

    try:
        sac.train(env, cfg, trainer=trainer, progress_fn=progress, verbose=False)
    except _Stop:
        pass
    return {"compile_s": compile_s}


class FinalSuccess(Wrapper):
    """brax eval wrapper: a metric ``final_success`` that is the env's ``success`` at
    an episode's last (``episode_length``-th) step and 0 before, so brax's evaluator,
    which sums each metric over an episode, reports the success rate this project
    reports (success at the final step)."""

    def __init__(self, env: Any, episode_length: int) -> None:
        super().__init__(env)
        self.episode_length = episode_length

    def reset(self, rng: jax.Array) -> Any:
        s = self.env.reset(rng)
        zero = s.metrics["success"] * 0
        return s.replace(metrics={**s.metrics, "final_success": zero},
                         info={**s.info, "final_success_t": zero})

    def step(self, state: Any, action: jax.Array) -> Any:
        s = self.env.step(state, action)
        t = state.info["final_success_t"] + 1
        final = s.metrics["success"] * (t >= self.episode_length)
        return s.replace(metrics={**s.metrics, "final_success": final},
                         info={**s.info, "final_success_t": t})


def run_brax(env: Any, cfg: sac.SACConfig, clock: _Clock) -> dict[str, Any]:
    """brax's sac.train on the same settings; its evaluator counts success at the end."""
    from bench.sac_throughput import patch_brax

    patch_brax()
    from brax.training.agents.sac import train as brax_sac

    from train.sac.networks import make_networks

    episode_length = ro.resolve_episode_length(env, cfg.episode_length)

    def progress(step: int, metrics: dict[str, Any]) -> None:
        # brax's eval/walltime is the evaluations' running total.
        eval_s = float(metrics.get("eval/walltime", 0.0)) - clock.eval_s
        clock.record(step, float(metrics["eval/episode_final_success"]), max(eval_s, 0.0),
                     {"sps": metrics.get("training/sps")})

    def factory(observation_size: int, action_size: int, **_: Any) -> Any:
        # The project's networks, with the normaliser brax would pass when asked to.
        return make_networks(observation_size, action_size, cfg)

    try:
        brax_sac.train(
            environment=env, eval_env=FinalSuccess(env, episode_length),
            num_timesteps=cfg.num_timesteps, episode_length=episode_length,
            num_envs=cfg.num_envs, num_eval_envs=cfg.eval_episodes,
            learning_rate=cfg.learning_rate, discounting=cfg.discounting, seed=cfg.seed,
            batch_size=cfg.batch_size, num_evals=cfg.num_evals + 1,
            normalize_observations=cfg.normalize_observations,
            reward_scaling=cfg.reward_scaling, tau=cfg.tau, min_replay_size=cfg.min_replay_size,
            max_replay_size=cfg.max_replay_size, grad_updates_per_step=cfg.grad_updates_per_step,
            network_factory=factory, progress_fn=progress, deterministic_eval=True)
    except _Stop:
        pass
    return {"compile_s": None}


def run_one(env: Any, name: str, impl: str, cfg: sac.SACConfig, sweep: SweepConfig,
            budget_s: float) -> dict[str, Any]:
    """One run, timed; an error (such as running out of GPU memory) is its row's result."""
    cfg = schedule(cfg, sweep)
    clock = _Clock(sweep, budget_s)
    row: dict[str, Any] = {"run": name, "impl": impl, "budget_s": budget_s}
    try:
        row.update((run_brax if impl == BRAX else run_ours)(env, cfg, clock))
    except Exception as e:  # noqa: BLE001 - a failed setting is a result of the sweep
        clock.stopped = "error"
        row["error"] = f"{type(e).__name__}: {str(e).splitlines()[0][:300] if str(e) else ''}"
    wall = time.perf_counter() - clock.t0
    row.update({
        "stopped": clock.stopped, "wall_s": wall, "eval_s": clock.eval_s,
        "reached": clock.reached, "evals": clock.evals,
        "final_success": clock.evals[-1]["success"] if clock.evals else None,
        "best_success": max((e["success"] for e in clock.evals), default=None),
        "env_steps": clock.evals[-1]["step"] if clock.evals else 0,
        "config": cfg,
    })
    return row


def _fmt(x: Any, spec: str = ".1f") -> str:
    return "-" if x is None else format(x, spec)


def print_row(row: dict[str, Any], targets: Sequence[float]) -> None:
    times = [row["reached"].get(f"{t:.2f}", {}).get("wall_s") for t in targets]
    sps = [e.get("sps") for e in row["evals"] if e.get("sps")]
    print(f"| {row['run'][:60]:<60} | {row['impl']:<4} | {_fmt(row.get('compile_s'))} | "
          + " | ".join(_fmt(t) for t in times)
          + f" | {_fmt(row['final_success'], '.3f')} | {row['env_steps']:,} | "
          f"{_fmt(max(sps) if sps else None, ',.0f')} | {row['wall_s']:.0f} | {row['stopped']}"
          + (f" ({row['error']})" if row.get("error") else "") + " |", flush=True)


def fastest(rows: Sequence[dict[str, Any]], target: float) -> dict[str, Any] | None:
    """The run quickest to ``target`` whose last evaluation is still at or above it."""
    key = f"{target:.2f}"
    ok = [r for r in rows if key in r["reached"] and (r["final_success"] or 0) >= target]
    return min(ok, key=lambda r: r["reached"][key]["wall_s"], default=None)


def main(argv: Sequence[str] | None = None) -> list[dict[str, Any]]:
    sweep, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS, "gpu")
    if sweep.env not in ("cup", "toy"):
        raise cli.ConfigError(f"--env must be cup or toy, got {sweep.env!r}")
    for name in ("budget_s", "eval_every_steps", "eval_episodes", "num_timesteps"):
        if not getattr(sweep, name) > 0:
            raise cli.ConfigError(f"--{name} must be positive")
    runs = parse_runs(sweep.runs, sweep.sac)
    if sweep.env_impl not in ("jax", "warp") or (sweep.env_impl == "warp" and sweep.env != "cup"):
        raise cli.ConfigError("--env_impl must be jax, or warp with --env=cup")
    from bench.sac_throughput import make_env

    env = make_env(sweep.env)
    dev = jax.devices()
    print(f"# device: {len(dev)} x {dev[0].device_kind} ({dev[0].platform}); env: {sweep.env}; "
          f"(MJX backend {sweep.env_impl}); "
          f"{len(runs)} runs, {sweep.budget_s:.0f} s each at most; evaluation: "
          f"{sweep.eval_episodes} deterministic episodes every {sweep.eval_every_steps:,} "
          "env steps; times include compilation and evaluations", flush=True)
    heads = [f"t{round(t * 100)}% s" for t in sweep.targets]
    print(f"| {'run':<60} | impl | compile s | " + " | ".join(heads)
          + " | final success | env steps | max env steps/s | wall s | stopped |")
    print("|" + "---|" * (8 + len(heads)), flush=True)
    t_start = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for name, impl, cfg in runs:
        budget = sweep.budget_s
        if sweep.total_s > 0:
            left = sweep.total_s - (time.perf_counter() - t_start)
            if left < sweep.min_run_s:
                print(f"# skipped (sweep time spent): {name}", flush=True)
                rows.append({"run": name, "impl": impl, "stopped": "skipped"})
                continue
            budget = min(budget, left)
        if sweep.env_impl == "warp":  # Warp's contact capacity is fixed per batch size
            most = max(cfg.num_envs, sweep.eval_episodes)
            env = make_env("cup", "warp", most * sweep.warp_naconmax_per_env, sweep.warp_njmax)
        row = run_one(env, name, impl, cfg, sweep, budget)
        gc.collect()  # the run's replay and states go before the next run allocates its own
        rows.append(row)
        print_row(row, sweep.targets)
        if sweep.out:
            io.write_json(sweep.out, {"device": dev[0].device_kind, "sweep": sweep,
                                      "rows": rows}, indent=1)
    done = [r for r in rows if r["stopped"] != "skipped"]
    for t in sweep.targets:
        best = fastest(done, t)
        print(f"# fastest to {t:.0%} that ended at or above it: "
              + (f"{best['run']} ({best['impl']}, {best['reached'][f'{t:.2f}']['wall_s']:.1f} s)"
                 if best else "none"), flush=True)
    ours = fastest([r for r in done if r["impl"] == "ours"], sweep.stop_at)
    theirs = fastest([r for r in done if r["impl"] == BRAX], sweep.stop_at)
    if ours and theirs:
        key = f"{sweep.stop_at:.2f}"
        a, b = ours["reached"][key]["wall_s"], theirs["reached"][key]["wall_s"]
        print(f"# time to {sweep.stop_at:.0%}: brax {b:.1f} s / ours {a:.1f} s = {b / a:.2f}x",
              flush=True)
    if sweep.out:
        io.write_json(sweep.out, {"device": dev[0].device_kind, "sweep": sweep, "rows": rows},
                      indent=1)
    return rows


if __name__ == "__main__":
    cli.run_main(main, "bench.sac_sweep")
