"""Files written whole or not at all, JSON that strict parsers read, and one clock.

Every file this project writes goes through `atomic_write`: a temp file beside the
target, fsynced, renamed over it, the folder fsynced, so a kill leaves the old file or
the new one, never half of one (a kill mid-write leaves at most a hidden ``.*tmp*``
file, which resumes delete).  A failed write (full disk, file-size limit) removes its
temp file and raises `WriteError` naming the path and the cause.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any


class WriteError(RuntimeError):
    """A file could not be written; the old one (if any) is unchanged."""


# ------------------------------------------------------------------------------ writes
def atomic_write(path: str | os.PathLike[str], write: Callable[[Path], None]) -> Path:
    """Publish what ``write(tmp_path)`` writes at ``path``, atomically.

    The temp file keeps ``path``'s suffix, so writers that pick a format from the
    name (mediapy, matplotlib) work unchanged.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=f".tmp{path.suffix}",
                                dir=path.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        write(tmp)
        _fsync(tmp)
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        raise WriteError(f"cannot write {path}: {e.strerror or e}; it is unchanged") from e
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync(path.parent)
    return path


def publish_dir(path: str | os.PathLike[str], fill: Callable[[Path], None],
                replace: bool = False) -> Path:
    """Publish a directory that ``fill(tmp_dir)`` populates, atomically: it appears
    whole or not at all.  ``replace``: an existing one is swapped out (the old one is
    removed only after the new one is complete)."""
    import shutil

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not replace:
        raise WriteError(f"cannot publish {path}: it exists")
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    old = path.with_name(f".{path.name}.old.tmp")
    try:
        fill(tmp)
        if path.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(path, old)
        os.replace(tmp, path)
    except OSError as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise WriteError(f"cannot write {path}: {e.strerror or e}") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(old, ignore_errors=True)
    _fsync(path.parent)
    return path


def write_bytes(path: str | os.PathLike[str], data: bytes) -> Path:
    return atomic_write(path, lambda tmp: tmp.write_bytes(data))


def write_text(path: str | os.PathLike[str], text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | os.PathLike[str], obj: Any, indent: int = 2) -> Path:
    """``obj`` as JSON through `to_json` (sorted keys, a final newline)."""
    return write_text(path, dumps(obj, indent=indent) + "\n")


def write_jsonl(path: str | os.PathLike[str], records: Iterable[Any],
                sort_keys: bool = True) -> Path:
    """One JSON record per line (a whole JSON-lines file, replaced at once)."""
    return write_text(path, "".join(dumps(r, sort_keys=sort_keys) + "\n" for r in records))


def _fsync(path: Path) -> None:
    flags = os.O_RDONLY | (os.O_DIRECTORY if path.is_dir() else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some filesystems refuse to fsync a directory
        pass
    finally:
        os.close(fd)


# ------------------------------------------------------------------------------ JSON
def to_json(x: Any) -> Any:
    """Plain JSON values: dataclasses as dicts, numpy/JAX scalars and arrays as
    numbers and lists, tuples as lists, paths as strings, and non-finite floats as
    null (strict parsers reject NaN and Infinity)."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return to_json(dataclasses.asdict(x))
    if isinstance(x, Mapping):
        return {str(k): to_json(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [to_json(v) for v in x]
    if isinstance(x, (bool, str, type(None))):
        return x
    if isinstance(x, int):
        return x
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if hasattr(x, "dtype") and hasattr(x, "tolist"):  # numpy / JAX arrays and scalars
        return to_json(x.tolist())
    if isinstance(x, os.PathLike):
        return os.fspath(x)
    return str(x)


def dumps(obj: Any, indent: int | None = None, sort_keys: bool = True) -> str:
    return json.dumps(to_json(obj), indent=indent, sort_keys=sort_keys, ensure_ascii=False,
                      allow_nan=False)


# ------------------------------------------------------------------------------ clock
def utc_now() -> _dt.datetime:
    return _dt.datetime.now(_dt.UTC)


def iso_ms(t: _dt.datetime | None = None) -> str:
    """``2026-12-15T05:30:00.123Z``: the timestamp format of every record."""
    t = (t or utc_now()).astimezone(_dt.UTC)
    return t.strftime("%Y-%m-%dT%H:%M:%S.") + f"{t.microsecond // 1000:03d}Z"


def stamp(t: _dt.datetime | None = None) -> str:
    """``20261215-053000``: a timestamp for directory names."""
    return (t or utc_now()).astimezone(_dt.UTC).strftime("%Y%m%d-%H%M%S")


def parse_time(text: str) -> _dt.datetime:
    """An ISO 8601 timestamp that must carry a UTC offset (``Z`` or ``+00:00``)."""
    if not isinstance(text, str):
        raise ValueError(f"timestamp must be a string, got {type(text).__name__}")
    try:
        t = _dt.datetime.fromisoformat(text.replace("Z", "+00:00") if text.endswith("Z")
                                       else text)
    except ValueError:
        raise ValueError(f"not an ISO 8601 timestamp: {text!r}") from None
    if t.tzinfo is None or t.utcoffset() != _dt.timedelta(0):
        raise ValueError(f"timestamp must be UTC (end in Z or +00:00): {text!r}")
    return t
