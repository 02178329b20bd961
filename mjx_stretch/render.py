"""Render MJX trajectories with MuJoCo's CPU renderer and write them as mp4.

MJX rollouts are kept as ``qpos`` per step plus the goal position; rendering replays
them on a CPU ``MjData`` (``mj_kinematics`` only: no physics is rerun), so any batch
collected on a GPU can be watched on a laptop.  Set ``MUJOCO_GL=egl`` headless.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from common import io
from mjx_stretch import GL_DISABLED
from mjx_stretch.env import EnvConfig, load_mj_model

CAMERA = "scene"


def _ensure_ffmpeg() -> None:
    import mediapy

    try:
        import imageio_ffmpeg

        mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    except ImportError:  # fall back to an ffmpeg on PATH
        pass


def render_trajectory(
    qpos: np.ndarray,
    goal_pos: np.ndarray,
    config: EnvConfig = EnvConfig(),
    height: int = 240,
    width: int = 320,
    camera: str = CAMERA,
    model: mujoco.MjModel | None = None,
) -> np.ndarray:
    """Frames [T, H, W, 3] uint8 of one trajectory (qpos [T, nq], goal_pos [3])."""
    gl = os.environ.get("MUJOCO_GL", "").lower().strip()
    if gl in GL_DISABLED:
        raise RuntimeError(f"rendering needs OpenGL but MUJOCO_GL={gl!r} (no libEGL was "
                           "found when mjx_stretch was imported): install libegl1 and set "
                           "MUJOCO_GL=egl, or render on another machine")
    model = model if model is not None else load_mj_model(config)
    qpos = np.asarray(qpos, dtype=np.float64)
    if qpos.ndim != 2 or qpos.shape[1] != model.nq:
        raise ValueError(f"qpos must be [T, {model.nq}], got shape {qpos.shape}")
    if not np.all(np.isfinite(qpos)):
        raise ValueError("qpos contains NaN or inf; cannot render")
    data = mujoco.MjData(model)
    data.mocap_pos[0] = np.asarray(goal_pos, dtype=np.float64)
    frames = np.empty((qpos.shape[0], height, width, 3), np.uint8)
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for t, q in enumerate(qpos):
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            mujoco.mj_camlight(model, data)
            renderer.update_scene(data, camera=camera)
            frames[t] = renderer.render()
    return frames


def render_trajectories(
    qpos: np.ndarray,
    goal_pos: np.ndarray,
    config: EnvConfig = EnvConfig(),
    height: int = 240,
    width: int = 320,
    camera: str = CAMERA,
) -> np.ndarray:
    """Frames [B, T, H, W, 3] of a batch (qpos [B, T, nq], goal_pos [B, 3])."""
    model = load_mj_model(config)
    return np.stack([
        render_trajectory(q, g, config, height, width, camera, model)
        for q, g in zip(np.asarray(qpos), np.asarray(goal_pos), strict=True)
    ])


def tile(frames: np.ndarray, columns: int | None = None) -> np.ndarray:
    """Tile a batch of videos [B, T, H, W, 3] into one grid video [T, H', W', 3]."""
    b, t, h, w, c = frames.shape
    columns = columns or int(np.ceil(np.sqrt(b)))
    rows = int(np.ceil(b / columns))
    grid = np.zeros((t, rows * h, columns * w, c), np.uint8)
    for i in range(b):
        r, col = divmod(i, columns)
        grid[:, r * h:(r + 1) * h, col * w:(col + 1) * w] = frames[i]
    return grid


def write_video(path: str | Path, frames: np.ndarray, fps: float = 10.0) -> Path:
    """Write [T, H, W, 3] frames to mp4 (written to a temp name, then renamed)."""
    import mediapy

    _ensure_ffmpeg()
    return io.atomic_write(path, lambda tmp: mediapy.write_video(tmp, frames, fps=fps))
