"""Presets are defined once and composed: a command's preset holds its stages' own."""

from __future__ import annotations

import dataclasses

from study import baseline, paper, presets, rlhf
from train import collect, label_sim, sac
from train import online as online_train
from train import reward as reward_train


def test_every_command_has_cpu_and_gpu_presets():
    for command, table in presets.PRESETS.items():
        assert {"cpu", "gpu"} <= set(table), command


def test_the_study_composes_its_stages_presets():
    for name in ("cpu", "gpu"):
        assert baseline.PRESETS[name]().sac == sac.PRESETS[name]()
        r = rlhf.PRESETS[name]()
        assert r.sac == sac.PRESETS[name]()
        assert r.collect == collect.PRESETS[name]()
        assert r.label == label_sim.PRESETS[name]()
        assert r.reward == reward_train.PRESETS[name]()
    # The GPU study's online runs are train.online's presets, the clone's included.
    g = paper.gpu_config()
    assert g.online == online_train.PRESETS["gpu"]()
    assert g.online_clone == online_train.PRESETS["gpu_clone"]()


def test_the_table_shows_what_each_preset_sets():
    t = presets.table("gpu")
    assert t["train.sac"]["gpu"]["num_envs"] == 1024
    assert t["study.rlhf"]["gpu"]["sac.num_envs"] == 1024
    assert t["study.rlhf"]["gpu"]["reward.max_epochs"] == 500
    default = sac.SACConfig()
    assert presets.differences(dataclasses.replace(default, tau=0.5), default) == {"tau": 0.5}


def test_gpu_presets_split_by_what_a_run_pays_for():
    """A run trained until it succeeds takes the sweep's fastest setting to 95%; every
    study run has a set length and pays per step, so it keeps the fixed-length preset's
    sizes (which also keeps the study's runs on one compiled program)."""
    fast, fixed = sac.gpu_preset(), sac.gpu_fixed_length_preset()
    fast.validate()
    assert (fast.batch_size, fixed.batch_size) == (8192, 1024)
    assert baseline.PRESETS["gpu"]().sac == fast
    g = paper.gpu_config()
    for cfg in (g.baseline_sac, g.rlhf_sac, g.finetune_sac, g.oracle_sac, g.online.sac,
                g.online_clone.sac):
        assert (cfg.num_envs, cfg.batch_size, cfg.grad_updates_per_step) == (
            fixed.num_envs, fixed.batch_size, fixed.grad_updates_per_step)
