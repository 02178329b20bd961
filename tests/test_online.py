"""Online preference learning (train/online/) on CPU: the query rules on constructed
inputs, the round schedule and budget, relabelling of the replay buffer, no retrace
when the reward changes, and the whole loop end to end with the simulated pool.

The loop test runs the ``tiny`` preset once (module fixture); the tests after it read
its result, so the cup env's programs compile once.
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from common import io
from mjx_stretch.env import REWARD_INPUTS
from models.reward_model import STEP_INPUTS, LearnedReward, RewardModelConfig
from train.dataset import Pair
from train.labelling import load_label_dataset
from train.labels import PreferenceLabel, append_records
from train.online import config as oc
from train.online import loop as ol
from train.online import queries as q
from train.reward import RewardTrainConfig, synthetic_preferences, train_reward_model
from train.sac import estimate_memory

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- query rules


def test_disagreement_picks_the_pairs_members_disagree_on():
    # 3 members, 4 trajectories. Pair (0, 1): members agree exactly (same logits);
    # pair (2, 3): members split strongly; pair (0, 2): a mild split.
    logits = np.array([[0.0, 0.0, 3.0, -3.0],
                       [0.0, 0.0, -3.0, 3.0],
                       [0.0, 0.0, 0.5, 0.0]])
    cand = np.array([[0, 1], [2, 3], [0, 2]])
    probs = q.pair_probabilities(logits, cand)
    chosen, score = q.select("disagreement", probs, 2, np.random.default_rng(0))
    assert list(chosen) == [1, 2]
    assert score[0] == 0.0 and score[1] > score[2] > 0.0
    np.testing.assert_allclose(score, probs.std(axis=0))


def test_entropy_picks_the_pairs_closest_to_a_coin_toss():
    # Mean preference probabilities: pair 0 certain, pair 1 exactly 0.5 on average
    # (though members disagree), pair 2 mildly uncertain.
    logits = np.array([[8.0, -8.0, 4.0, -4.0, 1.0, 0.0],
                       [8.0, -8.0, -4.0, 4.0, 1.0, 0.0]])
    cand = np.array([[0, 1], [2, 3], [4, 5]])
    probs = q.pair_probabilities(logits, cand)
    chosen, score = q.select("entropy", probs, 3, np.random.default_rng(0))
    assert list(chosen) == [1, 2, 0]
    np.testing.assert_allclose(score[1], np.log(2.0))
    # Disagreement ranks the same candidates differently: pair 2 has none.
    assert q.select("disagreement", probs, 1, np.random.default_rng(0))[0][0] == 1
    assert q.disagreement(probs)[2] == 0.0 and q.entropy(probs)[2] > 0.5


def test_ties_and_uniform_are_seeded_random_choices():
    probs = np.full((3, 50), 0.5)  # an untrained ensemble: every pair scores the same
    for s in range(4):  # with nothing to go on, every rule is the same uniform choice
        picks = {tuple(q.select(m, probs, 5, np.random.default_rng(s))[0])
                 for m in q.SELECTIONS}
        assert len(picks) == 1
    seeded = {tuple(q.select("entropy", probs, 5, np.random.default_rng(s))[0])
              for s in range(4)}
    assert len(seeded) == 4 and (0, 1, 2, 3, 4) not in seeded  # not the first five
    a = q.select("uniform", probs, 5, np.random.default_rng(7))[0]
    b = q.select("uniform", probs, 5, np.random.default_rng(7))[0]
    assert list(a) == list(b) and len(set(a)) == 5
    with pytest.raises(ValueError, match="unknown selection"):
        q.select("bald", probs, 1, np.random.default_rng(0))


def test_candidate_pairs_are_distinct_and_unordered():
    cand = q.candidate_pairs(6, 100, np.random.default_rng(0))
    assert len(cand) == 15  # all of them: only 15 exist
    assert (cand[:, 0] < cand[:, 1]).all() and len({tuple(c) for c in cand}) == 15
    assert len(q.candidate_pairs(10, 7, np.random.default_rng(1))) == 7


def test_schedule_decays_and_never_passes_the_budget():
    assert [q.pairs_in_round(k, 10, 0.0, 100) for k in range(3)] == [10, 10, 10]
    assert [q.pairs_in_round(k, 10, 1.0, 100) for k in range(4)] == [10, 5, 3, 2]
    assert q.pairs_in_round(0, 10, 0.0, 4) == 4 and q.pairs_in_round(5, 10, 0.0, 0) == 0


def test_config_refuses_what_the_loop_cannot_run():
    with pytest.raises(ValueError, match="selection"):
        dataclasses.replace(oc.tiny(), selection="random")
    with pytest.raises(ValueError, match="multiple"):
        dataclasses.replace(oc.tiny(), query_every=150)
    with pytest.raises(ValueError, match="candidates"):
        dataclasses.replace(oc.tiny(), candidates=2)
    with pytest.raises(ValueError, match="shares of the same query episodes"):
        dataclasses.replace(oc.tiny(), query_guided=0.5, query_deterministic=0.75)
    assert oc.tiny().sac_config().num_evals == oc.tiny().num_epochs == 2


def test_a_pool_with_its_own_weights_is_the_runs_hidden_score():
    """A re-run against another pool labels, and is judged, by that pool's score."""
    from train.raters import ScoreConfig

    assert ol.hidden_score(oc.tiny()) == ScoreConfig()
    reweighted = ol.hidden_score(dataclasses.replace(oc.tiny(), pool="reweighted"))
    default = ScoreConfig()
    assert reweighted.w_jerk == 2 * default.w_jerk
    assert reweighted.w_progress == default.w_progress / 2
    assert ol.hidden_score(dataclasses.replace(oc.tiny(), pool="bpref")) == default


def test_cli_bad_option_is_one_line_and_exit_2():
    r = subprocess.run([sys.executable, "-m", "train.online", "--preset=tiny",
                        "--selection=bogus"], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "selection" in r.stderr


# ----------------------------------------------------------------------------- warm start


def test_reward_refit_starts_from_the_warm_params():
    syn = synthetic_preferences(24, horizon=10, obs_size=5, seed=1)
    cfg = RewardTrainConfig(model=RewardModelConfig(hidden_sizes=(8,), ensemble=2,
                                                         inputs=STEP_INPUTS),
                            heldout_fraction=0.0, max_epochs=1, patience=1,
                            learning_rate=1e-9)
    fresh = train_reward_model(syn.obs, syn.actions, syn.traj_ids, syn.labels, cfg, log=None)
    warm = jax.tree.map(lambda x: x + 0.25, fresh.params.mlp)
    again = train_reward_model(syn.obs, syn.actions, syn.traj_ids, syn.labels, cfg, log=None,
                               warm_start=warm)
    for a, b in zip(jax.tree.leaves(again.params.mlp), jax.tree.leaves(warm), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)  # one tiny step away from the start


# ----------------------------------------------------------------------------- people path


def test_people_labels_are_read_from_the_pages_store(tmp_path):
    pairs = [Pair("p00000", "t00000", "t00001"), Pair("p00001", "t00002", "t00003")]
    rec = PreferenceLabel(pair_id="p00000", left="t00001", right="t00000", label="left",
                          labeller="human:alice", source="human", answered_at=io.iso_ms())
    append_records(tmp_path / "people" / "labels" / "human_alice.jsonl", [rec])
    cfg = dataclasses.replace(oc.tiny(), labeller="people", people_wait_s=0.0)
    got = ol.ask_people(tmp_path, pairs, cfg, log=lambda _m: None)
    assert [g.preferred for g in got] == ["t00001"]  # what arrived, after the wait


# ----------------------------------------------------------------------------- the loop


@pytest.fixture(scope="module")
def online(tmp_path_factory):
    """One tiny run, budget 6 (rounds of 4 then 2), with a trace counter on the reward."""
    out = tmp_path_factory.mktemp("online") / "run"
    # Guided: SAC explores with the scripted guide and a quarter of each round's query
    # episodes are the guide's (2 of 8), another quarter the policy's mean action's.
    tiny = oc.tiny()
    cfg = dataclasses.replace(tiny, out=str(out), label_budget=6, selection="entropy",
                              query_guided=0.25, query_deterministic=0.25,
                              sac=dataclasses.replace(tiny.sac, guide_fraction=0.5))
    traces: list[int] = []
    at_log: list[tuple[str, int]] = []
    original = LearnedReward.__call__

    def counting(self, params, ctx):
        traces.append(1)  # runs when a program is traced, not when it runs
        return original(self, params, ctx)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(LearnedReward, "__call__", counting)
        res = ol.run_online(cfg, log=lambda m: at_log.append((m, len(traces))))
    return res, cfg, at_log


def test_loop_runs_end_to_end_within_the_budget(online):
    res, cfg, _ = online
    assert [r["pairs_asked"] for r in res.rounds] == [4, 2]  # the budget cut round 1
    assert res.summary["pairs_asked"] == 6 and len(res.epochs) == cfg.num_epochs
    assert res.rounds[1]["env_step"] == cfg.query_every  # after the first epoch
    assert all(r["refit"] == "refit" or r["refit"].startswith("kept") for r in res.rounds)
    for k, r in enumerate(res.rounds):
        d = res.out / "queries" / f"round_{k:03d}"
        pairs = json.loads((d / "pairs.json").read_text())["pairs"]
        assert len(pairs) == r["pairs_asked"]
        # The labelling page's own reader takes the round's queue (videos aside).
        assert len(load_label_dataset(d, mode=None).pairs) == r["pairs_asked"]
        lines = (d / "labels" / "sim.jsonl").read_text().splitlines()
        assert len(lines) == r["pairs_asked"]  # one simulated label per asked pair
        # Each asked episode names its source: the guide's rows are the round's first
        # 2, the policy's mean action's the next 2.
        manifest = json.loads((d / "manifest.json").read_text())
        rows = manifest["online"]["episode_rows"]
        assert manifest["policy_sources"] == [
            "scripted" if row < 2 else "sac_mean" if row < 4 else "sac" for row in rows]
        assert r["episodes_guided"] == 2 and r["episodes_mean"] == 2
        assert 0.0 <= r["episodes_success_mean"] <= 1.0
    summary = json.loads((res.out / "summary.json").read_text())
    assert summary["final_true_score"] == pytest.approx(res.summary["final_true_score"])
    assert 0.0 <= summary["final_eval"]["success_rate"] <= 1.0
    assert any(e.get("train/guided", 0) > 0 for e in res.epochs)  # SAC explored guided
    assert not (res.out / ol.CLONE_DIR).exists()  # no clone: nothing to keep


def test_reward_changes_never_retrace(online):
    res, _, at_log = online
    # init, epoch, evaluation and relabel: one compilation each for the whole run,
    # though the reward params changed after every round.
    assert res.summary["programs_compiled"] == 4
    counts = [n for _, n in at_log]
    assert counts[0] > 0 and len(set(counts)) == 1, at_log


def test_relabel_makes_every_reward_the_new_params_reward(online):
    res, _, _ = online
    tr = res.trainer
    env = tr.env
    state = res.state
    buf = state.replay
    size = int(buf.size)
    stored = jax.vmap(jax.vmap(tr.replay.unravel))(buf.data[:size])

    @jax.jit
    def recompute(params):
        return jax.vmap(jax.vmap(lambda inp: env.reward_from_inputs(params, inp)))(
            stored.extras["state_extras"][REWARD_INPUTS])

    def assert_same_reward(got, want):
        """Equal but for rounding: programs of other batch shapes round differently, and
        a reward model fit to a few labels magnifies that (features of tiny spread) to
        ~1e-3 of the reward on a few steps; a wrong row or wrong params is off by
        several per cent (neighbouring steps' rewards differ by that much)."""
        close = np.isclose(got, want, rtol=1e-5, atol=1e-5)
        assert close.mean() >= 0.95, f"{(~close).sum()} of {close.size} rewards differ"
        np.testing.assert_allclose(got, want, rtol=5e-3, atol=1e-5)

    # The stored rewards are the current params' (the env paid them, or the last
    # relabel wrote them): the stored inputs are exactly what the env's reward read.
    assert_same_reward(stored.reward, recompute(res.reward_params))
    new = res.reward_params.replace(
        hand_weight=jnp.float32(0.7), learned_weight=jnp.float32(-2.0),
        mlp=jax.tree.map(lambda x: x * 1.5 + 0.01, res.reward_params.mlp))
    keep = jax.tree.map(jnp.copy, state)  # relabel donates its input
    fn, _ = tr.compiled("relabel", keep, new)
    after = fn(keep, new)
    got = jax.vmap(jax.vmap(tr.replay.unravel))(after.replay.data[:size]).reward
    assert_same_reward(got, recompute(new))
    assert not np.allclose(got, stored.reward)
    # Nothing but the reward column changed, and unfilled rows stay untouched.
    col = tr.replay._reward_column()
    rest = np.delete(np.asarray(after.replay.data), col, axis=2)
    np.testing.assert_array_equal(rest, np.delete(np.asarray(buf.data), col, axis=2))
    np.testing.assert_array_equal(np.asarray(after.replay.data[size:]),
                                  np.asarray(buf.data[size:]))
    assert res.summary["programs_compiled"] == 4  # relabel with new params: same program


def test_memory_estimate_counts_the_stored_reward_inputs(online):
    res, cfg, _ = online
    env, sac_cfg = res.trainer.env, cfg.sac_config()
    plain = estimate_memory(env, sac_cfg)["replay"]
    with_inputs = estimate_memory(env, sac_cfg, (REWARD_INPUTS,))["replay"]
    width = res.trainer.replay.width
    rows = sac_cfg.max_replay_size // sac_cfg.num_envs
    assert with_inputs == rows * sac_cfg.num_envs * (width + 1) * 4  # it counts 4 scalars, not 3
    assert with_inputs > plain


def test_a_run_from_the_clone_keeps_the_clone_as_a_policy_run(tmp_path):
    """A run from an offline clone saves the clone as it was before RL and preferences
    (the study assesses it beside online_clone: what SAC and the labels added)."""
    from train.sac import load_policy, policy_params

    cfg = oc.from_clone(dataclasses.replace(oc.tiny(), out=str(tmp_path / "run"),
                                            label_budget=4, pairs_per_round=4),
                        pretrain_updates=20, pretrain_episodes=4)
    res = ol.run_online(cfg, log=lambda m: None)
    _, clone, _ = load_policy(res.out / ol.CLONE_DIR)
    _, final, _ = load_policy(res.out / ol.POLICY_DIR)
    # The run's own start (its init program, its seed), before pretraining.
    key = jax.random.PRNGKey(cfg.sac_config().seed)
    init_fn, _ = res.trainer.compiled("init", key, res.reward_params)
    start = policy_params(init_fn(key, res.reward_params))

    def same(a, b):
        return all(np.array_equal(x, y) for x, y in zip(
            jax.tree.leaves(a), jax.tree.leaves(b), strict=True))

    assert not same(clone, start)  # saved after pretraining, not before
    assert not same(clone, final)  # and SAC went on from it

    def holds_demos(run):  # orbax's tree metadata names every saved leaf
        meta = (run / "checkpoints").glob("*/train/_METADATA")
        return any("demos" in f.read_text() for f in meta)

    # The clone is kept without the demonstrations (the final policy's run keeps them).
    assert holds_demos(res.out / ol.POLICY_DIR) and not holds_demos(res.out / ol.CLONE_DIR)
