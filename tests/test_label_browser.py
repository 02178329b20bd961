"""The labelling page end to end in a real headless browser.

Debian's chromium (``/usr/bin/chromium``, installed by tests/browser_deps.sh) driven by
playwright's sync API; ``playwright install`` is never needed. The server is a real
``python -m train.labelling`` process, so a SIGKILL is a real crash.

The test skips, saying why, only where chromium or playwright is missing and cannot be
installed; with ``CI`` set (or ``LABEL_BROWSER_REQUIRED=1``) a missing browser fails.
``LABEL_SCREENSHOT=docs/media/labelling_page.png`` also saves the page's screenshot there.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.test_label_server import _start_process, make_fake_dataset
from train import labelling as S
from train import labels as L

LAUNCH_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--autoplay-policy=no-user-gesture-required", "--mute-audio",
]
TIMEOUT_MS = 20_000  # generous: two CPU cores are shared with other work


def _missing(reason: str) -> None:
    if os.environ.get("CI") or os.environ.get("LABEL_BROWSER_REQUIRED") == "1":
        pytest.fail(f"{reason} (required here because CI / LABEL_BROWSER_REQUIRED is set)")
    pytest.skip(reason)


def _chromium_path() -> str:
    for cand in (os.environ.get("CHROMIUM"), "/usr/bin/chromium", shutil.which("chromium"),
                 shutil.which("chromium-browser")):
        if cand and os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    _missing("Debian's chromium is not installed and could not be (run `bash "
             "tests/browser_deps.sh` as root, i.e. apt-get install chromium)")
    raise AssertionError("unreachable")


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        _missing("the playwright package is not installed (pip install -e '.[web]')")
    exe = _chromium_path()
    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=exe, headless=True, args=LAUNCH_ARGS)
        try:
            yield b
        finally:
            b.close()


class Page:
    """A page plus the uncaught JavaScript errors it raised (there must be none)."""

    def __init__(self, browser: Any, base: str) -> None:
        self.context = browser.new_context(viewport={"width": 1040, "height": 700})
        self.context.set_default_timeout(TIMEOUT_MS)
        self.page = self.context.new_page()
        self.errors: list[str] = []
        self.page.on("pageerror", lambda e: self.errors.append(str(e)))
        self.page.goto(f"{base}/")

    def login(self, labeller: str) -> None:
        from playwright.sync_api import expect

        expect(self.page.locator("#login")).to_be_visible()
        self.page.fill("#labeller-input", labeller)
        self.page.keyboard.press("Enter")
        expect(self.page.locator("#labeller-name")).to_have_text(labeller)

    def expect_pair(self, pair_id: str, done: int, total: int) -> dict[str, str]:
        """Wait until ``pair_id`` is shown with this progress; return the shown sides."""
        from playwright.sync_api import expect

        expect(self.page.locator("#pairs-view")).to_have_attribute("data-pair-id", pair_id)
        expect(self.page.locator("#progress-text")).to_have_text(f"{done} / {total} done")
        srcs = self.page.evaluate(
            "() => ['video-left', 'video-right'].map(id => document.getElementById(id).src)")
        return {"left": Path(srcs[0]).stem, "right": Path(srcs[1]).stem}

    def wait_playing(self) -> None:
        self.page.wait_for_function(
            "() => [...document.querySelectorAll('video')].filter(v => v.src)"
            ".every(v => !v.paused && v.currentTime > 0.1)")

    def close(self) -> None:
        assert not self.errors, self.errors
        self.context.close()


def _kill(proc: subprocess.Popen[str]) -> None:
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(10)


def _stop(proc: subprocess.Popen[str]) -> None:
    if proc.poll() is None:
        proc.terminate()
        proc.wait(10)


def _labels(ds: Path, who: str) -> list[L.PreferenceLabel]:
    path = ds / "people" / "labels" / f"human_{who}.jsonl"
    return L.read_labels(path) if path.exists() else []


def test_label_by_click_and_key_survives_kill(browser: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    ds = make_fake_dataset(tmp_path / "demo", n_pairs=4, n_frames=30)  # 2.5 s clips
    ids = [p.pair_id for p in S.load_label_dataset(ds).pairs]
    proc, base = _start_process(ds)
    port = int(base.rsplit(":", 1)[1])
    p = Page(browser, base)
    try:
        p.login("alice")
        shown0 = p.expect_pair(ids[0], 0, 4)
        p.wait_playing()
        page = p.page
        # looping: after the clip ends, both videos play again from the start
        page.evaluate("() => { window.__ends = 0; document.getElementById('video-left')"
                      ".addEventListener('ended', () => window.__ends++); }")
        page.wait_for_function("() => window.__ends >= 1 && !document.getElementById("
                               "'video-left').paused && document.getElementById("
                               "'video-left').currentTime > 0.05")
        # in step: knock the right video 0.7 s ahead; the page pulls it back within this
        # loop (a restart at the next loop would also line them up, hence the loop count)
        page.evaluate("() => { window.__loop = window.__ends; const l = document."
                      "getElementById('video-left'); document.getElementById('video-right')"
                      ".currentTime = l.currentTime + 0.7; }")
        page.wait_for_function(
            "() => { const l = document.getElementById('video-left'), "
            "r = document.getElementById('video-right'); return window.__ends === "
            "window.__loop && !r.seeking && !l.paused && !r.paused && "
            "Math.abs(l.currentTime - r.currentTime) < 0.15; }")
        page.wait_for_timeout(700)  # mid-clip, for the screenshot
        shot = tmp_path / "labelling_page.png"
        page.screenshot(path=str(shot))
        assert shot.stat().st_size > 10_000
        if os.environ.get("LABEL_SCREENSHOT"):
            shutil.copyfile(shot, os.environ["LABEL_SCREENSHOT"])

        page.click("#btn-left")  # by click
        shown1 = p.expect_pair(ids[1], 1, 4)
        page.keyboard.press("ArrowRight")  # by key
        shown2 = p.expect_pair(ids[2], 2, 4)
        recs = _labels(ds, "alice")
        assert [(r.pair_id, r.label, r.left, r.right) for r in recs] == [
            (ids[0], "left", shown0["left"], shown0["right"]),
            (ids[1], "right", shown1["left"], shown1["right"])]
        page.keyboard.press("u")  # undo: the last pair again, and a new answer replaces it
        assert p.expect_pair(ids[1], 2, 4) == shown1
        expect(page.locator("#status")).to_contain_text("it was: right")
        page.click("#btn-tie")
        p.expect_pair(ids[2], 2, 4)
        assert [(r.pair_id, r.label) for r in _labels(ds, "alice")][2:] == [(ids[1], "tie")]

        _kill(proc)  # a crash, then an answer while the server is down
        page.keyboard.press("ArrowDown")
        expect(page.locator("#status")).to_contain_text("NOT saved")
        assert len(_labels(ds, "alice")) == 3
        proc, base = _start_process(ds, port)
        p.expect_pair(ids[3], 3, 4)  # the page re-sent it by itself
        recs = _labels(ds, "alice")
        assert [(r.pair_id, r.label) for r in recs][3:] == [(ids[2], "tie")]
        assert (recs[3].left, recs[3].right) == (shown2["left"], shown2["right"])

        _kill(proc)  # and a reload after a restart resumes at the next pair
        proc, base = _start_process(ds, port)
        page.reload()
        p.expect_pair(ids[3], 3, 4)
        page.keyboard.press("s")
        expect(page.locator("#finished")).to_be_visible()
        expect(page.locator("#progress-text")).to_have_text("4 / 4 done")
        recs = _labels(ds, "alice")
        assert [r.label for r in recs] == ["left", "right", "tie", "tie", "skip"]
        latest = L.latest_per_pair(recs)
        assert sorted((r.pair_id, r.label) for r in latest) == list(zip(
            ids, ["left", "tie", "tie", "skip"], strict=True))
        assert all(r.shown_at and r.shown_at <= r.answered_at for r in recs)
        p.close()
    finally:
        _stop(proc)


def test_two_labellers_at_once(browser: Any, tmp_path: Path) -> None:
    ds = make_fake_dataset(tmp_path / "demo", n_pairs=3)
    pairs = S.load_label_dataset(ds).pairs
    ids = [q.pair_id for q in pairs]
    proc, base = _start_process(ds)
    try:
        ann, ben = Page(browser, base), Page(browser, base)  # two contexts: two people
        ann.login("ann")
        ben.login("ben")
        keys = {"ann": ["ArrowLeft", "t", "ArrowUp"], "ben": ["ArrowRight", "ArrowLeft", "T"]}
        for i in range(3):
            sides = {w: p.expect_pair(ids[i], i, 3) for w, p in (("ann", ann), ("ben", ben))}
            for who in ("ann", "ben"):
                assert (sides[who]["left"], sides[who]["right"]) == S.sides(f"human:{who}",
                                                                            pairs[i])
            ann.page.keyboard.press(keys["ann"][i])  # both answer before either is checked
            ben.page.keyboard.press(keys["ben"][i])
        for p in (ann, ben):
            p.page.locator("#finished").wait_for(state="visible")
        assert [r.label for r in _labels(ds, "ann")] == ["left", "tie", "skip"]
        assert [r.label for r in _labels(ds, "ben")] == ["right", "left", "tie"]
        for who in ("ann", "ben"):
            assert {r.labeller for r in _labels(ds, who)} == {f"human:{who}"}
        ann.close()
        ben.close()
    finally:
        _stop(proc)


def test_ratings_page(browser: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    ds = make_fake_dataset(tmp_path / "demo", n_traj=3, n_pairs=2)
    proc, base = _start_process(ds, extra=["--mode=ratings"])
    try:
        p = Page(browser, base)
        p.login("cy")
        view = p.page.locator("#ratings-view")
        expect(view).to_have_attribute("data-traj-id", "t00000")
        expect(p.page.locator("#title")).to_have_text("How human-like is the robot?")
        p.page.keyboard.press("4")
        expect(view).to_have_attribute("data-traj-id", "t00001")
        p.page.keyboard.press("s")  # later: not saved, comes back at the end
        expect(view).to_have_attribute("data-traj-id", "t00002")
        p.page.click("#btn-r2")
        expect(view).to_have_attribute("data-traj-id", "t00001")
        expect(p.page.locator("#progress-text")).to_have_text("2 / 3 done")
        rs = L.read_ratings(ds / "people" / "ratings" / "human_cy.jsonl")
        assert [(r.traj_id, r.rating) for r in rs] == [("t00000", 4), ("t00002", 2)]
        p.close()
    finally:
        _stop(proc)


def test_later_comes_back_at_the_end(browser: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    ds = make_fake_dataset(tmp_path / "demo", n_traj=5, n_pairs=2)
    proc, base = _start_process(ds, extra=["--mode=ratings"])
    try:
        p = Page(browser, base)
        p.login("dee")
        view = p.page.locator("#ratings-view")
        order = []
        expect(view).to_have_attribute("data-traj-id", "t00000")
        for key in ("3", "s", "3", "3", "3"):  # t00001 put off with "later"
            order.append(view.get_attribute("data-traj-id"))
            p.page.keyboard.press(key)
            expect(view).not_to_have_attribute("data-traj-id", order[-1])
        order.append(view.get_attribute("data-traj-id"))
        assert order == ["t00000", "t00001", "t00002", "t00003", "t00004", "t00001"], order
        p.close()
    finally:
        _stop(proc)


def test_phone_shows_videos_and_answers_at_once_and_a_broken_video_stops_answers(
        browser: Any, tmp_path: Path) -> None:
    from playwright.sync_api import expect

    ds = make_fake_dataset(tmp_path / "demo", n_traj=4, n_pairs=2)
    proc, base = _start_process(ds)
    try:
        p = Page(browser, base)
        p.page.set_viewport_size({"width": 390, "height": 844})
        p.login("phil")
        p.expect_pair("p00000", 0, 2)
        p.wait_playing()
        boxes = p.page.evaluate(
            "() => [...document.querySelectorAll('#video-left, #video-right, "
            "#pairs-view .answers button')].map(e => { const r = e.getBoundingClientRect();"
            " return [e.id || e.dataset.answer, r.left, r.top, r.right, r.bottom]; })")
        assert len(boxes) >= 6, boxes
        for name, left, top, right, bottom in boxes:
            assert 0 <= left and right <= 390 and 0 <= top and bottom <= 844, (name, boxes)
        # the next pair's video is gone: answering is off except skip, and it says why
        pair = S.load_label_dataset(ds).pair("p00001")
        shown = {pair.a, pair.b} - set(p.expect_pair("p00000", 0, 2).values())
        (ds / "videos" / f"{sorted(shown)[0]}.mp4").unlink()  # one not on screen now
        p.page.keyboard.press("ArrowLeft")
        p.expect_pair("p00001", 1, 2)
        expect(p.page.locator("#status")).to_contain_text("did not load")
        states = p.page.evaluate(
            "() => [...document.querySelectorAll('#pairs-view .answers button')]"
            ".map(b => [b.dataset.answer, b.disabled])")
        assert {a: d for a, d in states} == {"left": True, "right": True, "tie": True,
                                             "skip": False}, states
        p.close()
    finally:
        _stop(proc)
