"""Preference and rating label files: one JSON object a line, appended and fsynced.

Simulated raters (``train.label_sim``) and people (the labelling page) write the same
records, so everything downstream — the reward model, the agreement statistics, the
paper's tables — reads one format and cannot tell (except by ``source``) who labelled.

Why JSON lines and append-only: a labelling session may be killed at any moment
(a closed browser tab, a pre-empted job). Appending one complete line per answer and
fsyncing it means an answer is either on disk whole or not at all, and nothing written
earlier can be lost by a later write. Reading is strict: a malformed line is an error
that names the file and the line, because a silently dropped label biases the data.

Record formats (``format_version`` 1)::

    {"format_version": 1, "kind": "preference", "pair_id": "p00003",
     "left": "t00006", "right": "t00007", "label": "left"|"right"|"tie"|"skip",
     "labeller": "sim:r03"|"human:<id>", "source": "sim"|"human",
     "shown_at": "<ISO 8601 UTC>"|null, "answered_at": "<ISO 8601 UTC>"}
    {"format_version": 1, "kind": "rating", "traj_id": "t00006", "rating": 1..5,
     "labeller": ..., "source": ..., "shown_at": ..., "answered_at": ...}

``left``/``right`` are the trajectories the labeller saw on each side; a page may swap
a pair's ``a``/``b``, so never assume ``left == pairs[pair_id].a``.

Keys other than these are kept in ``extra`` (e.g. a page's response time), so a newer
writer does not break an older reader; missing or ill-typed required keys are errors.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

from common import io

FORMAT_VERSION = 1
LABEL_CHOICES = ("left", "right", "tie", "skip")
SOURCES = ("sim", "human")
RATING_MIN, RATING_MAX = 1, 5

PreferenceChoice = Literal["left", "right", "tie", "skip"]
Source = Literal["sim", "human"]

_TRAJ_ID = re.compile(r"^t\d{5,}$")
_PAIR_ID = re.compile(r"^p\d{5,}$")
_PREF_KEYS = (
    "format_version", "kind", "pair_id", "left", "right", "label",
    "labeller", "source", "shown_at", "answered_at",
)
_RATING_KEYS = (
    "format_version", "kind", "traj_id", "rating", "labeller", "source", "shown_at",
    "answered_at",
)


class LabelFormatError(ValueError):
    """A label record or file that cannot be accepted; names the file and line if known."""

    def __init__(self, message: str, path: str | os.PathLike[str] | None = None,
                 line: int | None = None) -> None:
        self.path = None if path is None else str(path)
        self.line = line
        self.reason = message
        where = ""
        if self.path is not None:
            where = f"{self.path}:{line}: " if line is not None else f"{self.path}: "
        super().__init__(where + message)


@dataclasses.dataclass(frozen=True)
class PreferenceLabel:
    """One answer to "which of these two trajectories is better?".

    ``label`` is relative to what was *shown*: ``"left"`` means the trajectory with id
    ``left`` was preferred. Use :attr:`preferred` / :attr:`mu` rather than comparing
    ``label`` with a pair's ``a``/``b``.
    """

    pair_id: str
    left: str
    right: str
    label: PreferenceChoice
    labeller: str
    source: Source
    answered_at: str
    shown_at: str | None = None
    format_version: int = FORMAT_VERSION
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        _check_preference(self)

    @property
    def preferred(self) -> str | None:
        """Id of the preferred trajectory, or None for tie/skip."""
        return {"left": self.left, "right": self.right}.get(self.label)

    @property
    def mu(self) -> float | None:
        """Bradley-Terry target P(left preferred): 1, 0, 0.5 for a tie, None for skip."""
        return {"left": 1.0, "right": 0.0, "tie": 0.5}.get(self.label)

    def to_json(self) -> dict[str, Any]:
        """The record as written to disk (key order fixed, ``extra`` keys last)."""
        out: dict[str, Any] = {
            "format_version": self.format_version, "kind": "preference",
            "pair_id": self.pair_id, "left": self.left, "right": self.right,
            "label": self.label, "labeller": self.labeller, "source": self.source,
            "shown_at": self.shown_at, "answered_at": self.answered_at,
        }
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out


@dataclasses.dataclass(frozen=True)
class Rating:
    """One 1-5 Likert answer to "how human-like is this robot's motion?" (paper Table II)."""

    traj_id: str
    rating: int
    labeller: str
    source: Source
    answered_at: str
    shown_at: str | None = None
    format_version: int = FORMAT_VERSION
    extra: Mapping[str, Any] = dataclasses.field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        _check_rating(self)

    def to_json(self) -> dict[str, Any]:
        """The record as written to disk (key order fixed, ``extra`` keys last)."""
        out: dict[str, Any] = {
            "format_version": self.format_version, "kind": "rating",
            "traj_id": self.traj_id, "rating": self.rating, "labeller": self.labeller,
            "source": self.source, "shown_at": self.shown_at, "answered_at": self.answered_at,
        }
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out


Record = PreferenceLabel | Rating


# ----------------------------------------------------------------------------- validation


def _check_common(rec: PreferenceLabel | Rating) -> None:
    if type(rec.format_version) is not int or rec.format_version != FORMAT_VERSION:
        raise LabelFormatError(
            f"unsupported format_version {rec.format_version!r} (this reader knows "
            f"{FORMAT_VERSION})")
    if rec.source not in SOURCES:
        raise LabelFormatError(f"source must be one of {SOURCES}, got {rec.source!r}")
    if not isinstance(rec.labeller, str) or not rec.labeller.startswith(f"{rec.source}:") \
            or len(rec.labeller) <= len(rec.source) + 1:
        raise LabelFormatError(
            f"labeller must look like '{rec.source}:<id>' for source {rec.source!r}, "
            f"got {rec.labeller!r}")
    try:
        answered = io.parse_time(rec.answered_at)
        if rec.shown_at is not None:
            shown = io.parse_time(rec.shown_at)
            if shown > answered:
                raise ValueError(
                    f"shown_at {rec.shown_at} is after answered_at {rec.answered_at}")
    except ValueError as e:
        raise LabelFormatError(str(e)) from None
    if not isinstance(rec.extra, Mapping):
        raise LabelFormatError("extra must be a mapping")


def _check_traj_id(value: Any, key: str) -> None:
    if not isinstance(value, str) or not _TRAJ_ID.match(value):
        raise LabelFormatError(f"{key} must be a trajectory id like 't00012', got {value!r}")


def _check_preference(rec: PreferenceLabel) -> None:
    _check_common(rec)
    if not isinstance(rec.pair_id, str) or not _PAIR_ID.match(rec.pair_id):
        raise LabelFormatError(f"pair_id must look like 'p00003', got {rec.pair_id!r}")
    _check_traj_id(rec.left, "left")
    _check_traj_id(rec.right, "right")
    if rec.left == rec.right:
        raise LabelFormatError(f"left and right are the same trajectory {rec.left!r}")
    if rec.label not in LABEL_CHOICES:
        raise LabelFormatError(f"label must be one of {LABEL_CHOICES}, got {rec.label!r}")


def _check_rating(rec: Rating) -> None:
    _check_common(rec)
    _check_traj_id(rec.traj_id, "traj_id")
    if type(rec.rating) is not int or not RATING_MIN <= rec.rating <= RATING_MAX:
        raise LabelFormatError(
            f"rating must be an integer {RATING_MIN}..{RATING_MAX}, got {rec.rating!r}")


def record_from_json(obj: Any) -> Record:
    """Build a validated record from a decoded JSON object (raises LabelFormatError)."""
    if not isinstance(obj, dict):
        raise LabelFormatError(f"a record must be a JSON object, got {type(obj).__name__}")
    kind = obj.get("kind")
    if kind == "preference":
        keys, cls = _PREF_KEYS, PreferenceLabel
    elif kind == "rating":
        keys, cls = _RATING_KEYS, Rating
    else:
        raise LabelFormatError(f"kind must be 'preference' or 'rating', got {kind!r}")
    missing = [k for k in keys if k not in obj]
    if missing:
        raise LabelFormatError(f"{kind} record is missing {', '.join(missing)}")
    fields = {k: obj[k] for k in keys if k != "kind"}
    extra = {k: v for k, v in obj.items() if k not in keys}
    return cls(**fields, extra=extra)  # type: ignore[arg-type]


def _as_record(rec: Record | Mapping[str, Any]) -> Record:
    if isinstance(rec, PreferenceLabel | Rating):
        return rec
    if isinstance(rec, Mapping):
        return record_from_json(dict(rec))
    raise LabelFormatError(f"cannot write a {type(rec).__name__} as a label record")


# ----------------------------------------------------------------------------- writing


def append_records(path: str | os.PathLike[str],
                   records: Iterable[Record | Mapping[str, Any]]) -> int:
    """Validate ``records`` and append them to the JSON-lines file ``path``; return count.

    Every record is validated before anything is written, so a bad record never leaves
    half a batch on disk. The batch is written with one ``write`` under an exclusive
    ``flock`` (several server threads or processes may append to one file) and
    fsynced before returning: once this returns, the labels survive a crash. If the
    file's last line was left incomplete by an earlier crash, a newline is written
    first so the new records stay parseable (the broken line is still reported by
    :func:`read_labels`, never silently merged into a new one).
    """
    path = Path(path)
    try:
        recs = [_as_record(r) for r in records]
    except LabelFormatError as e:
        raise LabelFormatError(f"refusing to append: {e.reason}", path) from None
    if not recs:
        return 0
    payload = "".join(json.dumps(r.to_json(), ensure_ascii=False) + "\n" for r in recs)
    data = payload.encode("utf-8")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        try:
            size = os.fstat(fd).st_size
            if size > 0:
                with open(path, "rb") as f:
                    f.seek(size - 1)
                    if f.read(1) != b"\n":
                        data = b"\n" + data
            view = memoryview(data)
            while view:
                n = os.write(fd, view)
                view = view[n:]
            os.fsync(fd)
        finally:
            fcntl.flock(fd, fcntl.LOCK_UN)
    finally:
        os.close(fd)
    return len(recs)


# ----------------------------------------------------------------------------- reading


def _label_files(path_or_dir: str | os.PathLike[str]) -> list[Path]:
    p = Path(path_or_dir)
    if p.is_dir():
        return sorted(q for q in p.glob("*.jsonl") if q.is_file())
    if not p.exists():
        raise LabelFormatError("no such label file or directory", p)
    return [p]


def check_against_pairs(path_or_dir: str | os.PathLike[str],
                        pairs: Mapping[str, tuple[str, str]], pairs_file: str) -> None:
    """Every preference in the files must be a pair of ``pairs`` (pair id -> its two
    trajectories) with those trajectories; the first that is not is an error naming
    its file and line.  Labels made against another pairing, or edited by hand, would
    otherwise train on the wrong comparisons without a word."""
    for f in _label_files(path_or_dir):
        for i, line in enumerate(f.read_bytes().split(b"\n"), start=1):
            if not line.strip():
                continue
            rec = record_from_json(json.loads(line.decode("utf-8")))
            if not isinstance(rec, PreferenceLabel):
                continue
            if rec.pair_id not in pairs:
                raise LabelFormatError(f"pair {rec.pair_id} is not in {pairs_file}", f, i)
            if {rec.left, rec.right} != set(pairs[rec.pair_id]):
                a, b = pairs[rec.pair_id]
                raise LabelFormatError(
                    f"pair {rec.pair_id} compares {rec.left} and {rec.right} here but {a} "
                    f"and {b} in {pairs_file}", f, i)


def read_records(path_or_dir: str | os.PathLike[str]) -> list[Record]:
    """All records of a file, or of every ``*.jsonl`` in a directory (sorted by name).

    Blank lines are ignored; anything else that is not a valid record raises
    :class:`LabelFormatError` naming the file and the 1-based line number.
    """
    out: list[Record] = []
    for f in _label_files(path_or_dir):
        try:
            raw = f.read_bytes()
        except OSError as e:
            raise LabelFormatError(f"cannot read: {e.strerror}", f) from None
        for i, line in enumerate(raw.split(b"\n"), start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line.decode("utf-8"))
            except UnicodeDecodeError:
                raise LabelFormatError("line is not valid UTF-8", f, i) from None
            except json.JSONDecodeError as e:
                raise LabelFormatError(
                    f"not valid JSON ({e.msg} at column {e.colno}); a truncated last "
                    f"line means a writer was interrupted", f, i) from None
            try:
                out.append(record_from_json(obj))
            except LabelFormatError as e:
                raise LabelFormatError(e.reason, f, i) from None
            except TypeError as e:
                raise LabelFormatError(f"bad record: {e}", f, i) from None
    return out


def read_labels(path_or_dir: str | os.PathLike[str]) -> list[PreferenceLabel]:
    """The preference records of a label file or directory, in file order.

    Rating records in the same files are validated but not returned (see
    :func:`read_ratings`).
    """
    return [r for r in read_records(path_or_dir) if isinstance(r, PreferenceLabel)]


def read_ratings(path_or_dir: str | os.PathLike[str]) -> list[Rating]:
    """The humanness rating records of a file or directory, in file order."""
    return [r for r in read_records(path_or_dir) if isinstance(r, Rating)]


# ----------------------------------------------------------------------------- views


@dataclasses.dataclass(frozen=True)
class PairwiseView:
    """Labels ready for a Bradley-Terry loss: ``mu`` = P(first preferred), skips dropped."""

    first: tuple[str, ...]
    second: tuple[str, ...]
    mu: tuple[float, ...]
    pair_ids: tuple[str, ...]
    labellers: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.mu)


def pairwise_view(labels: Sequence[PreferenceLabel], include_ties: bool = True) -> PairwiseView:
    """Pairwise training view: one row per non-skip label, as shown (left first).

    Ties become ``mu = 0.5`` (B-Pref's "equally preferable"); ``include_ties=False``
    drops them too, for losses that only take strict preferences.
    """
    rows = [lab for lab in labels if lab.mu is not None and (include_ties or lab.label != "tie")]
    return PairwiseView(
        first=tuple(r.left for r in rows), second=tuple(r.right for r in rows),
        mu=tuple(float(r.mu) for r in rows),  # type: ignore[arg-type]
        pair_ids=tuple(r.pair_id for r in rows), labellers=tuple(r.labeller for r in rows))


def per_trajectory_view(labels: Sequence[PreferenceLabel]) -> dict[str, bool]:
    """The paper's per-trajectory boolean view: ``traj_id -> preferred over its pair``.

    Only strict answers (left/right) give booleans; trajectories of tied or skipped
    pairs are absent. If one trajectory was labelled several times (several raters or
    pairings) the majority decides and an exact split is left out, because the paper's
    view has one boolean per trajectory.
    """
    votes: dict[str, int] = {}
    for lab in labels:
        if lab.preferred is None:
            continue
        loser = lab.right if lab.preferred == lab.left else lab.left
        votes[lab.preferred] = votes.get(lab.preferred, 0) + 1
        votes[loser] = votes.get(loser, 0) - 1
    return {t: v > 0 for t, v in sorted(votes.items()) if v != 0}


def latest_per_pair(labels: Sequence[PreferenceLabel]) -> list[PreferenceLabel]:
    """Keep each labeller's last answer per pair (a person may change their mind).

    Order follows the position of the kept answer in ``labels``; "last" is file order,
    which is answer order for an append-only file.
    """
    last: dict[tuple[str, str], int] = {}
    for i, lab in enumerate(labels):
        last[(lab.pair_id, lab.labeller)] = i
    keep = sorted(last.values())
    return [labels[i] for i in keep]
