"""A profile of the SAC training step: a jax.profiler trace and its top costs.

    python -m bench.profile_sac --trace_dir=/tmp/sac_trace --out=profile.json
                                    # cup env, GPU preset sizes (bench/gpu_profile.sh)
    python -m bench.profile_sac --env_impl=warp   # the env on MJX's Warp backend
    python -m bench.profile_sac --preset=tiny --env=toy --epochs=1 --breakdown=false
                                    # seconds on a CPU

After compiling and one untraced warm-up epoch, ``epochs`` training epochs and one
evaluation run under ``jax.profiler.trace`` (with its Perfetto JSON).  That JSON is
then read back: every complete event of a device (GPU streams; on a CPU, XLA's
threads) summed by name, so the top ``top`` kernels or ops and their share of device
time print as a table, each with the jitted program it ran in (``epoch``,
``evaluate``) where the trace names it.  TensorBoard or Perfetto
(https://ui.perfetto.dev) open the same directory for the timeline.

``--breakdown`` (default on) also prints the per-stage device-side timings of
`bench.sac_step_breakdown` at the same sizes: acting alone (policy + env step +
auto-reset), our step with 1 and with U gradient updates, hence one update's cost
and the rest (replay, normaliser, metrics).  Kernel names say what runs; the stages
say what a training step spends its time on.
"""

from __future__ import annotations

import collections
import dataclasses
import gzip
import json
import re
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax

from common import cli, io
from train import sac


@dataclasses.dataclass(frozen=True)
class ProfileConfig:
    """Options of the profile; ``--preset`` picks the SAC sizes."""

    sac: sac.SACConfig = dataclasses.field(default_factory=sac.gpu_preset)
    env: str = "cup"  # cup | toy
    # The cup env's MJX backend: jax, or warp (a GPU run's; contact capacity per env of
    # the larger of the training and evaluation batches, as bench.sac_sweep's).
    env_impl: str = "jax"
    warp_naconmax_per_env: int = 32
    warp_njmax: int = 128
    epochs: int = 2  # traced training epochs (after an untraced warm-up epoch)
    steps_per_epoch: int = 64  # training steps an epoch (sets num_timesteps)
    trace_dir: str = "/tmp/sac_trace"  # where jax.profiler writes the trace
    top: int = 25  # rows of the top-costs table
    breakdown: bool = True  # also time the stages (bench.sac_step_breakdown)
    out: str = ""  # JSON path (optional)


PRESETS = {name: (lambda f=f: ProfileConfig(sac=f())) for name, f in sac.PRESETS.items()}


def sized(bench: ProfileConfig) -> sac.SACConfig:
    """The preset at ``steps_per_epoch`` steps an epoch, buffer warm from the start."""
    cfg = bench.sac
    steps = bench.steps_per_epoch * cfg.num_envs * (bench.epochs + 1)
    return dataclasses.replace(
        cfg, num_timesteps=steps, num_evals=bench.epochs + 1,
        min_replay_size=min(cfg.min_replay_size, cfg.num_envs),
        max_replay_size=max(cfg.max_replay_size // cfg.num_envs, 2) * cfg.num_envs,
        checkpoint_every=10**9)


def trace(env: Any, cfg: sac.SACConfig, bench: ProfileConfig) -> dict[str, Any]:
    """Compile, warm up one epoch, then trace ``epochs`` epochs and one evaluation."""
    from mjx_stretch import rollout as ro

    trainer = sac.make_trainer(env, cfg)
    rp = ro.reward_params_of(env)
    t0 = time.perf_counter()
    trainer.precompile(rp)
    compile_s = time.perf_counter() - t0
    init, _ = trainer.compiled("init", jax.random.PRNGKey(cfg.seed), rp)
    state = init(jax.random.PRNGKey(cfg.seed), rp)
    epoch, _ = trainer.compiled("epoch", state, rp)
    state, m = epoch(state, rp)
    jax.block_until_ready(m)
    epoch_s = []
    with jax.profiler.trace(bench.trace_dir, create_perfetto_trace=True):
        for _ in range(bench.epochs):
            t = time.perf_counter()
            state, m = epoch(state, rp)
            jax.block_until_ready(m)
            epoch_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        res = trainer.evaluation(sac.policy_params(state), rp, cfg.eval_episodes, seed=1)
        eval_s = time.perf_counter() - t
    steps = trainer.steps_per_epoch
    sources = {}
    for compiled in trainer._compiled.values():
        text = compiled.as_text()
        name = re.match(r"HloModule ([\w.\-]+)", text)
        if name:
            sources[name.group(1)] = hlo_sources(text)
    return {"sources": sources, "compile_s": compile_s, "epoch_s": epoch_s, "eval_s": eval_s,
            "steps_per_epoch": steps,
            "env_steps_per_s": steps * cfg.num_envs / min(epoch_s),
            "eval_episodes": res.n_episodes}


def _perfetto_file(trace_dir: str) -> Path:
    found = sorted(Path(trace_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir}")
    return found[-1]


# Stages: the first pattern (in this order) found anywhere in an op's stack of source
# files, so an op inside the env step counts as physics even though brax's wrappers and
# acting code are on its stack too, and a Dense layer inside a loss counts as learning.
STAGES: tuple[tuple[str, str], ...] = (
    ("mujoco/mjx/", "physics (MJX)"),
    ("mjx_stretch/rewards.py", "reward"),
    ("mjx_stretch/env.py", "env task code (obs, limits, success)"),
    ("train/sac/replay.py", "replay (insert, sample)"),
    ("running_statistics.py", "observation normaliser"),
    ("optax/", "optimiser (Adam)"),
    ("sac/losses.py", "learning (losses, their networks)"),
    ("brax/training/gradients.py", "learning (losses, their networks)"),
    ("mjx_stretch/rollout.py", "evaluation rollout (policy)"),
    ("brax/training/acting.py", "acting (policy)"),
    ("brax/envs/wrappers", "brax wrappers (episode, auto-reset)"),
    ("brax/training/", "networks, elsewhere"),
    ("flax/", "networks, elsewhere"),
    ("train/sac/trainer.py", "trainer (step glue, metrics)"),
)
_CONTAINERS = ("while", "cond", "conditional", "call", "end: ")


def hlo_sources(text: str) -> dict[str, tuple[str, tuple[str, ...]]]:
    """Instruction name -> (op_name, source files of its stack, innermost first), from
    a compiled program's HLO text (its metadata and stack-frame tables)."""
    sections: dict[str, dict[int, str]] = {"FileNames": {}, "FileLocations": {},
                                           "StackFrames": {}}
    current = None
    ops: dict[str, tuple[str, int]] = {}
    for line in text.splitlines():
        head = line.strip()
        if head in sections:
            current = head
            continue
        if current and re.match(r"^\d+ ", head):
            k, v = head.split(" ", 1)
            sections[current][int(k)] = v
            continue
        current = None
        m = re.match(r"^\s*(?:ROOT )?%?([\w.\-]+) = .*metadata=\{op_name=\"([^\"]*)\"(.*)\}",
                     line)
        if m:
            frame = re.search(r"stack_frame_id=(\d+)", m.group(3))
            ops[m.group(1)] = (m.group(2), int(frame.group(1)) if frame else 0)
    files = {k: v.strip('"') for k, v in sections["FileNames"].items()}
    loc_file = {k: files.get(int(re.search(r"file_name_id=(\d+)", v).group(1)), "")
                for k, v in sections["FileLocations"].items() if "file_name_id" in v}
    frames = {}
    for k, v in sections["StackFrames"].items():
        loc = re.search(r"file_location_id=(\d+)", v)
        par = re.search(r"parent_frame_id=(\d+)", v)
        # The text prints a frame's parent id plus one (0 + 1 for a root frame).
        frames[k] = (int(loc.group(1)) if loc else 0, int(par.group(1)) - 1 if par else 0)
    out = {}
    for name, (op_name, fid) in ops.items():
        chain: list[str] = []
        seen: set[int] = set()
        while fid and fid in frames and fid not in seen:
            seen.add(fid)
            loc, parent = frames[fid]
            chain.append(loc_file.get(loc, ""))
            fid = parent
        out[name] = (op_name, tuple(chain))
    return out


def stage_of(files: Sequence[str]) -> str:
    for pattern, stage in STAGES:
        if any(pattern in f for f in files):
            return stage
    return "other (copies, layout: no source)" if not any(files) else "other"


def top_costs(path: Path, top: int,
              sources: dict[str, dict[str, tuple[str, tuple[str, ...]]]]) -> dict[str, Any]:
    """Device time by op and by stage from a Perfetto (Chrome JSON) trace.

    Counted: events that name an XLA op (``hlo_op``), on device streams (GPU); where
    the trace has no device (a CPU run), XLA's ops on host threads, without the
    control-flow ops (while, cond) that contain others.  ``sources`` (program name ->
    `hlo_sources`) attributes each op to a `STAGES` stage.
    """
    with gzip.open(path, "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in events
             if e.get("ph") == "M" and e.get("name") == "process_name"}
    device = {p for p, n in pname.items() if "/device:" in n and "CPU" not in n.upper()}
    spans = [e for e in events if e.get("ph") == "X" and "dur" in e
             and (e.get("args") or {}).get("hlo_op")]
    # Device events of no XLA op: kernels a custom call launched itself (MJX's Warp
    # backend steps the physics so), copies, module spans. Listed apart, by name, not
    # in the stages: which of them overlap XLA's ops the trace alone does not say.
    foreign: dict[str, float] = collections.defaultdict(float)
    for e in events:
        if (e.get("ph") == "X" and "dur" in e and e.get("pid") in device
                and not (e.get("args") or {}).get("hlo_op")):
            foreign[str(e.get("name", ""))] += float(e["dur"])
    if any(e["pid"] in device for e in spans):
        spans = [e for e in spans if e["pid"] in device]
        where = "device"
    else:
        spans = [e for e in spans if not e["name"].startswith(_CONTAINERS)]
        where = "host threads (no device in the trace)"
    by_op: dict[tuple[str, str], float] = collections.defaultdict(float)
    count: collections.Counter = collections.Counter()
    by_stage: dict[str, float] = collections.defaultdict(float)
    for e in spans:
        args = e["args"]
        key = (str(args.get("hlo_module", "")), str(args["hlo_op"]))
        by_op[key] += float(e["dur"])
        count[key] += 1
    total = sum(by_op.values())
    rows = []
    for (module, op), us in sorted(by_op.items(), key=lambda kv: -kv[1]):
        op_name, files = _lookup(sources, module, op)
        stage = stage_of(files)
        by_stage[stage] += us
        if len(rows) < top:
            rows.append({"program": module, "op": op, "total_ms": us / 1e3,
                         "share": us / total if total else 0.0, "count": count[(module, op)],
                         "stage": stage, "op_name": op_name,
                         "source": next((f for f in files if f), "")})
    stages = [{"stage": k, "total_ms": v / 1e3, "share": v / total if total else 0.0}
              for k, v in sorted(by_stage.items(), key=lambda kv: -kv[1])]
    outside = [{"name": k, "total_ms": v / 1e3}
               for k, v in sorted(foreign.items(), key=lambda kv: -kv[1])[:top]]
    return {"trace": str(path), "counted": where, "total_ms": total / 1e3,
            "events": len(spans), "rows": rows, "stages": stages, "outside_xla_ops": outside}


def _lookup(sources: dict[str, dict[str, tuple[str, tuple[str, ...]]]], module: str,
            op: str) -> tuple[str, tuple[str, ...]]:
    """An op's (op_name, files) in its program; trace names may lack the ``jit_``."""
    for name, table in sources.items():
        if module and (module == name or module.endswith(name) or name.endswith(module)):
            if op in table:
                return table[op]
    return "", ()


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    bench, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv), PRESETS, "gpu")
    if bench.epochs <= 0 or bench.steps_per_epoch <= 0 or bench.top <= 0:
        raise cli.ConfigError("--epochs, --steps_per_epoch and --top must be positive")
    from bench.sac_throughput import make_env

    cfg = sized(bench)
    most = max(cfg.num_envs, cfg.eval_episodes)
    env = make_env(bench.env, bench.env_impl, most * bench.warp_naconmax_per_env,
                   bench.warp_njmax)
    dev = jax.devices()
    print(f"# device: {len(dev)} x {dev[0].device_kind} ({dev[0].platform}); env: {bench.env} "
          f"(MJX backend {bench.env_impl}); "
          f"num_envs={cfg.num_envs} batch={cfg.batch_size} "
          f"updates/step={cfg.grad_updates_per_step} hidden={cfg.hidden_sizes} "
          f"critic={cfg.critic_hidden_sizes} dtype={cfg.network_dtype} n_step={cfg.n_step}",
          flush=True)
    run = trace(env, cfg, bench)
    print(f"# traced {bench.epochs} epochs of {run['steps_per_epoch']} steps "
          f"({run['env_steps_per_s']:,.0f} env steps/s, fastest epoch) and one evaluation of "
          f"{run['eval_episodes']} episodes ({run['eval_s']:.2f} s); compile "
          f"{run['compile_s']:.1f} s; trace in {bench.trace_dir}", flush=True)
    costs = top_costs(_perfetto_file(bench.trace_dir), bench.top, run.pop("sources"))
    print(f"# time on {costs['counted']}: {costs['total_ms']:.1f} ms over "
          f"{costs['events']:,} op events; by stage:")
    print("| stage | total ms | share |")
    print("|---|---|---|")
    for r in costs["stages"]:
        print(f"| {r['stage']} | {r['total_ms']:.2f} | {r['share']:.1%} |")
    print(f"# top {len(costs['rows'])} ops")
    print("| program | op | stage | total ms | share | calls | op_name (jax) | source |")
    print("|---|---|---|---|---|---|---|---|")
    for r in costs["rows"]:
        print(f"| {r['program']} | {r['op']} | {r['stage']} | {r['total_ms']:.2f} | "
              f"{r['share']:.1%} | {r['count']:,} | {r['op_name'][-70:]} | "
              f"{r['source'].split('site-packages/')[-1]} |")
    if costs["outside_xla_ops"]:
        print(f"# device events of no XLA op (custom calls' own kernels, copies), top "
              f"{len(costs['outside_xla_ops'])}")
        print("| event | total ms |")
        print("|---|---|")
        for r in costs["outside_xla_ops"]:
            print(f"| {r['name'][:90]} | {r['total_ms']:.2f} |")
    result: dict[str, Any] = {"device": dev[0].device_kind, "config": cfg, "run": run,
                              "top_costs": costs}
    # Written now and again after the breakdown: a run cut during the breakdown (its
    # programs compile anew) keeps the trace's costs.
    if bench.out:
        io.write_json(bench.out, result, indent=1)
    if bench.breakdown:
        from bench import sac_step_breakdown as sb

        steps = run["steps_per_epoch"]
        t_act = sb.time_acting(env, cfg, steps, repeats=2)
        t1 = sb.time_ours(env, dataclasses.replace(cfg, grad_updates_per_step=1), steps, 2)
        u = cfg.grad_updates_per_step
        tu = sb.time_ours(env, cfg, steps, 2) if u > 1 else t1
        per_update = (tu - t1) / (u - 1) if u > 1 else float("nan")
        stages = {"acting_ms": t_act * 1e3, "step_1_update_ms": t1 * 1e3}
        if u > 1:  # one update's cost needs two update counts
            stages.update({f"step_{u}_updates_ms": tu * 1e3, "one_update_ms": per_update * 1e3,
                           "rest_ms": (t1 - t_act - per_update) * 1e3})
        result["stages"] = stages
        print("| stage (device-side, per training step) | ms |")
        print("|---|---|")
        for k, v in stages.items():
            print(f"| {k[:-3]} | {v:.2f} |")
    if bench.out:
        io.write_json(bench.out, result, indent=1)
    return result


if __name__ == "__main__":
    cli.run_main(main, "bench.profile_sac")
