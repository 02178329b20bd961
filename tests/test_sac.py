"""The SAC loop (train/sac/) and its run directories (train/run_dir.py), on CPU.

Everything runs on the toy point-mass env (train/toy_envs.py), which is not the cup
task: the loop must work with any brax env.  Sizes are tiny because CI has two
cores; most of the time here is XLA compilation, so tests share one compiled
`Trainer` where they can.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from common import io
from mjx_stretch import rollout as ev
from train import run_dir as rd
from train import sac
from train.toy_envs import PointMassConfig, PointMassEnv

REPO = Path(__file__).resolve().parents[1]


def tiny_config(**kw) -> sac.SACConfig:
    """4 envs x 64 training steps per epoch, 4 epochs, checkpoints every 2 epochs."""
    base = dataclasses.replace(
        sac.tiny_preset(), num_timesteps=1024, num_evals=4, checkpoint_every=2, seed=3
    )
    return dataclasses.replace(base, **kw)


class Killed(Exception):
    """Stands in for a kill -9 between epochs (after the epoch's checkpoint, if any)."""


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """One full tiny run in a run directory, plus its compiled trainer for reuse."""
    env = PointMassEnv()
    cfg = tiny_config()
    trainer = sac.make_trainer(env, cfg)
    run = tmp_path_factory.mktemp("runs") / "full"
    result = sac.train(env, cfg, run, trainer=trainer, verbose=False)
    return env, cfg, trainer, run, result


def leaves_close(a, b, **kw) -> None:
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), **kw)


# ----------------------------------------------------------------------------------
# config
# ----------------------------------------------------------------------------------
def test_presets_valid_and_invalid_config_named():
    for make in sac.PRESETS.values():
        make().validate(1)
    with pytest.raises(ValueError, match="batch_size=24 and num_envs=16"):
        dataclasses.replace(sac.cpu_preset(), batch_size=24).validate(1)
    with pytest.raises(ValueError, match="not divisible by 2 devices"):
        dataclasses.replace(sac.tiny_preset(), num_envs=3, batch_size=3).validate(2)
    for field, bad, named in (("learning_rate", -1e-3, "learning_rate must be a positive"),
                              ("discounting", 1.5, r"discounting must be in \(0, 1\]"),
                              ("hidden_sizes", (), "hidden_sizes must be one or more")):
        with pytest.raises(ValueError, match=named):
            dataclasses.replace(sac.tiny_preset(), **{field: bad}).validate(1)


# ----------------------------------------------------------------------------------
# learning
# ----------------------------------------------------------------------------------
def test_learns_point_mass_better_than_random():
    """SAC must clearly beat a uniform-random policy on a task that is not the cup task."""
    env = PointMassEnv()
    cfg = sac.SACConfig(
        num_envs=16, num_timesteps=8192, batch_size=128, grad_updates_per_step=4,
        learning_rate=1e-3, discounting=0.9, min_replay_size=256, max_replay_size=16384,
        hidden_sizes=(64, 64), num_evals=4, eval_episodes=64, seed=0,
    )
    result = sac.train(env, cfg, verbose=False)
    assert result.env_steps >= cfg.num_timesteps
    trained = ev.evaluate_policy(env, result.policy_fn, result.params, 256, True, seed=777)

    def random_policy(params, obs, rng, deterministic):
        return jax.random.uniform(rng, obs.shape[:-1] + (2,), minval=-1.0, maxval=1.0)

    rand = ev.evaluate_policy(env, random_policy, None, 256, False, seed=777)
    # Random wanders (return ~ -25, success ~ 2%); the learned policy goes to the target.
    assert trained.mean_return > 0.5 * rand.mean_return, (trained, rand)
    assert trained.success_rate > rand.success_rate + 0.4, (trained, rand)
    # The loop's own learning curve shows it too.
    evals = [r["eval/return"] for r in result.history]
    assert evals[-1] > evals[0] + 5.0, evals


# ----------------------------------------------------------------------------------
# data parallel
# ----------------------------------------------------------------------------------
_TWO_DEVICE_SCRIPT = textwrap.dedent(
    """
    import json, dataclasses
    import jax, numpy as np
    from train import sac
    from train.toy_envs import PointMassEnv
    assert len(jax.devices()) == 2, jax.devices()
    env = PointMassEnv()
    cfg = sac.SACConfig(num_envs=8, num_timesteps=512, batch_size=32, grad_updates_per_step=2,
                        min_replay_size=64, max_replay_size=2048, hidden_sizes=(32, 32),
                        num_evals=2, eval_episodes=8, seed=1)
    out = {}
    res = {}
    for n in (1, 2):
        tr = sac.make_trainer(env, cfg, devices=jax.devices()[:n])
        res[n] = sac.train(env, cfg, trainer=tr, verbose=False)
        if n == 2:
            s = res[n].state
            out["replay_spec"] = list(s.replay.data.sharding.spec)
            out["env_devices"] = len(jax.tree.leaves(s.env_state)[0].sharding.device_set)
            out["param_spec"] = list(s.training.log_alpha.sharding.spec)
            hlo = tr.compiled("epoch", s, env.reward_params)[0].as_text()
            out["all_gathers"] = sum(" all-gather(" in l or "all-gather-start(" in l
                                     for l in hlo.splitlines())
            out["all_reduces"] = sum(" all-reduce(" in l or "all-reduce-start(" in l
                                     for l in hlo.splitlines())
    a, b = res[1], res[2]
    out["param_diff"] = max(float(np.max(np.abs(np.asarray(x) - np.asarray(y))))
                            for x, y in zip(jax.tree.leaves(a.params), jax.tree.leaves(b.params)))
    out["param_scale"] = max(float(np.max(np.abs(np.asarray(x))))
                             for x in jax.tree.leaves(a.params))
    out["metrics"] = {k: [a.metrics[k], b.metrics[k]] for k in
                      ("loss/critic", "loss/actor", "alpha", "train/reward", "eval/return")}
    out["steps"] = [a.env_steps, b.env_steps]
    print("RESULT " + json.dumps(out))
    """
)


def test_two_cpu_devices_match_one_device():
    """Sharding over 2 devices computes the same run as 1 device (up to float order)."""
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2",
               JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", _TWO_DEVICE_SCRIPT], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))
    out = json.loads(line[len("RESULT "):])
    assert out["replay_spec"] == [None, "data"]
    assert out["env_devices"] == 2
    assert out["param_spec"] == []  # replicated
    # Replay inserts/samples stay on their device: only reductions cross devices.
    assert out["all_gathers"] == 0 and out["all_reduces"] > 0, out
    assert out["steps"][0] == out["steps"][1] == 512
    assert out["param_diff"] <= 1e-4 * max(1.0, out["param_scale"]), out
    for name, (one, two) in out["metrics"].items():
        assert one == pytest.approx(two, rel=1e-4, abs=1e-5), (name, one, two)


# ----------------------------------------------------------------------------------
# run directory, checkpoints, resume
# ----------------------------------------------------------------------------------
def test_run_dir_contents(tiny_run):
    env, cfg, trainer, run, result = tiny_run
    desc = json.loads((run / "config.json").read_text())
    assert desc["sac"]["batch_size"] == cfg.batch_size
    assert desc["sac"]["episode_length"] == env.config.episode_length  # resolved from env
    assert desc["env"] == dataclasses.asdict(env.config)
    assert desc["env_type"] == "train.toy_envs:PointMassEnv"
    records = rd.read_metrics(run)
    assert [r["epoch"] for r in records] == [0, 1, 2, 3, 4]
    # Compilation, of it tracing and lowering (ahead of time, so it precedes the evaluation).
    first = records[0]
    assert 0 < first["time/lower_s"] < first["time/compile_s"] < first["walltime"]
    last = records[-1]
    for key in ("loss/critic", "loss/actor", "loss/alpha", "alpha", "train/sps",
                "train/reward", "train/reward/dist", "train/reward/action", "train/success",
                "train/episode_return", "eval/return", "eval/success", "eval/reward/dist",
                "walltime"):
        assert last.get(key) is not None, key
    # Per-step reward is the sum of its terms.
    terms = sum(last[f"train/reward/{t}"] for t in ("dist", "action", "success"))
    assert last["train/reward"] == pytest.approx(terms, rel=1e-4)
    assert result.env_steps == 1024 and last["step"] == 1024
    assert (run / "reward_curve.png").stat().st_size > 1000
    assert rd.Checkpoints(run, read_only=True).all_steps() == [512, 1024]


def test_resume_continues_exactly_and_refuses_mismatch(tiny_run, tmp_path):
    env, cfg, trainer, _, full = tiny_run
    run = tmp_path / "killed"

    def kill_after_epoch_3(step, record):
        if record["epoch"] == 3:
            raise Killed

    with pytest.raises(Killed):
        sac.train(env, cfg, run, trainer=trainer, verbose=False, progress_fn=kill_after_epoch_3)
    assert rd.Checkpoints(run, read_only=True).latest_step() == 512  # epoch 2's
    assert [r["epoch"] for r in rd.read_metrics(run)] == [0, 1, 2, 3]
    # The reused trainer compiled nothing new, so nothing was traced for this run either.
    first = rd.read_metrics(run)[0]
    assert first["time/compile_s"] == 0.0 and first["time/lower_s"] == 0.0

    # A changed field is refused, naming it, before anything is touched.
    other = dataclasses.replace(cfg, batch_size=16, learning_rate=1e-3)
    with pytest.raises(rd.ConfigMismatchError) as err:
        sac.train(env, other, run, resume=True, verbose=False)
    assert "sac.batch_size: run has 32, now 16" in str(err.value)
    assert "sac.learning_rate" in str(err.value)
    changed_env = PointMassEnv(PointMassConfig(speed=0.3))
    with pytest.raises(rd.ConfigMismatchError, match="env.speed"):
        sac.train(changed_env, cfg, run, resume=True, verbose=False)
    # Starting a new run over an existing one is refused too.
    with pytest.raises(rd.RunDirError, match="already holds a run"):
        sac.train(env, cfg, run, trainer=trainer, verbose=False)

    resumed = sac.train(env, cfg, run, resume=True, trainer=trainer, verbose=False)
    assert resumed.env_steps == full.env_steps == 1024
    assert int(resumed.state.training.grad_steps) == int(full.state.training.grad_steps)
    leaves_close(resumed.params, full.params, rtol=1e-6, atol=1e-7)
    leaves_close(resumed.state.training.q_params, full.state.training.q_params,
                 rtol=1e-6, atol=1e-7)
    # The killed run's epoch 3 (after its last checkpoint) is logged once, not twice.
    assert [r["epoch"] for r in rd.read_metrics(run)] == [0, 1, 2, 3, 4]
    assert rd.read_metrics(run)[-1]["eval/return"] == pytest.approx(
        full.metrics["eval/return"], rel=1e-5)


def test_resume_without_saved_replay_refills(tmp_path):
    """checkpoint_replay=False: resume keeps the step count and re-warms the buffer."""
    env = PointMassEnv()
    cfg = tiny_config(checkpoint_replay=False, num_timesteps=512, num_evals=2,
                      checkpoint_every=1)
    trainer = sac.make_trainer(env, cfg)
    run = tmp_path / "noreplay"

    def kill(step, record):
        raise Killed

    with pytest.raises(Killed):
        sac.train(env, cfg, run, trainer=trainer, verbose=False, progress_fn=kill)
    resumed = sac.train(env, cfg, run, resume=True, trainer=trainer, verbose=False)
    assert resumed.env_steps == 512
    # The buffer restarts empty: SGD waits again until the step that stores the 16th
    # row (64 transitions), exactly as in the first epoch of the run.
    first_epoch = rd.read_metrics(run)[1]
    assert first_epoch["epoch"] == 1
    assert resumed.metrics["warm_steps"] == first_epoch["warm_steps"] == 64 - 16 + 1


def test_no_sgd_until_the_buffer_is_warm():
    """Cold steps leave the learner exactly as it was; warm steps each run the updates."""
    env = PointMassEnv()
    # 4 envs x 64 steps an epoch: 256 transitions, so epoch 1 is all cold and epoch 2
    # turns warm at the step that stores the 80th row (320 transitions).
    cfg = tiny_config(min_replay_size=320, grad_updates_per_step=2)
    trainer = sac.make_trainer(env, cfg)
    state = trainer.init(jax.random.PRNGKey(cfg.seed), ev.reward_params_of(env))
    initial = jax.device_get(state.training)
    state, m1 = trainer.epoch(state, ev.reward_params_of(env))
    after_cold = jax.device_get(state.training)
    assert int(m1["warm_steps"]) == 0 and int(after_cold.grad_steps) == 0
    assert np.isnan(m1["critic_loss"])  # no loss to report, not a zero
    for name in ("policy_params", "q_params", "target_q_params", "log_alpha",
                 "policy_opt_state", "q_opt_state", "alpha_opt_state"):
        leaves_close(getattr(after_cold, name), getattr(initial, name), rtol=0, atol=0)
    state, m2 = trainer.epoch(state, ev.reward_params_of(env))
    assert int(m2["warm_steps"]) == 128 - 80 + 1  # steps 80..128 of the run
    assert int(state.training.grad_steps) == 2 * int(m2["warm_steps"])
    assert np.isfinite(m2["critic_loss"])
    assert not np.allclose(np.asarray(jax.tree.leaves(state.training.policy_params)[0]),
                           np.asarray(jax.tree.leaves(initial.policy_params)[0]))


def test_init_from_other_run_and_trainer_checks(tiny_run, tmp_path):
    """Fine-tuning starts from another run's learner (fresh counters and replay)."""
    env, cfg, trainer, full_run, full = tiny_run
    run = tmp_path / "finetune"
    tuned = sac.train(env, cfg, run, trainer=trainer, verbose=False, init_from=full_run)
    first = tuned.history[0]
    assert first["step"] == 0
    expected = trainer.evaluation(full.params, env.reward_params, cfg.eval_episodes,
                                  seed=cfg.seed * 100_003 + 7919)
    assert first["eval/return"] == pytest.approx(expected.mean_return, rel=1e-6)
    assert tuned.env_steps == 1024
    assert int(tuned.state.training.grad_steps) == int(full.state.training.grad_steps)
    # An incompatible network is refused, naming the field.
    bigger = dataclasses.replace(cfg, hidden_sizes=(32, 32))
    with pytest.raises(rd.RunDirError, match="sac.hidden_sizes"):
        sac.train(env, bigger, tmp_path / "bad", verbose=False, init_from=full_run)
    # A trainer compiled for another setup is refused rather than silently used.
    with pytest.raises(ValueError, match="batch_size"):
        sac.train(env, dataclasses.replace(cfg, batch_size=16), trainer=trainer, verbose=False)
    # A rescheduled run is validated as a fresh trainer's config would be.
    with pytest.raises(ValueError, match="checkpoint_every"):
        sac.train(env, dataclasses.replace(cfg, checkpoint_every=0), trainer=trainer,
                  verbose=False)
    with pytest.raises(ValueError, match="env config differs"):
        sac.train(PointMassEnv(PointMassConfig(speed=0.5)), cfg, trainer=trainer, verbose=False)


def test_resume_before_first_checkpoint_starts_over(tiny_run, tmp_path):
    env, cfg, trainer, _, full = tiny_run
    run = tmp_path / "early"

    def kill(step, record):
        raise Killed

    with pytest.raises(Killed):  # epoch 1 ends without a checkpoint (every 2 epochs)
        sac.train(env, cfg, run, trainer=trainer, verbose=False, progress_fn=kill)
    resumed = sac.train(env, cfg, run, resume=True, trainer=trainer, verbose=False)
    leaves_close(resumed.params, full.params, rtol=1e-6, atol=1e-7)
    assert [r["epoch"] for r in rd.read_metrics(run)] == [0, 1, 2, 3, 4]


def test_finetune_killed_before_first_checkpoint_starts_over_from_its_source(
        tiny_run, tmp_path):
    """The RLHF driver resumes any run dir with a config; a fine-tune with no checkpoint
    yet must start again from its source policy, not from scratch."""
    env, cfg, trainer, full_run, full = tiny_run
    run = tmp_path / "finetune_early"

    def kill(step, record):
        raise Killed

    with pytest.raises(Killed):
        sac.train(env, cfg, run, trainer=trainer, verbose=False, init_from=full_run,
                  progress_fn=kill)
    resumed = sac.train(env, cfg, run, resume=True, trainer=trainer, verbose=False,
                        init_from=full_run)
    expected = trainer.evaluation(full.params, env.reward_params, cfg.eval_episodes,
                                  seed=cfg.seed * 100_003 + 7919)
    assert resumed.history[0]["step"] == 0
    assert resumed.history[0]["eval/return"] == pytest.approx(expected.mean_return, rel=1e-6)


def test_nan_stops_with_diagnostic_and_keeps_last_good_checkpoint(tmp_path):
    # Rewards turn NaN after 100 steps of each env's life: epoch 2, training step 37.
    env = PointMassEnv(PointMassConfig(nan_reward_after=100))
    cfg = tiny_config(checkpoint_every=1)
    run = tmp_path / "nan"
    with pytest.raises(sac.NonFiniteError) as err:
        sac.train(env, cfg, run, verbose=False)
    msg = str(err.value)
    assert "reward non-finite first at env step 404 (training step 37/64 of epoch 2)" in msg
    assert "critic_loss non-finite first at env step" in msg
    assert "last good checkpoint (step 256)" in msg and str(run / "checkpoints") in msg
    ckpts = rd.Checkpoints(run, read_only=True)
    assert ckpts.all_steps() == [256]
    policy_fn, params, _ = sac.load_policy(run)
    assert all(np.all(np.isfinite(np.asarray(x))) for x in jax.tree.leaves(params))
    last = rd.read_metrics(run)[-1]
    assert last["event"] == "non_finite" and last["epoch"] == 2


def test_reward_params_are_data_not_program(tiny_run):
    """Another reward runs through the same compiled functions, with its own effect."""
    env, cfg, trainer, _, result = tiny_run
    base = env.reward_params
    doubled = jax.tree.map(lambda x: 2.0 * x, base)
    key = jax.random.PRNGKey(5)
    flagged = (jnp.float32(0.0), result.params)
    out_a = trainer.evaluate(flagged, base, key)
    out_b = trainer.evaluate(flagged, doubled, key)
    assert trainer.evaluate._cache_size() == 1
    np.testing.assert_allclose(out_b["returns"], 2.0 * out_a["returns"], rtol=1e-5)

    n_compiled = len(trainer._compiled)
    init, _ = trainer.compiled("init", key, base)
    epoch, _ = trainer.compiled("epoch", init(key, base), base)
    _, m_a = epoch(init(key, base), base)
    _, m_b = epoch(init(key, doubled), doubled)
    assert len(trainer._compiled) == n_compiled  # nothing new compiled
    # Same dynamics, doubled weights: the (negative) mean reward about doubles.
    assert float(m_b["train/reward"]) / float(m_a["train/reward"]) > 1.5


# ----------------------------------------------------------------------------------
# load_policy
# ----------------------------------------------------------------------------------
def test_load_policy_round_trip(tiny_run):
    env, cfg, _, run, result = tiny_run
    policy_fn, params, config = sac.load_policy(run)
    assert config == result.config
    leaves_close(params, result.params, rtol=0, atol=0)
    obs = jnp.zeros((3, env.observation_size))
    action = policy_fn(params, obs, jax.random.PRNGKey(0), True)
    assert action.shape == (3, env.action_size)
    np.testing.assert_allclose(action, result.policy_fn(result.params, obs, None, True))


def test_load_policy_errors_name_the_path(tiny_run, tmp_path):
    _, _, _, run, _ = tiny_run
    missing = tmp_path / "no_such_run"
    with pytest.raises(rd.RunDirError, match=str(missing)):
        sac.load_policy(missing)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(rd.RunDirError, match=r"config\.json is missing"):
        sac.load_policy(empty)
    no_ckpt = tmp_path / "no_ckpt"
    no_ckpt.mkdir()
    shutil.copy(run / "config.json", no_ckpt / "config.json")
    with pytest.raises(rd.CheckpointError, match=str(no_ckpt)):
        sac.load_policy(no_ckpt)
    corrupt = tmp_path / "corrupt"
    shutil.copytree(run, corrupt)
    for f in (corrupt / "checkpoints" / "1024" / "policy").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage")
    with pytest.raises(rd.CheckpointError, match=str(corrupt / "checkpoints" / "1024")):
        sac.load_policy(corrupt)
    # A config.json whose networks are not the saved ones: said so, without orbax's
    # advice to pad or truncate arrays (which would load garbage).
    edited = tmp_path / "edited"
    shutil.copytree(run, edited)
    desc = json.loads((edited / "config.json").read_text())
    desc["sac"]["hidden_sizes"] = [w * 2 for w in desc["sac"]["hidden_sizes"]]
    (edited / "config.json").write_text(json.dumps(desc))
    with pytest.raises(rd.CheckpointError, match="not the ones that were saved") as e:
        sac.load_policy(edited)
    assert "strict" not in str(e.value)


def _garble(step_dir: Path) -> None:
    for f in step_dir.rglob("*"):
        if f.is_file() and f.suffix != ".json":
            f.write_bytes(b"\x00garbage")


def test_resume_falls_back_past_a_corrupt_latest_checkpoint_and_keeps_it(
        tiny_run, tmp_path, capsys):
    """A garbled newest checkpoint: resume names it, sets it aside (not deleted), goes on
    from the one before and ends where the uninterrupted run ended."""
    env, cfg, trainer, run, full = tiny_run
    corrupt = tmp_path / "corrupt"
    shutil.copytree(run, corrupt)
    _garble(corrupt / "checkpoints" / "1024")
    garbled = sorted(p.read_bytes() for p in (corrupt / "checkpoints" / "1024").rglob("*")
                     if p.is_file())
    result = sac.train(env, cfg, corrupt, resume=True, trainer=trainer, verbose=False)
    err = capsys.readouterr().err
    assert "checkpoints/1024 is corrupt" in err and "resumed from step 512" in err, err
    aside = corrupt / rd.CORRUPT_CHECKPOINT_DIR / "1024"
    assert sorted(p.read_bytes() for p in aside.rglob("*") if p.is_file()) == garbled
    leaves_close(result.params, full.params, rtol=0, atol=0)
    steps = [r["step"] for r in rd.read_metrics(corrupt) if "event" not in r]
    assert steps == sorted(set(steps)), steps  # every epoch once: none lost, none twice


def test_resume_with_no_intact_checkpoint_names_them_keeps_files_and_closes_orbax(
        tiny_run, tmp_path, monkeypatch):
    env, cfg, trainer, run, _ = tiny_run
    corrupt = tmp_path / "corrupt"
    shutil.copytree(run, corrupt)
    for step_dir in (corrupt / "checkpoints").iterdir():
        if step_dir.name.isdigit():
            _garble(step_dir)
    before = (corrupt / "metrics.jsonl").read_bytes()
    closed = []
    real_close = rd.Checkpoints.close
    monkeypatch.setattr(rd.Checkpoints, "close", lambda self: (closed.append(1),
                                                                real_close(self)))
    with pytest.raises(rd.CheckpointError, match="no checkpoint in .* restores") as e:
        sac.train(env, cfg, corrupt, resume=True, trainer=trainer, verbose=False)
    assert "checkpoints/1024" in str(e.value) and "checkpoints/512" in str(e.value)
    assert len(str(e.value)) < 1500, "orbax's internals leaked into the message"
    assert closed, "the failed restore left orbax's checkpoint manager open"
    assert (corrupt / "metrics.jsonl").read_bytes() == before
    assert not (corrupt / rd.CORRUPT_CHECKPOINT_DIR).exists()  # nothing moved


# ----------------------------------------------------------------------------------
# small helpers
# ----------------------------------------------------------------------------------
def test_config_differences_and_dataclass_round_trip():
    saved = {"sac": dataclasses.asdict(sac.cpu_preset()), "env": {"a": 1}}
    now = {"sac": dataclasses.asdict(dataclasses.replace(sac.cpu_preset(), hidden_sizes=(64,))),
           "env": {"a": 1}}
    diffs = rd.config_differences(json.loads(json.dumps(saved)), now, ["sac", "env"])
    assert diffs == ["sac.hidden_sizes: run has [128, 128], now [64]"]
    back = rd.dataclass_from_dict(sac.SACConfig, json.loads(json.dumps(saved["sac"])))
    assert back == sac.cpu_preset()
    with pytest.raises(rd.RunDirError, match="no field"):
        rd.dataclass_from_dict(sac.SACConfig, {"bogus": 1})


def test_progress_line_format():
    line = rd.progress_line(4096, 8192, 1234.5, 65.0, 125.0, -3.25, 0.5)
    assert line.startswith("[sac] step")
    for part in ("4,096/8,192", "50.0%", "1,234 steps/s", "-3.250", "50.0%", "1m05s", "ETA 2m05s"):
        assert part in line, part


def test_baseline_config_parsing():
    pytest.importorskip("mjx_stretch.env")
    from study import baseline

    cfg, extra = baseline.parse_args(
        ["--preset=gpu", "--sac.batch_size=512", "--env.episode_length=50", "--run_root=r"]
    )
    assert cfg.sac.batch_size == 512 and cfg.sac.num_envs == sac.gpu_preset().num_envs
    assert cfg.env.episode_length == 50
    assert extra["run_root"] == "r"


def test_resume_needs_only_the_run_dir(tmp_path):
    """--resume=DIR rebuilds the run's own config (overrides, preset and all); a changed
    preset is refused naming it, and an unchanged override beside it is fine."""
    pytest.importorskip("mjx_stretch.env")
    from common import cli as cli_mod
    from mjx_stretch.env import CupPlacementEnv
    from study import baseline

    started, _ = baseline.parse_args(["--preset=gpu", "--sac.batch_size=384",
                                      "--env.episode_length=60", "--eval_episodes=77"])
    desc = sac.run_description(
        CupPlacementEnv(started.env), started.sac,
        {"command": "study.baseline", "preset": "gpu",
         "baseline": {"eval_episodes": 77, "eval_seed": started.eval_seed}})
    io.write_json(tmp_path / rd.CONFIG_FILE, desc)
    cfg, extra = baseline.parse_args([f"--resume={tmp_path}"])
    assert cfg == started and extra["preset"] == "gpu"
    again, _ = baseline.parse_args([f"--resume={tmp_path}", "--sac.batch_size=384"])
    assert again == started
    with pytest.raises(cli_mod.ConfigError, match="is a 'gpu' run"):
        baseline.parse_args([f"--resume={tmp_path}", "--preset=cpu"])


def test_metrics_file_damage_is_named_not_dropped(tmp_path, capsys):
    """A torn last line (a kill mid-append) is skipped with a warning; a garbled line
    anywhere else stops the read, naming the line, so no resume rewrites it away."""
    path = tmp_path / rd.METRICS_FILE
    path.write_text('{"step": 0}\n{"step": 10}\n{"step": 2')
    assert [r["step"] for r in rd.read_metrics(tmp_path)] == [0, 10]
    assert "torn last line" in capsys.readouterr().err
    path.write_text('{"step": 0}\nnot json\n{"step": 20}\n')
    with pytest.raises(rd.RunDirError, match=r"metrics.jsonl:2 is not a JSON record"):
        rd.truncate_metrics(tmp_path, 10)
    assert path.read_text() == '{"step": 0}\nnot json\n{"step": 20}\n'  # untouched


def test_epoch_record_is_written_before_its_checkpoint(tmp_path, monkeypatch):
    """Kill between the two: the record survives; a resume drops it (past the last
    checkpoint) and writes the epoch again, so nothing is lost or duplicated."""
    order = []
    real_append = rd.append_metrics
    monkeypatch.setattr(rd, "append_metrics",
                        lambda p, r: (order.append(("metrics", r.get("epoch"))),
                                      real_append(p, r)))
    real_save = rd.Checkpoints.save
    monkeypatch.setattr(rd.Checkpoints, "save",
                        lambda self, step, items: (order.append(("checkpoint", step)),
                                                   real_save(self, step, items)))
    cfg = dataclasses.replace(sac.tiny_preset(), num_evals=2, checkpoint_every=1)
    sac.train(PointMassEnv(), cfg, tmp_path / "run", verbose=False)
    saved = [i for i, (kind, _) in enumerate(order) if kind == "checkpoint"]
    assert saved and all(order[i - 1][0] == "metrics" for i in saved), order


# ----------------------------------------------------------------------------------
# overoptimisation watch
# ----------------------------------------------------------------------------------
def test_overoptimisation_detector_reads_slopes_of_the_last_window():
    from train.sac.loop import overoptimisation

    def hist(proxy, gold):
        return [{"step": 100 * i, "eval/return": p, "eval/reward/gold": g}
                for i, (p, g) in enumerate(zip(proxy, gold, strict=True))]

    key = "eval/reward/gold"
    w = overoptimisation(hist([1, 2, 3, 4], [5, 5, 4, 3]), key)
    assert w is not None and w["from_step"] == 100 and w["to_step"] == 300
    assert w["proxy_change"] == 2 and w["gold_change"] == -2
    assert overoptimisation(hist([1, 2, 3, 4], [1, 2, 3, 4]), key) is None  # both rise
    assert overoptimisation(hist([4, 3, 2, 1], [4, 3, 2, 1]), key) is None  # both fall
    assert overoptimisation(hist([1, 2], [2, 1]), key) is None  # fewer than the window
    assert overoptimisation(hist([1, 2], [2, 1]), key, window=2) is not None
    # Gold dipped once in the middle but rises over the window: no warning.
    assert overoptimisation(hist([1, 2, 3], [1, 0.5, 2]), key) is None
    # Records without gold (a training-only record) are skipped, not read as zero.
    h = hist([1, 2, 3], [3, 2, 1])
    h.insert(1, {"step": 150, "eval/return": 9.0})
    assert overoptimisation(h, key) is not None


def test_watch_term_is_logged_plotted_and_must_exist(tiny_run, tmp_path):
    env, cfg, trainer, _, _ = tiny_run
    res = sac.train(env, cfg, tmp_path / "watched", trainer=trainer, verbose=False,
                    watch_term="dist")
    evals = [r for r in rd.read_metrics(tmp_path / "watched") if "eval/return" in r]
    assert len(evals) == cfg.num_evals + 1
    # The watched term's episode sum sits in every evaluation record; on this env the
    # return is dist + action (+ 0 x success), so the gold is at most the return's size.
    for r in evals:
        assert r["eval/reward/dist"] <= 0 and r["eval/reward/dist"] >= r["eval/return"] - 1e-4
    assert (tmp_path / "watched" / rd.CURVE_FILE).stat().st_size > 0
    assert all(("warning/overoptimisation" in r) == (
        sac.overoptimisation(evals[:i + 1], "eval/reward/dist") is not None)
        for i, r in enumerate(evals))
    assert res.env_steps > 0
    with pytest.raises(KeyError, match="no reward term 'eval/reward/nope'"):
        sac.train(env, cfg, tmp_path / "bad", trainer=trainer, verbose=False,
                  watch_term="nope")


def test_baseline_evaluation_counts_are_checked():
    """0 final episodes skips the evaluation (the study assesses the baseline itself);
    a negative count, or a video without the evaluation, is refused before training."""
    from common.cli import ConfigError
    from study import baseline

    assert baseline.BaselineConfig(eval_episodes=0).eval_episodes == 0
    with pytest.raises(ConfigError, match="--eval_episodes must be >= 0"):
        baseline.BaselineConfig(eval_episodes=-1)
    with pytest.raises(ConfigError, match="--video_episodes needs the final evaluation"):
        baseline.BaselineConfig(eval_episodes=0, video_episodes=2)


def test_memory_estimate_counts_warps_shared_contact_buffer_once() -> None:
    """On MJX's Warp backend the contact buffer (``DATA_NON_VMAP``) is one for the
    whole batch, sized for it: counting it once per env made a 4096-env run look like
    it needed 185 GiB and be refused."""
    from brax.envs.base import State
    from flax import struct

    @struct.dataclass
    class Contact:
        pos: jax.Array

    @struct.dataclass
    class Pipe:
        qpos: jax.Array
        contact: Contact  # the path contact.pos is Warp's "contact__pos"

    class FakeWarpEnv:
        observation_size, action_size = 3, 2

        def __init__(self, impl: str) -> None:
            self.config = dataclasses.make_dataclass("C", [("impl", str)])(impl)

        def reset(self, key: jax.Array) -> State:
            z = jnp.zeros(())
            return State(pipeline_state=Pipe(qpos=jnp.zeros(5), contact=Contact(
                pos=jnp.zeros((1000, 3)))), obs=jnp.zeros(3), reward=z, done=z)

    cfg = sac.SACConfig(num_envs=4, eval_episodes=6, max_replay_size=64)
    per_env = 4 * (5 + 3 + 1 + 1)  # qpos, obs, reward, done (float32)
    shared = 4 * 1000 * 3
    warp = sac.estimate_memory(FakeWarpEnv("warp"), cfg)
    assert warp["env_states"] == 2 * (4 * per_env + shared)
    assert warp["eval_states"] == 6 * per_env + shared
    jax_backend = sac.estimate_memory(FakeWarpEnv("jax"), cfg)  # every leaf is per env
    assert jax_backend["env_states"] == 2 * 4 * (per_env + shared)
