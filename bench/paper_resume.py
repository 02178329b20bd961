"""Which runs a study restored on a fresh machine must train again, and clearing them.

    python -m bench.paper_resume --run_root=/tmp/runs/paper [--study_preset=gpu]

`bench/gpu_paper.sh` restores a study's records (``paper_gpu.tgz``) and the checkpoints
later runs start from (``state.tgz``) into a new run root, then asks this for the
``--policies`` of the call that goes on (the last line printed). A policy is kept when
its assessment finished; every other run directory of the preset is removed, so the
study trains it from the start. Records alone cannot finish a run: trajectory arrays
and most checkpoints do not travel.
"""

from __future__ import annotations

import dataclasses
import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from common import cli
from study import layout
from study import paper as study_paper


@dataclasses.dataclass(frozen=True)
class ResumeConfig:
    run_root: str = ""
    """The restored study's run root (holds ``assess/``)."""
    study_preset: str = "gpu"
    """The study preset whose policies the call goes on with."""


def resume(root: Path, cfg: study_paper.PaperConfig) -> list[str]:
    """Remove what must be redone under ``root``; return the policies to train (each
    finished one is skipped by the study, so listing it only orders the call)."""
    def finished(name: str) -> bool:
        return layout.is_done(layout.assessment(root, name))

    # Ours at a label budget fine-tunes on the trajectories of the paper's run at that
    # budget, which do not travel: an unfinished one redoes that run too.
    for name in cfg.policy_list:
        family, pairs = study_paper.recipe_of(name)
        if family == "ours" and not finished(name):
            source = study_paper.paper_run_at(cfg, pairs or cfg.large_pairs)
            shutil.rmtree(layout.assessment(root, source), ignore_errors=True)
    todo = []
    for name in cfg.policy_list:
        if finished(name):
            print(f"kept {name}")
        else:
            shutil.rmtree(root / name, ignore_errors=True)
            todo.append(name)
    # A re-run against another pool is planned only with its variant, so the variant is
    # always listed (a finished one is kept, not retrained); an unfinished re-run is redone.
    for name in cfg.pool_runs():
        if finished(name):
            print(f"kept {name}")
        else:
            shutil.rmtree(root / name, ignore_errors=True)
    if cfg.pool_list and cfg.pool_variant not in todo:
        todo.append(cfg.pool_variant)
    return todo


def main(argv: Sequence[str] | None = None) -> list[str]:
    args, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv),
                               {"default": ResumeConfig}, "default")
    root = Path(args.run_root)
    if not (root / layout.ASSESS).is_dir():
        raise cli.ConfigError(f"--run_root: {root} holds no {layout.ASSESS}/ (not a study's "
                              "run root, or nothing restored)")
    if args.study_preset not in study_paper.PRESETS:
        raise cli.ConfigError(f"--study_preset must be one of {sorted(study_paper.PRESETS)}, "
                              f"got {args.study_preset!r}")
    todo = resume(root, study_paper.PRESETS[args.study_preset]())
    print(f"--policies={','.join(todo)}" if todo else "")
    return todo


if __name__ == "__main__":
    cli.run_main(main, "bench.paper_resume")
