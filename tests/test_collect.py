"""Collection, replay, the commands, and videos — on a tiny batch and a short horizon.

One rollout program is compiled for the whole module (the expensive part on CPU)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jp
import numpy as np
import pytest

from mjx_stretch.env import CupPlacementEnv, EnvConfig
from train.collect import SOURCES, CollectConfig, collect, make_plan, make_rollout, source_counts
from train.collect import main as collect_main
from train.dataset import load_dataset, load_pairs, save_dataset
from train.label_sim import LabelSimConfig, run
from train.labels import read_labels
from train.videos import VideoConfig, plan_tasks, render_videos, side_by_side

HORIZON, N, BATCH = 6, 5, 3


FAKE_SAC, FAKE_SAMPLE = 0.5, -0.2


def fake_sac_policy(params, obs, rng, deterministic: bool):
    """Stands in for train.sac's policy_fn (no checkpoint needed): a constant action,
    one for the mean and another for a sample."""
    return jp.full(6, jp.tanh(FAKE_SAC if deterministic else FAKE_SAMPLE)) + 0.0 * obs[:6]


@pytest.fixture(scope="module")
def tiny() -> tuple[CollectConfig, object]:
    """One compiled rollout (with a SAC branch) shared by every test of the module."""
    cfg = CollectConfig(n_trajectories=N, batch_size=BATCH, seed=3, frac_random=0.4,
                        frac_scripted=0.4, frac_push=0.2, env=EnvConfig(episode_length=HORIZON))
    return cfg, make_rollout(CupPlacementEnv(cfg.env), fake_sac_policy, sac_deterministic=False)


@pytest.fixture(scope="module")
def collected(tiny, tmp_path_factory) -> Path:
    cfg, rollout = tiny
    ds = collect(cfg, log=lambda _: None, rollout=rollout)
    return save_dataset(ds, tmp_path_factory.mktemp("c") / "tiny")


@pytest.mark.parametrize(("n", "batch", "calls"), [(3, 8, [4]), (5, 8, [8]), (9, 4, [4, 4, 4])])
def test_batches_are_the_dataset_rounded_up_to_a_power_of_two(collected, n, batch, calls):
    """Datasets of nearby sizes share one compiled program: a batch is the size rounded
    up to a power of two (at most batch_size); the padding is dropped."""
    template = load_dataset(collected).arrays
    seen: list[int] = []

    def fake(keys, source, std, rho, sac_params):
        seen.append(keys.shape[0])
        return {k: np.zeros((keys.shape[0], *v.shape[1:]), v.dtype) for k, v in template.items()}

    cfg = CollectConfig(n_trajectories=n, batch_size=batch, seed=3,
                        env=EnvConfig(episode_length=HORIZON))
    ds = collect(cfg, log=lambda _: None, rollout=fake)
    assert seen == calls
    assert all(len(v) == n for v in ds.arrays.values())


def test_plan_is_exact_and_reproducible() -> None:
    assert source_counts(10, (0.15, 0.65, 0.0, 0.2)) == [2, 6, 0, 2]
    assert sum(source_counts(7, (1, 1, 1, 0))) == 7
    cfg = CollectConfig(n_trajectories=40, seed=1)
    a, b = make_plan(cfg), make_plan(cfg)
    np.testing.assert_array_equal(a.seeds, b.seeds)
    np.testing.assert_array_equal(a.source, b.source)
    assert len(set(a.seeds.tolist())) == 40
    assert np.bincount(a.source, minlength=4).tolist() == source_counts(40, (0.15, 0.65, 0, 0.2))
    lo, hi = cfg.scripted_noise
    std = a.noise_std[a.source == SOURCES.index("scripted")]
    assert (std >= lo).all() and (std <= hi).all()
    assert not np.array_equal(make_plan(dataclasses.replace(cfg, seed=2)).seeds, a.seeds)


@pytest.mark.slow
def test_collect_writes_a_valid_dataset(collected: Path) -> None:
    ds = load_dataset(collected)
    nq = CupPlacementEnv(EnvConfig(episode_length=HORIZON)).mj_model.nq
    assert ds.n == N and ds.horizon == HORIZON
    assert ds.arrays["obs"].shape[:2] == (N, HORIZON + 1)
    assert ds.arrays["qpos"].shape == (N, HORIZON + 1, nq)
    assert ds.arrays["actions"].shape == (N, HORIZON, 6)
    assert np.abs(ds.arrays["actions"]).max() <= 1.0
    assert {"goal", "reach", "success"} <= set(ds.reward_terms)
    assert sorted(set(ds.policy_sources)) == ["push", "random", "scripted"]
    assert len(ds.manifest["policy_params"]) == N
    assert ds.manifest["env_config"]["episode_length"] == HORIZON
    # obs[0] is the reset state: the cup starts upright on the floor.
    assert np.allclose(ds.arrays["cup_up"][:, 0, 2], 1.0, atol=1e-3)


@pytest.mark.slow
def test_trajectory_replays_from_its_seed(tiny, collected: Path) -> None:
    cfg, rollout = tiny
    ds = load_dataset(collected)
    plan = make_plan(cfg)
    i = N - 1  # was in the padded last batch; replay it in another batch position
    rows = [i, 0, 1]
    keys = jp.stack([jax.random.PRNGKey(int(plan.seeds[r])) for r in rows])
    out = rollout(keys, jp.asarray(plan.source[rows]), jp.asarray(plan.noise_std[rows]),
                  jp.asarray(plan.noise_rho[rows]), None)
    np.testing.assert_allclose(np.asarray(out["qpos"][0]), ds.arrays["qpos"][i], atol=1e-5)


@pytest.mark.slow
def test_label_sim_and_videos_on_collected(collected: Path) -> None:
    summary = run(LabelSimConfig(dataset=str(collected), n_pairs=2, seed=1), log=lambda _: None)
    labels = read_labels(collected / "labels")
    assert len(labels) == 2 == summary["n_pairs"] and len(load_pairs(collected)) == 2
    assert (collected / "eval" / "rater_scores.json").exists()
    with pytest.raises(Exception, match="exists"):
        run(LabelSimConfig(dataset=str(collected), n_pairs=2, seed=1), log=lambda _: None)
    with pytest.raises(Exception, match="only 2 pairs"):
        run(LabelSimConfig(dataset=str(collected), n_pairs=3, seed=2), log=lambda _: None)

    cfg = VideoConfig(dataset=str(collected), n_pairs=1, workers=1, height=48, width=64)
    written = render_videos(cfg, log=lambda _: None)
    pair = load_pairs(collected)[0]
    assert sorted(Path(w).name for w in written) == sorted(
        [f"pair_{pair.pair_id}.mp4", f"{pair.a}.mp4", f"{pair.b}.mp4"])
    assert all(Path(w).stat().st_size > 0 for w in written)
    assert plan_tasks(cfg)[0] == []          # resumable: nothing left to do


def test_side_by_side_holds_the_last_frame() -> None:
    a = np.zeros((5, 4, 6, 3), np.uint8)
    b = np.full((3, 4, 6, 3), 9, np.uint8)
    v = side_by_side(a, b, gap=2)
    assert v.shape == (5, 4, 14, 3) and (v[4, :, 8:] == 9).all() and (v[:, :, 6:8] == 255).all()


def test_cli_refuses_bad_configs(tmp_path: Path, capsys) -> None:
    assert collect_main(["--frac_sac=0.5"]) == 2
    assert "sac_run" in capsys.readouterr().err
    assert collect_main(["--no_such_option=1"]) == 2
    assert "unknown option" in capsys.readouterr().err
    (tmp_path / "ds").mkdir()
    (tmp_path / "ds" / "manifest.json").write_text("{}")
    assert collect_main([f"--out={tmp_path / 'ds'}"]) == 2
    assert "already holds a dataset" in capsys.readouterr().err
    assert collect_main([f"--out={tmp_path / 'ds'}", "--skip_existing=true"]) == 0


@pytest.mark.slow
def test_sac_source_uses_the_policy(tiny) -> None:
    """The SAC branches: "sac" the policy's sample, "sac_mean" its mean action, each
    plus the trajectory's own noise, in one batch of one program."""
    _, rollout = tiny
    keys = jp.stack([jax.random.PRNGKey(i) for i in range(BATCH)])
    src = jp.asarray([SOURCES.index("sac"), SOURCES.index("sac_mean"),
                      SOURCES.index("sac_mean")])
    std = jp.asarray([0.0, 0.0, 0.3], jp.float32)
    out = rollout(keys, src, std, jp.zeros(BATCH, jp.float32), None)
    a = np.asarray(out["actions"])
    np.testing.assert_allclose(a[0], np.tanh(FAKE_SAMPLE), atol=1e-6)  # the sample
    np.testing.assert_allclose(a[1], np.tanh(FAKE_SAC), atol=1e-6)     # the mean
    assert np.abs(a[2] - np.tanh(FAKE_SAC)).max() > 0.01               # mean + noise
