"""bench.land_paper: a GPU study's returned files become one results folder."""

from __future__ import annotations

import json
import tarfile
from pathlib import Path

import pytest

from bench import land_paper
from tests.test_reported_numbers import _check

DRIVER = "NVIDIA H100 80GB HBM3, 580.178.04, 81559 MiB"


def _archive(call: Path, files: dict[str, str | bytes]) -> None:
    """A paper_gpu.tgz holding ``paper/<name>`` for each of ``files``."""
    src = call / "src"
    for name, body in files.items():
        path = src / "paper" / name
        path.parent.mkdir(parents=True, exist_ok=True)
        (path.write_bytes if isinstance(body, bytes) else path.write_text)(body)
    with tarfile.open(call / land_paper.ARCHIVE, "w:gz") as tar:
        tar.add(src / "paper", arcname="paper")


def _returned(tmp_path: Path) -> tuple[Path, Path]:
    """Two calls' files: the first's archive older, the second's the whole study."""
    first, second = tmp_path / "call1", tmp_path / "call2"
    first.mkdir()
    second.mkdir()
    _archive(first, {"results.json": "{}", "assess/baseline/DONE.json": "{}"})
    (first / "warp.log").write_text(f"{DRIVER}\n== paper at 3 s\n")
    timing = {"preset": "gpu", "wall_s": 1374.2, "calls": [
        {"policies": ["baseline", "ours"], "jobs": 3, "wall_s": 254.2,
         "versions": {"device": "NVIDIA H100 80GB HBM3", "jax": "0.11.2",
                      "mujoco-mjx": "3.17.0", "python": "3.12.3"}},
        {"policies": ["online_clone"], "jobs": 3, "wall_s": 566.4, "versions": {}}]}
    _archive(second, {
        "results.json": json.dumps({"results": {"baseline": {"success": 0.959}}}),
        "timing.json": json.dumps(timing), "report.md": "# report\n",
        "assess/baseline/DONE.json": "{}",
        "media/baseline_episodes.npz": b"npz", "media/label_budget.png": b"png",
        "media/baseline_strip.png": b"png", "media/rlhf_small_strip.png": b"png",
        "media/ours_sac_reward_curve.png": b"png",
        "media/online_clone_pool_bpref_sac_reward_curve.png": b"png",
        "media/online_clone.mp4": b"mp4", "media/baseline.mp4": b"mp4",
        "logs/baseline.log": "".join(f"epoch {i}\n" for i in range(1000))})
    (second / "warp.log").write_text(f"{DRIVER}\n== paper at 3 s\n== all done at 1400 s\n")
    (second / "paper.log").write_text("[paper] done\n")
    (second / "profile.json").write_text(json.dumps({"step_ms": 13.9}))
    return first, second


def _land(*args: str) -> None:
    land_paper.main(["--render=false", "--media_policies=baseline,ours",
                     "--videos=online_clone", "--log_tail=10", *args])


def test_lands_the_newest_records_and_keeps_the_named_media(tmp_path):
    first, second = _returned(tmp_path)
    out = tmp_path / "results" / "study"
    _land(f"--returned={first},{second}", f"--out={out}", "--commit=abc1234")
    assert (out / "report.md").read_text() == "# report\n"  # the newest call's archive
    assert json.loads((out / "profile.json").read_text()) == {"step_ms": 13.9}
    assert sorted(p.name for p in (out / "media").iterdir()) == [
        "baseline_episodes.npz", "baseline_strip.png", "label_budget.png",
        "online_clone.mp4", "ours_sac_reward_curve.png"]
    log = (out / "logs" / "baseline.log").read_text().splitlines()
    assert log[0] == "[first 990 lines left out]" and log[-1] == "epoch 999"
    gpu_log = (out / "gpu_log.txt").read_text()
    assert "== all done at 1400 s" in gpu_log and "[paper] done" in gpu_log
    readme = (out / "README.md").read_text()
    assert "driver `580.178.04`" in readme and "commit `abc1234`" in readme
    assert "| 1 | NVIDIA H100 80GB HBM3 | baseline, ours | 3 | 254.2 |" in readme
    assert "| 2 | ? | online_clone | 3 | 566.4 |" in readme
    _check("landed README", readme)  # every number it reports is in its sources


def test_bad_input_is_one_line_and_nothing_is_replaced(tmp_path, capsys):
    first, second = _returned(tmp_path)
    out = tmp_path / "landed"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(SystemExit) as e:
        land_paper.cli.run_main(lambda: _land(f"--returned={second}", f"--out={out}"),
                                "bench.land_paper")
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and f"{out} exists" in err
    assert (out / "keep.txt").read_text() == "mine"
    (second / land_paper.ARCHIVE).unlink()
    (first / land_paper.ARCHIVE).unlink()
    with pytest.raises(land_paper.cli.ConfigError, match="no paper_gpu.tgz"):
        _land(f"--returned={first},{second}", f"--out={tmp_path / 'new'}")
    with pytest.raises(land_paper.cli.ConfigError, match="is not a folder"):
        _land(f"--returned={tmp_path / 'missing'}", f"--out={tmp_path / 'new'}")
    assert not (tmp_path / "new").exists()


def test_renders_with_the_study_s_name_and_args_and_keeps_every_machine_s_log(
        tmp_path, monkeypatch):
    first, second = _returned(tmp_path)
    (first / "warp.log").write_text("an earlier machine's log\n")  # not the start of the next
    calls = []
    monkeypatch.setattr(land_paper.subprocess, "run", lambda cmd, **kw: calls.append(cmd))
    monkeypatch.setattr(land_paper.ctypes.util, "find_library", lambda name: f"lib{name}.so")
    out = tmp_path / "landed"
    land_paper.main([f"--returned={first},{second}", f"--out={out}", "--render=true", "--commit=c",
                     "--study_args=--pools=reweighted,bpref"])
    (cmd,) = calls
    assert cmd[-3:] == ["--name=paper", "--render_only=true", "--pools=reweighted,bpref"]
    log = (out / "gpu_log.txt").read_text()
    assert "an earlier machine's log" in log and "== all done at 1400 s" in log
    assert log.count("==> ") == 3  # both warp.log copies and the one paper.log


def test_refuses_an_archive_that_lost_what_an_older_one_held(tmp_path):
    first, second = _returned(tmp_path)
    _archive(first, {"results.json": "{}", "assess/baseline/DONE.json": "{}",
                     "assess/ours/DONE.json": "{}"})
    with pytest.raises(land_paper.cli.ConfigError, match=r"lacks assessments .*\(ours\)"):
        _land(f"--returned={first},{second}", f"--out={tmp_path / 'new'}")
    (second / land_paper.ARCHIVE).write_bytes(b"not a tar")
    with pytest.raises(land_paper.cli.ConfigError, match="not a readable archive"):
        _land(f"--returned={second}", f"--out={tmp_path / 'new'}")
    assert not (tmp_path / "new").exists()
