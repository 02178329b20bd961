"""A pick-and-place controller on privileged state.

It proves the task is solvable and that the success test is right, and with added
noise it seeds preference datasets with purposeful, humanlike motion.  Stateless: the
phase (approach, descend, grasp, carry, place, release, retreat) is read off the
physics each step, so it is a pure function that vmaps over a batch.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jp
from brax.envs.base import State

from mjx_stretch.env import CupPlacementEnv, _rot2
from mjx_stretch.rewards import cup_base


@dataclasses.dataclass(frozen=True)
class ScriptedConfig:
    gain: float = 0.8  # fraction of the remaining error commanded each step
    hover_height: float = 0.17  # grasp point above the floor while moving empty
    grasp_height: float = 0.05  # grasp point at the cup's middle
    carry_height: float = 0.12  # grasp point while carrying (cup base 7 cm up)
    place_height: float = 0.052
    align_tol: float = 0.008  # m, horizontal alignment before descending / placing
    clear_height: float = 0.145  # below this the empty gripper does not move sideways
    lifted_height: float = 0.03  # cup base height before carrying sideways


class ScriptedController:
    """``act(state, rng, noise_std)`` -> action in [-1, 1]^6 for one env state."""

    def __init__(self, env: CupPlacementEnv, config: ScriptedConfig = ScriptedConfig()):
        self.env = env
        self.config = config

    def act(self, state: State, rng: jax.Array | None = None,
            noise_std: float | jax.Array = 0.0) -> jax.Array:
        env, cfg = self.env, self.config
        f = env.trajectory_features(state)
        grip, cup, up, goal = f["gripper_pos"], f["cup_pos"], f["cup_up"], f["goal_pos"]
        base = cup_base(cup, up, env._cup_half_height)
        holding = f["grasped"] > 0.5
        upright = up[2] > 0.8

        # Holding: carry the cup's base over the goal, lower it, let go.
        e_hold = goal[:2] - base[:2]
        over_goal = jp.linalg.norm(e_hold) < cfg.align_tol
        lifted = base[2] > cfg.lifted_height
        hold_z = jp.where(over_goal, cfg.place_height, cfg.carry_height)
        hold_xy = jp.where(lifted | over_goal, e_hold, 0.0)
        release = over_goal & (base[2] < 0.008)
        hold_grip = jp.where(release, 1.0, -1.0)

        # Empty-handed: hover over the cup, descend around it, close.
        e_reach = cup[:2] - grip[:2]
        aligned = jp.linalg.norm(e_reach) < cfg.align_tol
        reach_z = jp.where(aligned, cfg.grasp_height, cfg.hover_height)
        high = grip[2] > cfg.clear_height
        reach_xy = jp.where(aligned | high, e_reach, 0.0)
        at_depth = jp.abs(grip[2] - cfg.grasp_height) < 0.008
        reach_grip = jp.where(aligned & at_depth, -1.0, 1.0)

        # Done (or the cup fell over): open and rise, do not touch it.
        done = (f["success"] > 0.5) | ~upright
        e_xy = jp.where(holding, hold_xy, jp.where(done, 0.0, reach_xy))
        z_t = jp.where(holding, hold_z, jp.where(done, cfg.hover_height, reach_z))
        g = jp.where(holding, hold_grip, jp.where(done, 1.0, reach_grip))

        return grasp_point_action(env, state, e_xy, z_t, g, cfg.gain, rng, noise_std)


def guide_policy(env: CupPlacementEnv) -> Callable[[State], jax.Array]:
    """The controller without noise, as SAC's exploration guide (``SACConfig.guide_fraction``;
    the trainer adds its own noise)."""
    return ScriptedController(env).act


def grasp_point_action(env: CupPlacementEnv, state: State, e_xy: jax.Array, z_t: jax.Array,
                       gripper: jax.Array, gain: float, rng: jax.Array | None = None,
                       noise_std: float | jax.Array = 0.0) -> jax.Array:
    """The action that moves the grasp point by ``e_xy`` (world) toward height ``z_t``.

    The one control law of every scripted policy: horizontal motion goes to the base
    (forward, wheels together) and the arm (extension, -y), height to the lift, and the
    wrist is held straight.  Each joint is commanded ``gain`` of its error per step,
    capped by the speed from which it can still stop within the error at its
    acceleration limit; the lead its servo target already has is subtracted, so the
    20 kg base does not overshoot.
    """
    ecfg = env.config
    f = env.trajectory_features(state)
    j = env.joint_positions(f["qpos"])
    ctrl, act = state.pipeline_state.ctrl, env._act
    lead = jp.stack([ctrl[act["base_x"]] - j["base_x"], ctrl[act["base_y"]] - j["base_y"]])
    e_b = _rot2(j["base_yaw"]).T @ (e_xy - lead)
    e_b = e_b + jp.array([0.0, ctrl[act["arm"]] - j["arm"]])
    # Errors of the channels drive (wheels together), lift, arm and wrist.
    errors = jp.stack([e_b[0], z_t - f["gripper_pos"][2], -e_b[1], -j["wrist_yaw"]])
    channel = jp.array([0, 2, 3, 4])
    speeds = jp.array(ecfg.max_speeds)[channel]
    accels = jp.array(ecfg.max_accels)[channel]
    v_p = gain * jp.abs(errors) / ecfg.control_dt
    v_stop = jp.sqrt(2.0 * accels * jp.abs(errors))
    drive, lift, arm, wrist = jp.clip(
        jp.sign(errors) * jp.minimum(v_p, v_stop) / speeds, -1.0, 1.0)
    action = jp.stack([drive, drive, lift, arm, wrist, jp.asarray(gripper, jp.float32)])
    if rng is not None:
        action = action + noise_std * jax.random.normal(rng, action.shape)
    return jp.clip(action, -1.0, 1.0)
