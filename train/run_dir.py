"""Run directories: config, checkpoints, metrics JSONL, curve plot, progress line.

Layout of one run::

    <run_dir>/
      config.json          the full config (SAC, env, what the env is) - resume checks it
      checkpoints/<step>/  orbax checkpoints, written atomically (tmp dir + rename)
      metrics.jsonl        one JSON object per epoch (training, losses, eval, timing)
      reward_curve.png     eval return against env steps; success against wall-clock
      eval.json            final batch evaluation (written by study.baseline / eval.evaluate)

Everything here is host-side and small; nothing is jitted.  The helpers are pure
functions or tiny classes with explicit paths, so several runs can be handled in
one process without global state.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import os
import re
import sys
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax

from common import io

CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.jsonl"
CURVE_FILE = "reward_curve.png"
CHECKPOINT_DIR = "checkpoints"
CORRUPT_CHECKPOINT_DIR = "checkpoints_unreadable"
FORMAT_VERSION = 1


class RunDirError(RuntimeError):
    """A run directory that is missing, incomplete or unreadable."""


class CheckpointError(RunDirError):
    """A checkpoint that is missing or cannot be restored."""


class ConfigMismatchError(RunDirError):
    """Resuming a run with a config that differs from the one it was started with."""


def _first_line(e: BaseException, limit: int = 300) -> str:
    """An exception's first line, cut to ``limit``: orbax and TensorStore put whole
    specs and traces into their messages."""
    text = str(e).strip().splitlines()
    line = text[0] if text else type(e).__name__
    return line if len(line) <= limit else line[:limit] + "..."


# --------------------------------------------------------------------------------------
# Temp files
# --------------------------------------------------------------------------------------
def remove_stale_temps(run_dir: str | Path) -> list[Path]:
    """Delete the temp files a kill -9 left mid-write (``.<name>.*tmp*``, never read:
    the file they were to replace is intact).  Called when a run resumes."""
    stale = [p for p in Path(run_dir).glob(".*tmp*") if p.is_file()]
    for p in stale:
        p.unlink(missing_ok=True)
    return stale


# --------------------------------------------------------------------------------------
# Directory and config
# --------------------------------------------------------------------------------------
def new_run_dir(root: str | Path, prefix: str) -> Path:
    """A fresh ``<root>/<prefix>-<UTC timestamp>[-n]`` directory."""
    stamp = io.stamp()
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    for i in range(1000):
        path = root / (f"{prefix}-{stamp}" + (f"-{i}" if i else ""))
        try:
            path.mkdir()
            return path
        except FileExistsError:
            continue
    raise RunDirError(f"could not create a new run directory under {root}")


def class_path(obj_or_type: Any) -> str:
    """``module:QualName`` of a class (or of an object's class)."""
    t = obj_or_type if isinstance(obj_or_type, type) else type(obj_or_type)
    return f"{t.__module__}:{t.__qualname__}"


def import_path(path: str) -> Any:
    """Inverse of `class_path`."""
    module, _, name = path.partition(":")
    obj: Any = importlib.import_module(module)
    for part in name.split("."):
        obj = getattr(obj, part)
    return obj


def env_description(env: Any) -> dict[str, Any]:
    """What config.json records about the env: class, its config, sizes."""
    cfg = getattr(env, "config", None)
    is_cfg = dataclasses.is_dataclass(cfg) and not isinstance(cfg, type)
    return {
        "env_type": class_path(env),
        "env_config_type": class_path(cfg) if is_cfg else None,
        "env": dataclasses.asdict(cfg) if is_cfg else None,
        "observation_size": env.observation_size,
        "action_size": env.action_size,
    }


def read_config(run_dir: str | Path) -> dict[str, Any]:
    """The run's config.json, or `RunDirError` naming the path."""
    path = Path(run_dir) / CONFIG_FILE
    if not Path(run_dir).is_dir():
        raise RunDirError(f"run directory {run_dir} does not exist")
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise RunDirError(f"{path} is missing: {run_dir} is not a run directory") from None
    except (OSError, json.JSONDecodeError) as e:
        raise RunDirError(f"{path} is unreadable: {e}") from None


def dataclass_from_dict(cls: type, data: Mapping[str, Any]) -> Any:
    """Rebuild a (nested) frozen config dataclass from its JSON dict.

    JSON turns tuples into lists and nested dataclasses into dicts; this reverses
    that from the type hints, and refuses unknown keys (a config file from another
    version should not load silently).
    """
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise RunDirError(f"{cls.__name__} has no field(s) {', '.join(unknown)}")
    kwargs = {}
    for name, value in data.items():
        hint = hints.get(name)
        default = getattr(cls, name, None) if hasattr(cls, name) else None
        field = next(f for f in dataclasses.fields(cls) if f.name == name)
        if field.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = field.default_factory()  # type: ignore[misc]
        if isinstance(value, Mapping) and dataclasses.is_dataclass(default):
            value = dataclass_from_dict(type(default), value)
        elif isinstance(value, list) and (
            typing.get_origin(hint) is tuple or hint is tuple or isinstance(default, tuple)
        ):
            value = tuple(value)
        kwargs[name] = value
    return cls(**kwargs)


def make_env(config_json: Mapping[str, Any]) -> Any:
    """Rebuild the env a run was trained on from its config.json (default reward).

    Envs are constructed as ``EnvType(config=EnvConfig(**env))`` (the convention of
    the cup and toy envs) or ``EnvType()`` when the run recorded no env config.
    """
    env_type = import_path(config_json["env_type"])
    if config_json.get("env_config_type") and config_json.get("env") is not None:
        cfg_type = import_path(config_json["env_config_type"])
        return env_type(config=dataclass_from_dict(cfg_type, config_json["env"]))
    return env_type()


def _flatten(d: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(d, Mapping):
        out: dict[str, Any] = {}
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: d}


def config_differences(
    saved: Mapping[str, Any], current: Mapping[str, Any], keys: Iterable[str]
) -> list[str]:
    """``'sac.batch_size: run has 256, now 512'`` for every differing leaf under ``keys``."""
    a = _flatten(io.to_json({k: saved.get(k) for k in keys}))
    b = _flatten(io.to_json({k: current.get(k) for k in keys}))
    diffs = []
    for name in sorted(set(a) | set(b)):
        old, new = a.get(name, "<absent>"), b.get(name, "<absent>")
        if old != new:
            diffs.append(f"{name}: run has {old!r}, now {new!r}")
    return diffs


def check_resume_config(
    run_dir: str | Path, current: Mapping[str, Any], keys: Sequence[str]
) -> None:
    """Refuse (`ConfigMismatchError`) to resume with a config that differs in ``keys``."""
    diffs = config_differences(read_config(run_dir), current, keys)
    if diffs:
        raise ConfigMismatchError(
            f"refusing to resume {run_dir}: the config differs from its {CONFIG_FILE} in "
            f"{len(diffs)} field(s):\n  " + "\n  ".join(diffs)
        )


# --------------------------------------------------------------------------------------
# Metrics
# --------------------------------------------------------------------------------------
def read_metrics(run_dir: str | Path) -> list[dict[str, Any]]:
    """All records of metrics.jsonl.

    A last line without its newline is what a kill mid-append leaves: it was never
    acknowledged, so it is skipped, with a warning.  Any other line that is not a JSON
    record is damage this code did not make: refused, naming the line, so a resume
    never rewrites the file without it.
    """
    path = Path(run_dir) / METRICS_FILE
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.split("\n")
    records = []
    for i, line in enumerate(lines):
        if not line:
            continue
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            if i == len(lines) - 1:  # no newline after it: a torn append
                print(f"[run_dir] {path}: skipped a torn last line (a write cut off by a "
                      "kill)", file=sys.stderr)
                continue
            raise RunDirError(f"{path}:{i + 1} is not a JSON record; fix or delete that "
                              "line (a resume would otherwise lose it)") from None
    return records


def append_metrics(run_dir: str | Path, record: Mapping[str, Any]) -> None:
    """Append one record and fsync, so a killed run keeps every finished epoch.  A
    failed append (full disk) is cut back off, so no half record stays behind."""
    path = Path(run_dir) / METRICS_FILE
    data = (io.dumps(record) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    start = os.lseek(fd, 0, os.SEEK_END)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except OSError as e:
        os.ftruncate(fd, start)
        raise RunDirError(f"cannot append to {path}: {e.strerror or e}; its earlier "
                          "records are intact") from e
    finally:
        os.close(fd)


def truncate_metrics(run_dir: str | Path, max_step: int) -> list[dict[str, Any]]:
    """Drop records past ``max_step`` (epochs after the checkpoint a resume starts from).

    Without this, a resumed run would log the killed run's last epochs twice.
    """
    kept = [r for r in read_metrics(run_dir) if r.get("step", 0) <= max_step]
    io.write_jsonl(Path(run_dir) / METRICS_FILE, kept)
    return kept


def plot_curves(run_dir: str | Path, records: Sequence[Mapping[str, Any]],
                watch_key: str | None = None) -> Path:
    """Regenerate reward_curve.png: return vs env steps, success vs wall-clock.

    The left panel is the paper's Fig. 3 (reward curve); the middle one is what the
    10-minute target is judged on (success rate against time, compilation included).
    With ``watch_key`` (a gold reward's eval record) a third panel puts the return
    (the proxy being optimised) and that gold return on twin axes against env steps,
    with the evaluations flagged ``warning/overoptimisation`` marked.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    evals = [r for r in records if r.get("eval/return") is not None]
    train = [r for r in records if r.get("train/episode_return") is not None]
    watched = [r for r in evals if watch_key and r.get(watch_key) is not None]
    fig, axes = plt.subplots(1, 3 if watched else 2, figsize=(16 if watched else 11, 4))
    ax1, ax2 = axes[0], axes[1]
    if evals:
        ax1.plot([r["step"] for r in evals], [r["eval/return"] for r in evals], "o-",
                 label="eval return")
    if train:
        ax1.plot([r["step"] for r in train], [r["train/episode_return"] for r in train],
                 alpha=0.7, label="training episode return")
    ax1.set_xlabel("env steps")
    ax1.set_ylabel("episode return")
    ax1.grid(alpha=0.3)
    ax1.legend(loc="lower right")
    succ = [r for r in evals if r.get("eval/success") is not None]
    if succ:
        t = [r.get("walltime", 0.0) / 60.0 for r in succ]
        ax2.plot(t, [r["eval/success"] for r in succ], "o-", color="tab:green",
                 label="eval success")
        lo = [r.get("eval/success_lo", r["eval/success"]) for r in succ]
        hi = [r.get("eval/success_hi", r["eval/success"]) for r in succ]
        ax2.fill_between(t, lo, hi, color="tab:green", alpha=0.2, label="95% interval")
        ax2.legend(loc="lower right")
    ax2.set_ylim(-0.02, 1.02)
    ax2.set_xlabel("wall-clock minutes (incl. compilation)")
    ax2.set_ylabel("success rate")
    ax2.grid(alpha=0.3)
    if watched:
        ax3 = axes[2]
        steps = [r["step"] for r in watched]
        ax3.plot(steps, [r["eval/return"] for r in watched], "o-", color="tab:blue",
                 label="proxy: eval return")
        ax3.set_xlabel("env steps")
        ax3.set_ylabel("proxy return", color="tab:blue")
        ax3.grid(alpha=0.3)
        gold = ax3.twinx()
        gold.plot(steps, [r[watch_key] for r in watched], "s-", color="tab:orange",
                  label=f"gold: {watch_key}")
        flagged = [r for r in watched if r.get("warning/overoptimisation")]
        if flagged:
            gold.plot([r["step"] for r in flagged], [r[watch_key] for r in flagged], "x",
                      color="red", markersize=12, label="proxy up, gold down")
        gold.set_ylabel("gold return", color="tab:orange")
        lines = ax3.get_lines() + gold.get_lines()
        ax3.legend(lines, [ln.get_label() for ln in lines], loc="lower right", fontsize=8)
        ax3.set_title("overoptimisation watch")
    fig.suptitle(Path(run_dir).name)
    fig.tight_layout()
    out = Path(run_dir) / CURVE_FILE
    try:
        io.atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    finally:
        plt.close(fig)
    return out


# --------------------------------------------------------------------------------------
# Checkpoints
# --------------------------------------------------------------------------------------
class Checkpoints:
    """A thin wrapper over an orbax CheckpointManager with named items.

    Saves are synchronous: a run only reports a checkpoint once it is final on
    disk (orbax writes to a temporary directory and renames it), so a kill right
    after a progress line never loses the checkpoint it announced.
    """

    def __init__(self, run_dir: str | Path, max_to_keep: int | None = 3, read_only: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.path = Path(run_dir).absolute() / CHECKPOINT_DIR
        if read_only and not self.path.is_dir():
            raise CheckpointError(f"no checkpoints in {run_dir}: {self.path} does not exist")
        self._options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else max_to_keep,
            save_interval_steps=0 if read_only else 1,
            enable_async_checkpointing=False,
            read_only=read_only,
            create=not read_only,
        )
        self._mgr = ocp.CheckpointManager(self.path, options=self._options)

    def latest_step(self) -> int | None:
        return self._mgr.latest_step()

    def all_steps(self) -> list[int]:
        return list(self._mgr.all_steps())

    def save(self, step: int, items: Mapping[str, Any]) -> None:
        args = self._ocp.args.Composite(
            **{k: self._ocp.args.StandardSave(v) for k, v in items.items()}
        )
        try:
            self._mgr.save(step, args=args, force=True)
            self._mgr.wait_until_finished()
        except OSError as e:  # a full disk or a file-size limit: the cause, not orbax's trace
            raise CheckpointError(
                f"cannot write checkpoint {self.path / str(step)}: {_first_line(e)}; the "
                "previous checkpoints are intact (free space, then resume)") from e

    def restore(self, step: int | None, targets: Mapping[str, Any]) -> dict[str, Any]:
        """Restore ``targets``' items (pytrees giving structure, shapes and shardings)."""
        step = self.latest_step() if step is None else step
        if step is None:
            raise CheckpointError(f"no checkpoint found in {self.path}")
        abstract = {
            k: jax.tree.map(self._ocp.utils.to_shape_dtype_struct, v) for k, v in targets.items()
        }
        args = self._ocp.args.Composite(
            **{k: self._ocp.args.StandardRestore(v) for k, v in abstract.items()}
        )
        try:
            restored = self._mgr.restore(step, args=args)
        except Exception as e:  # orbax/tensorstore raise many types for a bad checkpoint
            shapes = re.search(r"Requested shape: (\([^)]*\)) is not compatible with the "
                               r"stored shape: (\([^)]*\))", str(e))
            if shapes:  # the networks asked for are not the ones saved; orbax's padding
                # option would load garbage, so it is not suggested
                raise CheckpointError(
                    f"checkpoint {self.path / str(step)} holds arrays of shape "
                    f"{shapes.group(2)} where the run's config asks for {shapes.group(1)}: "
                    f"the networks in {CONFIG_FILE} are not the ones that were saved") from e
            raise CheckpointError(
                f"checkpoint {self.path / str(step)} is corrupt or incompatible: "
                f"{type(e).__name__}: {_first_line(e)}"
            ) from e
        return {k: restored[k] for k in targets}

    def restore_newest_intact(
        self, targets: Mapping[str, Any], log: Callable[[str], None] = print
    ) -> tuple[int, dict[str, Any]]:
        """``(step, items)`` of the newest checkpoint that restores.

        Newer unreadable ones are moved to ``checkpoints_unreadable/`` (never deleted:
        they may be recoverable by hand), each named with its reason through ``log``,
        so the run's next save of that step does not collide with them.  When none
        restores, nothing is moved and the error names every one.
        """
        failures: list[str] = []
        for step in sorted(self.all_steps(), reverse=True):
            try:
                items = self.restore(step, targets)
            except CheckpointError as e:
                failures.append(str(e))
                continue
            newer = sorted(self.all_steps(), reverse=True)[:len(failures)]
            for bad_step, why in zip(newer, failures, strict=True):
                aside = self._set_aside(bad_step)
                log(f"{why}; moved it to {aside} and resumed from step {step}")
            return step, items
        if not failures:
            raise CheckpointError(f"no checkpoint found in {self.path}")
        raise CheckpointError(f"no checkpoint in {self.path} restores ({len(failures)} tried): "
                              + "; ".join(failures))

    def _set_aside(self, step: int) -> Path:
        aside_root = self.path.parent / CORRUPT_CHECKPOINT_DIR
        aside_root.mkdir(exist_ok=True)
        dest = aside_root / str(step)
        n = 1
        while dest.exists():
            dest, n = aside_root / f"{step}.{n}", n + 1
        self._mgr.close()
        os.replace(self.path / str(step), dest)
        self._mgr = self._ocp.CheckpointManager(self.path, options=self._options)
        return dest

    def close(self) -> None:
        self._mgr.close()


# --------------------------------------------------------------------------------------
# Progress line
# --------------------------------------------------------------------------------------
def format_duration(seconds: float) -> str:
    """``1h02m``, ``3m05s``, ``42s``."""
    if not math.isfinite(seconds):
        return "?"
    s = int(round(seconds))
    if s >= 3600:
        return f"{s // 3600}h{(s % 3600) // 60:02d}m"
    if s >= 60:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s}s"


def progress_line(
    step: int, total: int, steps_per_s: float, elapsed: float, eta: float,
    eval_return: float | None = None, success: float | None = None,
) -> str:
    """One line: steps, rate, latest eval, elapsed and time left."""
    pct = 100.0 * step / max(total, 1)
    parts = [f"step {step:>12,}/{total:,} ({pct:5.1f}%)", f"{steps_per_s:>10,.0f} steps/s"]
    if eval_return is not None:
        parts.append(f"eval return {eval_return:9.3f}")
    if success is not None:
        parts.append(f"success {success:6.1%}")
    parts.append(f"elapsed {format_duration(elapsed)}")
    parts.append(f"ETA {format_duration(eta)}")
    return "[sac] " + " | ".join(parts)
