"""Behavioural tests of the preference reward model and its fusion as a RewardFn.

Sizes are tiny (a few hundred short synthetic trajectories, a (32, 32) MLP) so the
whole file runs in well under two minutes on a shared CPU.
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from common import io
from mjx_stretch.rewards import RewardContext, context_shapes
from models.reward_model import (
    INPUTS,
    STEP_INPUTS,
    LearnedReward,
    RewardModelConfig,
    RewardModelError,
    dataset_context,
    hand_coded_only,
    member_step_scores,
    member_trajectory_logits,
    normalised_step_reward,
    trajectory_features,
    with_blend,
)
from train.labels import PreferenceLabel
from train.reward import (
    RewardTrainConfig,
    load_reward_model,
    main,
    pair_table,
    save_reward_model,
    synthetic_preferences,
    train_reward_model,
)

OBS, ACT, T = 6, 6, 10
# Synthetic data has observations and actions only: the step's own input groups.
SMALL = dict(model=RewardModelConfig(hidden_sizes=(32, 32), ensemble=1, inputs=STEP_INPUTS),
             batch_size=32,
             max_epochs=60, patience=15)


@dataclasses.dataclass(frozen=True)
class StandInHand:
    """A hand-coded reward with the RewardFn protocol: -w * |gripper - cup|."""

    def init_params(self) -> dict[str, Any]:
        return {"reach": 1.0}

    def __call__(self, params: dict[str, jax.Array], ctx: Any) -> tuple[jax.Array, dict]:
        reach = -params["reach"] * jnp.linalg.norm(ctx.gripper_pos - ctx.cup_pos)
        return reach, {"reach": reach}


def make_ctx(rng: np.random.Generator, batch: tuple[int, ...] = (),
             obs_size: int = OBS) -> RewardContext:
    """Random contexts (every field), steps of an episode of T."""
    f = {k: jnp.asarray(rng.normal(size=batch + s), jnp.float32)
         for k, s in context_shapes(obs_size, ACT).items()}
    f.update(action=jnp.clip(f["action"], -1, 1), prev_action=jnp.clip(f["prev_action"], -1, 1),
             grasped=jnp.zeros(batch), success=jnp.zeros(batch),
             step=jnp.asarray(rng.integers(0, T, size=batch), jnp.float32),
             horizon=jnp.full(batch, float(T)))
    return RewardContext(**f)


@pytest.fixture(scope="module")
def data() -> dict[str, Any]:
    """Training pairs plus an independent, larger labelled test set (same hidden score)."""
    train = synthetic_preferences(150, horizon=T, obs_size=OBS, seed=3, tie_fraction=0.1)
    test = synthetic_preferences(300, horizon=T, obs_size=OBS, seed=3, first_id=1000,
                                 tie_fraction=0.0)
    return {
        "obs": np.concatenate([train.obs, test.obs]),
        "actions": np.concatenate([train.actions, test.actions]),
        "ids": train.traj_ids + test.traj_ids, "labels": train.labels, "test": test.labels,
        "oracle": np.concatenate([train.true_return, test.true_return]),
    }


def fit(data: dict[str, Any], **kw: Any):
    cfg = RewardTrainConfig(**{**SMALL, **kw})
    return train_reward_model(data["obs"], data["actions"], data["ids"], data["labels"], cfg,
                              hand=StandInHand(), hand_stats=(-0.5, 0.2),
                              test_labels=data["test"], oracle_scores=data["oracle"], log=None)


@pytest.fixture(scope="module")
def trained(data: dict[str, Any]):
    return fit(data, mode="bradley_terry")


# ----------------------------------------------------------------------------- learning


@pytest.mark.parametrize("mode", ["classifier", "bradley_terry"])
def test_learns_hidden_score_above_chance(data, trained, mode) -> None:
    result = trained if mode == "bradley_terry" else fit(data, mode=mode)
    m = result.metrics
    # 600 held-out pairs: chance is 0.5 +- 0.02; the label noise allows ~0.9.
    assert m["test_accuracy"] > 0.7, m
    assert m["test_accuracy"] <= m["test_oracle_accuracy"] + 0.05
    assert len(result.history["val_accuracy"]) == m["epochs_run"]


def test_cross_validated_ensemble_members_normalised_separately(data) -> None:
    result = fit(data, mode="bradley_terry", max_epochs=20,
                 model=dataclasses.replace(SMALL["model"], ensemble=3))
    m = result.metrics
    # Three folds: every strict label not set aside is held out by exactly one member;
    # the ones set aside (heldout_fraction) no member saw, and they give the interval.
    assert m["cv_folds"] == 3 and len(m["val_member_accuracy"]) == 3
    assert m["val_n_strict"] + m["heldout_n_strict"] == m["labels"]["strict"]
    assert 0.15 < m["heldout_n_strict"] / m["labels"]["strict"] < 0.25
    lo, hi = m["heldout_accuracy_ci95"]
    assert lo <= m["heldout_accuracy"] <= hi and hi - lo < 0.5
    off = fit(data, mode="bradley_terry", max_epochs=2, heldout_fraction=0.0,
              model=dataclasses.replace(SMALL["model"], ensemble=3)).metrics
    assert "heldout_accuracy" not in off and off["val_n_strict"] == off["labels"]["strict"]
    p = result.params
    assert p.norm.score_mean.shape == (3,) and p.norm.score_std.shape == (3,)
    assert all(x.shape[0] == 3 for x in jax.tree.leaves(p.mlp))
    assert len(set(np.round(np.asarray(p.norm.score_std), 6))) == 3  # own stats per member
    # Each member's step score, standardised with its own stats, is mean 0 / std 1 over
    # the data's steps.
    raw = member_step_scores(result.reward.config, p.mlp, p.norm, trajectory_features(
        result.reward.config, data["obs"], data["actions"]))
    z = (raw - p.norm.score_mean[:, None, None]) / p.norm.score_std[:, None, None]
    np.testing.assert_allclose(z.mean(axis=(1, 2)), 0.0, atol=1e-3)
    np.testing.assert_allclose(z.std(axis=(1, 2)), 1.0, atol=1e-3)
    assert m["test_accuracy"] > 0.65 and m["val_accuracy"] > 0.65


def test_learned_reward_matches_hand_scale(data, trained) -> None:
    """Over the dataset's steps the learned reward has the hand-coded reward's mean/std."""
    r, p = trained.reward, trained.params
    ctx = dataset_context(r.config.inputs, data["obs"], data["actions"])
    ctx = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:]), ctx)  # every step
    _, terms = jax.jit(jax.vmap(r, in_axes=(None, 0)))(p, ctx)
    assert abs(float(terms["learned"].mean()) - (-0.5)) < 1e-3
    assert abs(float(terms["learned"].std()) - 0.2) < 1e-3


def test_mean_aggregation_is_horizon_invariant() -> None:
    """A trajectory that loops back to its start, played twice, keeps its logit (for
    inputs that do not see the position in the episode or the previous action)."""
    cfg = RewardModelConfig(hidden_sizes=(8,), inputs=("obs", "action", "dobs"))
    reward = LearnedReward(cfg, obs_size=OBS, action_size=ACT, hand=StandInHand())
    p = reward.init_params()
    mlp = jax.tree.map(lambda x: x + 0.1, p.mlp)  # non-zero output layer
    rng = np.random.default_rng(0)
    o, a = rng.normal(size=(T, OBS)), rng.normal(size=(T, ACT))
    once = np.concatenate([o, o[:1]])
    twice = np.concatenate([o, o, o[:1]])
    one = member_trajectory_logits(cfg, mlp, p.norm, trajectory_features(cfg, once, a))
    two = member_trajectory_logits(cfg, mlp, p.norm, trajectory_features(
        cfg, twice, np.concatenate([a, a])))
    np.testing.assert_allclose(one, two, rtol=1e-5)


# ----------------------------------------------------------------------------- ties and bad input


def _label(pair: int, left: str, right: str, label: str) -> PreferenceLabel:
    return PreferenceLabel(pair_id=f"p{pair:05d}", left=left, right=right, label=label,
                           labeller="sim:r00", source="sim", answered_at=io.iso_ms())


def test_ties_dropped_by_default_included_as_half_by_option(data) -> None:
    labels = data["labels"]
    n_tie = sum(lab.label == "tie" for lab in labels)
    assert n_tie > 0
    dropped = pair_table(labels, data["ids"])
    assert len(dropped) == len(labels) - n_tie and not (dropped.target == 0.5).any()
    kept = pair_table(labels, data["ids"], include_ties=True)
    assert len(kept) == len(labels) and int((kept.target == 0.5).sum()) == n_tie
    result = fit(data, mode="classifier", include_ties=True, max_epochs=3)
    assert result.metrics["labels"]["ties_dropped"] == 0
    assert result.metrics["val_n_pairs"] > result.metrics["val_n_strict"]


def test_bad_inputs_name_the_cause(data) -> None:
    ids = [f"t{i:05d}" for i in range(20)]
    obs = np.zeros((20, T + 1, OBS), np.float32)
    act = np.zeros((20, T, ACT), np.float32)
    cfg = RewardTrainConfig(**SMALL)
    missing = [_label(0, "t00001", "t00099", "left")]
    with pytest.raises(RewardModelError, match=r"not in the dataset.*t00099.*p00000"):
        train_reward_model(obs, act, ids, missing, cfg, hand=StandInHand(), log=None)
    ties = [_label(i, ids[2 * i], ids[2 * i + 1], "tie") for i in range(10)]
    for include in (False, True):
        with pytest.raises(RewardModelError, match="all 10 answered labels are ties"):
            train_reward_model(obs, act, ids, ties, dataclasses.replace(cfg, include_ties=include),
                               hand=StandInHand(), log=None)
    few = [_label(i, ids[2 * i], ids[2 * i + 1], "left") for i in range(2)] + ties[2:]
    with pytest.raises(RewardModelError, match="only 2 labelled pairs with a strict"):
        train_reward_model(obs, act, ids, few, cfg, hand=StandInHand(), log=None)
    with pytest.raises(RewardModelError, match="need at least 5 for 5-fold"):
        four = [_label(i, ids[2 * i], ids[2 * i + 1], "right") for i in range(4)]
        five = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, ensemble=5))
        train_reward_model(obs, act, ids, four, five, hand=StandInHand(), log=None)
    with pytest.raises(RewardModelError, match=r"obs \(20, 11, 6\) and actions"):
        train_reward_model(obs, act[:, :5], ids, few, cfg, hand=StandInHand(), log=None)


# ----------------------------------------------------------------------------- checkpoints


def test_save_load_round_trip(tmp_path, trained) -> None:
    out = save_reward_model(tmp_path / "rm", trained)
    assert (out / "accuracy.png").stat().st_size > 1000
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["best_epoch"] == trained.metrics["best_epoch"] and "history" in metrics
    reward, params = load_reward_model(out, hand=StandInHand(), obs_size=OBS, action_size=ACT)
    assert reward.config == trained.reward.config
    ctx = make_ctx(np.random.default_rng(1), (32,))
    before = jax.vmap(trained.reward, in_axes=(None, 0))(trained.params, ctx)
    after = jax.vmap(reward, in_axes=(None, 0))(params, ctx)
    np.testing.assert_array_equal(np.asarray(before[0]), np.asarray(after[0]))
    np.testing.assert_array_equal(np.asarray(before[1]["learned"]),
                                  np.asarray(after[1]["learned"]))
    assert jax.tree.structure(params) == jax.tree.structure(trained.params)


def test_model_directory_with_a_flat_train_config_loads(tmp_path, trained) -> None:
    """Directories written before the architecture was nested in the training config
    hold it flat in ``train_config``; loading reads the ``model`` block only."""
    out = save_reward_model(tmp_path / "rm", trained, plot=False)
    meta_path = out / "reward_model.json"
    meta = json.loads(meta_path.read_text())
    tc = meta["train_config"]
    meta["train_config"] = {**{k: v for k, v in tc.items() if k != "model"}, **tc["model"]}
    meta_path.write_text(json.dumps(meta))
    reward, params = load_reward_model(out, hand=StandInHand(), obs_size=OBS, action_size=ACT)
    assert reward.config == trained.reward.config
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(trained.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_model_saved_on_another_device_layout_loads(tmp_path, trained) -> None:
    """A model trained on a GPU loads on a CPU (it did not: orbax's untargeted restore
    recreates the saving machine's shardings and refuses another topology). Stand-in: a
    process with two CPU devices re-saves the weights on its second device."""
    import subprocess
    import sys
    import textwrap

    out = save_reward_model(tmp_path / "rm", trained, plot=False)
    script = textwrap.dedent(f"""
        import os, shutil
        os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
        import jax, orbax.checkpoint as ocp
        p = {str(out / "params")!r}
        c = ocp.StandardCheckpointer()
        raw = jax.device_put(c.restore(p), jax.devices()[1])
        shutil.rmtree(p)
        c.save(p, raw)
        c.wait_until_finished()
        c.close()
    """)
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    done = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    _, params = load_reward_model(out, hand=StandInHand(), obs_size=OBS, action_size=ACT)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(trained.params), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_checkpoint_errors(tmp_path, trained) -> None:
    with pytest.raises(RewardModelError, match="does not exist"):
        load_reward_model(tmp_path / "nope", hand=StandInHand())
    (tmp_path / "empty").mkdir()
    with pytest.raises(RewardModelError, match="reward_model.json: missing"):
        load_reward_model(tmp_path / "empty", hand=StandInHand())
    out = save_reward_model(tmp_path / "rm", trained, plot=False)
    with pytest.raises(RewardModelError, match="observations of size 6.*size 37"):
        load_reward_model(out, hand=StandInHand(), obs_size=37)
    meta_path = out / "reward_model.json"
    meta = json.loads(meta_path.read_text())
    meta["model"]["hidden_sizes"] = [16, 32]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(RewardModelError, match=r"Dense_0.*has shape .*needs"):
        load_reward_model(out, hand=StandInHand())
    meta_path.write_text("{not json")
    with pytest.raises(RewardModelError, match="not valid JSON"):
        load_reward_model(out, hand=StandInHand())


# ----------------------------------------------------------------------------- fusion


def test_switching_reward_params_does_not_retrace(tmp_path, trained) -> None:
    """Hand-coded <-> learned, and one trained model -> another: new data, same program."""
    traces = []

    def batched_reward(params, ctx):
        traces.append(1)  # runs only while tracing
        reward, terms = jax.vmap(trained.reward, in_axes=(None, 0))(params, ctx)
        return reward, terms

    step = jax.jit(batched_reward)
    ctx = make_ctx(np.random.default_rng(2), (16,))
    untrained = trained.reward.init_params()
    other = with_blend(trained.params.replace(
        mlp=jax.tree.map(lambda x: -x, trained.params.mlp)), 0.5, 0.5)
    _, loaded = load_reward_model(save_reward_model(tmp_path / "rm", trained, plot=False),
                                  hand=StandInHand())
    outs = [step(p, ctx)[0] for p in (trained.params, hand_coded_only(trained.params),
                                      untrained, other, loaded)]
    assert len(traces) == 1 and step._cache_size() == 1
    hand_only, _ = jax.vmap(StandInHand(), in_axes=(None, 0))({"reach": jnp.float32(1.0)}, ctx)
    np.testing.assert_allclose(outs[1], hand_only, rtol=1e-6)
    assert not np.allclose(outs[0], outs[1])


def test_learned_reward_in_jitted_vmapped_step(trained) -> None:
    """The RewardFn as the env uses it: unbatched ctx, vmapped over envs, under jit."""
    from mjx_stretch.rewards import HandCodedReward

    reward = dataclasses.replace(trained.reward, hand=HandCodedReward())
    params = reward.make_params(trained.params.mlp, trained.params.norm, hand_weight=0.3)
    ctx = make_ctx(np.random.default_rng(3), (64,))
    r, terms = jax.jit(jax.vmap(reward, in_axes=(None, 0)))(params, ctx)
    assert r.shape == (64,) and np.isfinite(np.asarray(r)).all()
    hand_r, hand_terms = jax.vmap(HandCodedReward(), in_axes=(None, 0))(params.hand, ctx)
    assert set(terms) == set(hand_terms) | {"hand", "learned"}
    assert all(np.isfinite(np.asarray(v)).all() and v.shape == (64,) for v in terms.values())
    np.testing.assert_allclose(r, 0.3 * hand_r + terms["learned"], rtol=1e-5, atol=1e-6)


# ----------------------------------------------------------------------------- CLI


def test_cli_trains_from_a_dataset_directory(tmp_path, capsys) -> None:
    from train.dataset import save_dataset, synthetic_dataset
    from train.labels import append_records

    ds = synthetic_dataset(n=40, horizon=8, seed=0, obs_size=OBS)
    root = save_dataset(ds, tmp_path / "ds")
    score = ds.arrays["reward_distance"].mean(axis=1)  # a rater who wants the cup at the goal
    ids = ds.ids
    labels = [_label(i, ids[2 * i], ids[2 * i + 1],
                     "left" if score[2 * i] > score[2 * i + 1] else "right") for i in range(20)]
    append_records(Path(root) / "labels" / "sim.jsonl", labels)
    out = tmp_path / "rm"
    # The inputs that read the dataset's positions get them from its arrays.
    code = main([f"--dataset={root}", f"--out={out}", "--max_epochs=5",
                 "--model.hidden_sizes=16,16", "--mode=bradley_terry",
                 "--model.inputs=obs,action,daction,start"])
    assert code == 0, capsys.readouterr().err
    reward, params = load_reward_model(out, hand=StandInHand(), obs_size=OBS)
    assert reward.config.inputs == ("obs", "action", "daction", "start")
    assert params.norm.in_mean.shape == (OBS + 2 * ACT + 6,)
    assert float(jnp.abs(params.norm.in_mean[-6:]).max()) > 0  # real displacements
    assert main([f"--dataset={tmp_path / 'missing'}", f"--out={out}"]) == 1
    assert main(["--dataset=x", "--no_such_option=1"]) == 2
    assert "no_such_option" in capsys.readouterr().err
    # The architecture is the nested --model.*: its own check names it, in one line.
    assert main(["--dataset=x", "--model.ensemble=0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: in --model.*: ensemble must be >= 1, got 0", err
    assert main(["--dataset=x", "--ensemble=3"]) == 2  # the old flat option is refused
    assert "unknown option --ensemble" in capsys.readouterr().err


# ----------------------------------------------------------------------------- model options

RICH = RewardModelConfig(hidden_sizes=(8,), ensemble=2, inputs=tuple(INPUTS),
                         aggregation="discounted", gamma=0.8, architecture="segment",
                         segment_width=8, segment_heads=2)
OPTIONS = {
    "sum": dict(aggregation="sum"),
    "discounted": dict(aggregation="discounted", gamma=0.9),
    "inputs": dict(inputs=("obs", "action", "prev_action", "daction", "progress", "last")),
    "segment": dict(architecture="segment", segment_width=16, segment_layers=2),
}


def _perturbed(reward: LearnedReward, seed: int):
    """Params with non-zero outputs and non-trivial input statistics (an untrained
    model's zero output layer would make every comparison trivially equal)."""
    rng = np.random.default_rng(seed)
    p = reward.init_params()
    mlp = jax.tree.map(lambda x: x + 0.3 * jnp.asarray(rng.normal(size=x.shape), x.dtype), p.mlp)
    n = p.norm.in_mean.shape[0]
    norm = p.norm.replace(in_mean=jnp.asarray(0.1 * rng.normal(size=n), jnp.float32),
                          in_std=jnp.asarray(1 + 0.5 * rng.random(n), jnp.float32),
                          score_mean=jnp.asarray([0.2, -0.1], jnp.float32),
                          score_std=jnp.asarray([1.5, 0.7], jnp.float32),
                          out_scale=jnp.float32(2.0), out_shift=jnp.float32(-0.3))
    return reward.make_params(mlp, norm)


def test_env_step_reward_equals_offline_step_scores() -> None:
    """The learned reward the env step pays is the per-step reward computed offline
    from the stored trajectory (context_from_arrays), every input group included."""
    from mjx_stretch.env import CupPlacementEnv, EnvConfig
    from mjx_stretch.rollout import dataset_arrays, make_rollout_fn

    probe = CupPlacementEnv(EnvConfig(episode_length=10))
    reward = LearnedReward(RICH, obs_size=probe.observation_size, hand=StandInHand())
    params = _perturbed(reward, 0)
    env = CupPlacementEnv(EnvConfig(episode_length=10), reward_fn=reward, reward_params=params)
    tr = jax.tree.map(np.asarray, make_rollout_fn(
        env, lambda s, k: jax.random.uniform(k, (6,), minval=-1, maxval=1), 3)(
            jax.random.PRNGKey(1)))
    arrays = dataset_arrays(tr)
    paid = tr["metrics/reward/learned"]
    assert paid.shape == (3, 10) and np.isfinite(paid).all() and paid.std() > 0.01
    feats = trajectory_features(RICH, tr["obs"], tr["actions"], arrays)
    steps = jnp.arange(10, dtype=jnp.float32)
    offline = normalised_step_reward(RICH, params.mlp, params.norm, feats, steps, 10.0)
    np.testing.assert_allclose(paid, offline, rtol=1e-4, atol=1e-5)
    # The episode return orders episodes as the trained logit (the aggregation's weights).
    logits = reward.trajectory_logits(
        params.replace(mlp={"head": params.mlp["head"], "weights": jax.tree.map(
            jnp.zeros_like, params.mlp["weights"])}), tr["obs"], tr["actions"], arrays)
    ret = (paid - params.norm.out_shift) / params.norm.out_scale
    np.testing.assert_allclose(ret.sum(1), 10 * np.asarray(logits), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("option", sorted(OPTIONS))
def test_each_option_trains_and_round_trips(tmp_path, data, option) -> None:
    model = dataclasses.replace(SMALL["model"], hidden_sizes=(16,), **OPTIONS[option])
    result = fit(data, mode="bradley_terry", max_epochs=25, model=model)
    m = result.metrics
    assert m["test_accuracy"] > 0.65, m  # chance is 0.5 +- 0.02 on 600 test pairs
    reward, params = load_reward_model(save_reward_model(tmp_path / "rm", result, plot=False),
                                       hand=StandInHand(), obs_size=OBS, action_size=ACT)
    assert reward.config == model
    ctx = make_ctx(np.random.default_rng(1), (32,))
    before = jax.vmap(result.reward, in_axes=(None, 0))(result.params, ctx)[0]
    after = jax.vmap(reward, in_axes=(None, 0))(params, ctx)[0]
    assert before.shape == (32,) and np.isfinite(np.asarray(before)).all()
    np.testing.assert_array_equal(np.asarray(before), np.asarray(after))
    obs, act = data["obs"][:20], data["actions"][:20]
    np.testing.assert_array_equal(np.asarray(result.reward.trajectory_logits(result.params, obs,
                                                                             act)),
                                  np.asarray(reward.trajectory_logits(params, obs, act)))


def test_segment_model_beats_the_mean_on_a_final_step_preference() -> None:
    """A rater who judges only how an episode ends (the last step's progress: no mean of
    per-step scores can single it out): the segment model's weights find the end."""
    d = synthetic_preferences(1300, horizon=T, obs_size=OBS, seed=0, tie_fraction=0.0,
                              judge="last_step", beta=8.0)
    data = {"obs": d.obs, "actions": d.actions, "ids": d.traj_ids, "labels": d.labels[:1000],
            "test": d.labels[1000:], "oracle": d.true_return}
    acc = {}
    for arch in ("mlp", "segment"):
        # The step's own inputs: with `last` a per-step MLP can see the end too.
        model = dataclasses.replace(SMALL["model"], architecture=arch,
                                    inputs=("obs", "action", "dobs"))
        acc[arch] = fit(data, mode="bradley_terry", model=model, learning_rate=3e-3,
                        patience=30).metrics["test_accuracy"]
    # 300 test pairs: chance 0.5 +- 0.03, the raters' ceiling ~0.92. With 1000 pairs
    # (bench.reward_options_bench, seeds 0-2) the mean MLP reaches ~0.61, the segment
    # model ~0.88; with 300 pairs the margin shrinks to 0.01-0.09 (docs/REWARD_MODEL.md).
    assert acc["segment"] > acc["mlp"] + 0.15, acc


def test_old_model_file_loads_with_its_old_behaviour() -> None:
    """tests/data/reward_model_v2 was written before `inputs` existed (format 2, its
    per-input normaliser); its step rewards and trajectory logits, as that code computed
    them, are stored beside it."""
    root = Path(__file__).parent / "data"
    reward, params = load_reward_model(root / "reward_model_v2", hand=StandInHand())
    assert reward.config.inputs == ("obs", "action", "dobs")
    want = json.loads((root / "reward_model_v2_expected.json").read_text())
    obs, act = (np.asarray(want[k], np.float32) for k in ("obs", "actions"))
    ctx = dataset_context(reward.config.inputs, obs, act)
    _, terms = jax.vmap(jax.vmap(reward, in_axes=(None, 0)), in_axes=(None, 0))(params, ctx)
    np.testing.assert_allclose(terms["learned"], want["step_reward"], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(reward.trajectory_logits(params, obs, act),
                               want["trajectory_logit"], rtol=1e-6, atol=1e-6)


def test_bad_model_options_name_the_cause(capsys) -> None:
    for kw, msg in ((dict(inputs=("obs", "bogus")), "inputs: unknown 'bogus'"),
                    (dict(inputs=()), "inputs: none given"),
                    (dict(inputs=("obs", "obs")), "a group named twice"),
                    (dict(aggregation="max"), "aggregation must be one of"),
                    (dict(gamma=0.0), r"gamma must be in \(0, 1\]"),
                    (dict(architecture="rnn"), "architecture must be one of"),
                    (dict(segment_width=6, segment_heads=4), "heads dividing the width")):
        with pytest.raises(RewardModelError, match=msg):
            RewardModelConfig(**kw)
    assert main(["--dataset=x", "--model.inputs=obs,bogus"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: in --model.*: inputs: unknown 'bogus' (known: obs,"), err
    assert "\n" not in err
    # A group that reads positions the data does not have says which and why.
    obs = np.zeros((4, T + 1, OBS), np.float32)
    with pytest.raises(RewardModelError, match="inputs start need the dataset arrays "
                                               "cup_pos, gripper_pos"):
        trajectory_features(RewardModelConfig(inputs=("obs", "start")), obs,
                            np.zeros((4, T, ACT), np.float32))


def _with_distractors(d: Any, extra: int, seed: int) -> Any:
    """The synthetic data with ``extra`` observation dims of noise no rater looks at."""
    rng = np.random.default_rng(seed)
    noise = rng.normal(size=d.obs.shape[:2] + (extra,))
    return dataclasses.replace(d, obs=np.concatenate([d.obs, noise], axis=-1))


def test_input_sparsity_prunes_inputs_the_rule_ignores() -> None:
    """The group lasso shrinks the first-layer weights of inputs no label depends on far
    more than those of the inputs the hidden score reads."""
    from train.reward import input_penalty

    d = _with_distractors(synthetic_preferences(300, horizon=T, obs_size=OBS, seed=5,
                                                tie_fraction=0.0), 18, 5)
    data = {"obs": d.obs, "actions": d.actions, "ids": d.traj_ids, "labels": d.labels,
            "test": d.labels, "oracle": d.true_return}
    model = dataclasses.replace(SMALL["model"], inputs=("obs",))
    ratio = {}
    for lam in (0.0, 0.1):
        # Small batches: Adam shrinks an unused weight by about the learning rate a step.
        r = fit(data, mode="bradley_terry", model=model, input_sparsity=lam, batch_size=8)
        rows = np.linalg.norm(np.asarray(r.params.mlp["Dense_0"]["kernel"])[0], axis=-1)
        ratio[lam] = rows[OBS:].mean() / rows[:OBS].mean()  # distractors / real inputs
        assert r.metrics["train_accuracy"] > 0.7, (lam, r.metrics)
    assert ratio[0.1] < 0.3 * ratio[0.0], ratio
    pen = input_penalty(model, r.params.mlp)
    assert pen.shape == (1,) and float(pen[0]) > 0


def test_sparsity_grid_keeps_the_lowest_validation_loss(data) -> None:
    grid = (0.0, 0.3)
    r = fit(data, mode="bradley_terry", max_epochs=20, sparsity_grid=grid)
    losses = r.metrics["sparsity_val_loss"]
    assert sorted(losses) == ["0", "0.3"] and r.metrics["input_sparsity"] in grid
    assert losses[f"{r.metrics['input_sparsity']:g}"] == min(losses.values())
    assert r.config.sparsity_grid == grid and r.config.input_sparsity == r.metrics[
        "input_sparsity"]
    alone = fit(data, mode="bradley_terry", max_epochs=20,
                input_sparsity=r.metrics["input_sparsity"])
    assert alone.metrics["val_loss"] == pytest.approx(losses[f"{r.metrics['input_sparsity']:g}"])


def test_final_group_is_the_end_state_on_the_last_step_only(data) -> None:
    cfg = RewardModelConfig(inputs=("final",))
    obs, act = data["obs"][:4], data["actions"][:4]
    feats = np.asarray(trajectory_features(cfg, obs, act))
    assert feats.shape == (4, T, OBS)
    np.testing.assert_array_equal(feats[:, :-1], 0.0)
    np.testing.assert_allclose(feats[:, -1], obs[:, -1], rtol=1e-6)


def test_the_paper_variant_fits_the_papers_classifier(capsys) -> None:
    """study.rlhf's paper variant trains the paper's classifier on every input; the
    others get the trainer's defaults (Bradley-Terry with input sparsity)."""
    from study import rlhf

    paper = rlhf.reward_config(rlhf.RLHFConfig(variant="paper"))
    assert (paper.mode, paper.input_sparsity, paper.sparsity_grid) == ("classifier", 0.0, ())
    ours = rlhf.reward_config(rlhf.RLHFConfig(variant="finetune", stages=("reward",)))
    assert ours == RewardTrainConfig() and ours.mode == "bradley_terry"
    assert ours.input_sparsity > 0
    for arg in ("--input_sparsity=-1", "--sparsity_grid=0,-0.1"):
        assert main(["--dataset=x", arg]) == 2
        err = capsys.readouterr().err.strip()
        assert "--sparsity_grid >= 0" in err and "\n" not in err, err
