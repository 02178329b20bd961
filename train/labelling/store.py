"""People's answers on disk: one append-only JSON-lines file per labeller."""

from __future__ import annotations

import fcntl
import json
import os
import secrets
import threading
from collections.abc import Callable
from pathlib import Path

from common import io
from train import labels as L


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


PEOPLE_DIR = "people"  # the default store, inside the dataset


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
