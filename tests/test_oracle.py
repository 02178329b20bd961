"""The oracle reward is the raters' score, step for step; WithGold reports gold beside
the proxy; pools may carry their own score weights."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.rewards import HandCodedReward, ReachShaping, context_from_arrays
from mjx_stretch.rollout import dataset_arrays, make_rollout_fn
from mjx_stretch.scripted import ScriptedController
from train.oracle import OracleReward, WithGold, with_gold
from train.raters import TERMS, ScoreConfig, score_arrays, step_terms

T = 40
POOLS = Path(__file__).resolve().parents[1] / "train" / "pools"
# Weights unlike the defaults, so a term that ignores its weight shows.
ODD = ScoreConfig(w_progress=0.7, w_placed=1.3, w_upright=2.0, w_knocked=0.9, w_lying=1.7,
                  w_dragged=1.1, w_detour=0.3, w_travel=0.6, w_jerk=0.8, w_action_rate=1.9)


@pytest.fixture(scope="module")
def rollout():
    """Scripted pick-and-place with action noise (drag, lift, jerk all occur), run with
    the oracle as the env's reward; dataset-layout arrays and the env's per-step terms."""
    cfg = EnvConfig(episode_length=T)
    env = CupPlacementEnv(cfg, reward_fn=OracleReward(ODD, cfg.control_dt))
    ctl = ScriptedController(env)
    tr = jax.tree.map(np.asarray, make_rollout_fn(
        env, lambda s, k: jp.clip(ctl.act(s) + 0.4 * jax.random.normal(k, (6,)), -1, 1),
        3)(jax.random.PRNGKey(5)))
    arrays = dataset_arrays(tr)
    return arrays, tr, float(cfg.control_dt)


def _moved(arrays: dict) -> dict:
    """The rollout with a cup that is dragged towards the goal, lifted, carried back
    out, knocked over and left lying (and one episode placed): every term occurs."""
    a = {k: np.array(v) for k, v in arrays.items()}
    n = a["cup_pos"].shape[0]
    s = np.linspace(0.0, 1.0, T + 1)
    start, goal = a["cup_pos"][:, :1], a["goal_pos"][:, None]
    path = start + (goal - start) * np.minimum(s, 0.6)[None, :, None] * np.array([1, 1, 0])
    path[:, :, 1] += 0.03 * np.sin(9 * s)[None]  # a wiggle: detour
    lift = (s > 0.3) & (s < 0.7)
    path[:, lift, 2] += 0.08
    a["cup_pos"] = path
    tip = s > 0.8
    a["cup_up"][:, tip] = np.array([0.9, 0.0, 0.2]) / np.linalg.norm([0.9, 0.0, 0.2])
    a["success"] = np.zeros((n, T))
    a["success"][0, -1] = 1.0
    return a


def test_oracle_terms_equal_the_raters_score_step_for_step(rollout):
    arrays, tr, dt = rollout
    # In the env step: the env paid the score's terms of its own trajectory.
    want = step_terms(arrays, ODD, control_dt=dt)
    for k in TERMS:
        np.testing.assert_allclose(tr[f"metrics/reward/{k}"], want[k], atol=2e-5, err_msg=k)
    # Offline, from stored trajectories in which every term occurs.
    moved = _moved(arrays)
    want = step_terms(moved, ODD, control_dt=dt)
    assert all(np.abs(want[k]).max() > 1e-4 for k in TERMS)
    reward = OracleReward(ODD, dt)
    ctx = context_from_arrays(moved)
    _, got = jax.vmap(jax.vmap(reward, in_axes=(None, 0)), in_axes=(None, 0))(
        reward.init_params(), ctx)
    for k in TERMS:
        np.testing.assert_allclose(np.asarray(got[k]), want[k], atol=2e-5, err_msg=k)
    total = score_arrays(moved, ["a", "b", "c"], ODD, dt).total
    np.testing.assert_allclose(sum(np.asarray(got[k]).sum(1) for k in TERMS), total,
                               atol=1e-4)


def test_other_weights_are_data_not_a_new_trace(rollout):
    arrays, _, dt = rollout
    reward = OracleReward(ScoreConfig(), dt)
    ctx = jax.tree.map(lambda x: x[0, 5], context_from_arrays(arrays))
    traces = []

    @jax.jit
    def f(p, c):
        traces.append(1)
        return reward(p, c)[0]

    f(reward.init_params(), ctx)
    f(OracleReward(ODD, dt).init_params(), ctx)
    assert len(traces) == 1
    # The scale multiplies the step, and the terms with it.
    r2 = OracleReward(ODD, dt, scale=3.0)
    a = reward.__class__(ODD, dt)(OracleReward(ODD, dt).init_params(), ctx)[0]
    b = r2(r2.init_params(), ctx)[0]
    assert float(b) == pytest.approx(3.0 * float(a), rel=1e-5)


def test_with_gold_pays_the_base_and_reports_gold(rollout):
    arrays, _, dt = rollout
    base = HandCodedReward()
    fn, params = with_gold(base, base.init_params(), ODD, dt)
    ctx = jax.tree.map(lambda x: x[1, 7], context_from_arrays(arrays))
    r, terms = fn(params, ctx)
    r_base, base_terms = base(base.init_params(), ctx)
    g, _ = OracleReward(ODD, dt)(OracleReward(ODD, dt).init_params(), ctx)
    assert float(r) == pytest.approx(float(r_base))
    assert float(terms["gold"]) == pytest.approx(float(g))
    assert set(terms) == set(base_terms) | {"gold"}
    # Paying gold (the oracle) adds pay x gold; the same params' structure either way.
    paid = {**params, "pay": jp.float32(100.0)}
    assert float(fn(paid, ctx)[0]) == pytest.approx(float(r_base) + 100.0 * float(g), rel=1e-5)
    assert jax.tree.structure(paid) == jax.tree.structure(params)
    with pytest.raises(ValueError, match="already reports"):
        WithGold(fn, fn.gold)(
            {"base": params, "gold": fn.gold.init_params()}, ctx)


def test_score_weights_from_a_pool_file(tmp_path):
    from train.raters import load_pool_file

    pool_file = tmp_path / "pool.json"
    pool_file.write_text(json.dumps({"score": {"w_jerk": 1.0, "w_progress": 0.5},
                                     "raters": "default"}))
    pool, score = load_pool_file(str(pool_file))
    assert len(pool) == 10 and score == ScoreConfig(w_jerk=1.0, w_progress=0.5)
    pool_file.write_text(json.dumps([{"name": "a"}, {"name": "b", "beta": 2.0}]))
    pool, score = load_pool_file(str(pool_file))
    assert [r.name for r in pool] == ["a", "b"] and score is None
    pool_file.write_text(json.dumps({"score": {"w_nonsense": 1.0}, "raters": "default"}))
    with pytest.raises(ValueError, match="w_nonsense"):
        load_pool_file(str(pool_file))


def test_shipped_pools_load_and_bpref_file_matches_the_function():
    from train.raters import bpref_pool, load_pool_file

    pool, score = load_pool_file(str(POOLS / "reweighted.json"))
    d = ScoreConfig()
    assert score == ScoreConfig(w_dragged=2 * d.w_dragged, w_jerk=2 * d.w_jerk,
                                w_progress=d.w_progress / 2)
    assert len(pool) == 10
    pool, score = load_pool_file(str(POOLS / "bpref.json"))
    assert score is None and pool == bpref_pool(0.1)
    assert {r.name for r in pool} == {"oracle", "stoc", "myopic", "skip", "equal", "mistake"}


def test_label_sim_labels_with_another_pool_and_its_weights(tmp_path):
    """The reweighted pool's file reaches the labels: the scores saved as ground truth
    are the reweighted score's; --score_file beside a weighted pool is refused."""
    from common.cli import ConfigError
    from train.dataset import save_dataset, synthetic_dataset
    from train.label_sim import LabelSimConfig, run
    from train.raters import score_dataset

    ds = synthetic_dataset(n=20, horizon=12, seed=1)
    save_dataset(ds, tmp_path / "ds")
    cfg = LabelSimConfig(dataset=str(tmp_path / "ds"), n_pairs=8,
                         pool=str(POOLS / "reweighted.json"))
    summary = run(cfg, log=lambda _: None)
    truth = json.loads((tmp_path / "ds" / "eval" / "rater_scores.json").read_text())
    want = score_dataset(ds, ScoreConfig(w_dragged=1.5, w_jerk=1.0, w_progress=0.5))
    np.testing.assert_allclose([truth["scores"][t] for t in ds.ids], want.total, atol=1e-9)
    assert summary["score"]["w_jerk"] == 1.0 and summary["n_labels"] == 8
    weights = tmp_path / "w.json"
    weights.write_text(json.dumps({"w_jerk": 3.0}))
    with pytest.raises(ConfigError, match="own score weights"):
        run(LabelSimConfig(dataset=str(tmp_path / "ds"), n_pairs=8, overwrite=True,
                           pool=str(POOLS / "reweighted.json"), score_file=str(weights)))
    run(LabelSimConfig(dataset=str(tmp_path / "ds"), n_pairs=8, overwrite=True, pool="bpref",
                       score_file=str(weights)), log=lambda _: None)
    truth = json.loads((tmp_path / "ds" / "eval" / "rater_scores.json").read_text())
    assert truth["score_config"]["w_jerk"] == 3.0
    with pytest.raises(ConfigError, match="--pool=nope.json: no such pool"):
        LabelSimConfig(pool="nope.json")
    with pytest.raises(ConfigError, match="--score_file=nope.json: no such file"):
        LabelSimConfig(score_file="nope.json")


def test_oracle_env_shares_the_learned_runs_program_shapes():
    """The study's oracle env is the learned runs' reward (blend 0, 0) with gold paid:
    same reward classes and params structure (one compiled SAC program), pay > 0 only
    there, and a pool's own weights are the gold of a run labelled by it."""
    from study import rlhf
    from train.label_sim import LabelSimConfig
    from train.sac.trainer import _reward_classes

    cfg = rlhf.RLHFConfig(env=EnvConfig(episode_length=T))
    learned, oracle = rlhf.hand_coded_as_learned(cfg), rlhf.oracle_env(cfg)
    assert _reward_classes(learned.reward_fn) == _reward_classes(oracle.reward_fn)
    assert jax.tree.structure(learned.reward_params) == jax.tree.structure(
        oracle.reward_params)
    watched = lambda env: env.reward_params["base"]  # noqa: E731  (inside the shaping)
    assert float(watched(learned)["pay"]) == 0.0
    assert float(watched(oracle)["pay"]) == cfg.oracle_scale
    assert float(watched(oracle)["base"].hand_weight) == 0.0
    assert float(watched(oracle)["base"].learned_weight) == 0.0
    # Shaping is data of the same program: off by default, on as configured.
    assert float(oracle.reward_params["weight"]) == 0.0
    shaped = rlhf.oracle_env(dataclasses.replace(cfg, shaping=50.0))
    assert float(shaped.reward_params["weight"]) == 50.0
    assert float(shaped.reward_params["gamma"]) == pytest.approx(cfg.sac.discounting)
    assert jax.tree.structure(shaped.reward_params) == jax.tree.structure(
        oracle.reward_params)
    pooled = dataclasses.replace(cfg, label=LabelSimConfig(pool="reweighted"))
    gold = watched(rlhf.hand_coded_as_learned(pooled))["gold"]
    assert float(gold["w_jerk"]) == 1.0 and float(gold["w_progress"]) == 0.5


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_reach_shaping_is_potential_based(rollout, gamma):
    """F_t = w (gamma Phi(s_t+1) - Phi(s_t)): the discounted sum over an episode is
    w (gamma^T Phi(s_T) - Phi(s_0)) whatever happened between (Ng et al.: the optimal
    policy is unchanged), Phi is 0 at the cup and negative away from it, and weight 0
    pays exactly the base reward."""
    arrays = rollout[0]
    ctx = context_from_arrays(arrays)
    base = HandCodedReward()
    shaped = ReachShaping(base, gamma=gamma, weight=3.0)
    pay = jax.vmap(jax.vmap(shaped, in_axes=(None, 0)), in_axes=(None, 0))
    r, terms = pay(shaped.init_params(), ctx)
    r0, _ = jax.vmap(jax.vmap(base, in_axes=(None, 0)), in_axes=(None, 0))(
        base.init_params(), ctx)
    f = np.asarray(terms["shaping"], np.float64)
    np.testing.assert_allclose(np.asarray(r), np.asarray(r0) + f, rtol=1e-5, atol=1e-5)
    grip, cup = arrays["gripper_pos"], arrays["cup_pos"]
    scale = (np.linalg.norm(grip[:, 0] - cup[:, 0], axis=-1)
             + np.linalg.norm(cup[:, 0, :2] - arrays["goal_pos"][:, :2], axis=-1))
    phi = -np.linalg.norm(grip - cup, axis=-1) / np.maximum(scale, 0.1)[:, None]  # [N, T+1]
    assert (phi <= 0).all() and phi.min() < -0.05
    disc = gamma ** np.arange(T)
    np.testing.assert_allclose((disc * f).sum(1), 3.0 * (gamma**T * phi[:, -1] - phi[:, 0]),
                               rtol=1e-4, atol=1e-4)
    off = ReachShaping(base, gamma=gamma)
    r_off, _ = pay(off.init_params(), ctx)
    np.testing.assert_array_equal(np.asarray(r_off), np.asarray(r0))

