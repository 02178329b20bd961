"""A local web page where people label preference pairs and rate humanness.

    python -m train.labelling --dataset=datasets/NAME [--host=127.0.0.1] [--port=8765]
        [--mode=pairs|ratings] [--store=DIR] [--verbose=true]
    python -m train.labelling export --dataset=datasets/NAME --out=FILE.jsonl
        [--ratings_out=FILE.jsonl] [--store=DIR] [--all_answers=true] [--drop_careless=..]
    python -m train.labelling invite|revoke --store=DIR --labeller=ID   (invites.py)
    python -m train.labelling gold --dataset=datasets/NAME --from_labels=FILE   (quality.py)

docs/LABELLING.md is the user's side; this docstring is the why of the design.

- **Standard library HTTP** (``http.server.ThreadingHTTPServer``): the server has five
  routes, one user per browser tab and runs on 127.0.0.1, so a framework would add a
  dependency (and an ASGI runner) without removing any code that matters here. The one
  part the standard library lacks, byte ranges for ``<video>`` seeking and looping, is
  :func:`parse_range` plus a streaming loop.
- **Storage**: one append-only JSON-lines file per labeller,
  ``<store>/labels/human_<id>.jsonl`` (``ratings/`` for ratings), written with
  :func:`train.labels.append_records` (``flock`` + ``fsync``) *before* the answer is
  acknowledged. That is the simulated raters' format, so a reward model reads people,
  raters or both with ``train.labels.read_labels`` and export is only a merge. Per-labeller
  files mean two labellers never write the same file; the lock per labeller serialises two
  tabs of the same person. A crash can at worst leave one unacknowledged, incomplete last
  line, which :func:`repair_torn_tail` moves aside at start-up.
- **Resume needs no state** beyond those files: the next item is the first in dataset
  order that the labeller has not answered, and left/right come from a hash of labeller
  and pair (:func:`sides`), so reloads and restarts show the same sides.
- **No global state**: the dataset, store and mode live on :class:`LabelApp`, which a
  request handler reaches through its server; tests run several servers in one process.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import email.utils
import fcntl
import hashlib
import hmac
import http.cookies
import json
import os
import re
import secrets
import socket
import sys
import threading
import traceback
from collections.abc import Callable, Iterable, Mapping, Sequence
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from common import io, net
from common.cli import ConfigError, parse_config
from train import labels as L
from train.dataset import DatasetError, Pair, load_pairs, read_manifest
from train.labelling import quality as Q
from train.labelling.invites import COOKIE, InviteBook, InviteConfig, Invitee, invite_link

PAGE_DIR = Path(__file__).with_name("page")
# URL -> (file in PAGE_DIR, content type). A fixed table, so no URL ever becomes a path.
STATIC_ROUTES: Mapping[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
MODES = ("pairs", "ratings")
LABELLER_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,39}")
LABELLER_RULE = "1-40 characters: letters, digits, '.', '_' or '-', starting with a letter or digit"
VIDEO_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,127}\.mp4")
MAX_BODY_BYTES = 16 * 1024
STREAM_CHUNK = 64 * 1024
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; media-src 'self'; "
       "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'")


# ----------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Command line of the server (``--field=value``, parsed by :mod:`common.cli`)."""

    dataset: str = ""
    host: str = "127.0.0.1"
    port: int = 8765
    mode: str = "pairs"
    store: str = ""  # where labels/ and ratings/ are written; empty: the dataset itself
    verbose: bool = False
    # Remote labellers (docs/LABELLING.md, "A remote crowd"): the address people open,
    # whose host name the Host and Origin checks accept; a certificate to serve HTTPS.
    public_url: str = ""
    tls_cert: str = ""
    tls_key: str = ""


@dataclasses.dataclass(frozen=True)
class GoldConfig:
    """Command line of ``gold``: an expert's clear answers become the gold pairs."""

    dataset: str = ""
    from_labels: str = ""


@dataclasses.dataclass(frozen=True)
class ExportConfig:
    """Command line of ``export``: merge every person's files into one label file."""

    dataset: str = ""
    out: str = ""
    ratings_out: str = ""
    store: str = ""
    all_answers: bool = False  # keep superseded answers too (default: latest per item)
    # Quality control (train/labelling/quality.py): labellers who fail the gold items are
    # left out of the export; the per-labeller report goes beside the output.
    drop_careless: bool = True
    min_gold: int = 3  # gold items a labeller must have answered before the rule applies
    min_agreement: float = 0.75  # ... and the share of them they must get right


# ----------------------------------------------------------------------------- dataset


@dataclasses.dataclass(frozen=True)
class LabelDataset:
    """What the page needs of a dataset: ids and the videos folder, nothing heavier.

    The server never loads ``trajectories.npz``: a labelling session must start in a
    second and must not need JAX. Manifest and pairs are read and checked by
    :mod:`train.dataset`, the one owner of the format.
    """

    root: Path  # resolved
    name: str
    pairs: tuple[Pair, ...]
    traj_ids: tuple[str, ...]
    _pair_index: Mapping[str, Pair] = dataclasses.field(repr=False, compare=False,
                                                        default_factory=dict)
    _traj_set: frozenset[str] = dataclasses.field(repr=False, compare=False,
                                                  default=frozenset())

    @property
    def videos_dir(self) -> Path:
        return self.root / "videos"

    def pair(self, pair_id: str) -> Pair | None:
        return self._pair_index.get(pair_id)

    def has_traj(self, traj_id: str) -> bool:
        return traj_id in self._traj_set

    def video_url(self, video_id: str) -> str:
        return f"/videos/{video_id}.mp4"


def load_label_dataset(path: str | os.PathLike[str], mode: str | None = "pairs") -> LabelDataset:
    """Read manifest.json and pairs.json of a dataset and check its videos for ``mode``.

    ``mode=None`` checks no videos (export). Missing videos are refused at start-up,
    not discovered by a labeller halfway through a session.
    """
    given = Path(path)
    if not given.is_dir():
        raise DatasetError(given, "no such dataset directory")
    root = given.resolve()
    manifest = read_manifest(root)
    pairs = tuple(load_pairs(root))
    traj_ids = tuple(manifest["ids"])
    name = str(manifest.get("name") or root.name)
    ds = LabelDataset(root, name, pairs, traj_ids, {p.pair_id: p for p in pairs},
                      frozenset(traj_ids))
    if mode is not None:
        _check_videos(ds, mode)
    return ds


def _check_videos(ds: LabelDataset, mode: str) -> None:
    vdir = ds.videos_dir.resolve()
    if not vdir.is_relative_to(ds.root):
        raise DatasetError(ds.videos_dir, f"points outside the dataset; the server only "
                                          f"serves files inside {ds.root}")
    if mode == "pairs":
        if not ds.pairs:
            raise DatasetError(ds.root / "pairs.json", "no pairs to label")
        needed = list(dict.fromkeys(t for p in ds.pairs for t in (p.a, p.b)))
    else:
        if not ds.traj_ids:
            raise DatasetError(ds.root / "manifest.json", "no trajectories to rate")
        needed = list(ds.traj_ids)
    missing = [t for t in needed if not (vdir / f"{t}.mp4").is_file()]
    if missing:
        shown = ", ".join(f"{t}.mp4" for t in missing[:5]) + (" ..." if len(missing) > 5 else "")
        raise DatasetError(vdir, f"{len(missing)} of {len(needed)} videos missing ({shown}); "
                                 f"render the dataset's videos first")


def sides(labeller: str, pair: Pair) -> tuple[str, str]:
    """(left, right) trajectory ids that ``labeller`` sees for ``pair``.

    A pure function of both ids (a hash, not a random draw) so that a reload, a second tab
    or a restarted server shows the same sides without storing anything, while different
    labellers see different sides and a position bias averages out.
    """
    digest = hashlib.sha256(f"{labeller}\x00{pair.pair_id}".encode()).digest()
    return (pair.b, pair.a) if digest[0] & 1 else (pair.a, pair.b)


# ----------------------------------------------------------------------------- storage


def repair_torn_tail(path: Path) -> Path | None:
    """Move an incomplete last line of a label file aside; return where it went.

    Such a line can only be a write cut short by a crash before its fsync returned, so
    its answer was never acknowledged to the labeller (the page re-sends it). Left in
    place it would make every strict read of the file fail. A last line that is complete
    JSON but lacks its newline is kept: ``append_records`` adds the newline.
    """
    with open(path, "r+b") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        data = f.read()
        if not data or data.endswith(b"\n"):
            return None
        cut = data.rfind(b"\n") + 1
        try:
            json.loads(data[cut:])
            return None
        except ValueError:
            pass
        aside = path.with_name(f"{path.name}.torn-{io.stamp()}")
        io.write_bytes(aside, data[cut:])
        f.truncate(cut)
        f.flush()
        os.fsync(f.fileno())
    return aside


class LabelStore:
    """Per-labeller append-only files under ``root/labels`` and ``root/ratings``.

    Reads are cached per file and invalidated by (size, mtime), so resuming is a re-read
    of the labeller's own file whenever it changed, including by another process.
    """

    def __init__(self, root: str | os.PathLike[str]) -> None:
        self.root = Path(root).resolve()
        self._locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()
        self._cache: dict[Path, tuple[tuple[int, int], list[L.Record]]] = {}

    def pref_path(self, labeller_id: str) -> Path:
        return self.root / "labels" / f"human_{labeller_id}.jsonl"

    def rating_path(self, labeller_id: str) -> Path:
        return self.root / "ratings" / f"human_{labeller_id}.jsonl"

    def human_files(self, kind: str) -> list[Path]:
        folder = self.root / ("labels" if kind == "preference" else "ratings")
        return sorted(p for p in folder.glob("human_*.jsonl") if p.is_file())

    def lock(self, labeller_id: str) -> threading.Lock:
        """The lock that makes check-then-append atomic for one labeller."""
        with self._guard:
            return self._locks.setdefault(labeller_id, threading.Lock())

    def prepare(self, log: Callable[[str], None]) -> None:
        """Repair torn tails and check every person's file before serving anyone.

        A corrupt file is refused at start-up (naming file and line) rather than when its
        labeller returns, because silently skipping it would re-ask answered pairs.
        """
        for kind in ("preference", "rating"):
            for path in self.human_files(kind):
                aside = repair_torn_tail(path)
                if aside is not None:
                    log(f"{path}: moved an incomplete last line (an unacknowledged answer "
                        f"cut off by a crash) to {aside}")
                self._records(path)

    def _records(self, path: Path) -> list[L.Record]:
        try:
            st = path.stat()
        except FileNotFoundError:
            return []
        key = (st.st_size, st.st_mtime_ns)
        with self._guard:
            hit = self._cache.get(path)
        if hit is not None and hit[0] == key:
            return hit[1]
        recs = L.read_records(path)
        with self._guard:
            self._cache[path] = (key, recs)
        return recs

    def answered_pairs(self, labeller_id: str) -> dict[str, L.PreferenceLabel]:
        """pair_id -> this labeller's latest answer (skips count: the page moves on)."""
        return {r.pair_id: r for r in self._records(self.pref_path(labeller_id))
                if isinstance(r, L.PreferenceLabel)}

    def rated(self, labeller_id: str) -> dict[str, L.Rating]:
        """traj_id -> this labeller's latest rating."""
        return {r.traj_id: r for r in self._records(self.rating_path(labeller_id))
                if isinstance(r, L.Rating)}

    def secret(self) -> bytes:
        """The key that signs the ``shown_at`` times this server hands out (kept in the
        store, so signatures outlive a restart)."""
        path = self.root / ".shown_secret"
        if not path.is_file():
            io.write_bytes(path, secrets.token_bytes(32))
            path.chmod(0o600)
        return path.read_bytes()

    def append(self, path: Path, record: L.Record) -> None:
        """Durably append one record (returns only after fsync)."""
        L.append_records(path, [record])


# ----------------------------------------------------------------------------- the app


class HTTPError(Exception):
    """An error answer: status and a message meant for a person reading it."""

    def __init__(self, status: int, message: str, headers: Mapping[str, str] | None = None,
                 **extra: Any) -> None:
        super().__init__(message)
        self.status = status
        self.message = message
        self.headers = dict(headers or {})
        self.extra = extra


def _check_fields(body: Mapping[str, Any], required: Sequence[str],
                  optional: Sequence[str] = ()) -> None:
    missing = [k for k in required if k not in body]
    unknown = sorted(k for k in body if k not in required and k not in optional)
    if missing:
        raise HTTPError(400, f"missing field(s): {', '.join(missing)}")
    if unknown:
        raise HTTPError(400, f"unknown field(s): {', '.join(unknown)} (expected "
                             f"{', '.join([*required, *optional])})")


def _check_text(value: Any, depth: int = 0) -> None:
    """Every string in a body must be valid Unicode text: a lone surrogate (``"\\ud800"``
    is valid JSON) cannot be written to a UTF-8 label file."""
    if isinstance(value, str):
        try:
            value.encode("utf-8")
        except UnicodeEncodeError:
            raise HTTPError(400, "body holds a string that is not valid Unicode text "
                                 "(a lone surrogate)") from None
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_text(k, depth + 1)
            _check_text(v, depth + 1)
    elif isinstance(value, list):
        for v in value:
            _check_text(v, depth + 1)


def _labeller_id_or_config_error(value: str) -> None:
    if not LABELLER_RE.fullmatch(value):
        raise ConfigError(f"--labeller must be {LABELLER_RULE}; got {value!r}")


def _labeller_id(value: Any) -> str:
    if not isinstance(value, str) or not LABELLER_RE.fullmatch(value):
        raise HTTPError(400, f"labeller id must be {LABELLER_RULE}; got {value!r}")
    return value


def _check_shown_at(value: Any) -> None:
    """The page echoes back the ``shown_at`` it was given; it must still be a timestamp
    (stored only with the server's signature: `LabelApp.shown`)."""
    if value is None:
        return
    try:
        io.parse_time(value)
    except ValueError as e:
        raise HTTPError(400, f"shown_at: {e}") from None


class LabelApp:
    """The labelling logic behind the HTTP routes: JSON in, JSON out, no sockets."""

    def __init__(self, dataset: LabelDataset, store: LabelStore, mode: str = "pairs",
                 verbose: bool = False) -> None:
        if mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {mode!r}")
        self.dataset = dataset
        self.store = store
        self.mode = mode
        self.verbose = verbose
        self.invites = InviteBook(store.root)
        self._secret = store.secret()

    def log(self, message: str) -> None:
        print(f"label_server: {message}", file=sys.stderr, flush=True)

    def progress(self) -> dict[str, Any]:
        """Everyone's progress (counts, never answers): the admin view."""
        total = len(self.dataset.pairs) if self.mode == "pairs" else len(self.dataset.traj_ids)
        people = sorted({p.stem.removeprefix("human_") for kind in ("preference", "rating")
                         for p in self.store.human_files(kind)} | set(self.invites.labellers()))
        rows = []
        for lid in people:
            done = self._done(self.store.answered_pairs(lid) if self.mode == "pairs"
                              else self.store.rated(lid), self.mode)
            rows.append({"labeller": lid, "done": done, "total": total})
        return {"dataset": self.dataset.name, "mode": self.mode, "labellers": rows}

    def info(self) -> dict[str, Any]:
        return {"dataset": self.dataset.name, "mode": self.mode,
                "pairs": len(self.dataset.pairs), "trajectories": len(self.dataset.traj_ids),
                "labeller_rule": LABELLER_RULE, "labeller_pattern": LABELLER_RE.pattern,
                "rating_scale": [L.RATING_MIN, L.RATING_MAX], "labels": list(L.LABEL_CHOICES)}

    def _mode(self, value: str | None) -> str:
        """The server collects what it was started for (``--mode``), nothing else."""
        mode = value or self.mode
        if mode not in MODES:
            raise HTTPError(400, f"mode must be one of {MODES}, got {mode!r}")
        if mode != self.mode:
            raise HTTPError(409, f"this server collects {self.mode}, not {mode}; start "
                                 f"another with --mode={mode}")
        return mode

    def next_item(self, labeller: Any, mode: str | None = None, after: str | None = None,
                  item: str | None = None) -> dict[str, Any]:
        """The labeller's progress and the item to show.

        By default the first unanswered item in dataset order (that is the resume rule);
        with ``after`` the first unanswered one after it, wrapping round (the ratings
        page's "later"); with ``item`` exactly that one, answered or not, with the
        labeller's current answer (the page's "undo"). ``shown_at`` is this server's
        clock when the item was handed out; the page sends it back with the answer, so
        no client clock enters a record.
        """
        lid = _labeller_id(labeller)
        mode = self._mode(mode)
        if after is not None and item is not None:
            raise HTTPError(400, "give either after or item, not both")
        ds = self.dataset
        with self.store.lock(lid):
            done_ids: Mapping[str, L.Record]
            if mode == "pairs":
                done_ids = self.store.answered_pairs(lid)
                order = [p.pair_id for p in ds.pairs]
            else:
                done_ids = self.store.rated(lid)
                order = list(ds.traj_ids)
        kind = "pair" if mode == "pairs" else "trajectory"
        for given in (after, item):
            if given is not None and given not in order:
                raise HTTPError(404, f"unknown {kind} id {given!r} in dataset {ds.name}")
        if item is not None:
            chosen: str | None = item
        else:
            start = 0 if after is None else order.index(after) + 1
            rotated = order[start:] + order[:start]
            chosen = next((i for i in rotated if i not in done_ids), None)
        out: dict[str, Any] | None = None
        if chosen is not None and mode == "pairs":
            pair = ds.pair(chosen)
            assert pair is not None
            left, right = sides(f"human:{lid}", pair)
            out = {"pair_id": pair.pair_id, "left": left, "right": right,
                   "left_video": ds.video_url(left), "right_video": ds.video_url(right)}
        elif chosen is not None:
            out = {"traj_id": chosen, "video": ds.video_url(chosen)}
        if out is not None:
            prev = done_ids.get(out.get("pair_id") or out["traj_id"])
            out["answer"] = (None if prev is None else prev.label
                             if isinstance(prev, L.PreferenceLabel) else prev.rating)
        done = sum(1 for i in order if i in done_ids)
        shown = io.iso_ms()
        sig = self._sign(lid, out.get("pair_id") or out["traj_id"], shown) if out else None
        return {"mode": mode, "labeller": lid, "done": done, "total": len(order),
                "item": out, "shown_at": shown, "shown_sig": sig}

    def _sign(self, lid: str, item_id: str, shown: str) -> str:
        msg = f"{lid}\n{item_id}\n{shown}".encode()
        return hmac.new(self._secret, msg, hashlib.sha256).hexdigest()[:32]

    def shown(self, lid: str, item_id: str, body: Mapping[str, Any],
              answered: _dt.datetime) -> str | None:
        """The record's ``shown_at``: the time this server handed ``item_id`` to ``lid``,
        as the page echoes it back with the server's signature (a page cannot forge or
        alter it, and it survives a restart); None without a valid signature."""
        shown, sig = body.get("shown_at"), body.get("shown_sig")
        if not isinstance(shown, str) or not isinstance(sig, str):
            return None
        if not hmac.compare_digest(self._sign(lid, item_id, shown), sig):
            return None
        return shown if io.parse_time(shown) <= answered else None

    def answer_pair(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and durably record one preference; 409 if already answered."""
        _check_fields(body, ("labeller", "pair_id", "left", "right", "label", "shown_at"),
                      ("revise", "shown_sig"))
        self._mode("pairs")
        _check_shown_at(body["shown_at"])
        lid = _labeller_id(body["labeller"])
        labeller = f"human:{lid}"
        pair_id = body["pair_id"]
        if not isinstance(pair_id, str):
            raise HTTPError(400, f"pair_id must be a string, got {pair_id!r}")
        pair = self.dataset.pair(pair_id)
        if pair is None:
            raise HTTPError(404, f"unknown pair id {pair_id!r} in dataset {self.dataset.name}")
        label = body["label"]
        if label not in L.LABEL_CHOICES:
            raise HTTPError(400, f"label must be one of {', '.join(L.LABEL_CHOICES)}; "
                                 f"got {label!r}")
        expected = sides(labeller, pair)
        if (body["left"], body["right"]) != expected:
            raise HTTPError(400, f"left/right {body['left']!r}/{body['right']!r} are not what "
                                 f"this page shows {labeller} for {pair_id} "
                                 f"({expected[0]}/{expected[1]})")
        revise = body.get("revise", False)
        if not isinstance(revise, bool):
            raise HTTPError(400, f"revise must be true or false, got {revise!r}")
        now = io.utc_now()
        rec = L.PreferenceLabel(
            pair_id=pair_id, left=expected[0], right=expected[1], label=label,
            labeller=labeller, source="human", answered_at=io.iso_ms(now),
            shown_at=self.shown(lid, pair_id, body, now))
        path = self.store.pref_path(lid)
        with self.store.lock(lid):
            answered = self.store.answered_pairs(lid)
            if pair_id in answered and not revise:
                prev = answered[pair_id]
                raise HTTPError(409, f"{labeller} already answered {pair_id} ({prev.label!r} at "
                                     f"{prev.answered_at}); send \"revise\": true to change it",
                                done=self._done(answered, "pairs"), total=len(self.dataset.pairs))
            self._append(path, rec)
            answered[pair_id] = rec
            done = self._done(answered, "pairs")
        if self.verbose:
            self.log(f"{labeller} {pair_id} -> {label} ({done}/{len(self.dataset.pairs)})")
        return {"ok": True, "record": rec.to_json(), "done": done,
                "total": len(self.dataset.pairs)}

    def answer_rating(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and durably record one 1-5 humanness rating; 409 if already rated."""
        _check_fields(body, ("labeller", "traj_id", "rating", "shown_at"),
                      ("revise", "shown_sig"))
        self._mode("ratings")
        _check_shown_at(body["shown_at"])
        lid = _labeller_id(body["labeller"])
        labeller = f"human:{lid}"
        traj_id = body["traj_id"]
        if not isinstance(traj_id, str):
            raise HTTPError(400, f"traj_id must be a string, got {traj_id!r}")
        if not self.dataset.has_traj(traj_id):
            raise HTTPError(404, f"unknown trajectory id {traj_id!r} in dataset "
                                 f"{self.dataset.name}")
        rating = body["rating"]
        if type(rating) is not int or not L.RATING_MIN <= rating <= L.RATING_MAX:
            raise HTTPError(400, f"rating must be an integer {L.RATING_MIN}..{L.RATING_MAX}; "
                                 f"got {rating!r}")
        revise = body.get("revise", False)
        if not isinstance(revise, bool):
            raise HTTPError(400, f"revise must be true or false, got {revise!r}")
        now = io.utc_now()
        rec = L.Rating(traj_id=traj_id, rating=rating, labeller=labeller, source="human",
                       answered_at=io.iso_ms(now), shown_at=self.shown(lid, traj_id, body, now))
        path = self.store.rating_path(lid)
        total = len(self.dataset.traj_ids)
        with self.store.lock(lid):
            rated = self.store.rated(lid)
            if traj_id in rated and not revise:
                prev = rated[traj_id]
                raise HTTPError(409, f"{labeller} already rated {traj_id} ({prev.rating} at "
                                     f"{prev.answered_at}); send \"revise\": true to change it",
                                done=self._done(rated, "ratings"), total=total)
            self._append(path, rec)
            rated[traj_id] = rec
            done = self._done(rated, "ratings")
        if self.verbose:
            self.log(f"{labeller} {traj_id} -> {rating} ({done}/{total})")
        return {"ok": True, "record": rec.to_json(), "done": done, "total": total}

    def _done(self, answered: Mapping[str, Any], mode: str) -> int:
        ids: Iterable[str] = ((p.pair_id for p in self.dataset.pairs) if mode == "pairs"
                              else self.dataset.traj_ids)
        return sum(1 for i in ids if i in answered)

    def _append(self, path: Path, rec: L.Record) -> None:
        try:
            self.store.append(path, rec)
        except (OSError, L.LabelFormatError) as e:
            self.log(f"could not write {path}: {e}")
            raise HTTPError(500, f"answer NOT saved: cannot write {path.name}: {e}") from None


# ----------------------------------------------------------------------------- HTTP


class RangeNotSatisfiable(Exception):
    """A byte range that starts beyond the end of the file (HTTP 416)."""


_DIGITS = re.compile(r"[0-9]{0,18}")  # up to an exabyte: int() stays cheap


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """Inclusive (first, last) byte positions of a single-range ``Range`` header.

    None means "send the whole file with 200": no header, another unit, several ranges
    or a malformed one, all of which RFC 9110 lets a server ignore. A range starting past
    the end raises :class:`RangeNotSatisfiable`. Chromium's ``<video>`` asks for
    ``bytes=0-`` first and then seeks with ``bytes=N-``; looping relies on this.
    """
    if not header:
        return None
    unit, eq, spec = header.strip().partition("=")
    if not eq or unit.strip().lower() != "bytes" or "," in spec:
        return None
    first_s, dash, last_s = spec.strip().partition("-")
    first_s, last_s = first_s.strip(), last_s.strip()
    if not dash or not _DIGITS.fullmatch(first_s) or not _DIGITS.fullmatch(last_s):
        return None
    if first_s == "":
        if last_s == "":
            return None
        suffix = int(last_s)
        if suffix == 0 or size == 0:
            raise RangeNotSatisfiable
        return max(0, size - suffix), size - 1
    first = int(first_s)
    if first >= size:
        raise RangeNotSatisfiable
    last = size - 1 if last_s == "" else min(int(last_s), size - 1)
    if last < first:
        return None
    return first, last


_LOCAL_NAMES = frozenset({"localhost", "127.0.0.1", "[::1]"})


class LabelHTTPServer(ThreadingHTTPServer):
    """A threading HTTP server that carries its :class:`LabelApp` (no module globals)."""

    daemon_threads = True
    allow_reuse_address = True  # a restart right after a kill must get its port back
    request_queue_size = 1024  # a crowd's burst of answers queues instead of being reset

    def __init__(self, address: tuple[str, int], app: LabelApp,
                 app_public_url: str = "") -> None:
        self.app = app
        self.public_url = app_public_url
        self.loopback_only = net.is_loopback(address[0])
        # The Host names a loopback-bound page may be opened under: the usual local
        # names and the address it was bound to (127.0.0.2 is loopback too).
        bound = address[0].lower()
        public = urlsplit(app_public_url).hostname if app_public_url else None
        own = {bound, f"[{bound}]"} | ({public} if public else set())  # behind a proxy too
        # On a network address only the names labellers are given, and the address.
        self.local_names = frozenset(own | (_LOCAL_NAMES if self.loopback_only else set()))
        self.tls = False
        self.address_family = socket.AF_INET6 if ":" in address[0] else socket.AF_INET
        super().__init__(address, LabelRequestHandler)

    @property
    def url(self) -> str:
        if self.public_url:
            return self.public_url.rstrip("/") + "/"
        host, port = self.server_address[:2]
        host = f"[{host}]" if ":" in str(host) else str(host)
        return f"{'https' if self.tls else 'http'}://{host}:{port}/"


class LabelRequestHandler(BaseHTTPRequestHandler):
    """Routes requests to the server's :class:`LabelApp`; every error answer is JSON."""

    server: LabelHTTPServer
    protocol_version = "HTTP/1.1"  # keep-alive: <video> makes many range requests
    timeout = 30  # s a client may take to send a request or body before it is dropped
    server_version = "stretch-label-server/1"

    # ------------------------------------------------------------------ plumbing

    def log_message(self, format: str, *args: Any) -> None:
        if self.server.app.verbose:
            sys.stderr.write(f"label_server: {self.address_string()} {format % args}\n")

    def _send(self, status: int, body: bytes, content_type: str,
              headers: Mapping[str, str] | None = None, head: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Referrer-Policy", "no-referrer")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _json(self, status: int, obj: Any, head: bool = False,
              headers: Mapping[str, str] | None = None) -> None:
        body = json.dumps(obj, ensure_ascii=False).encode("utf-8")
        self._send(status, body, "application/json; charset=utf-8",
                   {"Cache-Control": "no-store", **(headers or {})}, head)

    def _error(self, err: HTTPError, head: bool = False) -> None:
        obj = {"error": err.message, "status": err.status, **err.extra}
        if err.status >= 500 or self.command not in ("GET", "HEAD"):
            self.close_connection = True  # a body may be left unread: do not reuse the socket
        self._json(err.status, obj, head, err.headers)

    def send_error(self, code: int, message: str | None = None,
                   explain: str | None = None) -> None:
        """The standard library's own errors (a malformed request line, an unknown
        method, an oversized header) answered in JSON like every other error; an
        unknown method is 405 with the methods there are, not 501."""
        headers = {}
        if code == 501:
            code, message = 405, f"method {self.command} not allowed (GET, HEAD, POST only)"
            headers = {"Allow": "GET, HEAD, POST"}
        self.close_connection = True
        if self.request_version == "HTTP/0.9":  # an unparsable request line: still HTTP/1.1
            self.request_version = "HTTP/1.1"
        try:
            self._json(code, {"error": message or explain or "bad request", "status": code},
                       head=getattr(self, "command", None) == "HEAD", headers=headers)
        except OSError:
            pass

    def _handle(self, fn: Callable[[], None], head: bool = False) -> None:
        try:
            self._check_host()
            fn()
        except HTTPError as e:
            self._error(e, head)
        except (BrokenPipeError, ConnectionResetError):
            self.close_connection = True  # the browser gave up on a video range: normal
        except TimeoutError:  # a body that never came: drop the connection, nothing stored
            self.close_connection = True
        except Exception as e:  # a bug must answer 500, not leave the page hanging
            traceback.print_exc()
            self._error(HTTPError(500, f"internal error: {type(e).__name__}: {e}"), head)

    def _check_host(self) -> None:
        """Refuse Host names other than the server's own (a DNS-rebinding guard).

        Without it a web page on another site could resolve its own name to the server's
        address and post answers in a labeller's name.  Bound to loopback the own names
        are localhost and the loopback addresses; bound to a network address, that
        address and ``--public_url``'s host.  A POST's Origin must be one of them too.
        """
        hosts = self.headers.get_all("Host") or []
        if len(hosts) != 1:
            raise HTTPError(400, f"expected one Host header, got {len(hosts)}")
        host = hosts[0].strip().lower()
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if name not in self.server.local_names:
            raise HTTPError(403, f"unexpected Host header {host!r}; open the page as "
                                 f"{self.server.url}")
        origin = self.headers.get("Origin")
        if self.command == "POST" and origin and origin != "null":
            o = urlsplit(origin).hostname or ""
            if o.lower() not in self.server.local_names and f"[{o}]" not in \
                    self.server.local_names:
                raise HTTPError(403, f"cross-site request from {origin!r} refused")

    # ------------------------------------------------------------------ invites

    def _invitee(self) -> Invitee | None:
        """Who this request is, by its invite cookie (None: no valid invite)."""
        cookies = http.cookies.SimpleCookie()
        try:
            cookies.load(self.headers.get("Cookie") or "")
        except http.cookies.CookieError:
            return None
        morsel = cookies.get(COOKIE)
        return self.server.app.invites.lookup(morsel.value if morsel else None)

    def _require_invitee(self) -> Invitee | None:
        """With invites in the store, every API call and video needs a valid one."""
        if not self.server.app.invites.exists():
            return None
        who = self._invitee()
        if who is None:
            raise HTTPError(401, "this labelling page needs your invite link (ask the "
                                 "study's organiser for one, or for a new one if yours "
                                 "was revoked)")
        return who

    def _same_labeller(self, who: Invitee | None, labeller: Any) -> None:
        if who is not None and labeller != who.labeller:
            raise HTTPError(403, f"this invite is for labeller {who.labeller!r}, not "
                                 f"{labeller!r}")

    def _accept_invite(self, token: str) -> None:
        """``/?invite=TOKEN``: keep the token in a cookie and drop it from the address."""
        who = self.server.app.invites.lookup(token)
        if who is None:
            raise HTTPError(401, "this invite link is not valid (revoked, or mistyped)")
        cookie = (f"{COOKIE}={token}; Path=/; HttpOnly; SameSite=Strict; Max-Age=31536000"
                  + ("; Secure" if self.server.tls or self.server.public_url.startswith(
                      "https") else ""))
        self._send(303, b"", "text/plain", {"Location": "/", "Set-Cookie": cookie})

    # ------------------------------------------------------------------ methods

    def do_GET(self) -> None:
        self._handle(lambda: self._route_get(head=False))

    def do_HEAD(self) -> None:
        self._handle(lambda: self._route_get(head=True), head=True)

    def do_POST(self) -> None:
        self._handle(self._route_post)

    def _refuse_method(self) -> None:
        def refuse() -> None:
            raise HTTPError(405, f"method {self.command} not allowed (GET, HEAD, POST only)",
                            headers={"Allow": "GET, HEAD, POST"})
        self._handle(refuse)

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _refuse_method

    def _route_get(self, head: bool) -> None:
        parts = urlsplit(self.path)
        path = parts.path
        app = self.server.app
        invite = parse_qs(parts.query).get("invite")
        if path == "/" and invite:
            self._accept_invite(invite[-1])
            return
        if path in STATIC_ROUTES:
            self._static(*STATIC_ROUTES[path], head=head)
            return
        if path == "/favicon.ico":
            self._send(204, b"", "image/x-icon", head=head)
            return
        who = self._require_invitee()
        if path == "/api/info":
            info = app.info()
            if who is not None:
                info["labeller"] = who.labeller
            self._json(200, info, head)
        elif path == "/api/admin":
            if who is None or not who.admin:
                raise HTTPError(403, "the progress view needs an admin invite")
            self._json(200, app.progress(), head)
        elif path == "/api/next":
            q = parse_qs(parts.query, keep_blank_values=True)
            one = {k: v[-1] for k, v in q.items()}
            unknown = sorted(set(one) - {"labeller", "mode", "after", "item"})
            if unknown:
                raise HTTPError(400, f"unknown query parameter(s): {', '.join(unknown)}")
            if "labeller" not in one:
                raise HTTPError(400, "missing query parameter: labeller")
            self._same_labeller(who, one["labeller"])
            self._json(200, app.next_item(one["labeller"], one.get("mode"), one.get("after"),
                                          one.get("item")), head)
        elif path.startswith("/videos/"):
            self._video(path[len("/videos/"):], head)
        elif path in ("/api/answer", "/api/rating"):
            raise HTTPError(405, f"{path} takes POST", headers={"Allow": "POST"})
        else:
            raise HTTPError(404, f"no such page: {path}")

    def _route_post(self) -> None:
        path = urlsplit(self.path).path
        app = self.server.app
        routes: dict[str, Callable[[Mapping[str, Any]], dict[str, Any]]] = {
            "/api/answer": app.answer_pair, "/api/rating": app.answer_rating}
        if path not in routes:
            if path in ("/api/next", "/api/info") or path in STATIC_ROUTES:
                raise HTTPError(405, f"{path} takes GET", headers={"Allow": "GET, HEAD"})
            raise HTTPError(404, f"no such route: POST {path}")
        who = self._require_invitee()
        body = self._read_json_body()
        self._same_labeller(who, body.get("labeller"))
        self._json(200, routes[path](body))

    def _read_json_body(self) -> dict[str, Any]:
        length_s = self.headers.get("Content-Length")
        if length_s is None:
            raise HTTPError(411, "a JSON body with Content-Length is required")
        try:
            length = int(length_s)
        except ValueError:
            raise HTTPError(400, f"bad Content-Length {length_s!r}") from None
        if length < 0:
            raise HTTPError(400, f"bad Content-Length {length_s!r}")
        if length > MAX_BODY_BYTES:
            raise HTTPError(413, f"body of {length} bytes is over the {MAX_BODY_BYTES} limit")
        raw = self.rfile.read(length)
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype != "application/json":
            # Also a CSRF guard: a cross-site form cannot send application/json.
            raise HTTPError(415, f"Content-Type must be application/json, got {ctype!r}")
        try:
            body = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise HTTPError(400, f"body is not valid JSON: {e}") from None
        except RecursionError:
            raise HTTPError(400, "body is nested too deeply") from None
        _check_text(body)
        if not isinstance(body, dict):
            raise HTTPError(400, f"body must be a JSON object, got {type(body).__name__}")
        return body

    # ------------------------------------------------------------------ files

    def _static(self, name: str, content_type: str, head: bool) -> None:
        try:
            body = (PAGE_DIR / name).read_bytes()
        except OSError:
            raise HTTPError(500, f"page file {name} missing from {PAGE_DIR}") from None
        self._send(200, body, content_type,
                   {"Cache-Control": "no-cache", "Content-Security-Policy": CSP}, head)

    def _video(self, rel: str, head: bool) -> None:
        """Serve ``videos/<name>.mp4`` with byte ranges, refusing anything else.

        Two checks, because either alone has a hole: the name must be one plain file name
        (no ``/``, ``..``, NUL or encoded separator survives :data:`VIDEO_NAME_RE`), and
        the resolved path must lie inside the dataset (a symlink in videos/ pointing out
        is refused).
        """
        name = unquote(rel)
        if not VIDEO_NAME_RE.fullmatch(name):
            raise HTTPError(403, f"refused: {name!r} is not a video file name "
                                 f"(only videos/<id>.mp4 inside the dataset are served)")
        root = self.server.app.dataset.root
        path = (root / "videos" / name).resolve()
        if not path.is_relative_to(root):
            raise HTTPError(403, f"refused: videos/{name} resolves outside the dataset")
        try:
            f = open(path, "rb")
        except OSError:  # missing, a directory, a name the filesystem refuses
            raise HTTPError(404, f"no video videos/{name} in this dataset") from None
        with f:
            st = os.fstat(f.fileno())
            size = st.st_size
            etag = f'"{size:x}-{st.st_mtime_ns:x}"'
            headers = {"Accept-Ranges": "bytes", "ETag": etag,
                       "Last-Modified": email.utils.formatdate(st.st_mtime, usegmt=True),
                       "Cache-Control": "no-cache"}
            if_range = self.headers.get("If-Range")
            range_header = self.headers.get("Range")
            if if_range is not None and if_range.strip() != etag:
                range_header = None  # the file changed since the client's copy: send it all
            try:
                rng = parse_range(range_header, size)
            except RangeNotSatisfiable:
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{size}")
                self.send_header("Content-Type", "application/json; charset=utf-8")
                body = json.dumps({"error": f"range {range_header!r} is beyond the "
                                            f"{size}-byte file", "status": 416}).encode()
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if not head:
                    self.wfile.write(body)
                return
            first, last = rng if rng is not None else (0, size - 1)
            length = max(0, last - first + 1)
            self.send_response(206 if rng is not None else 200)
            self.send_header("Content-Type", "video/mp4")
            self.send_header("Content-Length", str(length))
            if rng is not None:
                self.send_header("Content-Range", f"bytes {first}-{last}/{size}")
            for k, v in headers.items():
                self.send_header(k, v)
            self.end_headers()
            if head:
                return
            f.seek(first)
            left = length
            while left > 0:
                chunk = f.read(min(STREAM_CHUNK, left))
                if not chunk:
                    break  # the file shrank under us; the client sees a short body
                self.wfile.write(chunk)
                left -= len(chunk)


# ----------------------------------------------------------------------------- commands


def make_server(config: ServerConfig) -> LabelHTTPServer:
    """Load the dataset, check the store and bind the socket (not yet serving)."""
    if not config.dataset:
        raise ConfigError("--dataset=datasets/NAME is required")
    if config.mode not in MODES:
        raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {config.mode!r}")
    ds = load_label_dataset(config.dataset, config.mode)
    store = LabelStore(config.store or ds.root)
    app = LabelApp(ds, store, config.mode, config.verbose)
    if not net.is_loopback(config.host):
        # Reachable by others: only invited people, under the name they were given.
        if not app.invites.labellers():
            raise ConfigError(
                f"refusing to listen on {config.host} without invites: anyone who reaches "
                "it could read and overwrite answers. Create them with `python -m "
                f"train.labelling invite --store={store.root} --labeller=ID`, or bind "
                "--host=127.0.0.1")
        if not config.public_url:
            raise ConfigError("--public_url=https://NAME/ is needed with a network --host: "
                              "the address labellers open (its host is the only Host "
                              "name the server accepts)")
        if not (config.tls_cert or config.public_url.startswith("https://")):
            app.log("warning: plain HTTP on a network address: invite cookies and answers "
                    "cross the network unencrypted; give --tls_cert/--tls_key or serve "
                    "behind an HTTPS reverse proxy (docs/LABELLING.md)")
    if bool(config.tls_cert) != bool(config.tls_key):
        raise ConfigError("--tls_cert and --tls_key go together")
    store.prepare(app.log)
    try:
        server = LabelHTTPServer((config.host, config.port), app, config.public_url)
    except OSError as e:
        raise ConfigError(f"cannot listen on {config.host}:{config.port}: {e.strerror}; "
                          f"pick another --port") from None
    if config.tls_cert:
        import ssl

        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        try:
            ctx.load_cert_chain(config.tls_cert, config.tls_key)
        except (OSError, ssl.SSLError) as e:
            server.server_close()
            raise ConfigError(f"cannot load --tls_cert/--tls_key: {e}") from None
        server.socket = ctx.wrap_socket(server.socket, server_side=True)
        server.tls = True
    return server


def serve(config: ServerConfig) -> None:
    """Run the server until Ctrl-C. Nothing to flush on exit: every answer is on disk."""
    server = make_server(config)
    app = server.app
    n = len(app.dataset.pairs) if app.mode == "pairs" else len(app.dataset.traj_ids)
    what = "pairs" if app.mode == "pairs" else "videos to rate"
    folder = "labels" if app.mode == "pairs" else "ratings"
    print(f"label_server: {app.dataset.name}: {n} {what}; answers go to "
          f"{app.store.root / folder}/human_<labeller>.jsonl", flush=True)
    print(f"label_server: open {server.url}  (Ctrl-C stops)", flush=True)
    try:
        server.serve_forever(poll_interval=0.2)
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()


class ExportError(ValueError):
    """Labels that cannot be exported as they stand (wrong dataset, bad destination)."""


def _refuse_inside(out: Path, store: LabelStore) -> None:
    parent = out.resolve().parent
    for folder in (store.root / "labels", store.root / "ratings"):
        if parent == folder:
            raise ExportError(f"--out {out} is inside {folder}, where it would be read twice "
                              f"(once merged, once per labeller); write it elsewhere")


def _latest_ratings(ratings: Sequence[L.Rating]) -> list[L.Rating]:
    last: dict[tuple[str, str], int] = {}
    for i, r in enumerate(ratings):
        last[(r.traj_id, r.labeller)] = i
    return [ratings[i] for i in sorted(last.values())]


def export_labels(config: ExportConfig) -> dict[str, int]:
    """Merge every person's answers into the files the reward model reads.

    Each record is checked against the dataset (a pair that is not in it, or sides that
    are not its trajectories, means the wrong ``--dataset``). By default only the latest
    answer per labeller and item is kept, as ``train.labels.latest_per_pair`` does. The
    output is re-read with ``train.labels`` before this returns.
    """
    if not config.dataset:
        raise ConfigError("--dataset=datasets/NAME is required")
    if not config.out and not config.ratings_out:
        raise ConfigError("give --out=FILE.jsonl (preferences) and/or --ratings_out=FILE.jsonl")
    ds = load_label_dataset(config.dataset, mode=None)
    store = LabelStore(config.store or ds.root)
    counts: dict[str, Any] = {}
    for given in (config.out, config.ratings_out):
        if given:
            _refuse_inside(Path(given), store)
    prefs: list[L.PreferenceLabel] = []
    for f in store.human_files("preference"):
        for lab in L.read_labels(f):
            pair = ds.pair(lab.pair_id)
            if pair is None or {lab.left, lab.right} != {pair.a, pair.b}:
                raise ExportError(f"{f}: {lab.pair_id} ({lab.left}/{lab.right}) is not a "
                                  f"pair of {ds.root}; wrong --dataset?")
            prefs.append(lab)
    ratings: list[L.Rating] = []
    for f in store.human_files("rating"):
        for r in L.read_ratings(f):
            if not ds.has_traj(r.traj_id):
                raise ExportError(f"{f}: {r.traj_id} is not a trajectory of {ds.root}; "
                                  f"wrong --dataset?")
            ratings.append(r)
    try:
        gold = Q.load_gold(ds.root)
    except ValueError as e:
        raise ExportError(str(e)) from None
    report = Q.quality_report(prefs, ratings, gold)
    dropped = (Q.careless(report, config.min_gold, config.min_agreement)
               if config.drop_careless else {})
    prefs = [p for p in prefs if p.labeller not in dropped]
    ratings = [r for r in ratings if r.labeller not in dropped]
    quality = Path(config.out or config.ratings_out).with_suffix(".quality.json")
    io.write_json(quality, {"gold_pairs": len(gold["pairs"]),
                            "gold_ratings": len(gold["ratings"]),
                            "rule": {"min_gold": config.min_gold,
                                     "min_agreement": config.min_agreement,
                                     "applied": config.drop_careless},
                            "dropped": dropped, "labellers": report})
    counts["quality"] = str(quality)
    counts["dropped"] = dropped
    if config.out:
        out = Path(config.out)
        if not config.all_answers:
            prefs = L.latest_per_pair(prefs)
        io.write_jsonl(out, [r.to_json() for r in prefs], sort_keys=False)
        if len(L.read_labels(out)) != len(prefs):
            raise ExportError(f"{out}: read back a different number of labels")
        counts["preferences"] = len(prefs)
        counts["preference_labellers"] = len({p.labeller for p in prefs})
    if config.ratings_out:
        rout = Path(config.ratings_out)
        if not config.all_answers:
            ratings = _latest_ratings(ratings)
        io.write_jsonl(rout, [r.to_json() for r in ratings], sort_keys=False)
        if len(L.read_ratings(rout)) != len(ratings):
            raise ExportError(f"{rout}: read back a different number of ratings")
        counts["ratings"] = len(ratings)
        counts["rating_labellers"] = len({r.labeller for r in ratings})
    return counts


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point: ``[serve] --dataset=...`` or ``export --dataset=... --out=...``."""
    args = list(sys.argv[1:] if argv is None else argv)
    try:
        if args and args[0] == "export":
            econf, _ = parse_config(args[1:], {"default": ExportConfig}, "default")
            counts = export_labels(econf)
            parts = []
            if "preferences" in counts:
                parts.append(f"{counts['preferences']} preferences from "
                             f"{counts['preference_labellers']} labeller(s) -> {econf.out}")
            if "ratings" in counts:
                parts.append(f"{counts['ratings']} ratings from {counts['rating_labellers']} "
                             f"labeller(s) -> {econf.ratings_out}")
            print("label_server export: " + "; ".join(parts))
            for who, why in counts["dropped"].items():
                print(f"label_server export: left out {who}: {why}")
            print(f"label_server export: per-labeller agreement -> {counts['quality']}")
            return 0
        if args and args[0] == "gold":
            gconf, _ = parse_config(args[1:], {"default": GoldConfig}, "default")
            if not gconf.dataset or not gconf.from_labels:
                raise ConfigError("gold needs --dataset=DIR and --from_labels=FILE (an "
                                  "expert's answers)")
            ds = load_label_dataset(gconf.dataset, mode=None)
            gold = Q.gold_from_labels(L.read_labels(gconf.from_labels))
            unknown = sorted(p for p in gold if ds.pair(p) is None)
            if unknown:
                raise ConfigError(f"{gconf.from_labels}: pairs not in {ds.root}: "
                                  f"{', '.join(unknown[:5])}")
            path = Q.write_gold(ds.root, gold, Q.load_gold(ds.root)["ratings"])
            print(f"label_server: {len(gold)} gold pairs -> {path}")
            return 0
        if args and args[0] in ("invite", "revoke"):
            iconf, _ = parse_config(args[1:], {"default": InviteConfig}, "default")
            if not iconf.store or not iconf.labeller:
                raise ConfigError(f"{args[0]} needs --store=DIR and --labeller=ID")
            _labeller_id_or_config_error(iconf.labeller)
            book = InviteBook(iconf.store)
            if args[0] == "revoke":
                book.revoke(iconf.labeller)
                print(f"label_server: revoked {iconf.labeller}'s invite in {book.path}")
                return 0
            token = book.create(iconf.labeller, admin=iconf.admin)
            print(f"label_server: invite for {iconf.labeller}"
                  f"{' (admin)' if iconf.admin else ''}: {invite_link(iconf.url, token)}")
            print(f"label_server: only its hash is kept, in {book.path}; send the link to "
                  "that person alone")
            return 0
        if args and args[0] == "serve":
            args = args[1:]
        sconf, _ = parse_config(args, {"default": ServerConfig}, "default")
        serve(sconf)
        return 0
    except (ConfigError, DatasetError, ExportError, L.LabelFormatError) as e:
        print(f"label_server: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
