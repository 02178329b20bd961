"""Invite links for remote labellers: one secret token per person, stored hashed.

``<store>/invites.json`` holds, per labeller id, the SHA-256 of their token (never the
token itself), when it was made and whether it was revoked; ``admin`` entries see the
progress page.  A server over a store with invites requires one: the link
``<url>?invite=<token>`` sets a cookie, and every API call and video is then answered
for that labeller only (they read and revise their own answers, nobody else's).

    python -m train.labelling invite --store=DIR --labeller=ID [--admin=true] [--url=URL]
    python -m train.labelling revoke --store=DIR --labeller=ID
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import hmac
import json
import secrets
import threading
from pathlib import Path
from typing import Any

from common import io
from common.cli import ConfigError

INVITES_FILE = "invites.json"
COOKIE = "label_invite"


def _digest(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


@dataclasses.dataclass(frozen=True)
class Invitee:
    labeller: str
    admin: bool


class InviteBook:
    """The invites of one store (re-read when the file changes: revoking takes effect
    on the next request, without a restart)."""

    def __init__(self, store_root: str | Path) -> None:
        self.path = Path(store_root) / INVITES_FILE
        self._lock = threading.Lock()
        self._cache: tuple[tuple[int, int], dict[str, Any]] | None = None

    def exists(self) -> bool:
        return self.path.is_file()

    def _load(self) -> dict[str, Any]:
        try:
            st = self.path.stat()
        except FileNotFoundError:
            return {"invites": {}}
        key = (st.st_size, st.st_mtime_ns)
        with self._lock:
            if self._cache is not None and self._cache[0] == key:
                return self._cache[1]
        try:
            data = json.loads(self.path.read_text())
            if not isinstance(data.get("invites"), dict):
                raise ValueError("no 'invites' object")
        except ValueError as e:
            raise ConfigError(f"{self.path} is not an invite file ({e})") from None
        with self._lock:
            self._cache = (key, data)
        return data

    def create(self, labeller: str, admin: bool = False) -> str:
        """A new token for ``labeller`` (replacing any earlier one); returned once."""
        token = secrets.token_urlsafe(24)
        data = copy.deepcopy(self._load())
        data["invites"][labeller] = {"sha256": _digest(token), "admin": bool(admin),
                                     "created_at": io.iso_ms(), "revoked_at": None}
        io.write_json(self.path, data)
        return token

    def revoke(self, labeller: str) -> None:
        data = copy.deepcopy(self._load())
        entry = data["invites"].get(labeller)
        if entry is None:
            raise ConfigError(f"no invite for {labeller!r} in {self.path}")
        entry["revoked_at"] = io.iso_ms()
        io.write_json(self.path, data)

    def lookup(self, token: str | None) -> Invitee | None:
        """Who ``token`` belongs to (None: unknown or revoked)."""
        if not token:
            return None
        digest = _digest(token)
        for labeller, entry in self._load()["invites"].items():
            if hmac.compare_digest(entry.get("sha256", ""), digest):
                if entry.get("revoked_at"):
                    return None
                return Invitee(labeller, bool(entry.get("admin")))
        return None

    def labellers(self) -> list[str]:
        return sorted(k for k, v in self._load()["invites"].items()
                      if not v.get("admin") and not v.get("revoked_at"))


@dataclasses.dataclass(frozen=True)
class InviteConfig:
    """Command line of ``invite`` and ``revoke``."""

    store: str = ""  # the labelling store: <dataset>/people, or the server's --store
    labeller: str = ""
    admin: bool = False  # an admin sees everyone's progress (not their answers)
    url: str = "http://127.0.0.1:8765/"  # the address labellers open


def invite_link(url: str, token: str) -> str:
    return f"{url.rstrip('/')}/?invite={token}"
