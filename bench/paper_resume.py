"""Which runs a study restored on a fresh machine must train again, and clearing them.

    python -m bench.paper_resume --run_root=/tmp/runs/paper [--preset=gpu] [STUDY FLAGS]

`bench/gpu_paper.sh` restores a study's records (``paper_gpu.tgz``) and the checkpoints
later runs start from (``state.tgz``) into a new run root, then asks this for the
``--policies`` of the call that goes on: the one line printed that starts with
``--policies=``. The preset and STUDY FLAGS are the study's own (``PAPER_ARGS``:
``--pools``, the label budgets...), so the plan is the call's; ``--policies`` among them
is refused, since the plan is this command's to make. A policy is kept when its
assessment finished, or when it is trained and its checkpoint is here (the study
assesses it); every other run directory of the preset is removed, so the study trains it
from the start. Records alone cannot finish a run: trajectory arrays and most
checkpoints do not travel.
"""

from __future__ import annotations

import shutil
import sys
from collections.abc import Sequence
from pathlib import Path

from common import cli
from study import layout
from study import paper as study_paper


def resume(root: Path, cfg: study_paper.PaperConfig) -> list[str]:
    """Remove what must be redone under ``root``; return the policies to train (each
    finished one is skipped by the study, so listing it only orders the call)."""
    def finished(name: str) -> bool:
        return layout.is_done(layout.assessment(root, name))

    # A run that starts from another run's labelled trajectories (ours, from the paper's
    # run at its budget) needs them here, and they do not travel: an unfinished one
    # redoes its source too.
    redo = set()
    for name in cfg.policy_list:
        source = study_paper.label_source(cfg, *study_paper.recipe_of(name))
        if source and not finished(name):
            redo.add(source)
    todo = []
    for name in cfg.policy_list:
        if name not in redo and (finished(name) or study_paper.assessable(root / name)):
            print(f"kept {name}")
            continue
        shutil.rmtree(layout.assessment(root, name), ignore_errors=True)
        shutil.rmtree(root / name, ignore_errors=True)
        todo.append(name)
    # A re-run against another pool is planned only with its variant, so the variant is
    # always listed (a finished one is kept, not retrained); an unfinished re-run is redone.
    for name in cfg.pool_runs():
        if finished(name) or study_paper.assessable(root / name):
            print(f"kept {name}")
        else:
            shutil.rmtree(root / name, ignore_errors=True)
    if cfg.pool_list and cfg.pool_variant not in todo:
        todo.append(cfg.pool_variant)
    return todo


def main(argv: Sequence[str] | None = None) -> list[str]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "policies" in cli.split_argv(argv)[0]:
        raise cli.ConfigError("--policies: a resumed study plans its own; leave it out of "
                              "the study's flags (PAPER_GROUPS=all)")
    cfg, extra = cli.parse_config(argv, study_paper.PRESETS, "gpu", passthrough=("run_root",))
    root = Path(extra.get("run_root", ""))
    if not (root / layout.ASSESS).is_dir():
        raise cli.ConfigError(f"--run_root: {root} holds no {layout.ASSESS}/ (not a study's "
                              "run root, or nothing restored)")
    todo = resume(root, cfg)
    # The line gpu_paper.sh reads; "--policies=" with nothing after it: nothing is left.
    print(f"--policies={','.join(todo)}")
    return todo

if __name__ == "__main__":
    cli.run_main(main, "bench.paper_resume")
