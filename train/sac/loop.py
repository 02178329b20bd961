"""The training driver: the host loop over epochs (`train`) with its run directory,
resume, evaluation and epoch records, checkpoints and non-finite checks.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from common import io
from mjx_stretch import rollout as ro
from train import distributed as dist
from train import run_dir as rd
from train.sac.checkpoint import (
    _check_init_from,
    _checkpoint_items,
    _init_from_run,
    _restore_state,
)
from train.sac.config import SACConfig
from train.sac.networks import PolicyFn, PyTree
from train.sac.trainer import (
    RunState,
    Trainer,
    check_trainer_fits,
    make_trainer,
    policy_params,
    reschedule,
    run_pretrain,
)


# --------------------------------------------------------------------------------------
# Training driver (host loop over epochs)
# --------------------------------------------------------------------------------------
class NonFiniteError(FloatingPointError):
    """A loss (or collected reward/observation) became NaN/inf; training stopped."""


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What `train` returns; ``params`` = (normaliser, policy params) for ``policy_fn``."""

    policy_fn: PolicyFn
    params: PyTree
    config: SACConfig
    env_steps: int
    metrics: dict[str, Any]
    history: list[dict[str, Any]]
    run_dir: Path | None
    state: RunState | None = dataclasses.field(default=None, repr=False)


def _lower_s(trainer: Trainer) -> float:
    """Seconds the trainer's init, epoch and evaluation programs spent tracing and lowering."""
    return sum(trainer.lower_times.get(n, 0.0) for n in ("init", "epoch", "evaluate"))


def run_description(env: Any, config: SACConfig, extra: Mapping[str, Any] | None) -> dict:
    return {"format_version": rd.FORMAT_VERSION, "sac": dataclasses.asdict(config),
            **rd.env_description(env), "extra": dict(extra or {})}


_RESUME_KEYS = ("sac", "env", "env_type", "env_config_type", "observation_size", "action_size")


def save_policy_run(run_dir: str | Path, env: Any, trainer: Trainer, state: RunState,
                    extra_config: Mapping[str, Any] | None = None) -> Path:
    """A run directory (config.json and one checkpoint, no replay) for a state trained
    outside `train`, e.g. by the online loop, so `load_policy`, evaluation and the study
    read it as they read any SAC run.  Refuses a directory that already holds a run."""
    run = Path(run_dir)
    if (run / rd.CONFIG_FILE).exists():
        raise rd.RunDirError(f"{run} already holds a run; pick a new directory")
    run.mkdir(parents=True, exist_ok=True)
    io.write_json(run / rd.CONFIG_FILE, run_description(env, trainer.config, extra_config))
    ckpts = rd.Checkpoints(run, max_to_keep=1)
    try:
        ckpts.save(int(state.training.env_steps), _checkpoint_items(state, False))
    finally:
        ckpts.close()
    return run


def _eval_record(trainer: Trainer, state: RunState, reward_params: PyTree, epoch: int) -> dict:
    cfg = trainer.config
    res = trainer.evaluation(policy_params(state), reward_params, cfg.eval_episodes,
                             seed=cfg.seed * 100_003 + 7919 * (epoch + 1))
    rec = {"eval/return": res.mean_return, "eval/success": res.success_rate,
           "eval/success_lo": res.success_ci95[0], "eval/success_hi": res.success_ci95[1],
           "eval/episodes": res.n_episodes}
    rec.update({f"eval/{k}": v for k, v in res.reward_terms.items()})
    rec.update({f"eval/final/{k}": v for k, v in res.final_metrics.items()})
    return rec


def overoptimisation(history: Sequence[Mapping[str, Any]], gold_key: str,
                     proxy_key: str = "eval/return", window: int = 3) -> dict[str, Any] | None:
    """Proxy rising while gold falls over the last ``window`` evaluations (Gao et al.
    2022), or None. Pure: reads only the eval records that carry both keys.

    "Rising" and "falling" are the signs of least-squares slopes against the step, so
    one noisy evaluation does not flip the verdict as a first-to-last difference would.
    """
    evals = [r for r in history if r.get(proxy_key) is not None and r.get(gold_key) is not None]
    if window < 2 or len(evals) < window:
        return None
    last = evals[-window:]
    x = np.asarray([float(r.get("step", i)) for i, r in enumerate(last)])
    x = x - x.mean()
    if not np.any(x):
        return None
    proxy = np.asarray([float(r[proxy_key]) for r in last])
    gold = np.asarray([float(r[gold_key]) for r in last])
    slope = lambda y: float(x @ (y - y.mean()) / (x @ x))  # noqa: E731
    sp, sg = slope(proxy), slope(gold)
    if not (sp > 0 > sg):
        return None
    return {"from_step": int(last[0].get("step", 0)), "to_step": int(last[-1].get("step", 0)),
            "proxy_change": float(proxy[-1] - proxy[0]), "gold_change": float(gold[-1] - gold[0]),
            "proxy_slope": sp, "gold_slope": sg, "window": window, "gold_key": gold_key}


def _overoptimisation_message(w: Mapping[str, Any]) -> str:
    return (f"overoptimisation: over the last {w['window']} evaluations (steps "
            f"{w['from_step']:,}-{w['to_step']:,}) the return rose by {w['proxy_change']:+.3g} "
            f"while {w['gold_key']} fell by {w['gold_change']:+.3g}")


def _watch(record: dict[str, Any], history: Sequence[Mapping[str, Any]],
           watch_key: str | None, window: int, verbose: bool) -> None:
    """Add the overoptimisation warning to ``record`` (and print it) when it applies."""
    if watch_key is None:
        return
    if watch_key not in record:
        terms = sorted(k for k in record if k.startswith("eval/reward/"))
        raise KeyError(f"watch: the env reports no reward term {watch_key!r} (it reports "
                       f"{terms})")
    warn = overoptimisation([*history, record], watch_key, window=window)
    if warn is not None:
        record["warning/overoptimisation"] = _overoptimisation_message(warn)
        if verbose:
            print(f"[sac] WARNING {record['warning/overoptimisation']}", flush=True)


def _epoch_record(m: Mapping[str, Any]) -> dict[str, Any]:
    """Host-side: turn the epoch's reduced arrays into named metrics."""
    rec: dict[str, Any] = {}
    n_ep = float(m["episodes"])
    for k, v in m.items():
        if k in ("first_bad", "params_finite", "episodes", "episode_return_sum"):
            continue
        if k.startswith("final_sum/"):
            rec[f"train/final/{k[len('final_sum/'):]}"] = float(v) / n_ep if n_ep else None
        elif k in ("critic_loss", "actor_loss", "alpha_loss"):
            rec[f"loss/{k[:-5]}"] = float(v)
        else:
            rec[k] = float(v)
    rec["train/episodes"] = n_ep
    rec["train/episode_return"] = float(m["episode_return_sum"]) / n_ep if n_ep else None
    return rec


def _nonfinite_message(m: Mapping[str, Any], epoch: int, start_step: int, trainer: Trainer,
                       last_ckpt: int | None, run_dir: Path | None) -> str | None:
    firsts = {k: int(v) for k, v in m["first_bad"].items() if int(v) >= 0}
    if not firsts and bool(m["params_finite"]):
        return None
    E = trainer.config.num_envs
    parts = [
        f"{k} non-finite first at env step {start_step + (i + 1) * E:,} "
        f"(training step {i + 1}/{trainer.steps_per_epoch} of epoch {epoch + 1})"
        for k, i in sorted(firsts.items(), key=lambda kv: kv[1])
    ]
    if not bool(m["params_finite"]):
        parts.append(f"parameters non-finite at the end of epoch {epoch + 1}")
    where = (f"last good checkpoint (step {last_ckpt:,}) kept in {run_dir / rd.CHECKPOINT_DIR}"
             if run_dir is not None and last_ckpt is not None else "no checkpoint was written")
    hint = ""
    if "reward" in firsts or "observation" in firsts:
        hint = " The env produced non-finite rewards/observations: check the env or reward model."
    return "training stopped: " + "; ".join(parts) + f". The {where}; nothing was saved after it." \
        + hint


def train(
    env: Any,
    config: SACConfig,
    run_dir: str | Path | None = None,
    *,
    resume: bool = False,
    trainer: Trainer | None = None,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    extra_config: Mapping[str, Any] | None = None,
    verbose: bool = True,
    init_from: str | Path | None = None,
    watch_term: str | None = None,
    watch_window: int = 3,
    guide: Callable[[Any], Any] | None = None,
) -> TrainResult:
    """Train SAC on ``env`` (its current reward params) and return the policy.

    With ``run_dir`` the run writes config.json, metrics.jsonl, reward_curve.png and
    checkpoints there.  ``resume=True`` continues from the latest checkpoint after
    checking the config matches (`rd.ConfigMismatchError` names the differences); a
    run killed before its first checkpoint starts over.  ``trainer`` reuses compiled
    functions across calls (same env class and config; new reward params are fine).
    ``init_from`` (another run directory) starts a new run from that run's policy,
    Q functions, alpha and normaliser (fresh optimisers, counters and replay): the
    fine-tuning used by RLHF.  ``progress_fn(step, record)`` is called after every
    epoch (and may raise to stop).  A non-finite loss raises `NonFiniteError` before
    anything is saved for that epoch.  ``watch_term`` names a reward term the env
    reports but the return does not pay (a gold reward beside a learned proxy): each
    evaluation's record holds its episode sum (``eval/reward/<term>``), the curve
    plots it beside the return, and proxy rising while it falls over the last
    ``watch_window`` evaluations (`overoptimisation`) is printed and recorded as
    ``warning/overoptimisation``.  ``guide``: the exploration guide of a trainer built
    here (`make_trainer`).
    """
    t_start = time.perf_counter()
    trainer = make_trainer(env, config, guide=guide) if trainer is None else reschedule(
        trainer, env, config)
    cfg = trainer.config
    check_trainer_fits(trainer, env, config)
    if init_from is not None and not resume:
        _check_init_from(Path(init_from), cfg, env)
    reward_params = ro.reward_params_of(env)
    watch_key = f"eval/reward/{watch_term}" if watch_term else None
    run_path = Path(run_dir) if run_dir is not None else None
    # Multi-process (train/distributed.py): every process runs this loop on one shared
    # run directory; all take part in checkpoint saves, process 0 alone writes files.
    primary = dist.is_primary()
    log_path = run_path if primary else None
    verbose = verbose and primary
    description = run_description(env, cfg, extra_config)
    digest = hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode())
    dist.agree(f"run_dir={run_path and run_path.absolute()} resume={resume} "
               f"config={digest.hexdigest()[:12]}", "the run (directory, resume, config hash)")
    ckpts: rd.Checkpoints | None = None
    if run_path is not None:
        if resume:
            rd.check_resume_config(run_path, description, _RESUME_KEYS)
            if primary:
                rd.remove_stale_temps(run_path)
        elif dist.any_process((run_path / rd.CONFIG_FILE).exists()):  # before anyone writes
            raise rd.RunDirError(f"{run_path} already holds a run; resume it or pick a new dir")
        elif primary:
            run_path.mkdir(parents=True, exist_ok=True)
            io.write_json(run_path / rd.CONFIG_FILE, description)
        ckpts = rd.Checkpoints(run_path, max_to_keep=cfg.keep_checkpoints)
    elif resume:
        raise ValueError("resume=True needs a run_dir")

    # From here on orbax holds threads: every exit (NaN, a kill via progress_fn, a failed
    # restore or compile) closes them.
    try:
        lowered_before = _lower_s(trainer)  # a reused trainer has compiled already
        compile_s = trainer.precompile(reward_params)
        init_fn, _ = trainer.compiled("init", jax.random.PRNGKey(cfg.seed), reward_params)
        state = init_fn(jax.random.PRNGKey(cfg.seed), reward_params)
        history: list[dict[str, Any]] = []
        wall_offset = 0.0
        last_ckpt: int | None = None
        if resume:
            assert ckpts is not None and run_path is not None
            last_ckpt = ckpts.latest_step()
            if last_ckpt is None:  # killed before its first checkpoint: start over
                if primary:
                    rd.truncate_metrics(run_path, -1)
                resume = False
                if init_from is not None:  # a fine-tune starts over from its source again
                    _check_init_from(Path(init_from), cfg, env)
                if verbose:
                    print(f"[sac] {run_path} has no checkpoint yet; starting it over", flush=True)
        pretrain_record: dict[str, Any] = {}
        if init_from is not None and not resume:
            state = _init_from_run(state, Path(init_from))
        elif not resume:
            state, pretrain_record = run_pretrain(trainer, state, reward_params)
            if verbose and pretrain_record:
                print(f"[sac] cloned the guide offline: loss "
                      f"{pretrain_record['pretrain/loss']}, its rollouts' success "
                      f"{pretrain_record['pretrain/rollout_success']} by round "
                      f"({pretrain_record['time/pretrain_s']:.0f} s)", flush=True)
        if resume:
            assert ckpts is not None and run_path is not None
            state = _restore_state(ckpts, state, cfg.checkpoint_replay)
            last_ckpt = ckpts.latest_step()
            steps = int(state.training.env_steps)
            history = rd.truncate_metrics(run_path, steps) if primary else [
                r for r in rd.read_metrics(run_path) if r.get("step", 0) <= steps]
            wall_offset = max((r.get("walltime", 0.0) for r in history), default=0.0)
            if verbose:
                print(f"[sac] resumed {run_path} at step {int(state.training.env_steps):,} "
                      f"(epoch {int(state.training.epoch)})", flush=True)

        epoch_fn, _ = trainer.compiled("epoch", state, reward_params)
        start_epoch = int(state.training.epoch)
        if start_epoch == 0 and not resume:
            rec = {"step": 0, "epoch": 0, **_eval_record(trainer, state, reward_params, 0),
                   **pretrain_record}
            _watch(rec, history, watch_key, watch_window, verbose)
            rec["walltime"] = time.perf_counter() - t_start
            rec["time/compile_s"] = compile_s
            # Of it, tracing and lowering in Python (what ahead-of-time export would skip).
            rec["time/lower_s"] = _lower_s(trainer) - lowered_before
            history.append(rec)
            if log_path is not None:
                rd.append_metrics(log_path, rec)

        total = trainer.total_steps
        loop_start = time.perf_counter()
        epochs_done = 0
        record: dict[str, Any] = history[-1] if history else {}
        for epoch in range(start_epoch, trainer.num_epochs):
            start_step = int(state.training.env_steps)
            t0 = time.perf_counter()
            state, m = epoch_fn(state, reward_params)
            m = jax.device_get(m)
            epoch_s = time.perf_counter() - t0
            msg = _nonfinite_message(m, epoch, start_step, trainer, last_ckpt, run_path)
            if msg is not None:
                if log_path is not None:
                    rd.append_metrics(log_path, {"event": "non_finite", "step": start_step,
                                                 "epoch": epoch + 1, "message": msg})
                raise NonFiniteError(msg)
            step = int(state.training.env_steps)
            record = {"step": step, "epoch": epoch + 1, **_epoch_record(m),
                      "train/sps": (step - start_step) / epoch_s, "time/epoch_s": epoch_s,
                      "grad_steps": int(state.training.grad_steps)}
            t_eval = time.perf_counter()
            record.update(_eval_record(trainer, state, reward_params, epoch + 1))
            record["time/eval_s"] = time.perf_counter() - t_eval
            _watch(record, history, watch_key, watch_window, verbose)
            save = run_path is not None and ckpts is not None and (
                (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == trainer.num_epochs)
            if save:
                record["checkpoint"] = step
            record["walltime"] = wall_offset + time.perf_counter() - t_start
            history.append(record)
            # The record is written before its checkpoint: a kill between the two leaves
            # a record past the last checkpoint, which a resume drops and writes again;
            # the other order lost the epoch's record for good.
            if log_path is not None:
                rd.append_metrics(log_path, record)
            if save:
                ckpts.save(step, _checkpoint_items(state, cfg.checkpoint_replay))
                last_ckpt = step
            if log_path is not None:
                rd.plot_curves(log_path, history, watch_key=watch_key)
            epochs_done += 1
            if verbose:
                eta = (time.perf_counter() - loop_start) / epochs_done * (
                    trainer.num_epochs - epoch - 1)
                print(rd.progress_line(step, total, record["train/sps"], record["walltime"], eta,
                                       record.get("eval/return"), record.get("eval/success")),
                      flush=True)
            if progress_fn is not None:
                progress_fn(step, record)
    finally:
        if ckpts is not None:
            ckpts.close()
    return TrainResult(
        policy_fn=trainer.policy_fn, params=policy_params(state), config=cfg,
        env_steps=int(state.training.env_steps), metrics=record, history=history,
        run_dir=run_path, state=state,
    )
