"""The model directory: `save_reward_model` and `load_reward_model`, its
`FORMAT_VERSION` and file names."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from common import io
from common.cli import to_dict
from models.reward_model import (
    LearnedReward,
    LearnedRewardParams,
    NormStats,
    RewardFnLike,
    RewardModelConfig,
    RewardModelError,
)
from train.reward.data import _check_obs_size
from train.reward.loop import TrainResult, _default_hand
from train.reward.metrics import plot_accuracy_curve

# 3: the step input is named feature groups (`RewardModelConfig.inputs`) with one
#    normaliser over all features (in_mean/in_std), aggregations, the segment model.
# 2: ensemble members, next-observation input and its normaliser (dobs_*); still read.
FORMAT_VERSION = 3
READABLE_VERSIONS = (2, 3)
# Format 2's input normaliser, one pair per input; format 3 concatenates them.
_V2_NORM = {"obs": ("obs_mean", "obs_std"), "action": ("act_mean", "act_std"),
            "dobs": ("dobs_mean", "dobs_std")}
MODEL_JSON = "reward_model.json"
PARAMS_DIR = "params"
METRICS_JSON = "metrics.json"
CURVE_PNG = "accuracy.png"


# ----------------------------------------------------------------------------- save / load


def save_reward_model(out: str | os.PathLike[str], result: TrainResult,
                      plot: bool = True) -> Path:
    """Write a checkpoint directory (replacing one there) and return its path.

    Written to a temporary sibling first and renamed into place, so an interrupted
    save never leaves a half checkpoint under ``out``.
    """
    import orbax.checkpoint as ocp

    out = Path(out).absolute()
    reward, params = result.reward, result.params
    meta = {
        "format_version": FORMAT_VERSION, "kind": "preference_reward_model",
        "model": reward.config.to_json(), "obs_size": reward.obs_size,
        "action_size": reward.action_size, "mode": result.config.mode,
        "horizon": result.metrics.get("horizon"), "train_config": to_dict(result.config),
    }

    def fill(tmp: Path) -> None:
        io.write_json(tmp / MODEL_JSON, meta)
        io.write_json(tmp / METRICS_JSON, {**result.metrics, "history": result.history})
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(tmp / PARAMS_DIR, {"mlp": params.mlp, "norm": params.norm.to_dict()})
        ckpt.wait_until_finished()
        ckpt.close()
        if plot:
            plot_accuracy_curve(result.history, tmp / CURVE_PNG, best_epoch=result.metrics.get(
                "best_epoch"), title=f"reward model ({result.config.mode})")

    io.publish_dir(out, fill, replace=True)
    return out


def load_reward_model(path: str | os.PathLike[str], hand: RewardFnLike | None = None,
                      obs_size: int | None = None, action_size: int | None = None,
                      hand_weight: float = 0.0,
                      learned_weight: float = 1.0) -> tuple[LearnedReward, LearnedRewardParams]:
    """Load a checkpoint as ``(LearnedReward, params)`` ready for the env.

    ``obs_size``/``action_size`` (e.g. ``env.observation_size``) are checked against what
    the model was trained on. Raises :class:`RewardModelError` for a missing or corrupt
    checkpoint and for mismatched shapes, naming the file and the cause.
    """
    import orbax.checkpoint as ocp

    path = Path(path).absolute()
    if not path.is_dir():
        raise RewardModelError(f"no reward model at {path}: directory does not exist")
    mpath = path / MODEL_JSON
    if not mpath.is_file():
        raise RewardModelError(f"{mpath}: missing; not a reward-model checkpoint, or its "
                               f"save was interrupted")
    try:
        meta = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RewardModelError(f"{mpath}: not valid JSON ({e}); the file is corrupt") from None
    version = meta.get("format_version") if isinstance(meta, dict) else meta
    if version not in READABLE_VERSIONS:
        raise RewardModelError(f"{mpath}: expected format_version in {READABLE_VERSIONS}, "
                               f"got {version!r}")
    try:
        cfg = RewardModelConfig.from_json(meta["model"])
        d, a = int(meta["obs_size"]), int(meta["action_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise RewardModelError(f"{mpath}: bad model description ({e})") from None
    reward = LearnedReward(cfg, obs_size=d, action_size=a,
                           hand=hand if hand is not None else _default_hand(),
                           hand_weight=hand_weight, learned_weight=learned_weight)
    _check_obs_size(reward, obs_size, "the env")
    if action_size is not None and int(action_size) != a:
        raise RewardModelError(f"the reward model was trained on actions of size {a}, but the "
                               f"env's action size is {action_size}")
    ppath = path / PARAMS_DIR
    if not ppath.is_dir():
        raise RewardModelError(f"{ppath}: missing; the checkpoint is incomplete")
    want = reward.init_params()
    norm_tree = want.norm.to_dict() if version == FORMAT_VERSION else _v2_norm_tree(d, a, cfg)
    expect = {"mlp": want.mlp, "norm": norm_tree}
    ckpt = ocp.StandardCheckpointer()
    try:
        saved = _saved_shapes(ckpt, ppath)
        if saved is not None:  # name an architecture mismatch before reading arrays
            _check_tree(saved, expect, str(ppath))
        # Restore into this machine's arrays: without a target orbax recreates the saving
        # machine's shardings, and a model trained on a GPU would not load on a CPU.
        raw = ckpt.restore(ppath, jax.tree.map(ocp.utils.to_shape_dtype_struct, expect))
    except RewardModelError:
        raise
    except Exception as e:  # orbax raises many types for damaged or mismatched files
        raise RewardModelError(f"{ppath}: cannot restore the weights "
                               f"({type(e).__name__}: {str(e)[:300]}); corrupt checkpoint")\
            from None
    finally:
        ckpt.close()
    # Through numpy: orbax returns arrays *committed* to a device, and committed-ness is
    # part of jit's cache key, so those would compile the env step a second time.
    got = jax.tree.map(lambda x: jnp.asarray(np.asarray(x), jnp.float32), raw)
    norm = got["norm"] if version == FORMAT_VERSION else _norm_from_v2(got["norm"], cfg)
    params = reward.make_params(got["mlp"], NormStats(**norm))
    return reward, params


def _v2_norm_tree(obs_size: int, action_size: int, cfg: RewardModelConfig) -> dict[str, Any]:
    """Format 2's normaliser layout (shapes only matter): per-input pairs, score, output."""
    sizes = {"obs": obs_size, "action": action_size, "dobs": obs_size}
    tree = {k: np.zeros((sizes[g],), np.float32) for g, ks in _V2_NORM.items() for k in ks}
    tree.update(score_mean=np.zeros((cfg.ensemble,), np.float32),
                score_std=np.zeros((cfg.ensemble,), np.float32),
                out_shift=np.zeros((), np.float32), out_scale=np.zeros((), np.float32))
    return tree


def _norm_from_v2(old: dict[str, Any], cfg: RewardModelConfig) -> dict[str, Any]:
    """Format 2's per-input statistics as format 3's one normaliser, in the inputs' order
    (its inputs are always obs, action[, dobs]: the same standardisation, element for
    element)."""
    new = {k: v for k, v in old.items() if k.startswith(("score_", "out_"))}
    for i, part in enumerate(("mean", "std")):
        new[f"in_{part}"] = jnp.concatenate([old[_V2_NORM[g][i]] for g in cfg.inputs])
    return new


def _saved_shapes(ckpt: Any, path: Path) -> Any:
    """The saved tree with `jax.ShapeDtypeStruct` leaves, from orbax's metadata (no
    arrays read); None where this orbax cannot say."""
    try:
        meta = ckpt.metadata(path)
    except Exception:
        return None
    meta = getattr(meta, "item_metadata", meta)  # StepMetadata in newer orbax
    meta = getattr(meta, "tree", meta)
    try:
        return jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype), meta,
                            is_leaf=lambda m: hasattr(m, "shape"))
    except (AttributeError, TypeError):
        return None


def _check_tree(raw: Any, expect: Any, where: str) -> None:
    """Same structure and leaf shapes (leaves with ``.shape``), or an error naming the
    first difference."""
    flat_raw = {jax.tree_util.keystr(k): v for k, v in
                jax.tree_util.tree_flatten_with_path(raw)[0]}
    flat_exp = {jax.tree_util.keystr(k): v for k, v in
                jax.tree_util.tree_flatten_with_path(expect)[0]}
    if set(flat_raw) != set(flat_exp):
        extra = sorted(set(flat_raw) - set(flat_exp))
        lack = sorted(set(flat_exp) - set(flat_raw))
        raise RewardModelError(f"{where}: weights do not match reward_model.json's architecture "
                               f"(missing {lack[:5]}, unexpected {extra[:5]})")
    for k, v in flat_exp.items():
        got = tuple(flat_raw[k].shape)
        if got != tuple(np.shape(v)):
            raise RewardModelError(
                f"{where}: {k} has shape {got}, the architecture in "
                f"reward_model.json needs {tuple(np.shape(v))}")
