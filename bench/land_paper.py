"""Land a GPU study's returned files in the tree: one command from a device call's
files to a committed-size results folder.

    python -m bench.land_paper --returned=DIR[,DIR...] --out=results/NAME

``--returned`` lists the folders the device calls of one `bench/gpu_warp.sh` (or
`bench/gpu_paper.sh`) run brought back, oldest first (a device call's ``files_at``).
Every call returns the study's records as they stand (``paper_gpu.tgz``) and its logs
so far, so the newest copy of each file is the whole of it. What it writes, as one
folder that appears whole or not at all:

- ``report.md``, ``report.html``, ``results.json``, ``timing.json``: rendered here
  (``study.paper --render_only=true`` on the records, which makes the strips, videos
  and figures a device without EGL leaves out);
- ``media/``: every policy's episode records, the label-budget figure, the strips and
  reward curves of ``--media_policies`` and the videos of ``--videos``; the rest the
  report links stays out, because the tree travels with every device call (64 MiB with
  the wheels) and ``--render_only`` on the records makes it again;
- ``gpu_log.txt``: the device's log and the study's (``warp.log``, ``paper.log``);
  ``logs/``: each worker's log when the study ran several runs at a time (``--jobs``),
  each cut to its last ``--log_tail`` lines;
- every JSON the calls returned besides the study's (``profile.json`` and the like);
- ``README.md``: the machine, the calls and what was kept, with its numbers' sources
  named, for the prose a person adds.

Files left on the device machine are lost when it goes back, and files outside the
working tree when this machine does: land a call's files, then commit, before the next.
"""

from __future__ import annotations

import ctypes.util
import dataclasses
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from common import cli, io
from study import layout

REPO = Path(__file__).resolve().parents[1]

ARCHIVE = "paper_gpu.tgz"
DEVICE_LOGS = ("warp.log", "paper.log")
# What the study writes at its run root that the results folder keeps.
REPORT_FILES = (layout.REPORT_MD, layout.REPORT_HTML, layout.RESULTS_FILE, layout.TIMING_FILE)
# The driver as nvidia-smi's csv query prints it: "NVIDIA H100 80GB HBM3, 580.178.04, ...".
# What reading a truncated or corrupt archive raises.
_UNREADABLE = (tarfile.TarError, EOFError, zlib.error, OSError)
DRIVER_LINE = re.compile(r"^(NVIDIA [^,]+), (\d+\.\d+(?:\.\d+)?)\b", re.M)


@dataclasses.dataclass(frozen=True)
class LandConfig:
    returned: str = ""
    """Comma-separated folders of returned files, oldest call first."""
    out: str = ""
    """The results folder to write; it must not exist (nothing already landed is replaced)."""
    run_name: str = "paper"
    """The study's run root inside the archive (`bench/gpu_paper.sh` keeps ``paper``)."""
    study_preset: str = "gpu"
    """The study's preset, for rendering the report again."""
    study_args: str = ""
    """More of the study's flags for the render, as the device ran it where they shape the
    report (``--pools=reweighted,bpref``); the env backend stays this machine's."""
    render: bool = True
    """Make strips, videos and the report on this machine (needs ``MUJOCO_GL=egl``);
    off, the report as the device wrote it is kept."""
    media_policies: str = "baseline,rlhf_large,ours,online_clone,clone,oracle,scripted"
    """Policies whose strips and reward curves are kept."""
    videos: str = "online_clone"
    """Policies whose videos are kept (a video is about 1 MB)."""
    log_tail: int = 400
    """Lines kept of each worker's log."""
    commit: str = ""
    """The commit the device ran, for the README (default: this checkout's HEAD)."""


def _names(text: str) -> list[str]:
    return [t for t in (s.strip() for s in text.split(",")) if t]


def newest(folders: Sequence[Path], name: str) -> Path | None:
    """The newest call's copy of ``name`` (calls return what they have so far)."""
    for folder in reversed(folders):
        if (folder / name).is_file():
            return folder / name
    return None


def check(cfg: LandConfig) -> list[Path]:
    """The returned folders, once every input is known good (before anything is written)."""
    if not cfg.returned:
        raise cli.ConfigError("--returned: name the folders the device calls brought back")
    if not cfg.out:
        raise cli.ConfigError("--out: name the results folder to write")
    if cfg.log_tail < 1:
        raise cli.ConfigError(f"--log_tail must be >= 1, got {cfg.log_tail}")
    folders = [Path(p) for p in _names(cfg.returned)]
    for folder in folders:
        if not folder.is_dir():
            raise cli.ConfigError(f"--returned: {folder} is not a folder")
    if newest(folders, ARCHIVE) is None:
        raise cli.ConfigError(f"--returned: no {ARCHIVE} in {', '.join(map(str, folders))}")
    out = Path(cfg.out)
    if os.path.lexists(out):
        raise cli.ConfigError(f"--out: {out} exists; land into a new folder (nothing is replaced)")
    parent = next((p for p in out.absolute().parents if p.exists()), None)
    if parent is not None and not parent.is_dir():
        raise cli.ConfigError(f"--out: {parent} is a file, not a folder")
    if cfg.render and os.environ.get("MUJOCO_GL", "egl") == "egl" \
            and ctypes.util.find_library("EGL") is None:
        raise cli.ConfigError("--render: this machine has no libEGL for MuJoCo's renderer; "
                              "pass --render=false to keep the device's report")
    # Every call returns the records as they stand, so a newer archive holds every
    # assessment an older one did; one that lacks some is a call that lost the state.
    done = [(a, _assessed(a, cfg.run_name)) for f in folders if (a := f / ARCHIVE).is_file()]
    for (old, had), (new, has) in zip(done, done[1:], strict=False):
        if had - has:
            raise cli.ConfigError(f"{new} lacks assessments {old} holds "
                                  f"({', '.join(sorted(had - has))}): was .paper_state carried?")
    return folders


def _assessed(archive: Path, run_name: str) -> set[str]:
    """The policies an archive holds finished assessments of."""
    pattern = re.compile(rf"^(?:\./)?{re.escape(run_name)}/{layout.ASSESS}/([^/]+)/"
                         rf"{re.escape(layout.DONE_FILE)}$")
    try:
        with tarfile.open(archive) as tar:
            return {m[1] for n in tar.getnames() if (m := pattern.match(n))}
    except _UNREADABLE as e:
        raise cli.ConfigError(f"{archive}: not a readable archive ({e})") from None


def _extract(archive: Path, into: Path, run_name: str) -> Path:
    try:
        with tarfile.open(archive) as tar:
            tar.extractall(into, filter="data")
    except _UNREADABLE as e:
        raise cli.ConfigError(f"{archive}: cannot unpack ({e})") from None
    root = into / run_name
    if not (root / layout.RESULTS_FILE).is_file() and not (root / layout.ASSESS).is_dir():
        raise cli.ConfigError(f"{archive} holds no study run under {run_name}/")
    return into


def _render(run_root: Path, cfg: LandConfig) -> None:
    cmd = [sys.executable, "-m", "study.paper", f"--preset={cfg.study_preset}",
           f"--run_root={run_root}", f"--name={cfg.run_name}", "--render_only=true",
           *shlex.split(cfg.study_args)]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    print("rendering:", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True, env=env)


def _kept_media(media: Path, policies: Sequence[str], videos: Sequence[str]) -> list[Path]:
    keep = []
    for path in sorted(media.iterdir()) if media.is_dir() else []:
        name = path.name
        # A reward curve is <policy>_<stage>_reward_curve.png (ours_sac_...).
        curve = (name.removesuffix("_reward_curve.png")
                 if name.endswith("_reward_curve.png") else None)
        if (name.endswith("_episodes.npz") or name == "label_budget.png"
                or name in {f"{p}_strip.png" for p in policies}
                or (curve is not None and curve.rpartition("_")[0] in policies)
                or name in {f"{v}.mp4" for v in videos}):
            keep.append(path)
    return keep


def _log_copies(folders: Sequence[Path], name: str) -> list[tuple[Path, str]]:
    """Each call's copy of log ``name`` that a later copy does not contain from its start
    (a call on the same machine returns the whole log so far; a new machine starts anew)."""
    copies = [(f / name, (f / name).read_text(errors="replace"))
              for f in folders if (f / name).is_file()]
    return [(p, t) for i, (p, t) in enumerate(copies)
            if i + 1 == len(copies) or not copies[i + 1][1].startswith(t)]


def _tail(text: str, lines: int) -> str:
    rows = text.splitlines()
    if len(rows) <= lines:
        return text
    return f"[first {len(rows) - lines} lines left out]\n" + "\n".join(rows[-lines:]) + "\n"


def _shown(path: Path) -> str:
    """``path`` as the README names its sources: from the repository root when inside it."""
    try:
        return path.resolve().relative_to(REPO).as_posix()
    except ValueError:
        return path.resolve().as_posix()


def _head_commit() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def readme(name: str, timing: dict[str, Any], log: str, kept: Sequence[str],
           extra_json: Sequence[str], commit: str, rendered: bool) -> str:
    """The results folder's README: the machine, the calls, what was kept."""
    calls = timing.get("calls", [])
    versions = next((c["versions"] for c in calls if c.get("versions")), {})
    device = versions.get("device", "unknown device")
    driver = DRIVER_LINE.search(log)
    sources = " ".join(f"{name}/{f}" for f in (layout.TIMING_FILE, layout.RESULTS_FILE,
                                               layout.REPORT_MD, "gpu_log.txt") if f in kept)
    lines = [f"# `make paper PRESET={timing.get('preset', 'gpu')}` on {device}",
             f"<!-- numbers from: {sources} -->", "",
             f"Device: {device}" + (f", driver `{driver[2]}`" if driver else "")
             + f"; `jax {versions.get('jax', '?')}`,"
             f" `mujoco-mjx {versions.get('mujoco-mjx', '?')}`,"
             f" `python {versions.get('python', '?')}`; commit `{commit}`.", "",
             "The study's calls (`timing.json`; wall-clock inside the study):", "",
             "| call | device | policies | runs at a time | wall-clock s |",
             "|---|---|---|---|---|"]
    for i, call in enumerate(calls, 1):
        policies = ", ".join(call.get("policies") or []) or "render only"
        wall = call.get("wall_s")
        lines.append(f"| {i} | {(call.get('versions') or {}).get('device', '?')} | {policies} "
                     f"| {call.get('jobs', 1)} | {'?' if wall is None else f'{wall:.1f}'} |")
    lines += ["", "The tables: [`report.md`](report.md). Kept: " + ", ".join(
        f"`{k}`" for k in kept) + (", " + ", ".join(f"`{j}`" for j in extra_json)
                                   if extra_json else "") + "."]
    lines.append("The report, strips and videos were rendered on a CPU from the returned "
                 "records (`python -m study.paper --render_only=true`)." if rendered else
                 "The report is the device's own (not rendered again).")
    lines.append("Media the report links but `media/` lacks are left out to keep the tree "
                 "small; `--render_only=true` on the records makes them again.")
    return "\n".join(lines) + "\n"


def land(cfg: LandConfig) -> Path:
    folders = check(cfg)
    out = Path(cfg.out)
    with tempfile.TemporaryDirectory(prefix="land_") as tmp:
        runs = _extract(newest(folders, ARCHIVE), Path(tmp), cfg.run_name)
        root = runs / cfg.run_name
        if cfg.render:
            _render(runs, cfg)

        def fill(dest: Path) -> None:
            kept = []
            for f in REPORT_FILES:
                if (root / f).is_file():
                    shutil.copy2(root / f, dest / f)
                    kept.append(f)
            media = _kept_media(root / layout.MEDIA, _names(cfg.media_policies),
                                _names(cfg.videos))
            if media:
                (dest / layout.MEDIA).mkdir()
                for path in media:
                    shutil.copy2(path, dest / layout.MEDIA / path.name)
                kept.append(f"{layout.MEDIA}/ ({len(media)} files)")
            log = "".join(f"==> {path} <==\n{text}\n" for name in DEVICE_LOGS
                          for path, text in _log_copies(folders, name))
            if log:
                io.write_text(dest / "gpu_log.txt", log)
                kept.append("gpu_log.txt")
            workers = sorted((root / layout.LOGS).glob("*.log"))
            if workers:
                (dest / layout.LOGS).mkdir()
                for path in workers:
                    io.write_text(dest / layout.LOGS / path.name,
                                  _tail(path.read_text(errors="replace"), cfg.log_tail))
                kept.append(f"{layout.LOGS}/ ({len(workers)} workers' logs)")
            # The calls' own JSON (the profile's, a bench's); the study's are rendered above.
            extra = sorted({p.name for f in folders for p in f.glob("*.json")} - set(REPORT_FILES))
            for name in extra:
                shutil.copy2(newest(folders, name), dest / name)
            try:
                timing = json.loads((root / layout.TIMING_FILE).read_text())
            except (OSError, ValueError):
                timing = {}  # a study cut before its first call ended has none
            io.write_text(dest / "README.md", readme(
                _shown(out), timing, log, kept, extra, cfg.commit or _head_commit(),
                cfg.render))

        io.publish_dir(out, fill)
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    print(f"landed {out}: {size / 2**20:.1f} MiB; commit it before the next device call")
    return out


def main(argv: Sequence[str] | None = None) -> None:
    cfg, _ = cli.parse_config(sys.argv[1:] if argv is None else argv, {"default": LandConfig},
                              default_preset="default")
    land(cfg)


if __name__ == "__main__":
    cli.run_main(main, "bench.land_paper", user_errors=(subprocess.CalledProcessError,))
