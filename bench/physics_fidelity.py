"""What the cup task needs of the physics, measured: the long versions of the fidelity
tests (tests/test_fidelity.py), MJX against MuJoCo's C engine.

    python -m bench.physics_fidelity [--seeds=16] [--hold_s=20] [--only=held,sliding,...]
        [--variant=current] [--out=physics.json]

``--variant``: a solver or contact change of `bench.physics_cost.VARIANTS` (``a+b``
for both), applied to MJX and C alike, to see what a cheaper physics gives up.

Tables:
- held: the cup lifted in the closed gripper for ``hold_s`` seconds under each named
  full-speed motion (mjx_stretch.fidelity.MOTIONS): worst sag in the grip over the
  seeds, seeds that sagged more than 5 mm, how far the cup moved in the grip (the
  wrist's frame) at worst, seeds still holding at the end; the same servo targets (and
  grasp lock) replayed in C.
- sliding: cups launched at 0.1-0.5 m/s: energy gain (the most the cup's energy ever
  exceeds its start), hop height, tipped, distance slid, against C at high accuracy
  (2 ms, 50 iterations).
- tilted: released on the rim at 0.3-0.8 rad: fraction upright at the end, MJX and C.
- push: the closed gripper pushes with its grasp point at 4.5 cm (the lowest it
  reaches) to 9.5 cm: max tilt, knocked over, and the MJX-C distance over the second
  after first touch (same settings).
"""

from __future__ import annotations

import sys
import time

import jax
import jax.numpy as jp
import numpy as np

from bench import physics_cost
from common import io
from mjx_stretch import fidelity as F
from mjx_stretch.env import CupPlacementEnv


def held(env: CupPlacementEnv, seeds: int, hold_s: float) -> list[dict]:
    keys = jax.random.split(jax.random.PRNGKey(0), seeds)
    starts = F.held_starts(env, keys)
    settle = round(F.GRIP_SETTLE_S / env.config.control_dt)
    steps = round(hold_s / env.config.control_dt)
    rows = []
    for name, action in F.MOTIONS.items():
        acts = np.array([F.MOTIONS["still"]] * settle + [action] * steps, np.float32)
        run = F.rollout(env, starts, jp.asarray(np.broadcast_to(acts, (seeds,) + acts.shape)))
        sag = F.sag_mm(env, run, settle)
        qc = F.replay_in_c(env, run)
        rel_c = F.cup_pos(env, qc)[..., 2] - run.grip_z
        sag_c = 1000 * (rel_c[:, settle:] - rel_c[:, settle:settle + 1]).min(1)
        rows.append({"motion": name, "worst_sag_mm": float(sag.min()),
                     "median_sag_mm": float(np.median(sag)),
                     "seeds_over_5mm": int((sag < -5).sum()),
                     "worst_moved_in_grip_mm": float(F.moved_in_grip_mm(env, run.qpos,
                                                                        settle).max()),
                     "holding_at_end": int(run.touching[:, -1].sum()),  # pads on the cup
                     "c_worst_sag_mm": float(sag_c.min()),
                     "c_seeds_over_5mm": int((sag_c < -5).sum()),
                     "c_worst_moved_in_grip_mm": float(F.moved_in_grip_mm(env, qc,
                                                                          settle).max())})
    return rows


def sliding(env: CupPlacementEnv, seeds: int) -> list[dict]:
    keys = jax.random.split(jax.random.PRNGKey(1), seeds)
    ang = np.linspace(0, 2 * np.pi, seeds, endpoint=False)
    rows = []
    for speed in (0.1, 0.2, 0.3, 0.4, 0.5):
        vel = jp.asarray(np.stack([speed * np.cos(ang), speed * np.sin(ang), 0 * ang], -1),
                         jp.float32)
        run = F.rollout(env, F.parked_starts(env, keys, cup_vel=vel), jp.zeros((seeds, 20, 6)))
        qc = F.replay_in_c(env, run, configure=F.reference_settings)
        e = F.cup_energy(env, run.qpos, run.qvel)
        slid = lambda q: np.linalg.norm(  # noqa: E731
            F.cup_pos(env, q)[:, -1, :2] - F.cup_pos(env, q)[:, 0, :2], axis=-1)
        rows.append({"speed_m_s": speed,
                     "max_energy_gain_mJ": float(1000 * (e - e[:, :1]).max()),
                     "max_hop_mm": float(1000 * (F.cup_pos(env, run.qpos)[..., 2]
                                                 - env._cup_half_height).max()),
                     "tipped": int((F.cup_up(env, run.qpos)[..., 2].min(1) < 0.9).sum()),
                     "slid_mm": float(1000 * slid(run.qpos).mean()),
                     "c_ref_slid_mm": float(1000 * slid(qc).mean()),
                     "c_ref_tipped": int((F.cup_up(env, qc)[..., 2].min(1) < 0.9).sum())})
    return rows


def tilted(env: CupPlacementEnv, seeds: int) -> list[dict]:
    keys = jax.random.split(jax.random.PRNGKey(2), seeds)
    az = jp.asarray(np.linspace(0, 2 * np.pi, seeds, endpoint=False), jp.float32)
    rows = []
    for tilt in (0.3, 0.45, 0.55, 0.6, 0.65, 0.8):
        quats = jax.vmap(lambda a, t=tilt: F.tilt_quat(jp.float32(t), a))(az)
        run = F.rollout(env, F.parked_starts(env, keys, cup_quat=quats),
                        jp.zeros((seeds, 20, 6)))
        qc = F.replay_in_c(env, run, configure=F.reference_settings)
        up = lambda q: float((F.cup_up(env, q)[:, -1, 2] > 0.99).mean())  # noqa: E731
        rows.append({"tilt_rad": tilt, "upright_after": up(run.qpos),
                     "c_ref_upright_after": up(qc)})
    return rows


def push(env: CupPlacementEnv, seeds: int) -> list[dict]:
    keys = jax.random.split(jax.random.PRNGKey(3), seeds)
    acts = jp.tile(jp.array([0, 0, 0, 1.0, 0, -1.0]), (seeds, 20, 1))
    rows = []
    # The grasp point reaches down to 4.5 cm (lift at 0): the lowest push a robot makes.
    for h in (0.045, 0.05, 0.065, 0.08, 0.095):
        run = F.rollout(env, F.push_starts(env, keys, h), acts)
        qc = F.replay_in_c(env, run)
        tilt = np.degrees(np.arccos(np.clip(F.cup_up(env, run.qpos)[..., 2], -1, 1)))
        t0 = F.first_touch(env, run.qpos)
        dev = [1000 * np.abs(F.cup_pos(env, run.qpos)[b, t0[b]:t0[b] + 11]
                             - F.cup_pos(env, qc)[b, t0[b]:t0[b] + 11]).max()
               for b in range(seeds) if t0[b] >= 0]
        rows.append({"height_cm": 100 * h, "max_tilt_deg": float(tilt.max()),
                     "knocked_over": int((tilt.max(1) > 60).sum()),
                     "median_dev_mm": float(np.median(dev)), "max_dev_mm": float(np.max(dev))})
    return rows


def _table(title: str, rows: list[dict]) -> None:
    print(f"\n{title}")
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |")
    print("|" + "---|" * len(keys))
    for r in rows:
        print("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v)
                                for v in r.values()) + " |", flush=True)


def main(argv: list[str] | None = None) -> dict:
    from common.cli import split_argv

    values, rest = split_argv(sys.argv[1:] if argv is None else argv)
    if rest:
        raise SystemExit(f"unexpected arguments: {rest}")
    seeds = int(values.pop("seeds", "16"))
    hold_s = float(values.pop("hold_s", "20"))
    only = values.pop("only", "held,sliding,tilted,push").split(",")
    out_path = values.pop("out", None)
    variant = values.pop("variant", "current")
    if values:
        raise SystemExit(f"unknown options: {sorted(values)}")
    unknown = set(only) - {"held", "sliding", "tilted", "push"}
    if unknown or seeds <= 0 or hold_s <= 0 or physics_cost.unknown_variants([variant]):
        raise SystemExit(f"bad options: only={only} seeds={seeds} hold_s={hold_s} "
                         f"variant={variant} (variants: {', '.join(physics_cost.VARIANTS)})")
    env = physics_cost.make_env(variant)
    opt = env.mj_model.opt
    print(f"variant {variant}: {physics_cost.describe(variant)}")
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}; "
          f"physics {opt.timestep * 1e3:.0f} ms, {opt.iterations} iterations, "
          f"{opt.ls_iterations} line-search, cone {'elliptic' if opt.cone else 'pyramidal'}, "
          f"impratio {opt.impratio:g}; {seeds} seeds")
    results: dict = {"variant": variant}
    t0 = time.perf_counter()
    if "held" in only:
        results["held"] = held(env, seeds, hold_s)
        _table(f"held cup, {hold_s:g} s per motion (sag in mm; C = same settings)",
               results["held"])
    if "sliding" in only:
        results["sliding"] = sliding(env, seeds)
        _table("sliding cup, 2 s (C ref = 2 ms, 50 iterations)", results["sliding"])
    if "tilted" in only:
        results["tilted"] = tilted(env, seeds)
        _table("tilted release, 2 s (tipping angle atan(35/50) = 0.61 rad)",
               results["tilted"])
    if "push" in only:
        results["push"] = push(env, seeds)
        _table("push by the closed gripper (arm extension), 2 s; dev = MJX vs C, 1 s "
               "after touch", results["push"])
    print(f"\n{time.perf_counter() - t0:.0f} s")
    if out_path:
        io.write_json(out_path, results, indent=1)
    return results


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
