"""Physics fidelity: what the cup task needs of MJX, checked against MuJoCo's C engine.

Every scenario runs through the env's own step (one compiled rollout shape, one compiled
reset and start for all of them) and, where a reference is needed, is replayed in the C
engine with the same servo targets substep by substep: at the env's settings ("same")
or at high accuracy (2 ms, 50 iterations; "reference"). bench/physics_fidelity.py runs
the long versions.
"""

from __future__ import annotations

import jax
import jax.numpy as jp
import numpy as np
import pytest

from mjx_stretch import fidelity as F
from mjx_stretch.env import CupPlacementEnv, EnvConfig, load_mj_model

B, T = 4, 30  # one rollout shape: 4 seeds x 3 s


@pytest.fixture(scope="module")
def env() -> CupPlacementEnv:
    return CupPlacementEnv(EnvConfig())


def _keys(seed: int) -> jax.Array:
    return jax.random.split(jax.random.PRNGKey(seed), B)


def _hold(motion: str, settle: int) -> jax.Array:
    acts = np.array([F.MOTIONS["still"]] * settle + [F.MOTIONS[motion]] * (T - settle),
                    np.float32)
    return jp.asarray(np.broadcast_to(acts, (B, T, 6)))


@pytest.fixture(scope="module")
def held_starts(env):
    return F.held_starts(env, _keys(0))


def test_free_space_motion_matches_c(env):
    """Random smooth actions, cup out of reach: robot joints agree with C to 2 mm."""
    starts = F.parked_starts(env, _keys(1), lift=0.7)
    rng = np.random.default_rng(0)
    acts = np.clip(np.cumsum(rng.normal(0, 0.3, (B, T, 6)), axis=1), -1, 1)
    acts[..., 2] = np.abs(acts[..., 2])  # lift stays high, away from the cup
    run = F.rollout(env, starts, jp.asarray(acts, jp.float32))
    qc = F.replay_in_c(env, run)
    robot = [env._qadr[j] for j in ("base_x", "base_y", "base_yaw", "lift", "arm",
                                     "wrist_yaw")]
    np.testing.assert_allclose(run.qpos[..., robot], qc[..., robot], atol=2e-3)
    assert not run.unstable.any()


@pytest.mark.parametrize("motion", ["still", "drive", "turn", "lift", "arm", "wrist"])
def test_held_cup_does_not_sag(env, held_starts, motion):
    """Closed gripper: the lifted cup sinks at most 3 mm in 2 s and stays in the grip,
    turning in place at full speed too, in MJX and in C (grasp lock replayed)."""
    settle = 10
    run = F.rollout(env, held_starts, _hold(motion, settle))
    assert (F.sag_mm(env, run, settle) > -3.0).all()
    # In the grip: locked throughout and both pads on the cup; in a full-speed turn they
    # chatter (a step off now and then, never three in a row, while the lock holds).
    assert run.locked[:, settle:].all()
    pads = run.touching[:, settle:].astype(bool)
    if motion == "turn":
        assert not (~pads[:, 2:] & ~pads[:, 1:-1] & ~pads[:, :-2]).any(), pads
    else:
        assert pads[:, -1].all(), pads
    qc = F.replay_in_c(env, run)
    rel_c = F.cup_pos(env, qc)[..., 2] - run.grip_z
    sag_c = 1000 * (rel_c[:, settle:] - rel_c[:, settle:settle + 1]).min(1)
    assert (sag_c > -3.0).all()
    # The cup stays where the grip took it: no outward drift at the end of a turning
    # arm (soft friction alone lets it slip out at about 9 mm/s, MODEL.md).
    assert (F.moved_in_grip_mm(env, run.qpos, settle) < 3.0).all()
    assert (F.moved_in_grip_mm(env, qc, settle) < 3.0).all()


def test_grasp_lock_engages_on_a_squeeze_and_releases_on_opening(env, held_starts):
    """The lock takes the cup only when both fingers squeeze it, and opening the
    gripper lets it fall: a held cup dropped over the floor lands."""
    settle = 10
    acts = np.array([F.MOTIONS["still"]] * settle + [(0, 0, 0, 0, 0, 1.0)] * (T - settle),
                    np.float32)
    run = F.rollout(env, held_starts, jp.asarray(np.broadcast_to(acts, (B, T, 6))))
    assert not run.locked[:, 0].any()  # a start is unlocked
    assert run.locked[:, settle].all()
    # It lets go when the opening target passes the fingers (a full squeeze has the
    # target 5.5 cm inside them, 0.55 s at the gripper's top speed).
    assert not run.locked[:, settle + 8:].any()
    z = F.cup_pos(env, run.qpos)[:, -1, 2]
    assert (z < env._cup_half_height + 0.005).all(), z  # on the floor, upright or not
    # Pads on the cup but no squeeze (servo targets where the joints are, lock off):
    # no lock; squeezing the same grip locks it at once.
    _, place = F._start_programs(env)
    resting = place(held_starts, jp.asarray(run.qpos[:, settle]), jp.asarray(run.qvel[:, settle]))
    idle = F.rollout(env, resting, jp.zeros((B, T, 6)))
    assert idle.touching[:, 0].all() and not idle.locked.any()
    assert F.rollout(env, resting, _hold("still", settle)).locked[:, 1].all()


def test_sliding_cup_gains_no_energy(env):
    """A cup launched at 0.3 m/s slides, loses energy monotonically, never hops or
    tips, and stops where the C engine at high accuracy stops it."""
    ang = np.linspace(0, 2 * np.pi, B, endpoint=False)
    vel = jp.asarray(np.stack([0.3 * np.cos(ang), 0.3 * np.sin(ang), 0 * ang], -1),
                     jp.float32)
    starts = F.parked_starts(env, _keys(2), cup_vel=vel)
    run = F.rollout(env, starts, jp.zeros((B, T, 6)))
    e = F.cup_energy(env, run.qpos, run.qvel)
    assert ((e - e[:, :1]) < 5e-4).all()  # J: never 0.5 mJ above its start
    z = F.cup_pos(env, run.qpos)[..., 2]
    assert (z - env._cup_half_height < 1e-3).all()
    assert (F.cup_up(env, run.qpos)[..., 2] > 0.99).all()
    qc = F.replay_in_c(env, run, configure=F.reference_settings)
    slid = np.linalg.norm(F.cup_pos(env, run.qpos)[:, -1, :2] - F.cup_pos(env, run.qpos)[:, 0, :2],
                          axis=-1)
    slid_c = np.linalg.norm(F.cup_pos(env, qc)[:, -1, :2] - F.cup_pos(env, qc)[:, 0, :2], axis=-1)
    # MJX's 10 ms step stops the cup a little early (v^2 / 2 mu g = 9.2 mm here).
    np.testing.assert_allclose(slid, slid_c, atol=0.004)


@pytest.mark.parametrize("tilt, rights_itself", [(0.45, True), (0.8, False)])
def test_tilted_release_as_the_reference(env, tilt, rights_itself):
    """Released on its rim below its tipping angle (0.61 rad) the cup rights itself;
    above it, it falls; the C engine at high accuracy agrees."""
    az = jp.asarray(np.linspace(0, 2 * np.pi, B, endpoint=False), jp.float32)
    quats = jax.vmap(lambda a: F.tilt_quat(jp.float32(tilt), a))(az)
    starts = F.parked_starts(env, _keys(3), cup_quat=quats)
    run = F.rollout(env, starts, jp.zeros((B, T, 6)))
    qc = F.replay_in_c(env, run, configure=F.reference_settings)
    for q in (run.qpos, qc):
        upright = F.cup_up(env, q)[:, -1, 2] > 0.99
        assert upright.all() if rights_itself else not upright.any()


@pytest.mark.parametrize("height", [0.05, 0.065])
def test_push_slides_the_cup_as_c_does(env, height):
    """The closed gripper pushes the cup low (its grasp point reaches down to 4.5 cm)
    and at mid-height: it slides, barely tilts, and MJX follows the C engine after
    touch. A cup glancing off the narrow closed gripper picks its side chaotically (a
    different CPU's float rounding flips it), so the bounds are chaos-proof: every
    seed within 8 mm for the 0.3 s after touch, and over the second the median seed
    within 6 mm along the push."""
    starts = F.push_starts(env, _keys(4), height)
    acts = jp.tile(jp.array([0, 0, 0, 1.0, 0, -1.0]), (B, T, 1))
    run = F.rollout(env, starts, acts)
    # Both closed pads' ends touch the cup: a push, which the grasp lock must not grab.
    assert not run.locked.any()
    tilt = np.degrees(np.arccos(np.clip(F.cup_up(env, run.qpos)[..., 2], -1, 1)))
    assert (tilt.max(1) < 15).all(), tilt.max(1)
    p = F.cup_pos(env, run.qpos)
    slid = p[:, -1, :2] - p[:, 0, :2]
    assert (np.linalg.norm(slid, axis=-1) > 0.2).all()
    along = slid / np.linalg.norm(slid, axis=-1, keepdims=True)
    pc = F.cup_pos(env, F.replay_in_c(env, run))
    t0 = F.first_touch(env, run.qpos)
    assert (t0 >= 0).all()
    early = [np.abs(p[b, t0[b]:t0[b] + 4] - pc[b, t0[b]:t0[b] + 4]).max() for b in range(B)]
    assert max(early) < 0.008, early
    second = [np.abs((p[b, t0[b]:t0[b] + 11, :2] - pc[b, t0[b]:t0[b] + 11, :2]) @ along[b]).max()
              for b in range(B)]
    assert np.median(second) < 0.006, second


def test_a_physics_variant_applies_every_named_change_and_unknown_ones_are_refused():
    """bench.physics_fidelity --variant=a+b measures the fidelity of a cheaper physics:
    both changes must reach the env's model (MJX and the C replay read it), and a
    misspelt one must stop the bench before any simulation."""
    from bench import physics_cost, physics_fidelity

    env = physics_cost.make_env("ls6+pads_only")
    m = env.mj_model
    assert m.opt.ls_iterations == 6 and m.opt.iterations == load_mj_model().opt.iterations
    assert m.geom_contype[m.geom("palm").id] == 0
    assert env.mjx_model.opt.ls_iterations == 6  # the MJX model was rebuilt from it
    with pytest.raises(SystemExit, match="variant=ls7"):
        physics_fidelity.main(["--variant=ls7", "--seeds=1"])
