"""Physics scenarios that check what the cup task needs of the simulator.

Each scenario is a batch of seeded start states (one compiled MJX rollout through
``CupPlacementEnv.step``) plus a fixed action sequence.  The same servo targets, substep
by substep, can be replayed in MuJoCo's C engine (`replay_in_c`), so MJX is checked
against the reference implementation on identical inputs.  Used by the fidelity tests
(tests/test_fidelity.py) and benchmark (bench/physics_fidelity.py); MODEL.md quotes it.

Scenarios:
- ``held``: the cup lifted in the closed gripper, then standing, driving, turning,
  lifting, extending or turning the wrist at full speed; measures sag in the grip.
- ``sliding``: an upright cup launched along the floor; measures energy gain and hops.
- ``tilted``: a cup released on its rim at a tilt below its tipping angle.
- ``push``: the closed gripper pushes the cup at a given height; slides or tips.
- ``free``: random actions with the cup out of reach (free-space motion).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jp
import mujoco
import numpy as np
from brax.envs.base import State
from mujoco import mjx

from mjx_stretch.env import ACTION_NAMES, LOCK, CupPlacementEnv

# Named full-speed actions for the held-cup scenario (gripper always closing).
MOTIONS: dict[str, tuple[float, ...]] = {
    "still": (0, 0, 0, 0, 0, -1),
    "drive": (1, 1, 0, 0, 0, -1),
    "reverse": (-1, -1, 0, 0, 0, -1),
    "turn": (1, -1, 0, 0, 0, -1),
    "arc": (1, 0.3, 0, 0, 0, -1),
    "lift": (0, 0, 1, 0, 0, -1),
    "arm": (0, 0, 0, 1, 0, -1),
    "wrist": (0, 0, 0, 0, 1, -1),
}
GRIP_SETTLE_S = 1.0  # the closed gripper settles on the cup before the motion starts


@dataclasses.dataclass(frozen=True)
class Run:
    """One scenario's result: per control step arrays, batch first."""

    qpos: np.ndarray  # [B, T+1, nq]
    qvel: np.ndarray  # [B, T+1, nv]
    ctrl: np.ndarray  # [B, T+1, nu] servo targets at the end of each control step
    grip_z: np.ndarray  # [B, T+1] grasp-site height
    grasped: np.ndarray  # [B, T+1] (a locked cup counts)
    touching: np.ndarray  # [B, T+1] both fingers' pads on the cup
    unstable: np.ndarray  # [B, T]
    start: dict[str, np.ndarray]  # the start state, for the C replay
    # The grasp lock through each control step (set at its start): on/off [B, T+1] and
    # the weld's pose [B, T+1, 7]; index t+1 is the step from t to t+1.
    locked: np.ndarray
    lock_pose: np.ndarray


def _with_state(env: CupPlacementEnv, state: State, qpos: jax.Array, qvel: jax.Array,
                ctrl: jax.Array, userdata: jax.Array) -> State:
    d = state.pipeline_state.replace(qpos=qpos, qvel=qvel, ctrl=ctrl, userdata=userdata)
    d = env._physics.forward(d)  # the env's shared, traced-once physics
    return state.replace(pipeline_state=d, obs=env._observation(d))


def _robot_qpos(env: CupPlacementEnv, qpos: jax.Array, **joints: jax.Array) -> jax.Array:
    for name, value in joints.items():
        qpos = qpos.at[env._qadr[name]].set(value)
    return qpos


def _cup_qpos(env: CupPlacementEnv, qpos: jax.Array, pos: jax.Array,
              quat: jax.Array) -> jax.Array:
    c = env._cup_qadr
    return qpos.at[c:c + 3].set(pos).at[c + 3:c + 7].set(quat)


def _yaw_quat(yaw: jax.Array) -> jax.Array:
    return jp.stack([jp.cos(yaw / 2), 0.0, 0.0, jp.sin(yaw / 2)])


# A scenario's start is a reset, a layout of the scene (qpos, qvel from the reset's
# data) and a forward pass. The reset and the forward pass are most of the compile
# time, so the batched builders (`held_starts`, ...) compile them once per env and
# only the small layout per scenario; the per-sample forms (`held_start`, ...) are
# the same functions composed, for callers that trace a start inside their own program.
Layout = Callable[..., tuple[jax.Array, jax.Array]]


def _held_layout(env: CupPlacementEnv, key: jax.Array, d: mjx.Data
                 ) -> tuple[jax.Array, jax.Array]:
    k = jax.random.split(key, 4)
    lift = jax.random.uniform(k[1], minval=0.2, maxval=0.45)
    arm = jax.random.uniform(k[2], minval=0.05, maxval=0.3)
    finger = jp.float32(env._cup_radius + 0.001)
    qpos = _robot_qpos(env, d.qpos, lift=lift, arm=arm, wrist_yaw=jp.float32(0.0),
                       finger_l=finger, finger_r=finger)
    site = mjx.kinematics(env.mjx_model, d.replace(qpos=qpos)).site_xpos[env._grasp_site]
    yaw = jax.random.uniform(k[3], minval=-math.pi, maxval=math.pi)
    return _cup_qpos(env, qpos, site, _yaw_quat(yaw)), jp.zeros_like(d.qvel)


def _held_reset_key(key: jax.Array) -> jax.Array:
    return jax.random.split(key, 4)[0]


def _parked_layout(env: CupPlacementEnv, key: jax.Array, d: mjx.Data,
                   cup_yaw: jax.Array | None = None, cup_quat: jax.Array | None = None,
                   cup_vel: jax.Array | None = None, lift: float = 0.9, arm: float = 0.0
                   ) -> tuple[jax.Array, jax.Array]:
    qpos = _robot_qpos(env, d.qpos, lift=jp.float32(lift), arm=jp.float32(arm))
    c = env._cup_qadr
    pos = qpos[c:c + 3]
    quat = cup_quat if cup_quat is not None else (
        qpos[c + 3:c + 7] if cup_yaw is None else _yaw_quat(cup_yaw))
    if cup_quat is not None:
        # Rest the tilted cup on its lowest rim point.
        up = _quat_up(quat)
        horiz = jp.sqrt(jp.maximum(1.0 - up[2] ** 2, 0.0))
        pos = pos.at[2].set(env._cup_half_height * up[2] + env._cup_radius * horiz + 1e-4)
    qpos = _cup_qpos(env, qpos, pos, quat)
    qvel = jp.zeros_like(d.qvel)
    if cup_vel is not None:
        v = env._cup_vadr
        qvel = qvel.at[v:v + 3].set(cup_vel)
    return qpos, qvel


def _push_layout(env: CupPlacementEnv, key: jax.Array, d: mjx.Data, height: float,
                 gap: float = 0.02) -> tuple[jax.Array, jax.Array]:
    """From a parked start's data ``d`` (its solver warm start is kept: the push after
    touch is chaotic enough that the start's history shows in the C comparison)."""
    qpos = d.qpos
    finger = jp.float32(0.0)
    qpos = _robot_qpos(env, qpos, wrist_yaw=jp.float32(0.0), finger_l=finger,
                       finger_r=finger, lift=jp.float32(0.3), arm=jp.float32(0.05))
    kin = mjx.kinematics(env.mjx_model, d.replace(qpos=qpos))
    site = kin.site_xpos[env._grasp_site]
    # Lift so the grasp point is at `height`, then put the cup ahead of the pad tips.
    lift = qpos[env._qadr["lift"]] + (height - site[2])
    qpos = _robot_qpos(env, qpos, lift=lift)
    out = -kin.xmat[env._gripper_body][:, 1]  # the gripper points along its -y axis
    tip = 0.015 + 0.008  # pad half-length + radius beyond the grasp point
    cup_xy = site[:2] + out[:2] * (tip + gap + env._cup_radius)
    c = env._cup_qadr
    pos = jp.array([cup_xy[0], cup_xy[1], env._cup_half_height])
    return _cup_qpos(env, qpos, pos, qpos[c + 3:c + 7]), jp.zeros_like(d.qvel)


def _start(env: CupPlacementEnv, state: State, qpos: jax.Array, qvel: jax.Array) -> State:
    """The reset ``state`` with this layout, servo targets at it, derived fields fresh."""
    return _with_state(env, state, qpos, qvel, env._joint_targets(qpos),
                       jp.zeros_like(state.pipeline_state.userdata))


def _one(env: CupPlacementEnv, layout: Layout, reset_key: Callable[[jax.Array], jax.Array],
         key: jax.Array, **kw) -> State:
    state = env.reset(reset_key(key))
    return _start(env, state, *layout(env, key, state.pipeline_state, **kw))


@functools.lru_cache(maxsize=8)
def _start_programs(env: CupPlacementEnv) -> tuple[Callable, Callable]:
    return (jax.jit(jax.vmap(env.reset)),
            jax.jit(jax.vmap(functools.partial(_start, env))))


def _batch(env: CupPlacementEnv, layout: Layout, reset_key: Callable[[jax.Array], jax.Array],
           keys: jax.Array, batched: dict | None = None, base: State | None = None,
           **kw) -> State:
    """Start states for ``keys`` [B] from a reset (or ``base``): ``batched`` layout
    arguments have a leading B axis, ``kw`` are shared (static: one compile a value)."""
    reset, place = _start_programs(env)
    states = reset(jax.vmap(reset_key)(keys)) if base is None else base
    lay = jax.jit(jax.vmap(lambda k, d, b: layout(env, k, d, **b, **kw)))
    return place(states, *lay(keys, states.pipeline_state, batched or {}))


def held_start(env: CupPlacementEnv, key: jax.Array) -> State:
    """The cup centred between the open-by-a-millimetre fingers, well above the floor."""
    return _one(env, _held_layout, _held_reset_key, key)


def held_starts(env: CupPlacementEnv, keys: jax.Array) -> State:
    """`held_start` for each of ``keys`` [B]."""
    return _batch(env, _held_layout, _held_reset_key, keys)


def parked_start(env: CupPlacementEnv, key: jax.Array, cup_yaw: jax.Array | None = None,
                 cup_quat: jax.Array | None = None, cup_vel: jax.Array | None = None,
                 lift: float = 0.9, arm: float = 0.0) -> State:
    """The robot parked (lift high, arm in) and the cup upright at its reset position."""
    return _one(env, _parked_layout, lambda k: k, key, cup_yaw=cup_yaw, cup_quat=cup_quat,
                cup_vel=cup_vel, lift=lift, arm=arm)


def parked_starts(env: CupPlacementEnv, keys: jax.Array, cup_yaw: jax.Array | None = None,
                  cup_quat: jax.Array | None = None, cup_vel: jax.Array | None = None,
                  lift: float = 0.9, arm: float = 0.0) -> State:
    """`parked_start` for each of ``keys`` [B]; ``cup_yaw`` [B], ``cup_quat`` [B, 4],
    ``cup_vel`` [B, 3] per start."""
    per = {k: v for k, v in (("cup_yaw", cup_yaw), ("cup_quat", cup_quat),
                             ("cup_vel", cup_vel)) if v is not None}
    return _batch(env, _parked_layout, lambda k: k, keys, per, lift=lift, arm=arm)


def push_start(env: CupPlacementEnv, key: jax.Array, height: float,
               gap: float = 0.02) -> State:
    """The closed gripper, its grasp point ``height`` above the floor, ``gap`` short of
    the cup along the arm's line (the arm extends toward it)."""
    state = parked_start(env, key)
    return _start(env, state, *_push_layout(env, key, state.pipeline_state, height=height,
                                            gap=gap))


def push_starts(env: CupPlacementEnv, keys: jax.Array, height: float,
                gap: float = 0.02) -> State:
    """`push_start` for each of ``keys`` [B]."""
    return _batch(env, _push_layout, lambda k: k, keys, base=parked_starts(env, keys),
                  height=height, gap=gap)


def _quat_up(quat: jax.Array) -> jax.Array:
    w, x, y, z = quat
    return jp.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


def tilt_quat(angle: jax.Array, azimuth: jax.Array) -> jax.Array:
    """A cup tilted by ``angle`` about the horizontal axis at ``azimuth``."""
    axis = jp.stack([jp.cos(azimuth), jp.sin(azimuth), 0.0])
    return jp.concatenate([jp.cos(angle / 2)[None], jp.sin(angle / 2) * axis])


def rollout(env: CupPlacementEnv, starts: State, actions: jax.Array) -> Run:
    """Step a batch of start states through ``actions`` [B, T, 6] (one compile per
    env and shape)."""
    if actions.shape[-1] != len(ACTION_NAMES):
        raise ValueError(f"actions must end in {len(ACTION_NAMES)}, got {actions.shape}")
    out = jax.tree.map(np.asarray, _compiled_rollout(env)(starts, actions))
    d = starts.pipeline_state
    start = {k: np.asarray(getattr(d, k)) for k in ("qpos", "qvel", "ctrl", "mocap_pos")}
    return Run(qpos=out["qpos"], qvel=out["qvel"], ctrl=out["ctrl"], grip_z=out["grip_z"],
               grasped=out["grasped"], touching=out["touching"], unstable=out["unstable"],
               start=start,
               locked=out["locked"], lock_pose=out["lock_pose"])


@functools.lru_cache(maxsize=8)
def _compiled_rollout(env: CupPlacementEnv) -> Callable[[State, jax.Array], dict]:
    def record(s: State) -> dict[str, jax.Array]:
        d = s.pipeline_state
        return {"qpos": d.qpos, "qvel": d.qvel, "ctrl": d.ctrl,
                "grip_z": d.site_xpos[env._grasp_site, 2], "grasped": s.metrics["grasped"],
                "touching": env._touching(d),
                "locked": env.grasp_locked(d), "lock_pose": env.lock_pose(d)}

    def one(s0: State, acts: jax.Array) -> dict[str, jax.Array]:
        def body(s: State, a: jax.Array) -> tuple[State, dict[str, jax.Array]]:
            s2 = env.step(s, a)
            return s2, {**record(s2), "unstable": s2.metrics["unstable"]}

        _, traj = jax.lax.scan(body, s0, acts)
        first = record(s0)
        for k, v in first.items():
            traj[k] = jp.concatenate([v[None], traj[k]])
        return traj

    return jax.jit(jax.vmap(one))


def replay_in_c(env: CupPlacementEnv, run: Run, model: mujoco.MjModel | None = None,
                configure: Callable[[mujoco.MjModel], None] | None = None
                ) -> np.ndarray:
    """The same episodes in MuJoCo's C engine: qpos [B, T+1, nq].

    Servo targets are replayed substep by substep exactly as the env ramps them, and
    the grasp lock as the env switched it, so both engines see identical inputs.
    ``configure`` may change the C model (more solver iterations, a smaller step: the
    reference settings).
    """
    m = copy_model(model if model is not None else env.mj_model)
    if configure is not None:
        configure(m)
    lock = m.equality(LOCK).id
    n = round(env.config.control_dt / m.opt.timestep)
    batch, steps = run.ctrl.shape[0], run.ctrl.shape[1] - 1
    out = np.zeros((batch, steps + 1, m.nq))
    for b in range(batch):
        d = mujoco.MjData(m)
        d.qpos[:] = run.start["qpos"][b]
        d.qvel[:] = run.start["qvel"][b]
        d.mocap_pos[:] = run.start["mocap_pos"][b]
        mujoco.mj_forward(m, d)
        out[b, 0] = d.qpos
        for t in range(steps):
            start, end = run.ctrl[b, t], run.ctrl[b, t + 1]
            d.eq_active[lock] = bool(run.locked[b, t + 1])
            m.eq_data[lock, 3:10] = run.lock_pose[b, t + 1]
            for i in range(n):
                d.ctrl[:] = start + (end - start) * ((i + 1) / n)
                mujoco.mj_step(m, d)
            out[b, t + 1] = d.qpos
    return out


def copy_model(m: mujoco.MjModel) -> mujoco.MjModel:
    """An independent copy of a compiled model."""
    return copy.deepcopy(m)


def reference_settings(m: mujoco.MjModel) -> None:
    """The C engine at high accuracy: 2 ms steps, 50 solver and line-search iterations."""
    m.opt.timestep = 0.002
    m.opt.iterations = 50
    m.opt.ls_iterations = 50


# -- measures ------------------------------------------------------------------------

def cup_pos(env: CupPlacementEnv, qpos: np.ndarray) -> np.ndarray:
    c = env._cup_qadr
    return qpos[..., c:c + 3]


def cup_up(env: CupPlacementEnv, qpos: np.ndarray) -> np.ndarray:
    c = env._cup_qadr
    w, x, y, z = (qpos[..., c + 3 + i] for i in range(4))
    return np.stack([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)], -1)


def sag_mm(env: CupPlacementEnv, run: Run, settle_steps: int) -> np.ndarray:
    """How far the cup sank in the grip after it settled, worst over time [B] (mm)."""
    rel = cup_pos(env, run.qpos)[..., 2] - run.grip_z
    return 1000.0 * (rel[:, settle_steps:] - rel[:, settle_steps:settle_steps + 1]).min(1)


def cup_in_wrist(env: CupPlacementEnv, qpos: np.ndarray) -> np.ndarray:
    """The cup's position in the wrist's frame [B, T, 3] (MJX or C qpos): what a grip
    that holds keeps fixed through any motion of the robot."""
    m = env.mj_model
    d = mujoco.MjData(m)
    w, c = env._gripper_body, env._cup_body
    out = np.zeros(qpos.shape[:2] + (3,))
    for b in range(qpos.shape[0]):
        for t in range(qpos.shape[1]):
            d.qpos[:] = qpos[b, t]
            mujoco.mj_kinematics(m, d)
            out[b, t] = d.xmat[w].reshape(3, 3).T @ (d.xpos[c] - d.xpos[w])
    return out


def moved_in_grip_mm(env: CupPlacementEnv, qpos: np.ndarray, settle_steps: int
                     ) -> np.ndarray:
    """How far the cup moved in the grip after it settled, worst over time [B] (mm)."""
    p = cup_in_wrist(env, qpos)
    return 1000.0 * np.linalg.norm(p[:, settle_steps:] - p[:, settle_steps:settle_steps + 1],
                                   axis=-1).max(1)


def cup_energy(env: CupPlacementEnv, qpos: np.ndarray, qvel: np.ndarray) -> np.ndarray:
    """Kinetic + potential energy of the cup (J) per step."""
    m = env.mj_model
    b = env._cup_body
    mass, inertia = float(m.body_mass[b]), np.asarray(m.body_inertia[b])
    v = env._cup_vadr
    lin, ang = qvel[..., v:v + 3], qvel[..., v + 3:v + 6]  # ang in the cup's own frame
    return (0.5 * mass * (lin ** 2).sum(-1) + 0.5 * (inertia * ang ** 2).sum(-1)
            + mass * 9.81 * cup_pos(env, qpos)[..., 2])


def first_touch(env: CupPlacementEnv, qpos: np.ndarray, moved: float = 5e-4) -> np.ndarray:
    """The first step at which the cup has moved ``moved`` m from its start [B]."""
    p = cup_pos(env, qpos)
    d = np.linalg.norm(p - p[:, :1], axis=-1)
    hit = d > moved
    return np.where(hit.any(1), hit.argmax(1), -1)
