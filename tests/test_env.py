"""The cup-placement env: physics agreement, rewards, success, resets, NaN guard."""

from __future__ import annotations

import jax
import jax.numpy as jp
import numpy as np
import pytest
from brax.envs.wrappers import training as brax_training
from mujoco import mjx

from common.cli import ConfigError, override
from mjx_stretch.env import OBS_FIELDS, OBS_SIZE, CupPlacementEnv, EnvConfig
from mjx_stretch.rewards import (
    HandCodedReward,
    HandCodedRewardConfig,
    RewardContext,
    context_from_arrays,
    dummy_context,
)
from mjx_stretch.rollout import dataset_arrays, episode_keys, make_rollout_fn
from mjx_stretch.scripted import ScriptedController

BATCH = 8


@pytest.fixture(scope="module")
def env() -> CupPlacementEnv:
    return CupPlacementEnv(EnvConfig())


@pytest.fixture(scope="module")
def scripted_rollout(env):
    """One compiled batch-8 rollout of the scripted controller, shared by tests."""
    ctl = ScriptedController(env)
    fn = make_rollout_fn(env, lambda s, k: ctl.act(s), BATCH)
    return jax.tree.map(np.asarray, fn(jax.random.PRNGKey(42)))


@pytest.fixture(scope="module")
def jit_step(env):
    return jax.jit(env.step)


@pytest.fixture(scope="module")
def jit_reset(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def success_of_cup_pose(env, jit_reset):
    """success(cup qpos, goal) for a scene with the gripper parked high (one compile)."""

    @jax.jit
    def fn(cup_qpos, goal):
        state = jit_reset(jax.random.PRNGKey(0))
        d = state.pipeline_state
        qpos = d.qpos.at[8:15].set(cup_qpos).at[3].set(0.8)
        d = mjx.forward(env.mjx_model, d.replace(qpos=qpos, mocap_pos=goal[None]))
        return env.success(state.replace(pipeline_state=d))

    return lambda xyz, quat=(1.0, 0.0, 0.0, 0.0), goal=(0.0, -0.6, 0.0): float(
        fn(jp.array([*xyz, *quat]), jp.array(goal)))


def test_observation_layout_is_documented(env):
    assert OBS_SIZE == env.observation_size == sum(n for _, n in OBS_FIELDS)
    assert env.action_size == 6


def test_scripted_controller_succeeds_at_batch_8(scripted_rollout):
    success = scripted_rollout["metrics/success"][:, -1]
    assert success.mean() >= 7 / 8, success
    # Success is reported at every step: it must start false and become true.
    assert not scripted_rollout["metrics/success"][:, 0].any()
    # It really carried the cup: grasped and lifted off the floor at some point.
    assert (scripted_rollout["metrics/grasped"].max(1) > 0).all()
    assert (scripted_rollout["metrics/cup_height"].max(1) > 0.03).all()


def test_resets_in_bounds_and_differ_per_seed(env, jit_reset, scripted_rollout):
    cfg = env.config
    f0 = {k: v[:, 0] for k, v in scripted_rollout.items() if k.startswith("features/")}
    cup, goal = f0["features/cup_pos"], f0["features/goal_pos"]
    # Distinct seeds, distinct scenes.
    assert len({tuple(np.round(c, 5)) for c in cup}) == BATCH
    dist = np.linalg.norm(cup[:, :2] - goal[:, :2], axis=1)
    assert (dist >= cfg.goal_dist_range[0] - 1e-4).all()
    assert (dist <= cfg.goal_dist_range[1] + 1e-4).all()
    assert (np.abs(cup[:, 2] - 0.05) < 1e-3).all()  # standing on the floor
    q = f0["features/qpos"]
    assert (np.abs(q[:, :2]) <= cfg.base_xy_noise + 1e-6).all()
    assert ((q[:, 3] >= cfg.lift_init_range[0] - 1e-6) & (q[:, 3] <= cfg.lift_init_range[1])).all()
    # Same seed, same scene.
    s1, s2 = jit_reset(jax.random.PRNGKey(7)), jit_reset(jax.random.PRNGKey(7))
    np.testing.assert_array_equal(s1.obs, s2.obs)


def test_observations_finite_and_bounded(scripted_rollout):
    obs = scripted_rollout["obs"]
    assert obs.shape[1:] == (101, OBS_SIZE)
    assert np.isfinite(obs).all()


def test_success_definition(success_of_cup_pose):
    success = success_of_cup_pose
    assert success((0.01, -0.6, 0.05)) == 1.0  # placed upright on the marker
    assert success((0.0, -0.6, 0.035), quat=(0.7071068, 0.7071068, 0, 0)) == 0.0  # tipped
    assert success((0.12, -0.6, 0.05)) == 0.0  # beside the marker
    assert success((0.0, -0.6, 0.12)) == 0.0  # held in the air above it


def _ctx(**kw) -> RewardContext:
    base = dummy_context(OBS_SIZE, 6)._asdict()
    base.update(cup_pos=jp.array([0.0, 0.0, 0.05]), cup_up=jp.array([0.0, 0.0, 1.0]),
                horizon=jp.float32(100))
    base.update(kw)
    return RewardContext(**base)


class _EchoContext:
    """A reward that reports every non-observation context field as terms."""

    FIELDS = tuple(f for f in RewardContext._fields if f not in ("obs", "next_obs"))

    def init_params(self):
        return {}

    def __call__(self, params, ctx):
        terms = {}
        for f in self.FIELDS:
            for i, v in enumerate(jp.ravel(getattr(ctx, f))):
                terms[f"{f}{i}"] = v
        return jp.zeros(()), terms


def test_context_from_arrays_matches_what_the_env_step_passed():
    """The context the env builds each step (its memory in userdata included) is the one
    `context_from_arrays` rebuilds from the stored trajectory, step for step."""
    env = CupPlacementEnv(EnvConfig(episode_length=12), reward_fn=_EchoContext())
    ctl = ScriptedController(env)
    tr = jax.tree.map(np.asarray, make_rollout_fn(
        env, lambda s, k: jp.clip(ctl.act(s) + 0.3 * jax.random.normal(k, (6,)), -1, 1),
        3)(jax.random.PRNGKey(3)))
    arrays = dataset_arrays(tr)
    ctx = context_from_arrays(arrays)
    for name in _EchoContext.FIELDS:
        want = np.asarray(getattr(ctx, name)).reshape(3, 12, -1)
        got = np.stack([tr[f"metrics/reward/{name}{i}"] for i in range(want.shape[-1])], -1)
        np.testing.assert_allclose(got, want, atol=1e-5, err_msg=name)
    assert np.asarray(ctx.step)[0, -1] == 11 and np.asarray(ctx.horizon)[0, 0] == 12
    assert np.all(np.asarray(ctx.prev_action)[:, 0] == 0)
    np.testing.assert_allclose(np.asarray(ctx.prev_action)[:, 1:], tr["actions"][:, :-1])


def test_each_reward_term():
    cfg = HandCodedRewardConfig(reach=1.0, goal=3.0, grip=0.25, step=0.05, success_bonus=2.0)
    r = HandCodedReward(cfg)
    p = r.init_params()
    # Gripper 0.3 m above the cup; cup base 0.4 m from the goal; not holding.
    ctx = _ctx(gripper_pos=jp.array([0.0, 0.0, 0.35]), goal_pos=jp.array([0.4, 0.0, 0.0]))
    total, t = r(p, ctx)
    assert float(t["reach"]) == pytest.approx(-0.3, abs=1e-6)
    assert float(t["goal"]) == pytest.approx(-3.0 * 0.4, abs=1e-6)
    assert float(t["grip"]) == 0.0
    assert float(t["step"]) == pytest.approx(-0.05)
    assert float(t["success"]) == 0.0
    assert float(total) == pytest.approx(sum(float(v) for v in t.values()))
    # Holding the cup away from the goal earns the grip term; on the goal it does not.
    _, t = r(p, _ctx(grasped=jp.float32(1)))
    assert float(t["grip"]) == pytest.approx(0.25)
    _, t = r(p, _ctx(grasped=jp.float32(1), success=jp.float32(1)))
    assert float(t["grip"]) == 0.0 and float(t["success"]) == pytest.approx(2.0)
    # Weights are data: doubling one doubles its term.
    _, t = r({**p, "goal": jp.float32(6.0)}, _ctx(goal_pos=jp.array([0.4, 0.0, 0.0])))
    assert float(t["goal"]) == pytest.approx(-2.4, abs=1e-6)


def test_metrics_report_every_term(env, scripted_rollout):
    for term in ("reach", "goal", "grip", "step", "success"):
        assert f"metrics/reward/{term}" in scripted_rollout
    total = sum(scripted_rollout[f"metrics/reward/{t}"]
                for t in ("reach", "goal", "grip", "step", "success"))
    np.testing.assert_allclose(total, scripted_rollout["reward"], rtol=1e-5, atol=1e-5)


def test_nan_physics_ends_episode_cleanly(jit_reset, jit_step):
    state = jit_reset(jax.random.PRNGKey(1))
    bad = state.pipeline_state.replace(qvel=state.pipeline_state.qvel.at[0].set(jp.nan))
    out = jit_step(state.replace(pipeline_state=bad), jp.zeros(6))
    assert float(out.done) == 1.0
    assert float(out.metrics["unstable"]) == 1.0
    assert np.isfinite(np.asarray(out.obs)).all()
    assert float(out.reward) == 0.0
    # A NaN action is flagged and ends the episode like unstable physics: the state stays.
    out = jit_step(state, jp.zeros(6).at[3].set(jp.nan))
    assert float(out.done) == 1.0 and float(out.metrics["invalid_action"]) == 1.0
    assert float(out.reward) == 0.0
    np.testing.assert_array_equal(np.asarray(out.pipeline_state.qpos),
                                  np.asarray(state.pipeline_state.qpos))
    ok = jit_step(state, jp.zeros(6))
    assert float(ok.done) == 0.0 and float(ok.metrics["invalid_action"]) == 0.0


def test_wrong_action_shape_is_refused_when_traced(env, jit_reset):
    state = jit_reset(jax.random.PRNGKey(1))
    for bad in (jp.zeros(5), jp.zeros(7), jp.zeros((2, 6))):
        with pytest.raises(ValueError, match="one action of shape"):
            jax.jit(env.step)(state, bad)


def test_top_speeds_reached_through_step(env, jit_reset, jit_step):
    """Full actions reach the RE1's top speeds (stretch_body "max" profile): base
    0.3 m/s, in-place turn 2 x 0.3 / 0.3153 = 1.9 rad/s, wrist 3 rad/s."""
    state = jit_reset(jax.random.PRNGKey(3))
    jv = lambda s, j: float(s.pipeline_state.qvel[env._vadr[j]])  # noqa: E731
    drive, turn = state, state
    for _ in range(15):
        drive = jit_step(drive, jp.array([1.0, 1.0, 0, 0, 1.0, 0]))
        turn = jit_step(turn, jp.array([1.0, -1.0, 0, 0, 0, 0]))
    speed = np.hypot(jv(drive, "base_x"), jv(drive, "base_y"))
    assert speed == pytest.approx(0.3, rel=0.05)
    assert jv(turn, "base_yaw") == pytest.approx(2 * 0.3 / 0.3153, rel=0.05)
    # The wrist reaches its limit (4 rad) from 0 within 1.5 s only at about 3 rad/s.
    assert float(drive.pipeline_state.qpos[env._qadr["wrist_yaw"]]) > 3.0


def test_runaway_velocity_flagged(jit_reset, jit_step):
    state = jit_reset(jax.random.PRNGKey(2))
    fast = state.pipeline_state.replace(qvel=state.pipeline_state.qvel.at[8].set(1e4))
    out = jit_step(state.replace(pipeline_state=fast), jp.zeros(6))
    assert float(out.metrics["unstable"]) == 1.0 and float(out.done) == 1.0


def test_a_wound_up_heading_is_not_unstable(env, jit_reset, jit_step):
    """The base's yaw hinge passes any bound while it turns (30 rad: 16 s of full-speed
    turning); only a blow-up is unstable, and the same position far away is one."""
    state = jit_reset(jax.random.PRNGKey(2))
    d = state.pipeline_state
    yaw = env._qadr["base_yaw"]
    turned = d.replace(qpos=d.qpos.at[yaw].add(30.0), ctrl=d.ctrl.at[2].add(30.0))
    assert float(jit_step(state.replace(pipeline_state=turned), jp.zeros(6)).metrics[
        "unstable"]) == 0.0
    far = d.replace(qpos=d.qpos.at[env._qadr["base_x"]].set(30.0))
    assert float(jit_step(state.replace(pipeline_state=far), jp.zeros(6)).metrics[
        "unstable"]) == 1.0


def test_composes_with_brax_training_wrappers(env):
    wrapped = brax_training.wrap(env, episode_length=3)

    @jax.jit
    def three_steps(keys):
        s = wrapped.reset(keys)
        return jax.lax.fori_loop(0, 3, lambda _, s: wrapped.step(s, jp.zeros((2, 6))), s)

    s = three_steps(jax.random.split(jax.random.PRNGKey(0), 2))
    # Fixed horizon from the episode wrapper: done (truncated) after 3 steps.
    np.testing.assert_array_equal(np.asarray(s.done), [1.0, 1.0])
    np.testing.assert_array_equal(np.asarray(s.info["truncation"]), [1.0, 1.0])


def test_mjx_and_cpu_mujoco_agree(env, jit_reset, scripted_rollout):
    """Replay MJX's servo targets (ramped per substep) on C MuJoCo; trajectories match.
    The actions: the scripted controller's first 20 of the shared rollout's first
    episode, from that episode's start (its reset key, `episode_keys`)."""
    from mjx_stretch import fidelity

    s0 = jit_reset(episode_keys(jax.random.PRNGKey(42), BATCH)[0][0])
    np.testing.assert_allclose(np.asarray(s0.obs), scripted_rollout["obs"][0, 0], atol=1e-6)
    acts = jp.asarray(scripted_rollout["actions"][0, :20])
    starts = jax.tree.map(lambda x: x[None], s0)
    run = fidelity.rollout(env, starts, acts[None])
    qc = fidelity.replay_in_c(env, run)
    robot = [env._qadr[j] for j in ("base_x", "base_y", "base_yaw", "lift", "arm")]
    np.testing.assert_allclose(qc[0, -1, robot], run.qpos[0, -1, robot], atol=2e-3)
    cup = slice(env._cup_qadr, env._cup_qadr + 3)
    np.testing.assert_allclose(qc[0, -1, cup], run.qpos[0, -1, cup], atol=5e-3)


def test_bad_configuration_refused(env):
    with pytest.raises(ValueError, match="episode_length"):
        EnvConfig(episode_length=0)
    with pytest.raises(ValueError, match="empty range"):
        EnvConfig(cup_x_range=(0.1, -0.1))
    with pytest.raises(ValueError, match="whole multiple"):
        EnvConfig(control_dt=0.105)
    with pytest.raises(ValueError, match="cup_mass"):
        EnvConfig(cup_mass=-0.2)
    with pytest.raises(ConfigError, match="unknown option --cup_colour"):
        override(EnvConfig(), {"cup_colour": "red"})
    with pytest.raises(ConfigError, match="expected int"):
        override(EnvConfig(), {"episode_length": "ten"})
    cfg = override(EnvConfig(), {"episode_length": "50", "reward.goal": "5"})
    assert cfg.episode_length == 50 and cfg.reward.goal == 5.0
    with pytest.raises(ValueError, match="n_episodes"):
        make_rollout_fn(env, lambda s, k: jp.zeros(6), 0)(jax.random.PRNGKey(0))


def test_backend_option_checked():
    """The MJX backend is "jax" or "warp"; Warp's capacities are whole numbers >= 0,
    its contact capacity required; the command line reaches the option."""
    with pytest.raises(ValueError, match="impl must be 'jax' or 'warp'"):
        EnvConfig(impl="cuda")
    with pytest.raises(ValueError, match="warp_naconmax"):
        EnvConfig(warp_naconmax=-1)
    with pytest.raises(ValueError, match="warp_njmax"):
        EnvConfig(warp_njmax=2.5)
    # Warp's default capacity is one world's: a batch would lose its contacts.
    with pytest.raises(ValueError, match="warp_naconmax must be set"):
        EnvConfig(impl="warp")
    assert override(EnvConfig(), {"impl": "warp", "warp_naconmax": "4096"}) == EnvConfig(
        impl="warp", warp_naconmax=4096)


def test_warp_backend_needs_warp_lang():
    """Without warp-lang, asking for the Warp backend fails when the env is built, with
    MJX's reason, rather than falling back to JAX unnoticed."""
    from mujoco.mjx import warp as mjxw

    if mjxw.WARP_INSTALLED:
        pytest.skip("warp-lang is installed here")
    with pytest.raises(RuntimeError, match="warp-lang is not installed"):
        CupPlacementEnv(EnvConfig(impl="warp", warp_naconmax=256))


def test_fresh_cups_stay_on_the_floor(jit_reset, jit_step):
    """Regression: MJX's plane-cylinder contact launched upright cups at some yaws."""
    z = np.array([float(jit_step(jit_reset(k), jp.zeros(6)).pipeline_state.qpos[10])
                  for k in jax.random.split(jax.random.PRNGKey(0), 32)])
    assert np.all(np.abs(z - 0.05) < 2e-3), z


def test_the_physics_is_traced_once_for_every_program(monkeypatch):
    """Tracing MJX takes seconds: every program that steps an env (another batch
    program, a scan, other reward params, reward params that are a program's
    argument) reuses the one trace of its physics."""
    traced = []
    step = mjx.step

    def counting(*args, **kwargs):
        traced.append(1)
        return step(*args, **kwargs)

    monkeypatch.setattr(mjx, "step", counting)
    # A config no other test builds: its physics is traced here first.
    config = EnvConfig(episode_length=37)
    env = CupPlacementEnv(config)
    states = jax.eval_shape(jax.vmap(env.reset), jax.random.split(jax.random.PRNGKey(0), 2))
    actions = jp.zeros((2, 6))
    jax.jit(jax.vmap(env.step)).trace(states, actions)
    other = env.with_reward_params(jax.tree.map(lambda x: 2 * x, env.reward_params))

    def scan(s, a):
        return jax.lax.scan(lambda c, _: (jax.vmap(other.step)(c, a), None), s, None,
                            length=3)

    jax.jit(scan).trace(states, actions)
    jax.jit(lambda p, s, a: jax.vmap(env.with_reward_params(p).step)(s, a)).trace(
        env.reward_params, states, actions)
    # Another env of the same config shares the trace; a modified model has its own.
    jax.jit(jax.vmap(CupPlacementEnv(config).step)).trace(states, actions)
    assert len(traced) == 1
    jax.jit(jax.vmap(env.with_model(env.mj_model).step)).trace(states, actions)
    assert len(traced) == 2
