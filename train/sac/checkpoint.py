"""Checkpoints: what a checkpoint holds and how a run's state comes back from it,
starting a run from another run's learner (fine-tuning), and loading a trained policy.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np

from train import run_dir as rd
from train.sac.config import _NETWORK_FIELDS, SACConfig
from train.sac.networks import PolicyFn, PyTree, init_normalizer, make_networks, make_policy_fn
from train.sac.trainer import RunState


def _nonempty(tree: PyTree) -> list[Any]:
    """Leaves with data: orbax refuses zero-size arrays (MJX Data has some)."""
    return [x for x in jax.tree.leaves(tree) if x.size]


def _fill_nonempty(template: PyTree, saved: list[Any]) -> PyTree:
    """Inverse of `_nonempty`: saved leaves back into ``template``'s structure."""
    it = iter(saved)
    leaves = [next(it) if x.size else x for x in jax.tree.leaves(template)]
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


def _checkpoint_items(state: RunState, with_replay: bool) -> dict[str, Any]:
    items = {
        "policy": {"normalizer": state.training.normalizer,
                   "policy_params": state.training.policy_params},
        "train": {"training": _nonempty(state.training), "key": state.key},
    }
    if state.demos[0].shape[0] > 1:  # the pretraining's demonstrations: learner data
        items["train"]["demos"] = state.demos
    if with_replay:
        items["rollout"] = {"env_state": _nonempty(state.env_state),
                            "replay": _nonempty(state.replay), "guide": state.guide}
    return items


def _restore_state(ckpts: rd.Checkpoints, state: RunState, with_replay: bool) -> RunState:
    """The run's newest intact checkpoint.  An unreadable newer one is set aside and
    named (single process only: processes sharing a run directory must not each move
    files, so there a bad checkpoint is an error naming it)."""
    items = _checkpoint_items(state, with_replay)
    if jax.process_count() == 1:
        _, restored = ckpts.restore_newest_intact(
            items, log=lambda m: print(f"[sac] {m}", file=sys.stderr, flush=True))
    else:
        restored = ckpts.restore(None, items)
    out = state.replace(training=_fill_nonempty(state.training, restored["train"]["training"]),
                        key=restored["train"]["key"],
                        demos=tuple(restored["train"].get("demos", state.demos)))
    if with_replay:
        out = out.replace(
            env_state=_fill_nonempty(state.env_state, restored["rollout"]["env_state"]),
            replay=_fill_nonempty(state.replay, restored["rollout"]["replay"]),
            guide=restored["rollout"]["guide"])
    return out


def check_source_run(source: Path, cfg: SACConfig, env: Any) -> None:
    """Refuse, before anything runs, a run to start from that has no checkpoint or
    whose networks do not fit (a fine-tune's source, checked by its callers up front)."""
    _check_init_from(source, cfg, env)
    ckpts = rd.Checkpoints(source, read_only=True)
    try:
        if ckpts.latest_step() is None:
            raise rd.RunDirError(f"cannot initialise from {source}: it has no checkpoint")
    finally:
        ckpts.close()


def _check_init_from(source: Path, cfg: SACConfig, env: Any) -> None:
    """Refuse (before compiling anything) a source run whose networks do not fit."""
    desc = rd.read_config(source)
    problems = [f"{k}: {source} has {desc.get(k)}, this env {getattr(env, k)}"
                for k in ("observation_size", "action_size") if desc.get(k) != getattr(env, k)]
    theirs = desc.get("sac", {})
    for f in _NETWORK_FIELDS:
        mine = getattr(cfg, f)
        other = tuple(theirs.get(f) or ()) if isinstance(mine, tuple) else theirs.get(f)
        if other != mine:
            problems.append(f"sac.{f}: {source} has {theirs.get(f)!r}, this run {mine!r}")
    if problems:
        raise rd.RunDirError(f"cannot initialise from {source}: " + "; ".join(problems))


def _init_from_run(state: RunState, source: Path) -> RunState:
    """``state`` with the learner parameters of another run's latest checkpoint."""
    ckpts = rd.Checkpoints(source, read_only=True)
    try:
        restored = ckpts.restore(None, {"train": {"training": _nonempty(state.training),
                                                  "key": state.key}})["train"]
    finally:
        ckpts.close()
    old = _fill_nonempty(state.training, restored["training"])
    training = state.training.replace(
        policy_params=old.policy_params, q_params=old.q_params,
        target_q_params=old.target_q_params, log_alpha=old.log_alpha, normalizer=old.normalizer)
    return state.replace(training=training)


# --------------------------------------------------------------------------------------
# Loading a trained policy
# --------------------------------------------------------------------------------------
def load_policy(run_dir: str | Path, step: int | None = None) -> tuple[PolicyFn, PyTree, SACConfig]:
    """``(policy_fn, params, config)`` from a run directory's latest (or given) checkpoint.

    Raises `train.run_dir.RunDirError` / `CheckpointError` naming the path when the
    directory, its config or its checkpoint is missing or unreadable.
    """
    desc = rd.read_config(run_dir)
    try:
        config = rd.dataclass_from_dict(SACConfig, desc["sac"])
        obs_size, act_size = int(desc["observation_size"]), int(desc["action_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise rd.RunDirError(f"{Path(run_dir) / rd.CONFIG_FILE} is not a SAC run config: {e}") \
            from None
    networks = make_networks(obs_size, act_size, config)
    target = {"normalizer": init_normalizer(obs_size),
              "policy_params": networks.policy_network.init(jax.random.PRNGKey(0))}
    try:
        ckpts = rd.Checkpoints(run_dir, read_only=True)
    except rd.CheckpointError:
        raise
    except Exception as e:
        raise rd.CheckpointError(f"cannot open checkpoints of {run_dir}: {e}") from e
    try:
        restored = ckpts.restore(step, {"policy": target})["policy"]
    finally:
        ckpts.close()
    params = (restored["normalizer"], restored["policy_params"])
    finite = all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(params)
                 if np.issubdtype(np.asarray(x).dtype, np.floating))
    if not finite:
        raise rd.CheckpointError(f"checkpoint in {ckpts.path} holds non-finite policy params")
    return make_policy_fn(networks), params, config
