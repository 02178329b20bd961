"""What each physics setting costs: control steps/s of the cup env per solver variant.

    python -m bench.physics_cost --batch=16384 --steps=50 [--variants=current,ls6]
        [--out=physics_cost.json]

Each variant is the env's model with a few `MjOption` fields or collision layers
changed (`VARIANTS`), timed like `bench.env_throughput` (random actions, reset then
``lax.scan`` of steps, timed on the second call). It prices the choices MODEL.md
makes for a grasp that holds (elliptic cones, Newton with 8 + 20 iterations, capsule
pushers against a prism cup): a variant here is a measurement, not a fidelity claim;
tests/test_fidelity.py decides whether a setting may be used. Rows are written as
they finish, so a run stopped at its time limit keeps what it measured.
"""

from __future__ import annotations

import sys
from collections.abc import Callable

import jax
import mujoco

from bench.env_throughput import time_batch
from common import io
from mjx_stretch.env import CupPlacementEnv, EnvConfig


def _opt(**fields: int | float) -> Callable[[mujoco.MjModel], None]:
    def apply(m: mujoco.MjModel) -> None:
        for k, v in fields.items():
            setattr(m.opt, k, v)
    return apply


def _no_collision(*geoms: str) -> Callable[[mujoco.MjModel], None]:
    def apply(m: mujoco.MjModel) -> None:
        for g in geoms:
            m.geom_contype[m.geom(g).id] = 0
    return apply


#: name -> (what it changes, how)
VARIANTS: dict[str, tuple[str, Callable[[mujoco.MjModel], None]]] = {
    "current": ("the model as shipped", lambda m: None),
    "ls6": ("6 line-search iterations instead of 20", _opt(ls_iterations=6)),
    "it4_ls6": ("4 solver + 6 line-search iterations", _opt(iterations=4, ls_iterations=6)),
    "pyramidal": ("pyramidal friction cones", _opt(cone=int(mujoco.mjtCone.mjCONE_PYRAMIDAL))),
    "cg": ("conjugate-gradient solver", _opt(solver=int(mujoco.mjtSolver.mjSOL_CG))),
    "pads_only": ("only the finger pads push the cup (no palm, arm or bumper contacts)",
                  _no_collision("palm", "arm_pusher", "base_bumper")),
}


def make_env(variant: str) -> CupPlacementEnv:
    """The env with ``variant``'s changes applied; ``a+b`` applies both."""
    env = CupPlacementEnv(EnvConfig())
    for name in variant.split("+"):
        VARIANTS[name][1](env.mj_model)
    return env.with_model(env.mj_model)


def describe(variant: str) -> str:
    return "; ".join(VARIANTS[n][0] for n in variant.split("+"))


def unknown_variants(names: list[str]) -> list[str]:
    return [n for n in names if any(p not in VARIANTS for p in n.split("+"))]


def main(argv: list[str] | None = None) -> dict:
    from common.cli import split_argv

    values, rest = split_argv(sys.argv[1:] if argv is None else argv)
    names = values.pop("variants", ",".join(VARIANTS)).split(",")
    batch, steps = int(values.pop("batch", "64")), int(values.pop("steps", "20"))
    out_path = values.pop("out", "")
    unknown = unknown_variants(names)
    if rest or values or unknown or batch <= 0 or steps <= 0:
        raise SystemExit(f"physics_cost: bad arguments {rest or values or unknown or ''} "
                         f"(variants: {', '.join(VARIANTS)}, or a+b for both; batch and steps > 0)")
    device = jax.devices()[0]
    result = {"device": device.device_kind, "backend": jax.default_backend(),
              "jax": jax.__version__, "batch": batch, "steps": steps, "rows": []}
    print(f"device: {device.device_kind} ({jax.default_backend()}), batch {batch:,}")
    print("| variant | change | compile s | control steps/s | vs current |")
    print("|---|---|---|---|---|")
    base = None
    for name in names:
        row = {"variant": name, "change": describe(name),
               **time_batch(make_env(name), batch, steps)}
        base = base or (row["control_steps_per_s"] if name == "current" else None)
        rel = f"{row['control_steps_per_s'] / base:.2f}x" if base else "-"
        print(f"| {name} | {row['change']} | {row['compile_s']:.1f} | "
              f"{row['control_steps_per_s']:,.0f} | {rel} |", flush=True)
        result["rows"].append(row)
        if out_path:
            io.write_json(out_path, result)
    return result


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()
    main()
