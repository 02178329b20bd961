"""The Stretch RE1 cup-placement task as a brax-compatible MJX environment.

One class, `CupPlacementEnv`, with ``reset``/``step``; observations, success and the
reward context are small named functions of the physics state (MuJoCo Playground
style).  Every per-episode quantity (goal, actuator targets, time) lives in the MJX
``Data`` itself, so brax's auto-reset wrapper, which restores ``pipeline_state``,
restores the whole episode.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from importlib import resources
from typing import Any

import jax
import jax.numpy as jp
import mujoco
from brax import math as brax_math
from brax.envs.base import Env, State
from mujoco import mjx

from mjx_stretch.rewards import (
    HandCodedReward,
    HandCodedRewardConfig,
    RewardContext,
    RewardFn,
    cup_base,
    dummy_context,
)

ASSET = "stretch_cup.xml"

# Observation layout, field by field (docs: mjx_stretch/MODEL.md).
OBS_FIELDS: tuple[tuple[str, int], ...] = (
    ("base_xy", 2),  # world position of the base
    ("base_yaw_cos_sin", 2),
    ("lift", 1),  # m, 0..1.10
    ("arm", 1),  # m, 0..0.52
    ("wrist_yaw_cos_sin", 2),
    ("finger", 1),  # m, half aperture measured at one finger, 0..0.045
    ("base_vel", 3),  # vx, vy (world), yaw rate
    ("joint_vel", 4),  # lift, arm, wrist yaw, finger
    ("gripper_pos", 3),  # point between the fingers, world
    ("cup_pos", 3),  # cup centre, world
    ("cup_up", 3),  # cup's z axis, world (tilt)
    ("gripper_to_cup", 3),  # cup - gripper, world
    ("gripper_to_cup_local", 3),  # the same vector in the gripper's frame
    ("cup_to_goal", 3),  # goal - cup base, world
    ("aperture", 1),  # m, distance between the finger surfaces
    ("phase", 1),  # t / episode duration, 0..1
    ("command", 6),  # commanded speed of each action channel, fraction of its maximum
)
OBS_SIZE = sum(n for _, n in OBS_FIELDS)

ACTION_NAMES = ("right_wheel", "left_wheel", "lift", "arm", "wrist_yaw", "gripper")

# Robot joints in qpos order; each has a position servo of the same name, except the
# fingers, which one "gripper" servo drives (finger_r mirrors finger_l).
JOINTS = ("base_x", "base_y", "base_yaw", "lift", "arm", "wrist_yaw", "finger_l", "finger_r")
ACTUATORS = ("base_x", "base_y", "base_yaw", "lift", "arm", "wrist_yaw", "gripper")
PADS = (("pad_l_top", "pad_l_low"), ("pad_r_top", "pad_r_low"))

# The episode's memory, kept in ``Data.userdata`` so brax's auto-reset restores it with
# the physics: name -> (start, size).  "command" is the commanded speed of each action
# channel; the rest is what `RewardContext` reports beyond the current step.
_A = len(ACTION_NAMES)
USERDATA: dict[str, tuple[int, int]] = {
    "command": (0, _A),
    "prev_action": (_A, _A),
    "start_cup_pos": (2 * _A, 3),
    "start_gripper_pos": (2 * _A + 3, 3),
    "gripper_hist": (2 * _A + 6, 6),  # gripper at steps t-2 and t-1
    # The grasp lock's weld pose: the cup's position and orientation in the wrist's
    # frame when the grip closed on it (`CupPlacementEnv._grasp_lock`).
    "lock_pose": (2 * _A + 12, 7),
}
USERDATA_SIZE = sum(n for _, n in USERDATA.values())

# The grasp lock engages only with the fingers held apart by the cup: each at least
# this much short of its radius (m; a grip presses the pads about 1 mm in).
_LOCK_APERTURE_SLACK = 0.004

# The info key under which a state records its last step's reward inputs (the
# `RewardContext` and the unstable flag), with ``record_reward_inputs=True``.
REWARD_INPUTS = "reward_inputs"


def _ud(userdata: jax.Array, name: str) -> jax.Array:
    start, n = USERDATA[name]
    return userdata[start:start + n]


def _set_ud(userdata: jax.Array, **values: jax.Array) -> jax.Array:
    for name, v in values.items():
        start, n = USERDATA[name]
        userdata = userdata.at[start:start + n].set(jp.ravel(v))
    return userdata


def _check_range(name: str, lo_hi: tuple[float, float]) -> None:
    if len(lo_hi) != 2:
        raise ValueError(f"EnvConfig.{name} must be a (low, high) pair, got {lo_hi!r}")
    lo, hi = lo_hi
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"EnvConfig.{name} must be finite, got {lo_hi!r}")
    if lo > hi:
        raise ValueError(f"EnvConfig.{name} is an empty range: low {lo} > high {hi}")


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Task, physics and randomisation settings.  Every field can be overridden.

    Positions of the cup and goal are drawn in the robot's spawn frame (x forward,
    y left); the arm reaches to the right (-y), so the workspace is at negative y
    along the arm's line x = -0.05.
    """

    episode_length: int = 100  # control steps; fixed horizon, no early termination
    control_dt: float = 0.1  # s per action (Assistive Gym: 0.02 s x 5)
    physics_dt: float = 0.01  # s per MJX step
    cup_mass: float = 0.2  # kg
    # Randomisation of each episode's start.
    base_xy_noise: float = 0.03  # m, uniform +-
    base_yaw_noise: float = 0.15  # rad, uniform +-
    cup_x_range: tuple[float, float] = (-0.15, 0.05)  # m, spawn frame
    cup_y_range: tuple[float, float] = (-0.62, -0.45)
    goal_dist_range: tuple[float, float] = (0.15, 0.30)  # m from the cup
    goal_x_range: tuple[float, float] = (-0.35, 0.25)  # goal kept inside these bounds
    goal_y_range: tuple[float, float] = (-0.78, -0.38)
    lift_init_range: tuple[float, float] = (0.12, 0.30)
    arm_init_range: tuple[float, float] = (0.0, 0.15)
    # Success: the cup's base rests upright on the goal marker.
    goal_radius: float = 0.06  # m, marker radius; the cup base centre must lie inside
    success_max_base_height: float = 0.012  # m above the floor
    success_min_upright: float = 0.9  # cos of tilt
    # The robot's motion limits (stretch_body's "max" motion profile for the RE1) bound
    # how fast each commanded speed may change and how fast each target moves.
    max_wheel_speed: float = 0.3  # m/s at each wheel
    max_lift_speed: float = 0.15  # m/s
    max_arm_speed: float = 0.3  # m/s
    max_wrist_speed: float = 3.0  # rad/s
    max_gripper_speed: float = 0.1  # m/s of half aperture
    max_wheel_accel: float = 0.4  # m/s^2 at each wheel
    max_lift_accel: float = 0.3  # m/s^2
    max_arm_accel: float = 0.3  # m/s^2
    max_wrist_accel: float = 10.0  # rad/s^2
    max_gripper_accel: float = 1.0  # m/s^2 of half aperture
    wheel_separation: float = 0.3153  # m
    # A target may lead its joint by the servo's tracking lag at full speed, one control
    # step of travel, and this margin (m or rad), so a blocked joint does not wind up.
    target_lag_margin: float = 0.05
    # Instability guard: beyond these the episode ends with `unstable`.
    max_qvel: float = 50.0
    max_abs_qpos: float = 20.0
    reward: HandCodedRewardConfig = HandCodedRewardConfig()
    # MJX backend: "jax" (any device) or "warp" (MuJoCo Warp; CUDA GPU, needs warp-lang).
    impl: str = "jax"
    # Warp only: contact capacity summed over every env of the largest batch any program
    # runs (Warp's contact buffer has no env axis; about 32 an env here, and a batch
    # past it loses contacts), required; constraint rows per env (0: mujoco_warp's
    # guess from nv, 64, fewer than the 80 elliptic rows this model can use).
    warp_naconmax: int = 0
    warp_njmax: int = 128

    def __post_init__(self) -> None:
        if not isinstance(self.episode_length, int) or self.episode_length <= 0:
            raise ValueError(f"EnvConfig.episode_length must be a positive int, got "
                             f"{self.episode_length!r}")
        for name in ("control_dt", "physics_dt", "cup_mass", "goal_radius", "max_qvel",
                     "max_abs_qpos", "max_wheel_speed", "max_lift_speed", "max_arm_speed",
                     "max_wrist_speed", "max_gripper_speed", "max_wheel_accel",
                     "max_lift_accel", "max_arm_accel", "max_wrist_accel",
                     "max_gripper_accel", "wheel_separation", "target_lag_margin",
                     "success_max_base_height"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EnvConfig.{name} must be a positive number, got {v!r}")
        ratio = self.control_dt / self.physics_dt
        if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
            raise ValueError(f"EnvConfig.control_dt ({self.control_dt}) must be a whole "
                             f"multiple of physics_dt ({self.physics_dt})")
        for name in ("cup_x_range", "cup_y_range", "goal_dist_range", "goal_x_range",
                     "goal_y_range", "lift_init_range", "arm_init_range"):
            _check_range(name, tuple(getattr(self, name)))
        if self.goal_dist_range[0] <= self.goal_radius:
            raise ValueError("EnvConfig.goal_dist_range must start beyond goal_radius, "
                             "or some episodes would begin already solved")
        if not (0.0 < self.success_min_upright <= 1.0):
            raise ValueError("EnvConfig.success_min_upright must be in (0, 1]")
        if not (0.0 <= self.lift_init_range[0] and self.lift_init_range[1] <= 1.10):
            raise ValueError("EnvConfig.lift_init_range must lie within the lift's 0..1.10 m")
        if not (0.0 <= self.arm_init_range[0] and self.arm_init_range[1] <= 0.52):
            raise ValueError("EnvConfig.arm_init_range must lie within the arm's 0..0.52 m")
        if self.impl not in ("jax", "warp"):
            raise ValueError(f"EnvConfig.impl must be 'jax' or 'warp', got {self.impl!r}")
        for name in ("warp_naconmax", "warp_njmax"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"EnvConfig.{name} must be an int >= 0, got {v!r}")
        if self.impl == "warp" and self.warp_naconmax == 0:
            raise ValueError("EnvConfig.warp_naconmax must be set for the Warp backend: "
                             "the contact capacity of the largest batch, about 32 x envs")

    @property
    def n_substeps(self) -> int:
        return round(self.control_dt / self.physics_dt)

    @property
    def max_speeds(self) -> tuple[float, ...]:
        """Per action channel (ACTION_NAMES), in m/s or rad/s."""
        return (self.max_wheel_speed, self.max_wheel_speed, self.max_lift_speed,
                self.max_arm_speed, self.max_wrist_speed, self.max_gripper_speed)

    @property
    def max_accels(self) -> tuple[float, ...]:
        """Per action channel (ACTION_NAMES), in m/s^2 or rad/s^2."""
        return (self.max_wheel_accel, self.max_wheel_accel, self.max_lift_accel,
                self.max_arm_accel, self.max_wrist_accel, self.max_gripper_accel)


def load_mj_model(config: EnvConfig = EnvConfig()) -> mujoco.MjModel:
    """The MuJoCo model with the config's physics settings applied."""
    xml = resources.files("mjx_stretch").joinpath("assets", ASSET).read_text()
    model = mujoco.MjModel.from_xml_string(xml)
    model.opt.timestep = config.physics_dt
    cup = model.body("cup").id
    scale = config.cup_mass / model.body_mass[cup]
    model.body_mass[cup] = config.cup_mass
    model.body_inertia[cup] *= scale
    return model


@dataclasses.dataclass(frozen=True)
class Physics:
    """An MJX model and its jitted physics: ``forward(data)`` and
    ``integrate(data, start, end)``, one control step of substeps with the servo
    targets ramped from ``start`` to ``end``.

    Jitted on their own so that JAX traces them once and every program that steps an
    env reuses the trace (tracing MJX takes seconds, and a study builds dozens of
    programs); XLA inlines the calls. They read no reward params, which may be another
    program's tracers (`CupPlacementEnv.with_reward_params`).
    """

    model: mjx.Model
    forward: Callable[[mjx.Data], mjx.Data]
    integrate: Callable[[mjx.Data, jax.Array, jax.Array], mjx.Data]


LOCK = "grasp_lock"  # the weld equality of the grasp lock (assets/stretch_cup.xml)


def with_lock_pose(model: mjx.Model, lock_eq: int, pose: jax.Array) -> mjx.Model:
    """``model`` with the grasp lock's weld holding the cup at ``pose`` (position and
    quaternion in the wrist's frame). MuJoCo keeps a weld's relative pose in the model
    (``eq_data[3:10]``); each env's lock has its own, so the step sets it per env."""
    return model.replace(eq_data=model.eq_data.at[lock_eq, 3:10].set(pose))


def make_physics(mj_model: mujoco.MjModel, config: EnvConfig) -> Physics:
    """`Physics` of ``mj_model`` on this process's own device (under jax.distributed,
    jax.devices()[0] may belong to another host, and a closed-over array there cannot
    be compiled here)."""
    model = mjx.put_model(mj_model, device=jax.local_devices()[0], impl=config.impl)
    if config.impl == "warp":
        # The solver stops at the model's iteration caps by design (the settings the
        # fidelity suite measured); Warp would say so at every step, tens of MB of log.
        # Capacity overflows (contacts, constraint rows) still warn.
        from mujoco.mjx.third_party.mujoco_warp import OverflowType

        caps = OverflowType.ITERATIONS | OverflowType.LS_ITERATIONS
        model = model.tree_replace(
            {"opt._impl.warn_overflow": int(model.opt._impl.warn_overflow) & ~int(caps)})
    n = config.n_substeps
    lock_eq = mj_model.equality(LOCK).id

    def integrate(data: mjx.Data, start: jax.Array, end: jax.Array) -> mjx.Data:
        m = with_lock_pose(model, lock_eq, _ud(data.userdata, "lock_pose"))

        def substep(i: jax.Array, d: mjx.Data) -> mjx.Data:
            # Servo targets move smoothly through the control step, as a motion profile
            # would: a target that jumps every 0.1 s shakes whatever the gripper holds.
            ctrl = start + (end - start) * ((i + 1) / n)
            return mjx.step(m, d.replace(ctrl=ctrl))

        return jax.lax.fori_loop(0, n, substep, data)

    return Physics(model, jax.jit(lambda d: mjx.forward(model, d)), jax.jit(integrate))


@functools.lru_cache(maxsize=16)
def shared_physics(config: EnvConfig) -> Physics:
    """The `Physics` of ``config``'s model, one per config in a process: every env
    built with equal configs (a study builds many) shares its traces."""
    return make_physics(load_mj_model(config), config)


class CupPlacementEnv(Env):
    """Move the cup's base onto the blue goal marker (lift, slide, any way).

    Actions in [-1, 1]^6 (right wheel, left wheel, lift, arm, wrist yaw, gripper) ask
    for a speed, as a fraction of each channel's maximum.  The commanded speed follows
    the request within the channel's acceleration limit, and each servo target moves
    at the commanded speed, ramped over the physics substeps.
    """

    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        reward_fn: RewardFn | None = None,
        reward_params: Any = None,
        record_reward_inputs: bool = False,
    ) -> None:
        self.config = config
        # With it, every state's info[REWARD_INPUTS] holds what the last step's reward
        # read, so a replay buffer can recompute that reward under new params
        # (`reward_from_inputs`). Off by default: no other program carries the bytes.
        self.record_reward_inputs = record_reward_inputs
        self.mj_model = load_mj_model(config)
        self._physics = shared_physics(config)
        self.mjx_model = self._physics.model
        self.reward_fn: RewardFn = reward_fn if reward_fn is not None else HandCodedReward(
            config.reward)
        self._reward_params = (self.reward_fn.init_params() if reward_params is None
                               else reward_params)
        m = self.mj_model
        if m.nuserdata != USERDATA_SIZE:
            raise ValueError(f"{ASSET} must declare <size nuserdata="
                             f"\"{USERDATA_SIZE}\"/> for the episode's memory (env.USERDATA)")
        # Indices by name (MuJoCo Playground style): nothing below assumes a layout.
        self._qadr = {j: int(m.jnt_qposadr[m.joint(j).id]) for j in JOINTS}
        self._vadr = {j: int(m.jnt_dofadr[m.joint(j).id]) for j in JOINTS}
        self._robot_q = jp.array([self._qadr[j] for j in JOINTS])
        self._act = {a: m.actuator(a).id for a in ACTUATORS}
        cup_joint = m.body("cup").jntadr[0]
        self._cup_qadr = int(m.jnt_qposadr[cup_joint])
        self._cup_vadr = int(m.jnt_dofadr[cup_joint])
        self._grasp_site = m.site("grasp").id
        self._cup_body = m.body("cup").id
        self._gripper_body = m.body("wrist").id
        self._cup_half_height = float(m.geom("cup_shell").size[1])
        self._cup_radius = float(m.geom("cup_shell").size[0])
        self._touch_adr = tuple(
            tuple(int(m.sensor_adr[m.sensor(f"touch_{g}").id]) for g in pads) for pads in PADS)
        self._mast_x = float(m.body("lift").pos[0])  # the arm's line in the base frame
        self._lock_eq = m.equality(LOCK).id
        # The grasp site in the wrist's frame, and how far along the pointing axis (the
        # wrist's y) a pad reaches from it: half its length plus its radius.
        self._grasp_local = jp.asarray(m.site_pos[self._grasp_site], jp.float32)
        pad = m.geom(PADS[0][0])
        self._pad_reach = float(pad.size[1] + pad.size[0])
        if (m.eq_type[self._lock_eq] != mujoco.mjtEq.mjEQ_WELD
                or m.eq_obj1id[self._lock_eq] != self._gripper_body
                or m.eq_obj2id[self._lock_eq] != self._cup_body):
            raise ValueError(f"{ASSET}: equality {LOCK!r} must weld body1 'wrist' to "
                             "body2 'cup'")
        if m.site_bodyid[self._grasp_site] != self._gripper_body:
            raise ValueError(f"{ASSET}: site 'grasp' must be on body 'wrist'")
        self._lead_cap = self._target_lead_caps()

    def _target_lead_caps(self) -> jax.Array:
        """How far each servo target (base x, y, yaw, lift, arm, wrist) may lead its joint.

        A position servo tracking a target that moves at speed v lags it by
        (kv + damping) * v / kp, and the target is set a whole control step ahead; the
        cap is both at the joint's top speed plus a margin, so the RE1's top speeds are
        reachable and a blocked joint's target stops.
        """
        cfg, m = self.config, self.mj_model
        base_omega = 2.0 * cfg.max_wheel_speed / cfg.wheel_separation
        top = {"base_x": cfg.max_wheel_speed, "base_y": cfg.max_wheel_speed,
               "base_yaw": base_omega, "lift": cfg.max_lift_speed, "arm": cfg.max_arm_speed,
               "wrist_yaw": cfg.max_wrist_speed}
        caps = []
        for name, v in top.items():
            a = self._act[name]
            kp, kv = float(m.actuator_gainprm[a, 0]), -float(m.actuator_biasprm[a, 2])
            damping = float(m.dof_damping[self._vadr[name]])
            caps.append((kv + damping) * v / kp + v * cfg.control_dt + cfg.target_lag_margin)
        return jp.array(caps, jp.float32)

    # -- brax Env API ---------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return OBS_SIZE

    @property
    def action_size(self) -> int:
        return len(ACTION_NAMES)

    @property
    def backend(self) -> str:
        return "mjx"

    @property
    def dt(self) -> float:
        return self.config.control_dt

    @property
    def reward_params(self) -> Any:
        return self._reward_params

    def with_reward_params(self, params: Any) -> CupPlacementEnv:
        """The same env (same compiled model) bound to other reward parameters."""
        env = copy.copy(self)
        env._reward_params = params
        return env

    def with_model(self, mj_model: mujoco.MjModel) -> CupPlacementEnv:
        """The same env on a modified copy of its MjModel (benchmarks of model
        variants), with physics of its own instead of the config's shared one."""
        env = copy.copy(self)
        env.mj_model = mj_model
        env._physics = make_physics(mj_model, self.config)
        env.mjx_model = env._physics.model
        return env

    def reset(self, rng: jax.Array) -> State:
        cfg = self.config
        keys = jax.random.split(rng, 8)
        u = lambda k, lo_hi, shape=(): jax.random.uniform(  # noqa: E731
            k, shape, minval=lo_hi[0], maxval=lo_hi[1])
        base_xy = u(keys[0], (-cfg.base_xy_noise, cfg.base_xy_noise), (2,))
        base_yaw = u(keys[1], (-cfg.base_yaw_noise, cfg.base_yaw_noise))
        cup_local = jp.array([self._mast_x + u(keys[2], cfg.cup_x_range),
                              u(keys[3], cfg.cup_y_range)])
        goal_local = self._sample_goal(keys[4], cup_local)
        rot = _rot2(base_yaw)
        cup_xy = base_xy + rot @ cup_local
        goal_xy = base_xy + rot @ goal_local
        cup_yaw = u(keys[5], (-math.pi, math.pi))
        lift = u(keys[6], cfg.lift_init_range)
        arm = u(keys[7], cfg.arm_init_range)
        finger = jp.float32(0.04)

        data = self._make_data()
        robot = jp.stack([base_xy[0], base_xy[1], base_yaw, lift, arm, jp.float32(0.0),
                          finger, finger])
        qpos = data.qpos.at[self._robot_q].set(robot)
        c = self._cup_qadr
        qpos = qpos.at[c:c + 7].set(jp.array([
            cup_xy[0], cup_xy[1], self._cup_half_height,
            jp.cos(cup_yaw / 2), 0.0, 0.0, jp.sin(cup_yaw / 2)]))
        data = data.replace(
            qpos=qpos, ctrl=self._joint_targets(qpos),
            userdata=jp.zeros_like(data.userdata),
            mocap_pos=jp.array([[goal_xy[0], goal_xy[1], 0.0]]),
        )
        data = self._physics.forward(data)
        grip0 = data.site_xpos[self._grasp_site]
        data = data.replace(userdata=_set_ud(
            data.userdata, start_cup_pos=data.xpos[self._cup_body], start_gripper_pos=grip0,
            gripper_hist=jp.stack([grip0, grip0])))
        obs = self._observation(data)
        feats = self._physics_features(data)
        metrics = self._metrics(
            feats, jp.zeros(()), {k: jp.zeros(()) for k in self._reward_term_names()},
            jp.zeros(()), jp.zeros(()), jp.zeros(()))
        info = {}
        if self.record_reward_inputs:  # zeros: no step yet (the structure a step returns)
            info[REWARD_INPUTS] = {"ctx": dummy_context(OBS_SIZE, self.action_size),
                                   "unstable": jp.zeros(())}
        return State(pipeline_state=data, obs=obs, reward=jp.zeros(()), done=jp.zeros(()),
                     metrics=metrics, info=info)

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        if action.shape != (self.action_size,):
            raise ValueError(f"CupPlacementEnv.step takes one action of shape "
                             f"({self.action_size},), got {action.shape}; vmap the step "
                             "for a batch")
        prev = state.pipeline_state
        # A non-finite action ends the episode like unstable physics: the state stays.
        invalid = ~jp.all(jp.isfinite(action))
        action = jp.clip(jp.where(invalid, 0.0, action), -1.0, 1.0)
        command = self._next_command(prev, action)
        targets = self._next_targets(prev, command)
        start = self._grasp_lock(prev.replace(
            userdata=_set_ud(prev.userdata, command=command)), targets)
        data = self._physics.integrate(start, prev.ctrl, targets)
        grip_before = prev.site_xpos[self._grasp_site]
        hist = _ud(prev.userdata, "gripper_hist").reshape(2, 3)
        data = data.replace(userdata=_set_ud(
            data.userdata, prev_action=action, gripper_hist=jp.stack([hist[1], grip_before])))

        unstable = self._is_unstable(data) | invalid
        # Keep the last finite state: no NaN ever reaches an observation or a learner.
        # (Data.where: Warp's shared contact buffer is not per env and must not be mixed.)
        data = data.where(unstable, prev)
        obs = self._observation(data)
        feats = self._physics_features(data)
        ud = prev.userdata
        ctx = RewardContext(
            obs=state.obs, action=action, next_obs=obs, gripper_pos=feats["gripper_pos"],
            cup_pos=feats["cup_pos"], goal_pos=feats["goal_pos"], cup_up=feats["cup_up"],
            grasped=feats["grasped"], success=feats["success"],
            prev_action=_ud(ud, "prev_action"),
            step=jp.round(prev.time / cfg.control_dt).astype(jp.float32),
            horizon=jp.float32(cfg.episode_length),
            start_cup_pos=_ud(ud, "start_cup_pos"),
            start_gripper_pos=_ud(ud, "start_gripper_pos"),
            cup_pos_before=prev.xpos[self._cup_body],
            cup_up_before=prev.xmat[self._cup_body][:, 2],
            gripper_hist=jp.concatenate([hist, grip_before[None]]))
        unstable_f = unstable.astype(jp.float32)
        reward, terms = self.paid_reward(self._reward_params, ctx, unstable_f)
        done = jp.maximum(state.done, unstable_f)
        # Keep keys a wrapper added (brax's evaluator adds 'reward'), update ours.
        metrics = {**state.metrics, **self._metrics(
            feats, unstable_f, terms, reward, invalid.astype(jp.float32),
            self.grasp_locked(data))}
        info = state.info
        if self.record_reward_inputs:
            info = {**info, REWARD_INPUTS: {"ctx": ctx, "unstable": unstable_f}}
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                             metrics=metrics, info=info)

    def paid_reward(self, params: Any, ctx: RewardContext, unstable: jax.Array
                    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """The reward (and terms) a step pays for ``ctx``: ``reward_fn(params, ctx)``,
        0 on an unstable step (whose context is the kept, stale state) and never
        non-finite. The one rule, for the step and for relabelling stored steps."""
        reward, terms = self.reward_fn(params, ctx)
        bad = unstable > 0
        reward = jp.where(bad, 0.0, jp.nan_to_num(reward, nan=0.0, posinf=0.0, neginf=0.0))
        return reward, {k: jp.where(bad, 0.0, v) for k, v in terms.items()}

    def reward_from_inputs(self, params: Any, inputs: Mapping[str, Any]) -> jax.Array:
        """The reward of a recorded step (``info[REWARD_INPUTS]``) under ``params``: what
        the step would have paid had the env been bound to them."""
        return self.paid_reward(params, inputs["ctx"], inputs["unstable"])[0]

    # -- pieces of the step -----------------------------------------------------------
    def _make_data(self) -> mjx.Data:
        """A fresh ``Data`` for the configured backend (Warp builds it from the MjModel,
        with the contact and constraint capacities of `EnvConfig`)."""
        cfg = self.config
        if cfg.impl == "jax":
            return mjx.make_data(self.mjx_model)
        return mjx.make_data(self.mj_model, impl="warp", naconmax=cfg.warp_naconmax,
                             njmax=cfg.warp_njmax or None)

    def _sample_goal(self, key: jax.Array, cup_local: jax.Array) -> jax.Array:
        """A goal at the configured distance from the cup, inside the workspace bounds.

        Draws 16 candidates and keeps the first inside the bounds (jit-friendly
        rejection sampling); the bounds are wide enough that one almost always is.
        """
        cfg = self.config
        k1, k2 = jax.random.split(key)
        ang = jax.random.uniform(k1, (16,), minval=-math.pi, maxval=math.pi)
        dist = jax.random.uniform(k2, (16,), minval=cfg.goal_dist_range[0],
                                  maxval=cfg.goal_dist_range[1])
        cand = cup_local[None] + dist[:, None] * jp.stack([jp.cos(ang), jp.sin(ang)], -1)
        lo = jp.array([self._mast_x + cfg.goal_x_range[0], cfg.goal_y_range[0]])
        hi = jp.array([self._mast_x + cfg.goal_x_range[1], cfg.goal_y_range[1]])
        ok = jp.all((cand >= lo) & (cand <= hi), axis=-1)
        return cand[jp.argmax(ok)]

    def _joint_targets(self, qpos: jax.Array) -> jax.Array:
        """Servo targets that hold the robot where ``qpos`` has it."""
        q = {j: qpos[a] for j, a in self._qadr.items()}
        targets = [q[a] for a in ACTUATORS[:-1]] + [q["finger_l"]]
        return jp.stack(targets).astype(jp.float32)

    def _next_command(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        """Commanded speeds (m/s, rad/s): the request, reached within the accel limits."""
        cfg = self.config
        want = action * jp.array(cfg.max_speeds, jp.float32)
        step = jp.array(cfg.max_accels, jp.float32) * cfg.control_dt
        prev = _ud(data.userdata, "command")
        return jp.clip(want, prev - step, prev + step)

    def _next_targets(self, data: mjx.Data, command: jax.Array) -> jax.Array:
        """Move each servo target at its commanded speed for one control step."""
        cfg, dt = self.config, self.config.control_dt
        ctrl, q = data.ctrl, data.qpos
        a = self._act
        v_r, v_l = command[0], command[1]
        v = 0.5 * (v_r + v_l)
        omega = (v_r - v_l) / cfg.wheel_separation
        yaw_mid = ctrl[a["base_yaw"]] + 0.5 * omega * dt
        base = jp.stack([ctrl[a["base_x"]] + v * jp.cos(yaw_mid) * dt,
                         ctrl[a["base_y"]] + v * jp.sin(yaw_mid) * dt,
                         ctrl[a["base_yaw"]] + omega * dt])
        joints = jp.stack([ctrl[a[j]] for j in ("lift", "arm", "wrist_yaw")]) + command[2:5] * dt
        new = jp.concatenate([base, joints])
        now = jp.stack([q[self._qadr[j]] for j in ACTUATORS[:-1]])
        new = jp.clip(new, now - self._lead_cap, now + self._lead_cap)
        # The gripper's target may run ahead of the fingers: that is how it squeezes.
        grip = ctrl[a["gripper"]] + command[5] * dt
        new = jp.concatenate([new, grip[None]])
        lo, hi = self.mjx_model.actuator_ctrlrange[:, 0], self.mjx_model.actuator_ctrlrange[:, 1]
        return jp.clip(new, lo, hi)

    def _grasp_lock(self, data: mjx.Data, targets: jax.Array) -> mjx.Data:
        """Switch the grasp lock for the coming control step.

        The lock holds while the gripper squeezes (its servo target inside the fingers)
        and engages when it squeezes with both fingers on the cup and the cup between
        them; opening releases it.
        On engaging, the weld takes the cup's pose in the wrist's frame as the last
        physics step's kinematics have it (10 ms old: a held cup barely moves in the
        grip), so the cup does not jump; the pads' contacts still act, and the weld's
        forces act on the robot like a grip's.
        """
        q_finger = data.qpos[self._qadr["finger_l"]]
        squeezing = targets[self._act["gripper"]] < q_finger - 1e-3
        was = data.eq_active[self._lock_eq].astype(bool)
        w, c = self._gripper_body, self._cup_body
        rel_pos = data.xmat[w].T @ (data.xpos[c] - data.xpos[w])
        rel_quat = brax_math.quat_mul(brax_math.quat_inv(data.xquat[w]), data.xquat[c])
        # A grasp has the cup between the fingers: they stand about its width apart and
        # its axis lies along the pads, not beyond their tips (a closed gripper poking
        # the cup touches it with both pads' ends, and must push, not grab).
        apart = q_finger >= self._cup_radius - _LOCK_APERTURE_SLACK
        along = jp.abs(rel_pos[1] - self._grasp_local[1]) <= self._pad_reach
        lock = squeezing & (was | ((self._touching(data) > 0) & apart & along))
        pose = jp.where(lock & ~was, jp.concatenate([rel_pos, rel_quat]),
                        self.lock_pose(data))
        return data.replace(eq_active=data.eq_active.at[self._lock_eq].set(lock),
                            userdata=_set_ud(data.userdata, lock_pose=pose))

    def grasp_locked(self, data: mjx.Data) -> jax.Array:
        """Whether the grasp lock held the cup through the last control step (1/0)."""
        return data.eq_active[self._lock_eq].astype(jp.float32)

    def lock_pose(self, data: mjx.Data) -> jax.Array:
        """The pose at which the grasp lock's weld holds the cup (wrist frame)."""
        return _ud(data.userdata, "lock_pose")

    def _is_unstable(self, data: mjx.Data) -> jax.Array:
        finite = jp.all(jp.isfinite(data.qpos)) & jp.all(jp.isfinite(data.qvel))
        # The base's heading winds up without bound as it turns (a hinge, not a blow-up).
        q = data.qpos.at[self._qadr["base_yaw"]].set(0.0)
        bounded = (jp.max(jp.abs(data.qvel)) < self.config.max_qvel) & (
            jp.max(jp.abs(q)) < self.config.max_abs_qpos)
        return ~(finite & bounded)

    def _touching(self, data: mjx.Data) -> jax.Array:
        """Both fingers touch the cup (MuJoCo contact sensors on the pads)."""
        touching = [jp.any(jp.stack([data.sensordata[i] > 0 for i in adrs])) for adrs in
                    self._touch_adr]
        return (touching[0] & touching[1]).astype(jp.float32)

    def _grasped(self, data: mjx.Data) -> jax.Array:
        """The gripper holds the cup: both fingers touch it, or the grasp lock holds it
        (a locked cup stays in the squeezing grip even where one pad's contact flickers
        with the mirrored finger's lag)."""
        return jp.maximum(self._touching(data), self.grasp_locked(data))

    def _physics_features(self, data: mjx.Data) -> dict[str, jax.Array]:
        cfg = self.config
        cup_pos = data.xpos[self._cup_body]
        cup_up = data.xmat[self._cup_body][:, 2]
        goal = data.mocap_pos[0]
        base = cup_base(cup_pos, cup_up, self._cup_half_height)
        on_goal = jp.linalg.norm(base[:2] - goal[:2]) < cfg.goal_radius
        resting = base[2] < cfg.success_max_base_height
        upright = cup_up[2] > cfg.success_min_upright
        return {
            "qpos": data.qpos,
            "cup_pos": cup_pos,
            "cup_up": cup_up,
            "gripper_pos": data.site_xpos[self._grasp_site],
            "goal_pos": goal,
            "grasped": self._grasped(data),
            "success": (on_goal & resting & upright).astype(jp.float32),
        }

    def trajectory_features(self, state: State) -> dict[str, jax.Array]:
        """What datasets store per step and simulated raters read (unbatched)."""
        return self._physics_features(state.pipeline_state)

    def success(self, state: State) -> jax.Array:
        """The paper's test: the cup's base rests upright on the goal marker."""
        return self._physics_features(state.pipeline_state)["success"]

    def joint_positions(self, qpos: jax.Array) -> dict[str, jax.Array]:
        """The robot's joint positions by name, from a qpos vector (or batch of them)."""
        return {j: qpos[..., a] for j, a in self._qadr.items()}

    def _observation(self, data: mjx.Data) -> jax.Array:
        q, qd = data.qpos, data.qvel
        j = {k: q[a] for k, a in self._qadr.items()}
        jv = {k: qd[a] for k, a in self._vadr.items()}
        grip = data.site_xpos[self._grasp_site]
        grip_rot = data.xmat[self._gripper_body]
        cup = data.xpos[self._cup_body]
        up = data.xmat[self._cup_body][:, 2]
        to_cup = cup - grip
        goal = data.mocap_pos[0]
        finger = 0.5 * (j["finger_l"] + j["finger_r"])
        duration = self.config.episode_length * self.config.control_dt
        command = _ud(data.userdata, "command") / jp.array(self.config.max_speeds)
        fields = {
            "base_xy": jp.stack([j["base_x"], j["base_y"]]),
            "base_yaw_cos_sin": jp.stack([jp.cos(j["base_yaw"]), jp.sin(j["base_yaw"])]),
            "lift": j["lift"][None],
            "arm": j["arm"][None],
            "wrist_yaw_cos_sin": jp.stack([jp.cos(j["wrist_yaw"]), jp.sin(j["wrist_yaw"])]),
            "finger": finger[None],
            "base_vel": jp.stack([jv["base_x"], jv["base_y"], jv["base_yaw"]]),
            "joint_vel": jp.stack([jv["lift"], jv["arm"], jv["wrist_yaw"],
                                   0.5 * (jv["finger_l"] + jv["finger_r"])]),
            "gripper_pos": grip,
            "cup_pos": cup,
            "cup_up": up,
            "gripper_to_cup": to_cup,
            "gripper_to_cup_local": grip_rot.T @ to_cup,
            "cup_to_goal": goal - cup_base(cup, up, self._cup_half_height),
            "aperture": (2.0 * finger)[None],
            "phase": jp.clip(data.time / duration, 0.0, 1.0)[None],
            "command": command,
        }
        obs = jp.concatenate([fields[name] for name, _ in OBS_FIELDS])
        return jp.clip(jp.nan_to_num(obs), -100.0, 100.0)

    def _reward_term_names(self) -> tuple[str, ...]:
        dummy = dummy_context(OBS_SIZE, self.action_size)
        _, terms = jax.eval_shape(lambda: self.reward_fn(self._reward_params, dummy))
        return tuple(terms)

    def _metrics(self, feats: dict[str, jax.Array], unstable: jax.Array,
                 terms: dict[str, jax.Array], reward: jax.Array,
                 invalid_action: jax.Array, locked: jax.Array) -> dict[str, jax.Array]:
        cup_base_pos = cup_base(feats["cup_pos"], feats["cup_up"], self._cup_half_height)
        metrics = {f"reward/{k}": jp.asarray(v, jp.float32) for k, v in terms.items()}
        metrics.update(
            success=feats["success"],
            grasped=feats["grasped"],
            grasp_locked=locked,
            cup_height=cup_base_pos[2],
            cup_upright=feats["cup_up"][2],
            cup_goal_dist=jp.linalg.norm(cup_base_pos[:2] - feats["goal_pos"][:2]),
            unstable=unstable,
            invalid_action=invalid_action,
        )
        return metrics


def _rot2(yaw: jax.Array) -> jax.Array:
    c, s = jp.cos(yaw), jp.sin(yaw)
    return jp.array([[c, -s], [s, c]])
