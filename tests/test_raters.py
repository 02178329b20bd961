"""Simulated raters: the score prefers what people prefer; each noise model behaves as
B-Pref defines it; ratings are 1..5; everything is reproducible from the seed."""

from __future__ import annotations

import datetime as dt

import numpy as np
import pytest

from train.dataset import Pair, synthetic_dataset
from train.labels import pairwise_view
from train.raters import (
    ORACLE,
    RaterParams,
    Scores,
    default_pool,
    expected_agreement,
    label_agreement,
    label_pairs,
    rate_trajectories,
    score_arrays,
    score_dataset,
)

START = dt.datetime(2024, 1, 1, tzinfo=dt.UTC)


def fake_scores(totals: np.ndarray, horizon: int = 10) -> Scores:
    """Scores whose per-step terms are spread evenly (so gamma=1 gives ``totals``)."""
    steps = np.repeat(np.asarray(totals, float)[:, None] / horizon, horizon, axis=1)
    ids = tuple(f"t{i:05d}" for i in range(len(totals)))
    return Scores(ids=ids, steps=steps, total=steps.sum(1), terms={})


def disjoint_pairs(n_traj: int) -> list[Pair]:
    return [Pair(f"p{i:05d}", f"t{2 * i:05d}", f"t{2 * i + 1:05d}") for i in range(n_traj // 2)]


def strict_agreement(labels, scores: Scores) -> np.ndarray:
    s = scores.by_id()
    return np.array([s[lab.preferred] > s[lab.right if lab.preferred == lab.left else lab.left]
                     for lab in labels if lab.preferred is not None])


# ----------------------------------------------------------------------------- the score


def _one(ds, kind: str) -> dict[str, np.ndarray]:
    i = [s.endswith(kind) for s in ds.policy_sources].index(True)
    return {k: v[i:i + 1].copy() for k, v in ds.arrays.items()}


def _cat(*trajs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: np.concatenate([t[k] for t in trajs]) for k in trajs[0]}


def test_score_prefers_lifting_upright_smooth_and_progress() -> None:
    ds = synthetic_dataset(n=8, horizon=30, seed=1)
    lift = _one(ds, "lift")
    lift["gripper_pos"] = lift["cup_pos"].copy()           # no jitter, same path as below
    drag = {k: v.copy() for k, v in lift.items()}
    drag["cup_pos"][..., 2] = drag["cup_pos"][:, :1, 2]    # same xy path, never lifted
    tipped = {k: v.copy() for k, v in lift.items()}
    tipped["cup_up"][:, 20:] = [0.0, 1.0, 0.0]             # knocked over two thirds in
    jerky = {k: v.copy() for k, v in lift.items()}
    jerky["gripper_pos"] = jerky["gripper_pos"] + np.random.default_rng(0).normal(
        0, 0.005, jerky["gripper_pos"].shape)
    idle = {k: v.copy() for k, v in lift.items()}
    idle["cup_pos"][:] = idle["cup_pos"][:, :1]
    idle["success"][:] = 0.0
    s = score_arrays(_cat(lift, drag, tipped, jerky, idle), [f"t{i:05d}" for i in range(5)],
                     control_dt=0.1)
    lifted, dragged, knocked, jittered, stayed = s.total
    assert lifted > dragged and s.terms["dragged"][1] < 0 == s.terms["dragged"][0]
    assert lifted > knocked and s.terms["knocked"][2] < 0
    assert lifted > jittered and s.terms["jerk"][3] < s.terms["jerk"][0]
    assert lifted > stayed
    np.testing.assert_allclose(s.steps.sum(1), s.total)   # decomposes per step


def test_score_orders_synthetic_behaviours() -> None:
    ds = synthetic_dataset(n=40, horizon=30, seed=2)
    s = score_dataset(ds)
    mean = {k: s.total[[p.endswith(k) for p in ds.policy_sources]].mean()
            for k in ("lift", "push", "knock", "idle")}
    assert mean["lift"] > mean["push"] > mean["knock"]
    assert mean["idle"] > mean["knock"]


# ----------------------------------------------------------------------------- noise models


def test_rational_rater_always_picks_higher_score() -> None:
    scores = fake_scores(np.random.default_rng(0).normal(size=400))
    labels = label_pairs(scores, disjoint_pairs(400), [ORACLE], seed=3, start_time=START)
    assert all(lab.label in ("left", "right") for lab in labels)
    assert strict_agreement(labels, scores).all()
    assert {lab.left for lab in labels[:50]} != {p.a for p in disjoint_pairs(400)[:50]}, \
        "sides should be randomised"


def test_mistake_rater_flips_at_rate_eps() -> None:
    eps = 0.2
    scores = fake_scores(np.random.default_rng(1).normal(size=6000))
    labels = label_pairs(scores, disjoint_pairs(6000), [RaterParams("m", eps=eps)], seed=4)
    wrong = 1.0 - strict_agreement(labels, scores).mean()
    assert abs(wrong - eps) < 4 * np.sqrt(eps * (1 - eps) / 3000)


def test_boltzmann_rater_matches_bradley_terry() -> None:
    beta, gap = 10.0, 0.1                      # P(better chosen) = sigmoid(1) = 0.731
    totals = np.tile([gap, 0.0], 3000)
    scores = fake_scores(totals)
    labels = label_pairs(scores, disjoint_pairs(6000), [RaterParams("b", beta=beta)], seed=5)
    p = strict_agreement(labels, scores).mean()
    assert abs(p - 1 / (1 + np.exp(-beta * gap))) < 4 * np.sqrt(0.73 * 0.27 / 3000)


def test_myopic_rater_weights_the_end() -> None:
    horizon = 20
    early = np.r_[np.full(10, 0.1), np.zeros(10)]   # good start, total 1.0
    late = np.r_[np.zeros(10), np.full(10, 0.09)]   # good end,   total 0.9
    steps = np.stack([early, late] * 100)
    scores = Scores(tuple(f"t{i:05d}" for i in range(200)), steps, steps.sum(1), {})
    pairs = disjoint_pairs(200)
    far = label_pairs(scores, pairs, [RaterParams("f")], seed=6)
    near = label_pairs(scores, pairs, [RaterParams("n", gamma=0.8)], seed=6)
    assert all(lab.preferred == lab.left if int(lab.left[1:]) % 2 == 0 else
               lab.preferred == lab.right for lab in far)          # prefers "early"
    assert all(int(lab.preferred[1:]) % 2 == 1 for lab in near)    # prefers "late"
    assert horizon == steps.shape[1]


def test_tie_threshold_and_skip_threshold() -> None:
    totals = np.array([1.0, 1.05, 1.0, 1.5, -2.0, -2.2, -2.0, 1.0])
    scores = fake_scores(totals)
    rater = RaterParams("ts", eps=0.0, tie_threshold=0.1, skip_threshold=-1.0)
    labels = label_pairs(scores, disjoint_pairs(8), [rater], seed=7)
    assert [lab.label for lab in labels][0] == "tie"           # |1.0 - 1.05| < 0.1
    assert labels[1].label in ("left", "right") and labels[1].preferred == "t00003"
    assert labels[2].label == "skip"                           # both below -1
    assert labels[3].preferred == "t00007"                     # one above: answered
    view = pairwise_view(labels)
    assert "p00002" not in view.pair_ids and len(view) == 3    # skips dropped
    assert pairwise_view(labels, include_ties=False).pair_ids == ("p00001", "p00003")


def test_same_seed_same_labels() -> None:
    ds = synthetic_dataset(n=40, horizon=20, seed=3)
    scores, pairs, pool = score_dataset(ds), disjoint_pairs(40), default_pool()
    a = label_pairs(scores, pairs, pool, seed=11, labels_per_pair=2, start_time=START)
    b = label_pairs(scores, pairs, pool, seed=11, labels_per_pair=2, start_time=START)
    c = label_pairs(scores, pairs, pool, seed=12, labels_per_pair=2, start_time=START)
    assert [x.to_json() for x in a] == [x.to_json() for x in b]
    assert [x.to_json() for x in a] != [x.to_json() for x in c]
    assert len(a) == 40 and all(a[2 * i].labeller != a[2 * i + 1].labeller for i in range(20))
    first = label_pairs(scores, pairs[:5], pool, seed=11, labels_per_pair=2, start_time=START)
    assert [x.label for x in first] == [x.label for x in a[:10]]   # prefix-stable


def test_ratings_lie_in_1_to_5_and_follow_score() -> None:
    scores = fake_scores(np.linspace(-3, 4, 200))
    ids = list(scores.ids)
    ratings = rate_trajectories(scores, ids, default_pool(), seed=0, ratings_per_traj=3)
    assert len(ratings) == 600 and {r.rating for r in ratings} <= {1, 2, 3, 4, 5}
    oracle = rate_trajectories(scores, ids, [ORACLE], seed=0)
    values = [r.rating for r in oracle]
    assert values == sorted(values) and values[0] == 1 and values[-1] == 5
    again = rate_trajectories(scores, ids, default_pool(), seed=0, ratings_per_traj=3,
                              start_time=START)
    assert [r.rating for r in again] == [r.rating for r in ratings]


def test_agreement_ceiling() -> None:
    scores = fake_scores(np.random.default_rng(2).normal(size=4000))
    pairs = disjoint_pairs(4000)
    assert expected_agreement(scores, pairs, [ORACLE])["ceiling"] == 1.0
    pool = [RaterParams("a", eps=0.1), RaterParams("b", beta=5.0, tie_threshold=0.05)]
    exp = expected_agreement(scores, pairs, pool)
    labels = label_pairs(scores, pairs, pool, seed=8)
    emp = label_agreement(labels, scores)
    assert 0.6 < exp["ceiling"] < 0.95
    assert abs(emp["agreement"] - exp["ceiling"]) < 0.03
    assert exp["per_rater"]["a"]["ceiling"] == pytest.approx(0.9)


def test_default_pool_is_valid_and_distinct() -> None:
    pool = default_pool(control_dt=0.1)
    assert len({r.name for r in pool}) == len(pool) >= 5
    assert any(r.gamma < 1 for r in pool) and any(r.skip_threshold is not None for r in pool)
    with pytest.raises(ValueError):
        RaterParams("bad", eps=1.5)


def test_likert_summary_reads_rollout_output() -> None:
    from train.raters import likert_summary

    ds = synthetic_dataset(n=8, horizon=20, seed=4)
    a = ds.arrays
    traj = {f"features/{k}": a[k] for k in ("cup_pos", "cup_up", "gripper_pos")}
    traj["features/goal_pos"] = np.repeat(a["goal_pos"][:, None], 21, axis=1)
    traj["metrics/success"], traj["actions"] = a["success"], a["actions"]
    s = likert_summary(traj, control_dt=0.1, seed=1)
    assert s["n_ratings"] == 24 and 1.0 <= s["mean"] <= 5.0
    assert s == likert_summary(dict(a), control_dt=0.1, seed=1) | {"ratings": s["ratings"]}
