"""The command line, ``python -m train.online [--preset=NAME] [--field=value ...]``
(NAME: tiny, cpu, gpu or gpu_clone)."""

from __future__ import annotations

import sys
from collections.abc import Sequence

from common.cli import parse_config
from train.online.config import PRESETS


def main(argv: Sequence[str] | None = None) -> int:
    """Parse the config (a bad one ends in one line before anything is built), run."""
    cfg, _ = parse_config(sys.argv[1:] if argv is None else argv, PRESETS)
    cfg.sac_config().validate()  # SAC's own checks, before the env is built
    from train.online.loop import run_online  # JAX and the env only once the config is good

    run_online(cfg)
    return 0
