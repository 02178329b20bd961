"""The measures the paper wished it had, per episode: how a policy moved the cup.

All from trajectory features (``features/*`` of `mjx_stretch.rollout.rollout`, or a
dataset's arrays): no human and no reward model involved.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

LIFT_HEIGHT = 0.01  # m: the cup's base this far above the floor counts as lifted


def _get(arrays: Mapping[str, np.ndarray], name: str) -> np.ndarray:
    for key in (f"features/{name}", name):
        if key in arrays:
            return np.asarray(arrays[key], np.float64)
    raise KeyError(f"trajectory arrays have no {name!r} (nor 'features/{name}')")


def episode_measures(arrays: Mapping[str, np.ndarray], control_dt: float = 0.1,
                     cup_half_height: float = 0.05) -> dict[str, np.ndarray]:
    """Per-episode measures, each ``[B]``.

    - ``max_tilt_deg``: the cup's largest tilt from upright.
    - ``lifted_fraction``: of the cup's horizontal travel, the share made while its
      base was off the floor (1 = carried, 0 = slid or pushed).
    - ``cup_path_m`` / ``gripper_path_m``: distance travelled.
    - ``path_efficiency``: straight-line start-to-end / cup path (1 = direct).
    - ``gripper_jerk``: mean |third difference| of the gripper position / dt^3 (m/s^3).
    - ``time_to_place_s``: first time the success test holds (NaN if never).
    - ``knocked_over``: the cup ever tilted beyond 60 degrees.
    """
    cup = _get(arrays, "cup_pos")
    up = _get(arrays, "cup_up")
    grip = _get(arrays, "gripper_pos")
    if cup.ndim != 3:
        raise ValueError(f"cup_pos must be [B, T+1, 3], got {cup.shape}")
    tilt = np.degrees(np.arccos(np.clip(up[..., 2], -1.0, 1.0)))
    base_z = cup[..., 2] - up[..., 2] * cup_half_height
    step_xy = np.linalg.norm(np.diff(cup[..., :2], axis=1), axis=-1)
    lifted = base_z[:, 1:] > LIFT_HEIGHT
    cup_path = step_xy.sum(1)
    lifted_frac = np.where(cup_path > 1e-3, (step_xy * lifted).sum(1) / np.maximum(
        cup_path, 1e-9), np.nan)
    straight = np.linalg.norm(cup[:, -1, :2] - cup[:, 0, :2], axis=-1)
    efficiency = np.where(cup_path > 1e-3, straight / np.maximum(cup_path, 1e-9), np.nan)
    grip_path = np.linalg.norm(np.diff(grip, axis=1), axis=-1).sum(1)
    jerk = np.linalg.norm(np.diff(grip, n=3, axis=1), axis=-1).mean(1) / control_dt**3
    out = {
        "max_tilt_deg": tilt.max(1),
        "lifted_fraction": lifted_frac,
        "cup_path_m": cup_path,
        "gripper_path_m": grip_path,
        "path_efficiency": efficiency,
        "gripper_jerk": jerk,
        "knocked_over": (tilt > 60.0).any(1).astype(np.float64),
    }
    for key in ("metrics/success", "success"):
        if key in arrays:
            s = np.asarray(arrays[key]) > 0.5
            first = np.where(s.any(1), s.argmax(1) + 1, -1).astype(np.float64)
            out["time_to_place_s"] = np.where(first > 0, first * control_dt, np.nan)
            break
    return out


def summarise_measures(measures: Mapping[str, np.ndarray]) -> dict[str, float]:
    """Mean of each measure over episodes (NaNs, e.g. never placed, left out)."""
    return {k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
            for k, v in measures.items()}
