"""Every command's presets in one place: ``python -m study.presets [--preset=gpu]``
prints, for each command, what each preset sets (the fields that differ from the
config's defaults).

A preset is defined once, by the package that owns its config (SAC's in
`train.sac.config`, collection's in `train.collect`, reward training's in
`train.reward.config`, ...), and composed upward: the study's commands build theirs
from their stages' presets instead of repeating values (tests/test_presets.py checks
that they agree).  ``--preset=NAME`` on any command picks from its entry here.
"""

from __future__ import annotations

import dataclasses
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from common import io
from study import baseline, paper, rlhf
from train import collect, label_sim, sac, videos
from train import online as online_train
from train import reward as reward_train

PRESETS: dict[str, Mapping[str, Callable[[], Any]]] = {
    "train.sac": sac.PRESETS,
    "train.collect": collect.PRESETS,
    "train.label_sim": label_sim.PRESETS,
    "train.reward": reward_train.PRESETS,
    "train.videos": videos.PRESETS,
    "train.online": online_train.PRESETS,
    "study.baseline": baseline.PRESETS,
    "study.rlhf": rlhf.PRESETS,
    "study.paper": paper.PRESETS,
}


def differences(config: Any, default: Any, prefix: str = "") -> dict[str, Any]:
    """``{dotted.field: value}`` where ``config`` differs from ``default``."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        a, b = getattr(config, f.name), getattr(default, f.name)
        if dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b):
            out.update(differences(a, b, f"{prefix}{f.name}."))
        elif a != b:
            out[f"{prefix}{f.name}"] = io.to_json(a)
    return out


def table(preset: str | None = None) -> dict[str, dict[str, dict[str, Any]]]:
    """command -> preset -> the fields it sets."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for command, presets in PRESETS.items():
        for name, make in presets.items():
            if preset is not None and name != preset:
                continue
            cfg = make()
            out.setdefault(command, {})[name] = differences(cfg, type(cfg)())
    return out


def main(argv: Sequence[str] | None = None) -> int:
    args = dict(a[2:].split("=", 1) for a in (sys.argv[1:] if argv is None else argv)
                if a.startswith("--") and "=" in a)
    for command, presets in table(args.get("preset")).items():
        for name, fields in presets.items():
            print(f"{command} --preset={name}")
            for k, v in sorted(fields.items()):
                text = (",".join(map(str, v)) if isinstance(v, list)
                        else str(v).lower() if isinstance(v, bool) else v)
                print(f"    --{k}={text}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
