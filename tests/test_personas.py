"""Test personas (train/personas.py) and their benchmark (bench/reward_personas.py)."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.cli import ConfigError, parse_config
from train.dataset import Pair, save_dataset, synthetic_dataset
from train.labels import check_against_pairs, read_labels
from train.personas import (
    PERSONAS,
    answer,
    best_single_feature,
    label_pairs,
    noise_free_agreement,
    persona_scores,
    strict_index,
    trajectory_features,
    write_labels,
)

T = 40


def _trajs(specs: list[dict]) -> dict[str, np.ndarray]:
    """Hand-made trajectories: the cup slides from 0.3 m away to ``end`` m from the goal,
    arriving at step ``arrive``, tilting to ``tilt`` degrees at mid-episode; commands
    with white ``jitter``."""
    rng = np.random.default_rng(0)
    n = len(specs)
    goal = np.zeros((n, 3))
    cup = np.zeros((n, T + 1, 3))
    up = np.zeros((n, T + 1, 3))
    act = np.zeros((n, T, 6))
    success = np.zeros((n, T))
    for i, s in enumerate(specs):
        frac = np.clip(np.arange(T + 1) / s.get("arrive", T), 0, 1)
        cup[i, :, 0] = 0.3 + frac * (s.get("end", 0.0) - 0.3)
        tilt = np.radians(s.get("tilt", 0.0)) * np.sin(np.pi * np.arange(T + 1) / T)
        if s.get("stays_down"):
            tilt = np.where(np.arange(T + 1) > T // 2, np.radians(s["tilt"]), tilt)
        up[i, :, 1], up[i, :, 2] = np.sin(tilt), np.cos(tilt)
        act[i] = 0.2 + s.get("jitter", 0.0) * rng.normal(size=(T, 6))
        on = (np.abs(cup[i, 1:, 0]) < 0.06) & (up[i, 1:, 2] > 0.9)
        success[i] = on
    return {"cup_pos": cup, "cup_up": up, "gripper_pos": cup + [0, 0, 0.1], "goal_pos": goal,
            "actions": act, "success": success, "grasped": np.zeros((n, T + 1)),
            "obs": np.zeros((n, T + 1, 4))}


def test_personas_rank_obvious_trajectories():
    a = _trajs([
        {"end": 0.0, "arrive": 10},               # 0 placed early, upright, smooth
        {"end": 0.0, "arrive": 35},               # 1 placed late
        {"end": 0.2},                             # 2 stops 20 cm short
        {"end": 0.0, "arrive": 10, "jitter": 0.5},  # 3 like 0, jittery commands
        {"end": 0.0, "arrive": 10, "tilt": 30},   # 4 like 0, tilted 30 deg on the way
        {"end": 0.3, "tilt": 90, "stays_down": True},  # 5 knocked over, no progress
    ])
    s = {name: persona_scores(p, a) for name, p in PERSONAS.items()}
    assert s["outcome"][0] > s["outcome"][2] > s["outcome"][5]
    assert s["outcome"][0] == pytest.approx(s["outcome"][1])  # only the end counts
    assert s["speed"][0] > s["speed"][1] > s["speed"][2] > s["speed"][5]
    assert s["smoothness"][0] > s["smoothness"][3]
    assert s["smoothness"][0] == pytest.approx(s["smoothness"][2])  # only commands count
    assert s["safety"][0] > s["safety"][4] > s["safety"][5]
    assert s["safety"][0] > s["safety"][2]  # equally safe: progress breaks the tie
    f = trajectory_features(a)
    assert f["max_tilt"][4] == pytest.approx(30.0, abs=0.1) and f["knocked"][5] == 1.0
    assert f["time_to_goal"][0] < f["time_to_goal"][1] < f["time_to_goal"][2]


def test_answer_noise_and_ties():
    p0 = dataclasses.replace(PERSONAS["outcome"], temperature=0.0, tie_threshold=0.1)
    got = answer(p0, np.array([1.0, 0.0, 0.5]), np.array([0.0, 1.0, 0.45]), np.full(3, 0.99))
    assert list(got) == ["left", "right", "tie"]
    p = dataclasses.replace(PERSONAS["outcome"], temperature=1.0)
    u = np.random.default_rng(0).random(20000)
    frac = (answer(p, np.ones_like(u), np.zeros_like(u), u) == "left").mean()
    assert frac == pytest.approx(1 / (1 + np.exp(-1.0)), abs=0.01)


@pytest.fixture(scope="module")
def syn_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("personas") / "ds"
    save_dataset(synthetic_dataset(n=96, horizon=20, seed=3), root)
    return root


def test_label_files_pass_the_trainers_checks(syn_dataset, tmp_path):
    from train.dataset import load_dataset
    from train.reward import main as reward_main

    ds = load_dataset(syn_dataset)
    ids = ds.ids
    pairs = [Pair(f"p{i:05d}", ids[2 * i], ids[2 * i + 1]) for i in range(len(ids) // 2)]
    persona = PERSONAS["safety"]
    scores = persona_scores(persona, ds.arrays)
    labels = label_pairs(persona, scores, ids, pairs, seed=1)
    path = write_labels(tmp_path / "safety.jsonl", labels)
    back = read_labels(path)
    assert back == labels and {lab.labeller for lab in back} == {"sim:persona_safety"}
    check_against_pairs(path, {p.pair_id: (p.a, p.b) for p in pairs}, "pairs.json")
    # Sides are shuffled, and the labels follow the score more often than not.
    assert 0 < sum(lab.left == p.a for lab, p in zip(labels, pairs, strict=True)) < len(pairs)
    assert noise_free_agreement(labels, ids, scores) > 0.6
    rational = dataclasses.replace(persona, temperature=0.0)
    assert noise_free_agreement(label_pairs(rational, scores, ids, pairs), ids, scores) == 1.0
    # The ordinary trainer command line reads them.
    from train.dataset import save_pairs

    save_pairs(syn_dataset, pairs, overwrite=True)
    status = reward_main([f"--dataset={syn_dataset}", f"--labels={path}",
                          f"--out={tmp_path / 'rm'}", "--model.ensemble=2", "--max_epochs=2",
                          "--heldout_fraction=0"])
    assert status == 0
    metrics = json.loads((tmp_path / "rm" / "metrics.json").read_text())
    assert metrics["labels"]["used"] == sum(lab.label != "tie" for lab in labels)
    (syn_dataset / "pairs.json").unlink()


def test_single_feature_selection_finds_the_deciding_feature():
    ds = synthetic_dataset(n=200, horizon=20, seed=5)
    feats = trajectory_features(ds.arrays)
    rng = np.random.default_rng(1)
    feats["secret"] = rng.normal(size=ds.n)  # unrelated to every other feature
    left, right = np.arange(0, 200, 2), np.arange(1, 200, 2)
    want = feats["secret"][left] < feats["secret"][right]  # lower is preferred
    rule = best_single_feature(feats, left, right, want)
    assert (rule.feature, rule.sign, rule.train_accuracy) == ("secret", -1, 1.0)
    # A feature the labels follow only noisily is still found over the others.
    p = dataclasses.replace(PERSONAS["smoothness"], temperature=0.05)
    scores = persona_scores(p, ds.arrays)
    ids = ds.ids
    pairs = [Pair(f"p{i:05d}", ids[2 * i], ids[2 * i + 1]) for i in range(100)]
    labs = label_pairs(p, scores, ids, pairs, seed=0)
    rule = best_single_feature({k: v for k, v in feats.items() if k != "secret"},
                               *strict_index(labs, ids))
    assert (rule.feature, rule.sign) == ("action_change", -1)


def test_bench_config_refuses_bad_input_before_work():
    from bench.reward_personas import PersonaBenchConfig, parse_variants

    presets = {"default": PersonaBenchConfig}
    for bad in (["--personas=outcome,nobody"], ["--sizes=101"],
                ["--variants=a: --model.no_such_field=1"], ["--variants=a; a"],
                ["--variants=a: --model.aggregation=median"]):
        with pytest.raises(ConfigError):
            parse_config(bad, presets, "default")
    spec = "--variants=default; h: --model.hidden_sizes=16,16 --mode=bradley_terry"
    cfg, _ = parse_config([spec], presets, "default")
    v = parse_variants(cfg.variants, cfg.train)
    assert v["h"].model.hidden_sizes == (16, 16) and v["h"].mode == "bradley_terry"
    assert v["default"] == cfg.train and cfg.train.heldout_fraction == 0.0


def test_bench_cli_bad_variant_is_one_line_exit_2(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "STRETCH_DEBUG"}
    out = subprocess.run(
        [sys.executable, "-m", "bench.reward_personas", "--dataset=nowhere",
         "--variants=x: --model.nope=1"], capture_output=True, text=True, cwd=tmp_path,
        # bench/ is a folder of the checkout, not an installed package.
        env={**env, "JAX_PLATFORMS": "cpu",
             "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                            env.get("PYTHONPATH", "")])}, timeout=300)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "nope" in out.stderr.strip().splitlines()[-1]


def test_bench_runs_end_to_end(syn_dataset, tmp_path):
    from bench.reward_personas import PersonaBenchConfig, run

    cfg, _ = parse_config([
        f"--dataset={syn_dataset}", "--personas=outcome,smoothness", "--sizes=8,24",
        "--seeds=0", "--heldout_trajectories=32", "--train.model.ensemble=2",
        "--train.max_epochs=3", "--variants=sum: --model.aggregation=sum",
        "--goal_large=24", "--goal_small=8", f"--out={tmp_path / 'r.json'}",
        f"--labels_dir={tmp_path / 'labels'}"], {"default": PersonaBenchConfig}, "default")
    res = run(cfg, log=lambda _m: None)
    saved = json.loads((tmp_path / "r.json").read_text())
    assert len(saved["rows"]) == 2 * 2 * 1 and len(saved["cells"]) == 4
    for r in saved["rows"]:
        assert 0.0 <= r["heldout_accuracy"] <= 1.0 and r["heldout_n_strict"] > 0
        assert r["n_train_strict"] <= r["size"] // 2
        assert r["ceiling"] == pytest.approx(r["ceiling_trainer"])
        assert r["n_trajectories_given"] == 32 + 2 * r["n_train_strict"]  # disjoint pairs
    assert saved["variants"]["sum"]["model"]["aggregation"] == "sum"
    g = res["goals"]["sum"]
    assert set(g["near_feature_at_large"]) == {"outcome", "smoothness"}
    assert isinstance(g["all_met"], bool)
    # The held-out pairs are never among the training labels.
    held = {lab.pair_id for lab in read_labels(tmp_path / "labels" / "outcome" / "s0" /
                                               "heldout.jsonl")}
    trained = {lab.pair_id for lab in read_labels(tmp_path / "labels" / "outcome" / "s0" /
                                                  "train_n24.jsonl")}
    assert held and trained and not held & trained
    assert "| outcome | 24 |" in res["table"]
