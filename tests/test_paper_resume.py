"""bench.paper_resume: a study restored from its records keeps what was assessed and
clears, to train again, what the records cannot finish."""

from __future__ import annotations

import dataclasses

import pytest

from bench import paper_resume
from common import cli
from study import layout
from study import paper as study_paper


def _restored(root, assessed, trained):
    """A run root as the records bring it back: ``assessed`` policies with a finished
    assessment, ``trained`` ones with a run directory but none."""
    for name in assessed:
        layout.mark_done(layout.assessment(root, name))
        (root / name).mkdir(exist_ok=True)
    for name in trained:
        (root / name / "sac").mkdir(parents=True)
        layout.mark_done(root / name / "sac")


def test_keeps_the_assessed_and_clears_the_rest(tmp_path):
    cfg = study_paper.gpu_config()
    root = tmp_path / "paper"
    kept = ["baseline", "rlhf_large", "ours", "rlhf_small", "online_clone", "ours_p50",
            "rlhf_p150", *cfg.pool_runs()]
    _restored(root, kept, ["ours_p150", "online_clone_p150"])
    todo = paper_resume.resume(root, cfg)
    # ours_p150 fine-tunes on rlhf_p150's trajectories, which did not travel.
    assert "rlhf_p150" in todo and not (root / "rlhf_p150").exists()
    assert not (root / "ours_p150").exists() and not (root / "online_clone_p150").exists()
    for name in ["baseline", "rlhf_large", "ours", "online_clone", *cfg.pool_runs()]:
        assert layout.is_done(layout.assessment(root, name)) and (root / name).is_dir()
    assert set(todo) == (set(cfg.policy_list) - set(kept) | {"rlhf_p150", "online_clone"})
    assert todo[-1] == cfg.pool_variant == "online_clone"  # its pool re-runs follow it


def test_an_unfinished_pool_rerun_is_redone(tmp_path):
    cfg = dataclasses.replace(study_paper.gpu_config(), pool_variant="ours")
    root = tmp_path / "paper"
    runs = list(cfg.pool_runs())
    _restored(root, ["baseline", "ours", runs[0]], [runs[1]])
    todo = paper_resume.resume(root, cfg)
    assert (root / runs[0]).is_dir() and not (root / runs[1]).exists()
    assert "ours" in todo and "baseline" not in todo


def test_a_trained_run_whose_checkpoint_is_here_is_kept(tmp_path):
    """state.tgz carries the baseline's checkpoint: trained but not assessed, it is
    assessed by the study, not trained again."""
    cfg = study_paper.gpu_config()
    root = tmp_path / "paper"
    (root / "baseline" / "checkpoints").mkdir(parents=True)  # the baseline is a SAC run
    layout.mark_done(root / "baseline")
    (root / layout.ASSESS).mkdir()
    todo = paper_resume.resume(root, cfg)
    assert "baseline" not in todo and (root / "baseline" / "checkpoints").is_dir()


def test_prints_the_policies_last_and_takes_the_study_flags(tmp_path, capsys):
    """gpu_paper.sh reads the one line starting --policies=; the study's own flags
    (PAPER_ARGS) shape the plan."""
    root = tmp_path / "paper"
    cfg = study_paper.cpu_config()
    _restored(root, list(cfg.policy_list), [])
    todo = paper_resume.main([f"--run_root={root}", "--preset=cpu", "--jobs=3",
                              "--env.impl=jax"])
    lines = capsys.readouterr().out.splitlines()
    assert todo == [] and lines[-1] == "--policies=" and "kept baseline" in lines
    todo = paper_resume.main([f"--run_root={root}", "--preset=cpu",
                              "--pools=reweighted", "--pool_variant=ours"])
    assert todo == ["ours"]  # its pool re-run is not here: planned with its variant
    assert capsys.readouterr().out.splitlines()[-1] == "--policies=ours"


def test_refuses_bad_input_before_removing_anything(tmp_path):
    with pytest.raises(cli.ConfigError, match="holds no assess/"):
        paper_resume.main([f"--run_root={tmp_path}"])
    _restored(tmp_path, ["baseline"], ["ours"])
    with pytest.raises(cli.ConfigError, match="unknown preset"):
        paper_resume.main([f"--run_root={tmp_path}", "--preset=big"])
    with pytest.raises(cli.ConfigError, match="--policies: a resumed study plans its own"):
        paper_resume.main([f"--run_root={tmp_path}", "--policies=ours"])
    assert (tmp_path / "ours").is_dir()
