"""bench.sac_sweep (time to result of SAC settings) and bench.profile_sac, at toy sizes."""

from __future__ import annotations

import json

import pytest

from bench import sac_sweep
from common import cli
from train import sac


def test_runs_are_parsed_and_bad_ones_refused_up_front():
    base = sac.tiny_preset()
    runs = sac_sweep.parse_runs("base; n_step=3:critic_hidden_sizes=32,32 ;brax:num_envs=8",
                                base)
    assert [(n, i) for n, i, _ in runs] == [
        ("base", "ours"), ("n_step=3:critic_hidden_sizes=32,32", "ours"),
        ("brax:num_envs=8", "brax")]
    assert runs[0][2] == base and runs[1][2].critic_hidden_sizes == (32, 32)
    assert runs[2][2].num_envs == 8
    for bad, match in (("batchsize=8", "unknown option"), ("n_step", "not field=value"),
                       ("brax:n_step=2", "no n-step"), ("num_envs=3", "divide")):
        with pytest.raises(cli.ConfigError, match=match):
            sac_sweep.parse_runs(bad, base)


def test_clock_times_targets_and_stops_after_confirming():
    sweep = sac_sweep.SweepConfig(sac=sac.tiny_preset(), targets=(0.5, 0.9), stop_at=0.9,
                                  confirm_evals=1)
    clock = sac_sweep._Clock(sweep, budget_s=1e9)
    clock.record(10, 0.2, 0.0, {})
    clock.record(20, 0.6, 0.0, {})
    assert set(clock.reached) == {"0.50"} and clock.reached["0.50"]["step"] == 20
    clock.record(30, 0.95, 0.0, {})  # reaches the stop level: one more evaluation
    assert clock.reached["0.90"]["step"] == 30
    with pytest.raises(sac_sweep._Stop):
        clock.record(40, 0.93, 0.0, {})
    assert clock.stopped == "target"
    spent = sac_sweep._Clock(sweep, budget_s=0.0)
    with pytest.raises(sac_sweep._Stop):
        spent.record(10, 0.1, 0.0, {})
    assert spent.stopped == "budget"


def test_fastest_must_end_at_or_above_the_target():
    rows = [{"run": "a", "reached": {"0.95": {"wall_s": 10.0}}, "final_success": 0.94},
            {"run": "b", "reached": {"0.95": {"wall_s": 20.0}}, "final_success": 0.96},
            {"run": "c", "reached": {}, "final_success": 0.5}]
    assert sac_sweep.fastest(rows, 0.95)["run"] == "b"
    assert sac_sweep.fastest(rows[2:], 0.95) is None


def test_two_tiny_runs_end_to_end(tmp_path):
    out = tmp_path / "sweep.json"
    rows = sac_sweep.main([
        "--preset=tiny", "--env=toy", "--runs=base;n_step=2:network_dtype=bfloat16",
        "--budget_s=120", "--eval_episodes=8", "--eval_every_steps=128",
        "--num_timesteps=512", "--targets=0.0", "--stop_at=0.0", "--confirm_evals=1",
        f"--out={out}"])
    assert [r["stopped"] for r in rows] == ["target", "target"], rows
    saved = json.loads(out.read_text())
    for row in saved["rows"]:
        # Reached 0% at its first evaluation, stopped one evaluation later.
        assert len(row["evals"]) == 2 and row["reached"]["0.00"]["step"] == row["evals"][0]["step"]
        assert row["compile_s"] > 0 and row["wall_s"] >= row["reached"]["0.00"]["wall_s"]
        assert row["config"]["eval_episodes"] == 8 and row["config"]["num_evals"] == 4
    assert saved["rows"][1]["config"]["n_step"] == 2


def _inner(x):
    import jax.numpy as jnp

    return jnp.sin(x)


def _outer(x):
    return _inner(x) * 2


def test_hlo_sources_walk_the_whole_stack():
    import jax
    import jax.numpy as jnp

    from bench import profile_sac

    text = jax.jit(_outer).lower(jnp.ones(3)).compile().as_text()
    sines = [v for k, v in profile_sac.hlo_sources(text).items() if v[0].endswith("/sin")]
    assert sines, "no sine op with metadata"
    op_name, files = sines[0]
    # _inner, _outer and this test's own frames: the stack, not only the innermost frame.
    assert len(files) >= 2 and all(f.endswith("test_bench_sweep.py") for f in files[:2])
    # A stage is the first pattern anywhere on the stack, in STAGES order.
    assert profile_sac.stage_of(["flax/linen/linear.py", "brax/training/agents/sac/losses.py",
                                 "train/sac/trainer.py"]) == "learning (losses, their networks)"
    assert profile_sac.stage_of(["mujoco/mjx/_src/smooth.py", "brax/envs/wrappers/training.py"]
                                ) == "physics (MJX)"
    assert profile_sac.stage_of([]).startswith("other")


def test_profile_of_a_tiny_run(tmp_path):
    from bench import profile_sac

    out = tmp_path / "profile.json"
    result = profile_sac.main([
        "--preset=tiny", "--env=toy", "--epochs=1", "--steps_per_epoch=8",
        "--sac.grad_updates_per_step=2", "--breakdown=false",
        f"--trace_dir={tmp_path / 'trace'}", f"--out={out}"])
    costs = result["top_costs"]
    assert costs["events"] > 0 and costs["rows"]
    assert abs(sum(s["share"] for s in costs["stages"]) - 1.0) < 1e-6
    stages = {s["stage"] for s in costs["stages"]}
    assert {"replay (insert, sample)", "optimiser (Adam)"} <= stages, stages
    assert "jit_epoch" in {r["program"] for r in costs["rows"]}
    assert json.loads(out.read_text())["run"]["steps_per_epoch"] == 8


def test_profile_keeps_the_trace_costs_when_the_breakdown_is_cut(tmp_path, monkeypatch):
    """The breakdown compiles programs of its own after the trace; a run cut there (a
    device stage's time limit) has already written the trace's costs."""
    from bench import profile_sac, sac_step_breakdown

    def cut(*args, **kwargs):
        raise KeyboardInterrupt("the stage's time limit")

    monkeypatch.setattr(sac_step_breakdown, "time_acting", cut)
    out = tmp_path / "profile.json"
    with pytest.raises(KeyboardInterrupt):
        profile_sac.main([
            "--preset=tiny", "--env=toy", "--epochs=1", "--steps_per_epoch=8",
            "--breakdown=true", f"--trace_dir={tmp_path / 'trace'}", f"--out={out}"])
    kept = json.loads(out.read_text())
    assert kept["top_costs"]["rows"] and "stages" not in kept


def test_aot_export_loads_what_it_exported(tmp_path):
    """bench.aot_export at toy size: the epoch program exported by one process loads and
    compiles in fresh ones, cold and warm (the times are the bench's, not checked here)."""
    import json
    import subprocess
    import sys

    out = tmp_path / "aot.json"
    subprocess.run([sys.executable, "-m", "bench.aot_export", "--env=toy", "--preset=tiny",
                    f"--out={out}"], check=True, capture_output=True, text=True)
    rows = {(r["program"], r["cache"]): r for r in json.loads(out.read_text())["rows"]}
    assert set(rows) == {(p, c) for p in ("traced", "loaded") for c in ("cold", "warm")}
    assert all(r["compile_s"] > 0 and r["lower_s"] >= 0 for r in rows.values())
