"""study.paper's ours_rounds (Table III's "rounds"): what it reuses, what it waits for,
which policy is its final one, and the configs it refuses; no training."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from common import cli
from study import layout, paper


def _cfg(**kw) -> paper.PaperConfig:
    return paper.PaperConfig(**{"small_pairs": 5, "large_pairs": 10, **kw})


def _labelled(root: Path, run: str) -> None:
    labels = root / run / layout.DATASET / layout.LABELS
    labels.mkdir(parents=True)
    layout.mark_done(labels)


def test_only_ours_reuses_the_paper_runs_labels() -> None:
    """ours at 5 pairs starts from rlhf_small's labels, at the large budget from
    rlhf_large's; ours_rounds at 10 pairs asks 5 a round, the same count, but asks them
    itself; a re-run against a pool asks its pool."""
    cfg = _cfg()
    assert paper.label_source(cfg, "ours", 5) == "rlhf_small"
    assert paper.label_source(cfg, "ours") == "rlhf_large"
    assert paper.label_source(cfg, "ours", 150) == "rlhf_p150"
    assert paper.label_source(cfg, "ours_rounds", 5) is None
    assert paper.label_source(cfg, "ours", 5, pool="reweighted") is None


def test_the_labels_are_reused_once_they_are_here(tmp_path: Path) -> None:
    cfg = _cfg()
    _labelled(tmp_path, "rlhf_small")
    assert paper.reused_dataset(cfg, tmp_path, "ours", 5) == (
        tmp_path / "rlhf_small" / layout.DATASET)
    assert paper.reused_dataset(cfg, tmp_path, "ours_rounds", 5) is None
    assert paper.reused_dataset(cfg, tmp_path, "ours", 5, pool="reweighted") is None
    assert paper.reused_dataset(cfg, tmp_path, "ours", 10) is None  # rlhf_large not here


def test_ours_rounds_waits_for_the_baseline_alone() -> None:
    cfg = _cfg(policies="baseline,rlhf_large,rlhf_small,ours,ours_rounds,ours_rounds_p6,"
                        "ours_p6")
    steps = paper.plan(cfg)
    needs = paper.prerequisites(cfg, steps)
    assert needs["ours_rounds"] == needs["ours_rounds_p6"] == ("baseline",)
    assert needs["ours"] == ("baseline", "rlhf_large")
    assert needs["ours_p6"] == ("baseline",)  # rlhf_p6 is not in this call


def test_final_policy_is_the_configured_last_round(tmp_path: Path) -> None:
    """A run between its rounds (round 0 trained, round 1 not begun) has no final policy
    yet: it is neither assessed nor taken for assessable."""
    run = tmp_path / "ours_rounds"
    (run / "round0" / layout.SAC).mkdir(parents=True)
    layout.mark_done(run / "round0" / layout.SAC)
    (run / layout.RLHF_CONFIG_FILE).write_text(json.dumps({"rounds": 2}))
    assert paper.final_policy(run) == run / "round1" / layout.SAC
    assert not paper.assessable(run)
    one = tmp_path / "ours"
    (one / layout.SAC).mkdir(parents=True)
    (one / layout.RLHF_CONFIG_FILE).write_text(json.dumps({"rounds": 1}))
    assert paper.final_policy(one) == one / layout.SAC


def test_rounds_configs_that_would_not_compare_are_refused(tmp_path: Path) -> None:
    root = f"--run_root={tmp_path}"
    with pytest.raises(cli.ConfigError, match="--ours_rounds=1"):
        paper.main(["--preset=cpu", root, "--policies=ours_rounds", "--ours_rounds=2"])
    with pytest.raises(cli.ConfigError, match="split_rounds=4"):
        paper.main(["--preset=cpu", root, "--policies=ours_rounds", "--split_rounds=4"])
    with pytest.raises(cli.ConfigError, match="split_rounds must be >= 1"):
        paper.main(["--preset=cpu", root, "--policies=ours_rounds", "--split_rounds=0"])
    assert not any(tmp_path.iterdir())  # refused before anything was written
