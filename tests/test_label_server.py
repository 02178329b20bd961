"""API-level tests of the labelling server (train/labelling/), stdlib HTTP only.

Servers run in a thread on an ephemeral port over a tiny fake dataset (a manifest,
pairs.json and a few small mp4s made here), except the crash test, which SIGKILLs a
real ``python -m train.labelling`` process. The browser test reuses
:func:`make_fake_dataset`.
"""

from __future__ import annotations

import contextlib
import dataclasses
import http.client
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from common import io
from train import labelling as S
from train import labels as L

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- fixtures


def _frames(traj: dict[str, np.ndarray], height: int, width: int) -> np.ndarray:
    """A cartoon top view of one synthetic trajectory: floor, goal ring, robot, cup.

    Drawn from the trajectory's own cup, gripper and goal positions, so a pair's two
    videos differ the way the trajectories do (lifted, pushed, knocked over, idle).
    """
    yy, xx = np.mgrid[0:height, 0:width]

    def px(p: np.ndarray) -> tuple[float, float]:  # table metres -> (row, col)
        return (0.8 - p[0]) / 0.5 * height, (p[1] + 0.22) / 0.62 * width

    floor = np.full((height, width, 3), 205, np.uint8)
    floor[(yy // 16 + xx // 16) % 2 == 0] = 192
    gr, gc = px(traj["goal_pos"])
    ring = np.hypot(yy - gr, xx - gc)
    floor[(ring > height * 0.07) & (ring < height * 0.1)] = (40, 160, 70)
    base_r, base_c = height * 0.92, width * 0.08
    n = traj["cup_pos"].shape[0]
    out = np.empty((n, height, width, 3), np.uint8)
    for i in range(n):
        img = floor.copy()
        cr, cc = px(traj["cup_pos"][i])
        hr, hc = px(traj["gripper_pos"][i])
        for s in np.linspace(0, 1, 40):  # the arm: base to gripper
            r, c = base_r + s * (hr - base_r), base_c + s * (hc - base_c)
            img[(abs(yy - r) < 2) & (abs(xx - c) < 2)] = (90, 95, 105)
        img[(abs(yy - base_r) < 10) & (abs(xx - base_c) < 14)] = (45, 50, 60)
        radius = height * (0.055 + 0.5 * max(0.0, float(traj["cup_pos"][i, 2]) - 0.05))
        tilt = float(traj["cup_up"][i, 2])
        cup = ((yy - cr) / radius) ** 2 + ((xx - cc) / (radius * (2 - tilt))) ** 2 < 1
        img[cup] = (205, 45, 40) if tilt > 0.9 else (120, 40, 40)
        img[(abs(yy - hr) < 3) & (abs(xx - hc) < 5)] = (30, 30, 35)
        out[i] = img
    return out


def make_fake_dataset(root: Path, n_traj: int = 6, n_pairs: int = 4, n_frames: int = 12,
                      height: int = 96, width: int = 128, fps: int = 12) -> Path:
    """A real-format dataset (train.dataset's synthetic trajectories) plus small videos.

    Pairs are distinct (a, b) combinations of the ``n_traj`` trajectories in a fixed
    order (more pairs than the paper's disjoint pairing allows, for the concurrency
    tests). Only per-trajectory videos are made: the page never shows pair videos.
    """
    import imageio_ffmpeg
    import mediapy

    from train.dataset import Pair, save_dataset, save_pairs, synthetic_dataset

    mediapy.set_ffmpeg(imageio_ffmpeg.get_ffmpeg_exe())
    ds = synthetic_dataset(n=n_traj, horizon=n_frames - 1, name=root.name)
    save_dataset(ds, root)
    ids = ds.ids
    combos = [(a, b) for i, a in enumerate(ids) for b in ids[i + 1:]]
    assert n_pairs <= len(combos)
    save_pairs(root, [Pair(f"p{k:05d}", a, b) for k, (a, b) in enumerate(combos[:n_pairs])])
    (root / "videos").mkdir(exist_ok=True)
    for t in ids:
        mediapy.write_video(root / "videos" / f"{t}.mp4",
                            _frames(ds.trajectory(t), height, width), fps=fps)
    return root


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_fake_dataset(tmp_path_factory.mktemp("ds") / "fake", n_pairs=12)


@pytest.fixture
def store(tmp_path: Path) -> Path:
    return tmp_path / "store"


@contextlib.contextmanager
def running(dataset: Path, store: Path | None, mode: str = "pairs") -> Iterator[str]:
    """A server in a thread on an ephemeral port; yields its base URL (no trailing /)."""
    server = S.make_server(S.ServerConfig(dataset=str(dataset), store=str(store or ""),
                                          port=0, mode=mode))
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05},
                              daemon=True)
    thread.start()
    try:
        yield server.url.rstrip("/")
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)


def call(url: str, method: str = "GET", body: Any = None, raw: bytes | None = None,
         headers: dict[str, str] | None = None) -> tuple[int, Any, Any]:
    """(status, decoded JSON or bytes, headers) without raising on 4xx/5xx."""
    data = raw if raw is not None else (None if body is None else json.dumps(body).encode())
    hdrs = {"Content-Type": "application/json"} if data is not None else {}
    hdrs.update(headers or {})
    req = urllib.request.Request(url, data=data, method=method, headers=hdrs)
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            status, content, rh = resp.status, resp.read(), resp.headers
    except urllib.error.HTTPError as e:
        status, content, rh = e.code, e.read(), e.headers
    if (rh.get("Content-Type") or "").startswith("application/json"):
        return status, json.loads(content), rh
    return status, content, rh


def raw_get(base: str, path: str, headers: dict[str, str] | None = None
            ) -> tuple[int, bytes, http.client.HTTPResponse]:
    """GET a path byte-for-byte as given (urllib would not normalise, but be explicit)."""
    host, port = base.removeprefix("http://").split(":")
    conn = http.client.HTTPConnection(host, int(port), timeout=10)
    try:
        conn.putrequest("GET", path, skip_host="Host" in (headers or {}),
                        skip_accept_encoding=True)
        for k, v in (headers or {}).items():
            conn.putheader(k, v)
        conn.endheaders()
        resp = conn.getresponse()
        return resp.status, resp.read(), resp
    finally:
        conn.close()


def next_item(base: str, labeller: str, **params: str) -> dict[str, Any]:
    q = "&".join(f"{k}={v}" for k, v in {"labeller": labeller, **params}.items())
    status, data, _ = call(f"{base}/api/next?{q}")
    assert status == 200, data
    return data


def answer(base: str, labeller: str, label: str = "left", **override: Any) -> tuple[int, Any]:
    """Fetch the labeller's next pair and answer it (fields overridable)."""
    nxt = next_item(base, labeller)
    it = nxt["item"]
    body = {"labeller": labeller, "pair_id": it["pair_id"], "left": it["left"],
            "right": it["right"], "label": label, "shown_at": nxt["shown_at"],
            "shown_sig": nxt["shown_sig"], **override}
    status, data, _ = call(f"{base}/api/answer", "POST", body)
    return status, data


def pair_ids(dataset: Path) -> list[str]:
    return [p["pair_id"] for p in json.loads((dataset / "pairs.json").read_text())["pairs"]]


# ----------------------------------------------------------------------------- units


def test_parse_range() -> None:
    pr = S.parse_range
    assert pr(None, 100) is None
    assert pr("bytes=0-", 100) == (0, 99)
    assert pr("bytes=0-9", 100) == (0, 9)
    assert pr("bytes=90-200", 100) == (90, 99)
    assert pr("bytes=-10", 100) == (90, 99)
    assert pr("bytes=-500", 100) == (0, 99)
    for ignored in ("items=0-1", "bytes=0-1,5-6", "bytes=5-2", "bytes=x-", "bytes=-", "bytes"):
        assert pr(ignored, 100) is None, ignored
    for bad in ("bytes=100-", "bytes=-0", "bytes=500-600"):
        with pytest.raises(S.RangeNotSatisfiable):
            pr(bad, 100)


def test_sides_are_stable_and_mixed() -> None:
    pairs = [S.Pair(f"p{i:05d}", f"t{2 * i:05d}", f"t{2 * i + 1:05d}") for i in range(64)]
    first = [S.sides("human:alice", p) for p in pairs]
    assert first == [S.sides("human:alice", p) for p in pairs]  # same every time
    assert all(set(s) == {p.a, p.b} for s, p in zip(first, pairs, strict=True))
    swapped = sum(s[0] == p.b for s, p in zip(first, pairs, strict=True))
    assert 16 < swapped < 48  # randomised, not always a-left
    assert first != [S.sides("human:bob", p) for p in pairs]  # per labeller


# ----------------------------------------------------------------------------- API


def test_label_written_and_resumed_after_restart(dataset: Path, store: Path) -> None:
    ids = pair_ids(dataset)
    with running(dataset, store) as base:
        status, info, _ = call(f"{base}/api/info")
        assert status == 200 and info["mode"] == "pairs" and info["pairs"] == len(ids)
        bob_first = next_item(base, "bob")["item"]
        first = next_item(base, "alice")
        assert first["done"] == 0 and first["total"] == len(ids)
        assert first["item"]["pair_id"] == ids[0]
        assert first["item"]["left_video"] == f"/videos/{first['item']['left']}.mp4"
        assert answer(base, "alice", "left")[0] == 200
        status, data = answer(base, "alice", "tie")
        assert status == 200 and data["done"] == 2 and data["record"]["label"] == "tie"
    recs = L.read_labels(store / "labels" / "human_alice.jsonl")
    assert [r.pair_id for r in recs] == ids[:2]
    assert [r.label for r in recs] == ["left", "tie"]
    pairs = {p.pair_id: p for p in S.load_label_dataset(dataset).pairs}
    for r in recs:
        assert (r.left, r.right) == S.sides("human:alice", pairs[r.pair_id])
        assert r.labeller == "human:alice" and r.source == "human"
        assert r.shown_at is not None and io.parse_time(r.shown_at) <= io.parse_time(r.answered_at)
    # a new server over the same files resumes at the next unanswered pair
    with running(dataset, store) as base:
        nxt = next_item(base, "alice")
        assert nxt["done"] == 2 and nxt["item"]["pair_id"] == ids[2]
        assert next_item(base, "bob")["item"] == bob_first  # same pair, same sides


def test_bad_requests_are_refused_and_write_nothing(dataset: Path, store: Path) -> None:
    with running(dataset, store) as base:
        nxt = next_item(base, "carol")
        it = nxt["item"]
        good = {"labeller": "carol", "pair_id": it["pair_id"], "left": it["left"],
                "right": it["right"], "label": "right", "shown_at": nxt["shown_at"],
                "shown_sig": nxt["shown_sig"]}
        url = f"{base}/api/answer"
        cases: list[tuple[int, str, dict[str, Any]]] = [
            (404, "unknown pair id", {**good, "pair_id": "p99999"}),
            (400, "pair_id must be a string", {**good, "pair_id": 3}),
            (400, "label must be one of", {**good, "label": "better"}),
            (400, "missing field(s): label", {k: v for k, v in good.items() if k != "label"}),
            (400, "unknown field(s): colour", {**good, "colour": "red"}),
            (400, "left/right", {**good, "left": it["right"], "right": it["left"]}),
            (400, "labeller id must be", {**good, "labeller": "../../etc"}),
            (400, "labeller id must be", {**good, "labeller": ""}),
            (400, "shown_at", {**good, "shown_at": "yesterday"}),
            (400, "revise must be", {**good, "revise": "yes"}),
        ]
        for status, needle, body in cases:
            got, data, _ = call(url, "POST", body)
            assert got == status, (body, data)
            assert needle in data["error"] and data["status"] == status, data
        raw_cases = [
            (400, "not valid JSON", b"{not json", {}),
            (400, "must be a JSON object", b"[1, 2]", {}),
            (415, "Content-Type must be application/json", json.dumps(good).encode(),
             {"Content-Type": "text/plain"}),
            (413, "limit", b"{" + b" " * (S.MAX_BODY_BYTES + 10) + b"}", {}),
        ]
        for status, needle, raw, hdrs in raw_cases:
            got, data, _ = call(url, "POST", raw=raw, headers=hdrs)
            assert got == status and needle in data["error"], data
        assert call(f"{base}/api/next")[0] == 400  # no labeller
        assert call(f"{base}/api/next?labeller=a%20b")[0] == 400
        assert call(f"{base}/api/next?labeller=ok&mode=other")[0] == 400
        assert call(f"{base}/api/next?labeller=ok&bogus=1")[0] == 400
        assert call(f"{base}/api/next?labeller=ok&after=p99999")[0] == 404
        assert call(f"{base}/api/answer")[0] == 405
        assert call(f"{base}/api/next?labeller=ok", "POST", {})[0] == 405
        status, data, hdrs = call(f"{base}/api/answer", "PUT", good)
        assert status == 405 and hdrs["Allow"]
        assert call(f"{base}/no/such/page")[0] == 404
        assert call(f"{base}/api/nothing", "POST", {})[0] == 404
        # a foreign Host header (DNS rebinding) is refused while bound to loopback
        assert raw_get(base, "/api/info", {"Host": "evil.example:80"})[0] == 403
        assert not (store / "labels" / "human_carol.jsonl").exists()
        # the valid answer is accepted once; a repeat is a 409 unless it says revise
        assert call(url, "POST", good)[0] == 200
        status, data, _ = call(url, "POST", good)
        assert status == 409 and "already answered" in data["error"] and data["done"] == 1
        status, data, _ = call(url, "POST", {**good, "label": "tie", "revise": True})
        assert status == 200 and data["done"] == 1
    recs = L.read_labels(store / "labels" / "human_carol.jsonl")
    assert [r.label for r in recs] == ["right", "tie"]
    assert [r.label for r in L.latest_per_pair(recs)] == ["tie"]


def test_malformed_input_is_a_4xx_in_json(dataset: Path, store: Path,
                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """What fuzzing found: each is a 4xx with a JSON message (no 500, no trace), and
    nothing is stored."""
    monkeypatch.setattr(S.LabelRequestHandler, "timeout", 1.0)
    with running(dataset, store) as base:
        url = f"{base}/api/answer"
        nested = b'{"labeller": ' + b"[" * 5000 + b"]" * 5000 + b"}"
        for raw, needle in ((nested, "nested too deeply"),
                            (b'{"labeller": "\\ud800x"}', "lone surrogate")):
            status, data, _ = call(url, "POST", raw=raw)
            assert status == 400 and needle in data["error"], data
        status, data, _ = raw_get(base, "/videos/" + "a" * 5000 + ".mp4")
        assert status == 403 and b"not a video file name" in data
        status, body, resp = raw_get(base, "/videos/t00001.mp4",
                                     {"Range": "bytes=" + "9" * 5000 + "-"})
        assert status == 200 and len(body) == (dataset / "videos" / "t00001.mp4").stat().st_size
        host, port = base.removeprefix("http://").split(":")
        for request, want in ((b"FOO /api/info HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 405),
                              (b"GARBAGE\r\n\r\n", 400)):
            with socket.create_connection((host, int(port)), timeout=5) as sock:
                sock.sendall(request)
                chunks = []
                while chunk := sock.recv(65536):  # the server closes after an error
                    chunks.append(chunk)
                reply = b"".join(chunks).decode("utf-8", "replace")
            head, _, body_text = reply.partition("\r\n\r\n")
            assert head.split()[1] == str(want), reply
            assert "application/json" in head and json.loads(body_text)["status"] == want
            if want == 405:
                assert "Allow: GET, HEAD, POST" in head
        # a body that never arrives: the connection is dropped after the read timeout
        with socket.create_connection((host, int(port)), timeout=10) as sock:
            sock.sendall(b"POST /api/answer HTTP/1.1\r\nHost: 127.0.0.1\r\n"
                         b"Content-Type: application/json\r\nContent-Length: 100\r\n\r\n{")
            t0 = time.monotonic()
            assert sock.recv(65536) == b""  # closed, not answered
            assert time.monotonic() - t0 < 8
        assert call(f"{base}/api/info")[0] == 200  # and the server goes on
        # the record's shown_at is the server's clock: one the page altered is not kept
        nxt = next_item(base, "erin")
        it = nxt["item"]
        body = {"labeller": "erin", "pair_id": it["pair_id"], "left": it["left"],
                "right": it["right"], "label": "left", "shown_at": "2001-01-01T00:00:00.000Z",
                "shown_sig": nxt["shown_sig"]}
        status, data, _ = call(url, "POST", body)
        assert status == 200 and data["record"]["shown_at"] is None
        body = {**body, "shown_at": nxt["shown_at"], "label": "tie", "revise": True}
        status, data, _ = call(url, "POST", body)
        assert status == 200 and data["record"]["shown_at"] == nxt["shown_at"]
        # a pairs server takes no ratings
        status, data, _ = call(f"{base}/api/rating", "POST", {
            "labeller": "erin", "traj_id": "t00000", "rating": 3, "shown_at": None})
        assert status == 409 and "--mode=ratings" in data["error"]
    assert [r.labeller for r in L.read_records(store / "labels")] == ["human:erin"] * 2
    assert not (store / "ratings").exists()


def test_a_burst_of_answers_is_served_and_other_loopback_hosts_work(
        dataset: Path, store: Path) -> None:
    """200 labellers answering at once all get through (a listen backlog of 5 reset
    most of them); a server bound to 127.0.0.2 accepts its own Host name."""
    with running(dataset, store) as base:
        pair = json.loads((dataset / "pairs.json").read_text())["pairs"][0]
        results: list[int] = []

        def one(i: int) -> None:
            lid = f"crowd{i:03d}"
            left, right = S.sides(f"human:{lid}", S.load_label_dataset(dataset).pair(
                pair["pair_id"]))
            try:
                status, _, _ = call(f"{base}/api/answer", "POST", {
                    "labeller": lid, "pair_id": pair["pair_id"], "left": left,
                    "right": right, "label": "left", "shown_at": None})
            except OSError as e:  # a reset connection
                status = -1
                print(e)
            results.append(status)

        threads = [threading.Thread(target=one, args=(i,)) for i in range(200)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert results.count(200) == 200, sorted(set(results))
    server = S.make_server(S.ServerConfig(dataset=str(dataset), store=str(store),
                                          host="127.0.0.2", port=0))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        status, _, _ = call(f"{server.url.rstrip('/')}/api/info")
        assert status == 200
    finally:
        server.shutdown()
        server.server_close()


def test_paths_outside_the_dataset_are_refused(dataset: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    secret = tmp_path / "secret.mp4"
    secret.write_bytes(b"SECRET-BYTES")
    (ds / "videos" / "t99999.mp4").symlink_to(secret)  # a link in videos/ pointing out
    with running(ds, tmp_path / "store") as base:
        refused = [
            "/videos/../manifest.json", "/videos/..%2fmanifest.json",
            "/videos/%2e%2e/%2e%2e/secret.mp4", "/videos/..%2f..%2fsecret.mp4",
            "/videos/t00000.mp4%00.txt", "/videos/sub/t00000.mp4", "/videos/.hidden.mp4",
            "/videos/t99999.mp4", "/videos/%2fetc%2fpasswd", "/videos/manifest.json",
        ]
        for path in refused:
            status, body, _ = raw_get(base, path)
            assert status == 403, (path, status)
            assert b"SECRET" not in body and b"format_version" not in body
        for path in ("/../../etc/passwd", "/static/../http.py", "/etc/passwd",
                     "//etc/passwd", "/static/app.js/../../../pairs.json", "/manifest.json"):
            status, body, _ = raw_get(base, path)
            assert status == 404, (path, status)
            assert b"root:" not in body and b"SECRET" not in body
        assert raw_get(base, "/videos/t12345.mp4")[0] == 404


def test_videos_served_with_ranges(dataset: Path, store: Path) -> None:
    data = (dataset / "videos" / "t00001.mp4").read_bytes()
    size = len(data)
    with running(dataset, store) as base:
        url = "/videos/t00001.mp4"
        status, body, resp = raw_get(base, url)
        assert status == 200 and body == data and resp.getheader("Accept-Ranges") == "bytes"
        assert resp.getheader("Content-Type") == "video/mp4"
        etag = resp.getheader("ETag")
        status, body, resp = raw_get(base, url, {"Range": "bytes=0-9"})
        assert status == 206 and body == data[:10]
        assert resp.getheader("Content-Range") == f"bytes 0-9/{size}"
        status, body, _ = raw_get(base, url, {"Range": "bytes=100-"})
        assert status == 206 and body == data[100:]
        status, body, _ = raw_get(base, url, {"Range": "bytes=-16"})
        assert status == 206 and body == data[-16:]
        status, body, resp = raw_get(base, url, {"Range": f"bytes={size}-"})
        assert status == 416 and resp.getheader("Content-Range") == f"bytes */{size}"
        status, body, _ = raw_get(base, url, {"Range": "bytes=0-1,4-5"})
        assert status == 200 and body == data  # several ranges: whole file, as allowed
        status, body, _ = raw_get(base, url, {"Range": "bytes=0-9", "If-Range": '"stale"'})
        assert status == 200 and body == data  # changed since the client's copy: all of it
        status, body, _ = raw_get(base, url, {"Range": "bytes=0-9", "If-Range": etag})
        assert status == 206 and body == data[:10]
        status, body, _ = call(f"{base}{url}", "HEAD")
        assert status == 200 and body == b""
        status, page, _ = call(f"{base}/")
        assert status == 200 and b"/static/app.js" in page


def test_two_labellers_at_once(dataset: Path, store: Path) -> None:
    ids = pair_ids(dataset)
    errors: list[BaseException] = []
    barrier = threading.Barrier(3)

    def label_all(who: str) -> None:
        try:
            barrier.wait()
            for _ in ids:
                status, data = answer(f"{base}", who, "left" if who == "alice" else "right")
                assert status == 200, data
        except BaseException as e:  # surface in the main thread
            errors.append(e)

    with running(dataset, store) as base:
        threads = [threading.Thread(target=label_all, args=(w,)) for w in ("alice", "bob")]
        for t in threads:
            t.start()
        # meanwhile, two tabs of one labeller race for the same pair: exactly one wins
        nxt = next_item(base, "carol")
        it = nxt["item"]
        body = {"labeller": "carol", "pair_id": it["pair_id"], "left": it["left"],
                "right": it["right"], "label": "tie", "shown_at": nxt["shown_at"],
                "shown_sig": nxt["shown_sig"]}
        results: list[int] = []
        racers = [threading.Thread(target=lambda: results.append(
            call(f"{base}/api/answer", "POST", body)[0])) for _ in range(2)]
        barrier.wait()
        for t in racers:
            t.start()
        for t in [*threads, *racers]:
            t.join(30)
        assert not errors, errors
        assert sorted(results) == [200, 409]
        assert next_item(base, "alice")["item"] is None
    for who, label in (("alice", "left"), ("bob", "right")):
        recs = L.read_labels(store / "labels" / f"human_{who}.jsonl")
        assert [r.pair_id for r in recs] == ids
        assert {r.labeller for r in recs} == {f"human:{who}"} and {r.label for r in recs} == {label}
    assert len(L.read_labels(store / "labels" / "human_carol.jsonl")) == 1
    assert len(L.read_labels(store / "labels")) == 2 * len(ids) + 1


def test_ratings_mode(dataset: Path, store: Path) -> None:
    with running(dataset, store, mode="ratings") as base:
        nxt = next_item(base, "dave")
        assert nxt["mode"] == "ratings" and nxt["total"] == 6 and nxt["item"]["traj_id"] == "t00000"
        url = f"{base}/api/rating"
        body = {"labeller": "dave", "traj_id": "t00000", "rating": 4, "shown_at": nxt["shown_at"],
                "shown_sig": nxt["shown_sig"]}
        for bad, needle in ((0, "rating must be"), (6, "rating must be"), ("3", "rating must be"),
                            (True, "rating must be"), (2.0, "rating must be")):
            status, data, _ = call(url, "POST", {**body, "rating": bad})
            assert status == 400 and needle in data["error"], bad
        assert call(url, "POST", {**body, "traj_id": "t77777"})[0] == 404
        assert call(url, "POST", body)[0] == 200
        assert call(url, "POST", body)[0] == 409
        assert next_item(base, "dave")["item"]["traj_id"] == "t00001"
        # "later" asks for the next one after the current, wrapping round, unanswered only
        assert next_item(base, "dave", after="t00001")["item"]["traj_id"] == "t00002"
        assert next_item(base, "dave", after="t00005")["item"]["traj_id"] == "t00001"
        # item= shows one item again with the current answer (the page's undo)
        again = next_item(base, "dave", item="t00000")
        assert again["item"]["traj_id"] == "t00000" and again["item"]["answer"] == 4
        assert next_item(base, "dave")["item"]["answer"] is None
        assert call(f"{base}/api/next?labeller=dave&item=t00000&after=t00001")[0] == 400
        assert call(f"{base}/api/next?labeller=dave&item=t99999")[0] == 404
        # a server collects what it was started for: no pairs from a ratings server
        status, data, _ = call(f"{base}/api/next?labeller=dave&mode=pairs")
        assert status == 409 and "--mode=pairs" in data["error"]
    rs = L.read_ratings(store / "ratings" / "human_dave.jsonl")
    assert [(r.traj_id, r.rating, r.labeller) for r in rs] == [("t00000", 4, "human:dave")]


def test_torn_last_line_is_moved_aside(dataset: Path, store: Path) -> None:
    ids = pair_ids(dataset)
    with running(dataset, store) as base:
        assert answer(base, "erin")[0] == 200
    path = store / "labels" / "human_erin.jsonl"
    with open(path, "ab") as f:
        f.write(b'{"format_version": 1, "kind": "prefer')  # a write cut off by a power cut
    with running(dataset, store) as base:
        assert next_item(base, "erin")["item"]["pair_id"] == ids[1]
        assert answer(base, "erin")[0] == 200
    assert [r.pair_id for r in L.read_labels(path)] == ids[:2]
    (aside,) = path.parent.glob("human_erin.jsonl.torn-*")
    assert aside.read_bytes().startswith(b'{"format_version"')


def test_corrupt_store_refused_at_start(dataset: Path, store: Path) -> None:
    (store / "labels").mkdir(parents=True)
    (store / "labels" / "human_frank.jsonl").write_text('{"kind": "preference"}\n')
    with pytest.raises(L.LabelFormatError, match=r"human_frank.jsonl:1"):
        S.make_server(S.ServerConfig(dataset=str(dataset), store=str(store), port=0))


def test_bad_datasets_refused(dataset: Path, tmp_path: Path) -> None:
    with pytest.raises(S.DatasetError, match="no such dataset"):
        S.load_label_dataset(tmp_path / "nope")
    with pytest.raises(S.DatasetError, match="manifest.json: missing"):
        S.load_label_dataset(tmp_path)
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    (ds / "videos" / "t00003.mp4").unlink()
    with pytest.raises(S.DatasetError, match=r"videos missing \(t00003.mp4\)"):
        S.load_label_dataset(ds, "pairs")
    S.load_label_dataset(ds, None)  # export needs no videos
    (ds / "pairs.json").write_text('{"format_version": 1, "pairs": [{"pair_id": "x"}]}')
    with pytest.raises(S.DatasetError, match="pair #0"):
        S.load_label_dataset(ds, None)
    (ds / "pairs.json").write_text("{")
    with pytest.raises(S.DatasetError, match="not valid JSON"):
        S.load_label_dataset(ds, None)


def test_export_merges_people_in_the_shared_format(dataset: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    ids = pair_ids(ds)
    # the simulated raters' labels/: people's answers never go there by default
    sim = L.PreferenceLabel(pair_id=ids[0], left="t00000", right="t00001", label="left",
                            labeller="sim:r00", source="sim", answered_at=io.iso_ms())
    L.append_records(ds / "labels" / "sim_r00.jsonl", [sim])
    with running(ds, None) as base:  # default store: <dataset>/people
        for who in ("gina", "hal"):
            for label in ("left", "skip", "right"):
                assert answer(base, who, label)[0] == 200
        body = {"labeller": "gina", "pair_id": ids[0], "label": "tie", "revise": True,
                "shown_at": None,
                **dict(zip(("left", "right"), S.sides("human:gina", S.Pair(
                    ids[0], "t00000", "t00001")), strict=True))}
        assert call(f"{base}/api/answer", "POST", body)[0] == 200
    with running(ds, None, mode="ratings") as base:  # ratings: a server of their own
        rbody = {"labeller": "gina", "traj_id": "t00002", "rating": 5, "shown_at": None}
        assert call(f"{base}/api/rating", "POST", rbody)[0] == 200
    assert len(L.read_labels(ds / "labels")) == 1  # the simulated rater's alone
    assert len(L.read_labels(ds / "people" / "labels")) == 7
    out, rout = tmp_path / "out" / "human.jsonl", tmp_path / "out" / "human_ratings.jsonl"
    assert S.main(["export", f"--dataset={ds}", f"--out={out}", f"--ratings_out={rout}"]) == 0
    got = L.read_labels(out)
    assert len(got) == 6 and {g.source for g in got} == {"human"}
    gina = [g for g in got if g.labeller == "human:gina"]
    assert [(g.pair_id, g.label) for g in gina] == [(ids[1], "skip"), (ids[2], "right"),
                                                    (ids[0], "tie")]
    assert [(r.traj_id, r.rating) for r in L.read_ratings(rout)] == [("t00002", 5)]
    every = tmp_path / "every.jsonl"
    assert S.main(["export", f"--dataset={ds}", f"--out={every}", "--all_answers=true"]) == 0
    assert len(L.read_labels(every)) == 7
    # writing the merge into labels/ would count every answer twice: refused
    assert S.main(["export", f"--dataset={ds}", f"--out={ds / 'labels' / 'all.jsonl'}"]) == 2
    assert S.main(["export", f"--dataset={ds}"]) == 2
    assert S.main(["export", f"--dataset={ds}", f"--out={every}", "--colour=red"]) == 2


def _start_process(dataset: Path, port: int = 0, extra: Sequence[str] = ()
                   ) -> tuple[subprocess.Popen[str], str]:
    """Start ``python -m train.labelling`` and return it with the URL it printed."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "train.labelling", f"--dataset={dataset}", f"--port={port}",
         *extra],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    deadline = time.monotonic() + 30
    lines = []
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        m = re.search(r"open (http://\S+?)/? ", line)
        if m:
            return proc, m.group(1).rstrip("/")
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f"server did not start: {''.join(lines)}")


def test_sigkill_loses_nothing_and_resumes(dataset: Path, tmp_path: Path) -> None:
    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    ids = pair_ids(ds)
    proc, base = _start_process(ds)
    try:
        acked = [answer(base, "ivy", lab)[1]["record"] for lab in ("left", "right", "tie")]
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    port = int(base.rsplit(":", 1)[1])
    proc, base = _start_process(ds, port)  # the same port, right after the kill
    try:
        nxt = next_item(base, "ivy")
        assert nxt["done"] == 3 and nxt["item"]["pair_id"] == ids[3]
    finally:
        proc.terminate()
        proc.wait(10)
    on_disk = [r.to_json() for r in L.read_labels(
        ds / "people" / "labels" / "human_ivy.jsonl")]
    assert on_disk == acked


def test_command_line_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert S.main([]) == 2
    assert "--dataset" in capsys.readouterr().err
    assert S.main([f"--dataset={tmp_path / 'none'}"]) == 2
    assert "no such dataset" in capsys.readouterr().err
    assert S.main(["--dataset=x", "--mode=triples"]) == 2
    assert "--mode" in capsys.readouterr().err
    assert S.main(["--dataset=x", "--colour=red"]) == 2
    assert "unknown option --colour" in capsys.readouterr().err


# ----------------------------------------------------------------------------- a crowd


def test_invites_let_each_labeller_see_only_their_own(dataset: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    from train.labelling.invites import COOKIE, InviteBook

    store = tmp_path / "store"
    assert S.main(["invite", f"--store={store}", "--labeller=ann",
                   "--url=https://labels.example.org/"]) == 0
    link = re.search(r"https://labels\.example\.org/\?invite=(\S+)", capsys.readouterr().out)
    assert link, "the invite command prints the link"
    t_ann = link.group(1)
    assert t_ann not in (store / "invites.json").read_text()  # only its hash is kept
    book = InviteBook(store)
    t_bob, t_boss = book.create("bob"), book.create("boss", admin=True)
    as_ = lambda t: {"Cookie": f"{COOKIE}={t}"}  # noqa: E731
    with running(dataset, store) as base:
        assert call(f"{base}/api/info")[0] == 401
        assert call(f"{base}/videos/t00000.mp4")[0] == 401
        assert raw_get(base, "/")[0] == 200  # the page itself holds no data
        assert raw_get(base, "/?invite=not-a-token")[0] == 401
        status, _, resp = raw_get(base, f"/?invite={t_ann}")
        cookie = resp.getheader("Set-Cookie") or ""
        assert status == 303 and resp.getheader("Location") == "/"
        assert f"{COOKIE}={t_ann}" in cookie and "HttpOnly" in cookie and "SameSite=Strict" \
            in cookie
        status, info, _ = call(f"{base}/api/info", headers=as_(t_ann))
        assert status == 200 and info["labeller"] == "ann"
        assert call(f"{base}/api/next?labeller=bob", headers=as_(t_ann))[0] == 403
        nxt = call(f"{base}/api/next?labeller=ann", headers=as_(t_ann))[1]
        it = nxt["item"]
        body = {"labeller": "ann", "pair_id": it["pair_id"], "left": it["left"],
                "right": it["right"], "label": "left", "shown_at": nxt["shown_at"],
                "shown_sig": nxt["shown_sig"]}
        assert call(f"{base}/api/answer", "POST", body, headers=as_(t_bob))[0] == 403
        assert call(f"{base}/api/answer", "POST", body)[0] == 401
        assert call(f"{base}/api/answer", "POST", body, headers=as_(t_ann))[0] == 200
        assert call(f"{base}/api/answer", "POST", {**body, "revise": True, "label": "tie"},
                    headers={**as_(t_ann), "Origin": "https://evil.example"})[0] == 403
        bob = call(f"{base}/api/next?labeller=bob", headers=as_(t_bob))[1]
        assert bob["done"] == 0 and bob["item"]["answer"] is None  # ann's answer is hers
        assert call(f"{base}/videos/t00000.mp4", headers=as_(t_bob))[0] == 200
        assert call(f"{base}/api/admin", headers=as_(t_ann))[0] == 403
        status, prog, _ = call(f"{base}/api/admin", headers=as_(t_boss))
        assert status == 200
        assert {r["labeller"]: r["done"] for r in prog["labellers"]} == {"ann": 1, "bob": 0}
        assert "answer" not in json.dumps(prog)  # counts, never answers
        assert S.main(["revoke", f"--store={store}", "--labeller=ann"]) == 0
        assert call(f"{base}/api/info", headers=as_(t_ann))[0] == 401  # at once, no restart
    assert S.main(["revoke", f"--store={store}", "--labeller=nobody"]) == 2


def test_a_network_address_needs_invites_and_a_public_url(dataset: Path, tmp_path: Path
                                                           ) -> None:
    from train.labelling.invites import InviteBook

    store = tmp_path / "store"
    cfg = S.ServerConfig(dataset=str(dataset), store=str(store), host="0.0.0.0", port=0)
    with pytest.raises(S.ConfigError, match="without invites"):
        S.make_server(cfg)
    InviteBook(store).create("ann")
    with pytest.raises(S.ConfigError, match="--public_url"):
        S.make_server(cfg)
    server = S.make_server(dataclasses.replace(cfg, public_url="https://labels.example.org/"))
    try:
        assert server.url == "https://labels.example.org/"
        assert server.local_names == {"0.0.0.0", "[0.0.0.0]", "labels.example.org"}
    finally:
        server.server_close()


def test_tls_from_a_certificate_file(dataset: Path, tmp_path: Path) -> None:
    import ssl

    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1",
                    "-subj", "/CN=localhost", "-keyout", str(key), "-out", str(cert)],
                   check=True, capture_output=True)
    server = S.make_server(S.ServerConfig(dataset=str(dataset), store=str(tmp_path / "s"),
                                          port=0, tls_cert=str(cert), tls_key=str(key)))
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        assert server.url.startswith("https://")
        ctx = ssl.create_default_context(cafile=str(cert))
        ctx.check_hostname = False
        with urllib.request.urlopen(f"{server.url}api/info", context=ctx, timeout=10) as r:
            assert r.status == 200 and json.loads(r.read())["mode"] == "pairs"
    finally:
        server.shutdown()
        server.server_close()


def test_gold_items_find_and_drop_a_careless_labeller(dataset: Path, tmp_path: Path,
                                                      capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    """An expert's answers become gold; a labeller who contradicts them is named in the
    quality report and left out of the export, one who agrees is kept."""
    from train.labelling import quality as Q

    ds = tmp_path / "ds"
    shutil.copytree(dataset, ds)
    pairs = [S.Pair(p["pair_id"], p["a"], p["b"])
             for p in json.loads((ds / "pairs.json").read_text())["pairs"]]
    now = io.iso_ms()

    def labels(who: str, pick_a: Sequence[bool]) -> list[L.PreferenceLabel]:
        return [L.PreferenceLabel(pair_id=p.pair_id, left=p.a, right=p.b,
                                  label="left" if a else "right", labeller=who,
                                  source="human", answered_at=now)
                for p, a in zip(pairs, pick_a, strict=False)]

    expert = tmp_path / "expert.jsonl"
    L.append_records(expert, labels("human:expert", [True] * 4))
    assert S.main(["gold", f"--dataset={ds}", f"--from_labels={expert}"]) == 0
    assert Q.load_gold(ds)["pairs"] == {p.pair_id: p.a for p in pairs[:4]}
    people = ds / "people" / "labels"
    L.append_records(people / "human_good.jsonl", labels("human:good", [True] * 6))
    L.append_records(people / "human_bad.jsonl", labels("human:bad", [False] * 6))
    (ds / "gold.json").write_text(json.dumps({**json.loads((ds / "gold.json").read_text()),
                                              "ratings": {"t00000": [1, 2]}}))
    out = tmp_path / "out" / "human.jsonl"
    assert S.main(["export", f"--dataset={ds}", f"--out={out}"]) == 0
    printed = capsys.readouterr().out
    assert "left out human:bad: agreed with 0 of 4 gold pairs" in printed
    assert {r.labeller for r in L.read_labels(out)} == {"human:good"}
    report = json.loads(out.with_suffix(".quality.json").read_text())
    good, bad = report["labellers"]["human:good"], report["labellers"]["human:bad"]
    assert good["gold_pairs_agreement"] == 1.0 and bad["gold_pairs_agreement"] == 0.0
    # on the two non-gold pairs each has one other labeller, who answered the other way
    assert good["peer_pairs"] == 2 and good["peer_agreement"] == 0.0
    assert list(report["dropped"]) == ["human:bad"]
    # the rule is documented and can be switched off; people's own files are untouched
    assert S.main(["export", f"--dataset={ds}", f"--out={out}", "--drop_careless=false"]) == 0
    assert {r.labeller for r in L.read_labels(out)} == {"human:good", "human:bad"}
    assert len(L.read_labels(people / "human_bad.jsonl")) == 6
