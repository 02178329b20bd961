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
import math
from importlib import resources
from typing import Any

import jax
import jax.numpy as jp
import mujoco
from brax.envs.base import Env, State
from mujoco import mjx

from mjx_stretch.rewards import (
    HandCodedReward,
    HandCodedRewardConfig,
    RewardContext,
    RewardFn,
    cup_base,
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
)
OBS_SIZE = sum(n for _, n in OBS_FIELDS)

ACTION_NAMES = ("right_wheel", "left_wheel", "lift", "arm", "wrist_yaw", "gripper")

# Joint / actuator order in the model.
_BASE_X, _BASE_Y, _BASE_YAW, _LIFT, _ARM, _WRIST, _FINGER_L, _FINGER_R = range(8)
# qpos layout: base_x, base_y, base_yaw, lift, arm, wrist_yaw, finger_l, finger_r, cup free (7)
_CUP_QPOS = slice(8, 15)
_CUP_QVEL = slice(8, 14)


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
    # The robot's speed limits (Stretch RE1 datasheet) bound each target change.
    max_wheel_speed: float = 0.3  # m/s at each wheel
    max_lift_speed: float = 0.15  # m/s
    max_arm_speed: float = 0.3  # m/s
    max_wrist_speed: float = 3.0  # rad/s
    max_gripper_speed: float = 0.1  # m/s of half aperture
    wheel_separation: float = 0.3153  # m
    max_target_lag: float = 0.05  # m or rad a target may lead its joint (no wind-up)
    # Instability guard: beyond these the episode ends with `unstable`.
    max_qvel: float = 50.0
    max_abs_qpos: float = 20.0
    reward: HandCodedRewardConfig = HandCodedRewardConfig()

    def __post_init__(self) -> None:
        if not isinstance(self.episode_length, int) or self.episode_length <= 0:
            raise ValueError(f"EnvConfig.episode_length must be a positive int, got "
                             f"{self.episode_length!r}")
        for name in ("control_dt", "physics_dt", "cup_mass", "goal_radius", "max_qvel",
                     "max_abs_qpos", "max_wheel_speed", "max_lift_speed", "max_arm_speed",
                     "max_wrist_speed", "max_gripper_speed", "wheel_separation",
                     "max_target_lag", "success_max_base_height"):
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

    @property
    def n_substeps(self) -> int:
        return round(self.control_dt / self.physics_dt)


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


class CupPlacementEnv(Env):
    """Move the cup's base onto the blue goal marker (lift, slide, any way).

    Actions in [-1, 1]^6 (right wheel, left wheel, lift, arm, wrist yaw, gripper)
    move actuator targets by at most the robot's speed limit times ``control_dt``.
    """

    def __init__(
        self,
        config: EnvConfig = EnvConfig(),
        reward_fn: RewardFn | None = None,
        reward_params: Any = None,
    ) -> None:
        self.config = config
        self.mj_model = load_mj_model(config)
        # This process's own device: under jax.distributed, jax.devices()[0] may belong
        # to another host, and a closed-over array there cannot be compiled here.
        self.mjx_model = mjx.put_model(self.mj_model, device=jax.local_devices()[0])
        self.reward_fn: RewardFn = reward_fn if reward_fn is not None else HandCodedReward(
            config.reward)
        self._reward_params = (self.reward_fn.init_params() if reward_params is None
                               else reward_params)
        m = self.mj_model
        self._grasp_site = m.site("grasp").id
        self._cup_body = m.body("cup").id
        self._gripper_body = m.body("wrist").id
        self._cup_half_height = float(m.geom("cup_shell").size[1])
        self._cup_radius = float(m.geom("cup_shell").size[0])
        # Each finger touches the cup through two stacked capsules (two contact
        # heights stop a held cup from pivoting about a single contact line).
        self._finger_geoms = tuple(
            tuple(g for g in range(m.ngeom) if m.geom_bodyid[g] == m.body(f).id
                  and m.geom_contype[g])
            for f in ("finger_l", "finger_r"))
        self._cup_touch = m.geom("cup_touch").id
        self._mast_x = float(m.body("lift").pos[0])  # the arm's line in the base frame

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

        qpos = jp.concatenate([
            base_xy, base_yaw[None], jp.array([lift, arm, 0.0, finger, finger]),
            jp.array([cup_xy[0], cup_xy[1], self._cup_half_height]),
            jp.array([jp.cos(cup_yaw / 2), 0.0, 0.0, jp.sin(cup_yaw / 2)]),
        ])
        ctrl = qpos[:8]
        data = mjx.make_data(self.mjx_model)
        data = data.replace(
            qpos=qpos, ctrl=ctrl,
            mocap_pos=jp.array([[goal_xy[0], goal_xy[1], 0.0]]),
        )
        data = mjx.forward(self.mjx_model, data)
        obs = self._observation(data)
        feats = self._physics_features(data)
        metrics = self._metrics(
            feats, jp.zeros(()), {k: jp.zeros(()) for k in self._reward_term_names()},
            jp.zeros(()))
        return State(pipeline_state=data, obs=obs, reward=jp.zeros(()), done=jp.zeros(()),
                     metrics=metrics, info={})

    def step(self, state: State, action: jax.Array) -> State:
        cfg = self.config
        prev = state.pipeline_state
        action = jp.clip(jp.nan_to_num(action, nan=0.0, posinf=1.0, neginf=-1.0), -1.0, 1.0)
        data = prev.replace(ctrl=self._next_targets(prev, action))
        data = jax.lax.fori_loop(
            0, cfg.n_substeps, lambda _, d: mjx.step(self.mjx_model, d), data)

        unstable = self._is_unstable(data)
        # Keep the last finite state: no NaN ever reaches an observation or a learner.
        data = jax.tree.map(lambda new, old: jp.where(unstable, old, new), data, prev)
        obs = self._observation(data)
        feats = self._physics_features(data)
        ctx = RewardContext(
            obs=state.obs, action=action, next_obs=obs, gripper_pos=feats["gripper_pos"],
            cup_pos=feats["cup_pos"], goal_pos=feats["goal_pos"], cup_up=feats["cup_up"],
            grasped=feats["grasped"], success=feats["success"])
        reward, terms = self.reward_fn(self._reward_params, ctx)
        reward = jp.where(unstable, 0.0, jp.nan_to_num(reward, nan=0.0, posinf=0.0,
                                                       neginf=0.0))
        terms = {k: jp.where(unstable, 0.0, v) for k, v in terms.items()}
        done = jp.maximum(state.done, unstable.astype(jp.float32))
        # Keep keys a wrapper added (brax's evaluator adds 'reward'), update ours.
        metrics = {**state.metrics, **self._metrics(feats, unstable.astype(jp.float32),
                                                    terms, reward)}
        return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done,
                             metrics=metrics)

    # -- pieces of the step -----------------------------------------------------------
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

    def _next_targets(self, data: mjx.Data, action: jax.Array) -> jax.Array:
        """Move each actuator target by a bounded increment (speed limit x dt)."""
        cfg, dt = self.config, self.config.control_dt
        ctrl, q = data.ctrl, data.qpos
        v_r, v_l = action[0] * cfg.max_wheel_speed, action[1] * cfg.max_wheel_speed
        v = 0.5 * (v_r + v_l)
        omega = (v_r - v_l) / cfg.wheel_separation
        yaw_mid = ctrl[_BASE_YAW] + 0.5 * omega * dt
        base = ctrl[:3] + jp.array([v * jp.cos(yaw_mid) * dt, v * jp.sin(yaw_mid) * dt,
                                    omega * dt])
        joints = ctrl[3:6] + action[2:5] * jp.array(
            [cfg.max_lift_speed, cfg.max_arm_speed, cfg.max_wrist_speed]) * dt
        new = jp.concatenate([base, joints])
        lag = cfg.max_target_lag * jp.array([1, 1, 4, 1, 1, 8], jp.float32)
        new = jp.clip(new, q[:6] - lag, q[:6] + lag)
        finger = ctrl[_FINGER_L] + action[5] * cfg.max_gripper_speed * dt
        new = jp.concatenate([new, jp.stack([finger, finger])])
        lo, hi = self.mjx_model.actuator_ctrlrange[:, 0], self.mjx_model.actuator_ctrlrange[:, 1]
        return jp.clip(new, lo, hi)

    def _is_unstable(self, data: mjx.Data) -> jax.Array:
        finite = jp.all(jp.isfinite(data.qpos)) & jp.all(jp.isfinite(data.qvel))
        bounded = (jp.max(jp.abs(data.qvel)) < self.config.max_qvel) & (
            jp.max(jp.abs(data.qpos)) < self.config.max_abs_qpos)
        return ~(finite & bounded)

    def _grasped(self, data: mjx.Data) -> jax.Array:
        """Both fingers touch the cup (contact distance below a 2 mm margin)."""
        con = data._impl.contact
        touching = []
        for geoms in self._finger_geoms:
            hit = jp.zeros((), bool)
            for g in geoms:
                pair = ((con.geom[:, 0] == g) & (con.geom[:, 1] == self._cup_touch)) | (
                    (con.geom[:, 1] == g) & (con.geom[:, 0] == self._cup_touch))
                hit = hit | jp.any(pair & (con.dist < 0.002))
            touching.append(hit)
        return (touching[0] & touching[1]).astype(jp.float32)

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

    def _observation(self, data: mjx.Data) -> jax.Array:
        q, qd = data.qpos, data.qvel
        grip = data.site_xpos[self._grasp_site]
        grip_rot = data.xmat[self._gripper_body]
        cup = data.xpos[self._cup_body]
        up = data.xmat[self._cup_body][:, 2]
        to_cup = cup - grip
        goal = data.mocap_pos[0]
        finger = 0.5 * (q[_FINGER_L] + q[_FINGER_R])
        aperture = 2.0 * finger
        duration = self.config.episode_length * self.config.control_dt
        obs = jp.concatenate([
            q[:2], jp.array([jp.cos(q[_BASE_YAW]), jp.sin(q[_BASE_YAW])]),
            q[_LIFT:_LIFT + 1], q[_ARM:_ARM + 1],
            jp.array([jp.cos(q[_WRIST]), jp.sin(q[_WRIST])]), finger[None],
            qd[:3], jp.stack([qd[_LIFT], qd[_ARM], qd[_WRIST], 0.5 * (qd[_FINGER_L] +
                                                                     qd[_FINGER_R])]),
            grip, cup, up, to_cup, grip_rot.T @ to_cup,
            goal - cup_base(cup, up, self._cup_half_height),
            aperture[None], jp.clip(data.time / duration, 0.0, 1.0)[None],
        ])
        return jp.clip(jp.nan_to_num(obs), -100.0, 100.0)

    def _reward_term_names(self) -> tuple[str, ...]:
        dummy = RewardContext(*(jp.zeros(s) for s in (
            (OBS_SIZE,), (6,), (OBS_SIZE,), (3,), (3,), (3,), (3,), (), ())))
        _, terms = jax.eval_shape(lambda: self.reward_fn(self._reward_params, dummy))
        return tuple(terms)

    def _metrics(self, feats: dict[str, jax.Array], unstable: jax.Array,
                 terms: dict[str, jax.Array], reward: jax.Array) -> dict[str, jax.Array]:
        cup_base_pos = cup_base(feats["cup_pos"], feats["cup_up"], self._cup_half_height)
        metrics = {f"reward/{k}": jp.asarray(v, jp.float32) for k, v in terms.items()}
        metrics.update(
            success=feats["success"],
            grasped=feats["grasped"],
            cup_height=cup_base_pos[2],
            cup_upright=feats["cup_up"][2],
            cup_goal_dist=jp.linalg.norm(cup_base_pos[:2] - feats["goal_pos"][:2]),
            unstable=unstable,
        )
        return metrics


def _rot2(yaw: jax.Array) -> jax.Array:
    c, s = jp.cos(yaw), jp.sin(yaw)
    return jp.array([[c, -s], [s, c]])
