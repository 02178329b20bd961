"""bench.warp_report: the tables of a Warp-vs-JAX run, from synthetic JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from bench import warp_report
from common import cli


def _write(path: Path, obj: dict) -> None:
    path.write_text(json.dumps(obj))


def test_report_ratios_and_cup_distances(tmp_path: Path) -> None:
    cups = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]
    _write(tmp_path / "warp_jax.json", {
        "device": "GPU", "rows": [{"impl": "jax", "batch": 16, "compile_s": 3.0,
                                   "control_steps_per_s": 100.0}],
        "scripted": {"jax": {"episodes": 2, "successes": 2, "success_rate": 1.0,
                             "success_ci95": [0.3, 1.0], "unstable": 0, "cup_final": cups}},
        "held": {"jax": {"turn": {"seeds": 2, "hold_s": 10.0, "worst_slip_mm": 9.0,
                                  "median_slip_mm": 4.0, "holding_at_end": 1}}}})
    _write(tmp_path / "warp.json", {
        "device": "GPU", "rows": [{"impl": "warp", "batch": 16, "compile_s": 1.0,
                                   "control_steps_per_s": 250.0},
                                  {"impl": "warp", "batch": 64, "error": "boom"}],
        "scripted": {"warp": {"episodes": 2, "successes": 1, "success_rate": 0.5,
                              "success_ci95": [0.1, 0.9], "unstable": 0,
                              "cup_final": [[0.0, 0.0, 0.002], [1.0, 0.0, 0.0]]}},
        "held": {}})
    row = {"compile_s": 2.0, "env_steps": 1000, "final_success": 0.96,
           "evals": [{"sps": 10.0}, {"sps": 30.0}]}
    _write(tmp_path / "sweep_a.json", {"sweep": {"env_impl": "warp"}, "rows": [
        {**row, "run": "base", "impl": "ours", "reached": {"0.95": {"wall_s": 40.0}}},
        {**row, "run": "brax:base", "impl": "brax", "compile_s": None,
         "reached": {"0.90": {"wall_s": 50.0}, "0.95": {"wall_s": 60.0}}}]})
    text = warp_report.report(tmp_path)
    assert "| warp | 16 | 1.0 | 250 | 2.50x |" in text
    assert "| warp | 64 | | error: boom | |" in text
    # Cups: 2 mm and 0 mm apart -> median 1.0, largest 2.0.
    assert "| warp | 1/2 = 50.0% | 10.0%-90.0% | 0 | 1.0 | 1.8 | 2.0 |" in text
    assert "| jax | turn (10 s) | 2 | 9.0 | 4.0 | 1/2 |" in text
    assert "| ours | 2.0 | - | 40.0 | 96.0% | 1,000 | 30 |" in text
    assert "brax / ours = 1.50x" in text


def test_bad_run_dir_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(cli.ConfigError, match="RUN_DIR"):
        warp_report.main([str(tmp_path / "missing")])


def test_sweeps_alone_leave_the_env_tables_out(tmp_path: Path) -> None:
    _write(tmp_path / "sweep_warp.json", {"device": "H200", "sweep": {"env_impl": "warp"},
                                          "rows": [{"run": "base", "impl": "ours",
                                                    "compile_s": 5.0, "env_steps": 10,
                                                    "final_success": 0.97, "evals": [],
                                                    "reached": {}}]})
    text = warp_report.report(tmp_path)
    assert text.startswith("device: H200")
    assert "control steps/s" not in text and "scripted success" not in text
    assert "| sweep_warp.json (warp) | base | ours | 5.0 | - | - | 97.0% | 10 | - |" in text
