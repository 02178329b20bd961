"""Videos of a dataset: one mp4 per trajectory and a side-by-side mp4 per pair.

    python -m train.videos --dataset=datasets/pref50                 # every pair
    python -m train.videos --dataset=datasets/pref500 --n_pairs=50 --workers=8

People label pairs from these videos (the labelling page shows
``videos/pair_<pair_id>.mp4``: ``a`` on the left, ``b`` on the right, or the two
single videos when it swaps sides). Frames come from ``mjx_stretch.render`` replaying
the stored ``qpos`` with kinematics only, so no physics is rerun and a dataset
collected on a GPU renders anywhere.

Rendering is CPU-bound (about 0.1 s a frame with software EGL), so work is spread
over processes, one pair (two trajectories, three files) per task; each process
loads the MuJoCo model once. Existing files are skipped, so an interrupted run
resumes, and every file is written to a temporary name and renamed (never a
half-written mp4 under the final name).
"""

from __future__ import annotations

import dataclasses
import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from common.cli import ConfigError, parse_config
from train.dataset import DatasetError, load_dataset, load_pairs

SEPARATOR_PX = 6


@dataclasses.dataclass(frozen=True)
class VideoConfig:
    """Which videos to make and how."""

    dataset: str = "datasets/pref50"
    n_pairs: int = 0             # first n pairs of pairs.json; 0 = all
    pairs: bool = True           # side-by-side pair videos
    trajectories: bool = True    # one video per trajectory of those pairs
    unpaired: bool = False       # also videos of trajectories in no (selected) pair
    workers: int = 0             # processes; 0 = all CPU cores
    height: int = 240
    width: int = 320
    camera: str = "scene"
    overwrite: bool = False


PRESETS: dict[str, Callable[[], VideoConfig]] = {"cpu": VideoConfig, "gpu": VideoConfig}


def side_by_side(left: np.ndarray, right: np.ndarray, gap: int = SEPARATOR_PX) -> np.ndarray:
    """[T, H, W, 3] x2 -> [T, H, 2W+gap, 3], a white bar between; the shorter clip holds
    its last frame so both play to the end."""
    t = max(len(left), len(right))
    pad = lambda f: np.concatenate([f, np.repeat(f[-1:], t - len(f), 0)]) if len(f) < t else f
    left, right = pad(left), pad(right)
    bar = np.full((t, left.shape[1], gap, 3), 255, np.uint8)
    return np.concatenate([left, bar, right], axis=2)


@dataclasses.dataclass(frozen=True)
class _Task:
    """Render ``trajs`` (qpos, goal) and write ``outputs``: (path, trajectory indices)."""

    trajs: tuple[tuple[np.ndarray, np.ndarray], ...]
    outputs: tuple[tuple[str, tuple[int, ...]], ...]


_WORKER: dict[str, Any] = {}


def _init_worker(env_config: dict[str, Any], height: int, width: int, camera: str) -> None:
    from common.cli import override
    from mjx_stretch.env import EnvConfig, load_mj_model

    cfg = _env_config(env_config, EnvConfig, override)
    _WORKER.update(config=cfg, model=load_mj_model(cfg), height=height, width=width,
                   camera=camera)


def _env_config(d: dict[str, Any], cls: type, override: Callable) -> Any:
    """EnvConfig from the manifest's dict: fields this code knows, parsed as overrides."""
    known = {f.name for f in dataclasses.fields(cls)}
    flat: dict[str, str] = {}

    def walk(prefix: str, obj: dict[str, Any]) -> None:
        for k, v in obj.items():
            if isinstance(v, dict):
                walk(f"{prefix}{k}.", v)
            else:
                flat[prefix + k] = v if isinstance(v, str) else _to_text(v)

    walk("", {k: v for k, v in d.items() if k in known})
    return override(cls(), flat)


def _to_text(v: Any) -> str:
    return json.dumps(v)


def _run_task(task: _Task, fps: float) -> list[str]:
    from mjx_stretch.render import render_trajectory, write_video

    w = _WORKER
    frames = [render_trajectory(q, g, w["config"], w["height"], w["width"], w["camera"],
                                w["model"]) for q, g in task.trajs]
    written = []
    for path, idx in task.outputs:
        video = frames[idx[0]] if len(idx) == 1 else side_by_side(frames[idx[0]], frames[idx[1]])
        write_video(path, video, fps=fps)
        written.append(path)
    return written


def plan_tasks(cfg: VideoConfig) -> tuple[list[_Task], dict[str, Any], float]:
    """The rendering work for ``cfg``, skipping files that exist unless ``overwrite``."""
    root = Path(cfg.dataset)
    ds = load_dataset(root)
    pairs = load_pairs(root) if (root / "pairs.json").exists() else []
    if cfg.n_pairs:
        if cfg.n_pairs > len(pairs):
            raise ConfigError(f"--n_pairs={cfg.n_pairs} but {root} has {len(pairs)} pairs "
                              f"(run train.label_sim or make pairs first)")
        pairs = pairs[: cfg.n_pairs]
    vdir = root / "videos"
    todo = lambda p: cfg.overwrite or not p.exists()
    qpos, goal = ds.arrays["qpos"], ds.arrays["goal_pos"]
    traj = lambda tid: (qpos[ds.index(tid)], goal[ds.index(tid)])
    tasks = []
    for p in pairs:
        outs: list[tuple[str, tuple[int, ...]]] = []
        if cfg.pairs and todo(vdir / f"pair_{p.pair_id}.mp4"):
            outs.append((str(vdir / f"pair_{p.pair_id}.mp4"), (0, 1)))
        if cfg.trajectories:
            outs += [(str(vdir / f"{t}.mp4"), (i,)) for i, t in enumerate((p.a, p.b))
                     if todo(vdir / f"{t}.mp4")]
        if outs:
            tasks.append(_Task((traj(p.a), traj(p.b)), tuple(outs)))
    if cfg.unpaired or not pairs:
        paired = {t for p in pairs for t in (p.a, p.b)}
        for t in ds.ids:
            if t not in paired and cfg.trajectories and todo(vdir / f"{t}.mp4"):
                tasks.append(_Task((traj(t),), ((str(vdir / f"{t}.mp4"), (0,)),)))
    env_cfg = dict(ds.manifest["env_config"])
    fps = 1.0 / float(env_cfg.get("control_dt", 0.1))
    return tasks, env_cfg, fps


def render_videos(cfg: VideoConfig, log: Callable[[str], None] = print) -> list[str]:
    """Render the planned videos in parallel processes; returns the paths written."""
    tasks, env_cfg, fps = plan_tasks(cfg)
    if not tasks:
        log("videos: nothing to do (all videos exist; --overwrite=true to redo)")
        return []
    workers = min(cfg.workers or os.cpu_count() or 1, len(tasks))
    init = (env_cfg, cfg.height, cfg.width, cfg.camera)
    written: list[str] = []
    t0 = time.time()
    if workers == 1:
        _init_worker(*init)
        for i, task in enumerate(tasks):
            written += _run_task(task, fps)
            log(f"videos: {i + 1}/{len(tasks)} tasks ({time.time() - t0:.0f} s)")
        return written
    # "spawn": the parent may hold a JAX/XLA runtime and threads, which fork breaks.
    import multiprocessing as mp

    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"),
                             initializer=_init_worker, initargs=init) as pool:
        futures = [pool.submit(_run_task, task, fps) for task in tasks]
        for i, fut in enumerate(as_completed(futures)):
            written += fut.result()
            log(f"videos: {i + 1}/{len(tasks)} tasks ({time.time() - t0:.0f} s, "
                f"{workers} processes)")
    return written


def main(argv: Sequence[str] | None = None) -> int:
    try:
        cfg, _ = parse_config(sys.argv[1:] if argv is None else argv, PRESETS)
        written = render_videos(cfg)
    except (ConfigError, DatasetError, ValueError) as e:
        print(f"train.videos: {e}", file=sys.stderr)
        return 2
    print(f"train.videos: wrote {len(written)} videos under {Path(cfg.dataset) / 'videos'}")
    return 0


if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.videos", (FileNotFoundError,))
