"""Where every stage of the study writes, and the one way a stage says it finished.

A study's run root (``runs/paper`` for ``make paper``; an RLHF run directory for
``study.rlhf``) holds one directory per stage.  A stage is finished when its
directory holds ``DONE.json``, written atomically after everything else the stage
writes, so a killed stage is redone and a finished one is never redone::

    <paper>/baseline/              SAC run (train/run_dir.py)                  DONE.json
    <paper>/<policy>/              an RLHF run (below)
    <paper>/<family>_p<n>/         the same at a label budget of n pairs (`budget_run`)
    <paper>/assess/<policy>/       assessment.json (eval.assess)               DONE.json
    <paper>/logs/<run>.log         a run's output when --jobs trains several at once
    <paper>/media/, report.md, report.html, results.json, timing.json

    <rlhf run>/rlhf_config.json
    <rlhf run>/[round<r>/]dataset/         train.collect's dataset              DONE.json
                          dataset/labels/  sim_s<seed>.jsonl                    DONE.json
                          reward_model/    train.reward's model                 DONE.json
                          sac/             SAC run                              DONE.json
                          eval/            assessment.json                      DONE.json

The stages below the study (train/, eval/) take these paths as arguments and know
nothing of this layout.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

from common import io

DONE_FILE = "DONE.json"

# The paper's run root
BASELINE = "baseline"
ASSESS = "assess"
MEDIA = "media"
LOGS = "logs"
RESULTS_FILE = "results.json"
TIMING_FILE = "timing.json"
REPORT_MD = "report.md"
REPORT_HTML = "report.html"
# The clone online_clone starts from, assessed as it was before RL (no preferences).
CLONE = "clone"

# One RLHF run (each round of a multi-round run in round<r>/)
RLHF_CONFIG_FILE = "rlhf_config.json"
DATASET = "dataset"
LABELS = "labels"
REWARD_MODEL = "reward_model"
SAC = "sac"
EVAL = "eval"
ASSESSMENT_FILE = "assessment.json"
EVAL_FILE = "eval.json"  # a baseline run's final evaluation


# Table III's runs at other label budgets: ``<family>_p<n>`` is the family's recipe at n
# pairs (``ours_p150``: ours at 150 pairs, 300 preferences); the name carries the budget.
# Each family's runs under their plain names, the last at the large budget (the one a
# budget run of the family is made like).
BUDGET_FAMILIES: dict[str, tuple[str, ...]] = {
    "rlhf": ("rlhf_small", "rlhf_large"), "ours": ("ours",), "ours_rounds": ("ours_rounds",),
    "online_uniform": ("online_uniform",), "online_disagreement": ("online_disagreement",),
    "online_entropy": ("online_entropy",),
    "online_clone": ("online_clone",)}
_BUDGET_RUN = re.compile(rf"^({'|'.join(BUDGET_FAMILIES)})_p([1-9][0-9]*)$")


def budget_run(name: str) -> tuple[str, int] | None:
    """(family, pairs) of a budget run's name, else None."""
    m = _BUDGET_RUN.match(name)
    return (m[1], int(m[2])) if m else None


def family_of(name: str) -> str | None:
    """The budget family a policy belongs to (``ours_p150`` and ``ours``: "ours")."""
    budget = budget_run(name)
    if budget:
        return budget[0]
    return next((f for f, plain in BUDGET_FAMILIES.items() if name in plain), None)


def round_dir(run: Path, r: int, rounds: int) -> Path:
    """Round ``r``'s directory: the run itself when there is one round."""
    return run if rounds == 1 else run / f"round{r}"


def sim_labels(dataset: Path, seed: int) -> Path:
    """The simulated raters' label file for ``dataset`` at ``seed``."""
    return dataset / LABELS / f"sim_s{seed}.jsonl"


def assessment(root: Path, policy: str) -> Path:
    return root / ASSESS / policy


def is_done(stage: Path) -> bool:
    return (Path(stage) / DONE_FILE).is_file()


def mark_done(stage: Path, **info: Any) -> None:
    """The stage's last write: ``DONE.json`` with when it finished and ``info``."""
    io.write_json(Path(stage) / DONE_FILE, {"finished_at": io.iso_ms(), **info})


def done_info(stage: Path) -> dict[str, Any]:
    import json

    return json.loads((Path(stage) / DONE_FILE).read_text())
