"""The labelling logic behind the HTTP routes: JSON in, JSON out, no sockets."""

from __future__ import annotations

import datetime as _dt
import hashlib
import hmac
import re
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from common import io
from common.cli import ConfigError
from train import labels as L
from train.labelling.dataset import LabelDataset, sides
from train.labelling.invites import InviteBook
from train.labelling.store import LabelStore

MODES = ("pairs", "ratings")
LABELLER_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,39}")
LABELLER_RULE = "1-40 characters: letters, digits, '.', '_' or '-', starting with a letter or digit"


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


def check_text(value: Any) -> None:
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
            check_text(k)
            check_text(v)
    elif isinstance(value, list):
        for v in value:
            check_text(v)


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

    def _answer_fields(self, body: Mapping[str, Any], mode: str,
                       fields: Sequence[str]) -> str:
        """What every answer is checked for first (its fields, this server's mode, the
        echoed ``shown_at``); returns the labeller id."""
        _check_fields(body, ("labeller", *fields, "shown_at"), ("revise", "shown_sig"))
        self._mode(mode)
        _check_shown_at(body["shown_at"])
        return _labeller_id(body["labeller"])

    def answer_pair(self, body: Mapping[str, Any]) -> dict[str, Any]:
        """Validate and durably record one preference; 409 if already answered."""
        lid = self._answer_fields(body, "pairs", ("pair_id", "left", "right", "label"))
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
        lid = self._answer_fields(body, "ratings", ("traj_id", "rating"))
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
