"""HTTP over :class:`LabelApp`: byte ranges, the server and its request handler."""

from __future__ import annotations

import email.utils
import http.cookies
import json
import os
import re
import socket
import sys
import traceback
from collections.abc import Callable, Mapping
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

from common import net
from train.labelling.app import HTTPError, LabelApp, check_text
from train.labelling.invites import COOKIE, Invitee

PAGE_DIR = Path(__file__).with_name("page")
# URL -> (file in PAGE_DIR, content type). A fixed table, so no URL ever becomes a path.
STATIC_ROUTES: Mapping[str, tuple[str, str]] = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/static/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/static/style.css": ("style.css", "text/css; charset=utf-8"),
}
VIDEO_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,127}\.mp4")
MAX_BODY_BYTES = 16 * 1024
STREAM_CHUNK = 64 * 1024
CSP = ("default-src 'self'; script-src 'self'; style-src 'self'; media-src 'self'; "
       "img-src 'self' data:; connect-src 'self'; frame-ancestors 'none'; base-uri 'none'")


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
        check_text(body)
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
