"""Batch evaluation (eval/evaluate.py) on the toy point-mass env, with scripted policies
whose success rates and returns are known exactly."""

from __future__ import annotations

import dataclasses
import json
import sys
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from common import io
from eval import evaluate as ev
from mjx_stretch import rollout as ro
from train import run_dir as rd
from train import sac
from train.toy_envs import PointMassEnv

ENV = PointMassEnv()
T = ENV.config.episode_length


def oracle(params, obs, rng, deterministic):
    """Straight to the target at full speed (reaches it within 10 of the 25 steps)."""
    return jnp.clip(obs[..., 2:4] / ENV.config.speed, -1.0, 1.0)


def half_oracle(params, obs, rng, deterministic):
    """Oracle when the target is right of x=0, otherwise stand still."""
    go = (obs[..., 0] + obs[..., 2] > 0)[..., None]
    return jnp.where(go, oracle(params, obs, rng, deterministic), 0.0)


def still(params, obs, rng, deterministic):
    return jnp.zeros(obs.shape[:-1] + (2,))


def test_wilson_interval_known_values():
    assert ro.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert ro.wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert ro.wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert ro.wilson_interval(1, 20) == pytest.approx((0.0089, 0.2361), abs=1e-4)
    lo, hi = ro.wilson_interval(970, 1000)
    assert lo < 0.97 < hi and hi - lo < 0.025  # 1000 episodes resolve +-1 point
    assert all(np.isnan(ro.wilson_interval(0, 0)))


def test_oracle_always_succeeds():
    res = ro.evaluate_policy(ENV, oracle, None, n_episodes=128, seed=1)
    assert res.n_episodes == 128 and res.success_rate == 1.0
    assert res.success_ci95 == pytest.approx(ro.wilson_interval(128, 128))
    assert res.final_metrics["dist"] < ENV.config.success_radius


def test_success_rate_matches_independent_count():
    """Success is the final-step metric; recount it from the episodes' own start states."""
    n, seed = 200, 4
    res = ro.evaluate_policy(ENV, half_oracle, None, n_episodes=n, seed=seed)
    # evaluate_policy's keys: chunk 0 -> fold_in(PRNGKey(seed), 0) -> split -> reset keys.
    k_reset, _ = jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), 0))
    states = jax.vmap(ENV.reset)(jax.random.split(k_reset, n))
    target, pos = states.pipeline_state["target"], states.pipeline_state["pos"]
    start_inside = np.linalg.norm(np.asarray(target - pos), axis=-1) < ENV.config.success_radius
    expected = int(np.sum((np.asarray(target[:, 0]) > 0) | start_inside))
    assert 0.3 < expected / n < 0.7
    assert res.success_rate == expected / n
    assert res.success_ci95 == pytest.approx(ro.wilson_interval(expected, n))


def test_returns_and_terms_are_consistent():
    res = ro.evaluate_policy(ENV, still, None, n_episodes=64, seed=2)
    # Standing still: every step costs the start distance, actions cost nothing.
    assert res.mean_return == pytest.approx(-T * res.final_metrics["dist"], rel=1e-5)
    assert res.reward_terms["reward/dist"] == pytest.approx(res.mean_return, rel=1e-5)
    assert res.reward_terms["reward/action"] == 0.0
    assert sum(res.reward_terms.values()) == pytest.approx(res.mean_return, rel=1e-5)
    doubled = jax.tree.map(lambda x: 2 * x, ENV.reward_params)
    res2 = ro.evaluate_policy(ENV, still, None, n_episodes=64, seed=2, reward_params=doubled)
    assert res2.mean_return == pytest.approx(2 * res.mean_return, rel=1e-5)
    assert res2.success_rate == res.success_rate


def test_deterministic_vs_stochastic_network_policy():
    cfg = dataclasses.replace(sac.tiny_preset())
    nets = sac.make_networks(ENV.observation_size, ENV.action_size, cfg)
    params = (sac.init_normalizer(ENV.observation_size),
              nets.policy_network.init(jax.random.PRNGKey(0)))
    policy_fn = sac.make_policy_fn(nets)
    key = jax.random.PRNGKey(3)
    outs = {}
    for det in (True, False):
        fn = jax.jit(ro.make_rollout(ENV, policy_fn, 32, T, det))
        outs[det] = [np.asarray(fn(params, ENV.reward_params, key)["returns"]) for _ in range(2)]
    np.testing.assert_array_equal(*outs[True])
    np.testing.assert_array_equal(*outs[False])  # seeded, so repeatable
    assert not np.allclose(outs[True][0], outs[False][0])


def test_chunks_cover_all_episodes():
    res = ro.evaluate_policy(ENV, oracle, None, n_episodes=100, chunk_size=64, seed=5)
    assert res.n_episodes == 100 and res.success_rate == 1.0


def test_video_gets_qpos_of_first_episodes(monkeypatch, tmp_path):
    """The renderer receives the first episodes' qpos [N, T+1, nq] and goals."""
    calls = {}
    fake = types.ModuleType("mjx_stretch.render")
    fake.render_trajectories = lambda qpos, goal, cfg: calls.update(qpos=qpos, goal=goal) or \
        np.zeros((qpos.shape[0], qpos.shape[1], 2, 2, 3), np.uint8)
    fake.tile = lambda frames: frames[0]
    fake.write_video = lambda path, frames, fps: calls.update(path=path, fps=fps) or path
    monkeypatch.setitem(sys.modules, "mjx_stretch.render", fake)
    out = tmp_path / "v.mp4"
    res = ro.evaluate_policy(ENV, oracle, None, 8, seed=6, video_path=out, video_episodes=3)
    assert calls["path"] == out and res.video_path == str(out)
    qpos, goal = calls["qpos"], calls["goal"]
    assert qpos.shape == (3, T + 1, 2) and goal.shape == (3, 2)
    assert np.all(np.abs(np.diff(qpos, axis=1)) <= ENV.config.speed + 1e-6)  # real motion
    # The oracle ends on its target.
    assert np.all(np.linalg.norm(qpos[:, -1] - goal, axis=-1) < ENV.config.success_radius)


def test_command_line_writes_eval_json(tmp_path):
    run = tmp_path / "run"
    cfg = sac.tiny_preset()
    nets = sac.make_networks(ENV.observation_size, ENV.action_size, cfg)
    run.mkdir()
    io.write_json(run / "config.json",
                         {"sac": dataclasses.asdict(cfg), **rd.env_description(ENV)})
    policy = {"normalizer": sac.init_normalizer(ENV.observation_size),
              "policy_params": nets.policy_network.init(jax.random.PRNGKey(1))}
    ck = rd.Checkpoints(run)
    ck.save(0, {"policy": policy})
    ck.close()
    res = ev.main([f"--run_dir={run}", "--n_episodes=24", "--deterministic=false"])
    data = json.loads((run / "eval.json").read_text())
    assert data["n_episodes"] == 24 and data["deterministic"] is False
    assert data["success_rate"] == res.success_rate
    assert len(data["success_ci95"]) == 2 and "reward/dist" in data["reward_terms"]
