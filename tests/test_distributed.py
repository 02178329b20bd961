"""Multi-process start-up (train/distributed.py): one SAC run over two CPU processes.

No multi-GPU or multi-host machine is available to CI, so a "multi-host" run is two
processes on this machine, each with one CPU device, joined through a loopback
coordinator and talking gloo over TCP.  That exercises everything a real multi-host
run does except the network and NCCL: the global device list, a mesh whose devices
live in different processes, cross-process all-reduces in the jitted epoch, orbax
saving/restoring sharded state from several processes, and the host-side rules
(process 0 alone writes files; all agree on the run directory).

The argument checks run in this process and never start jax.distributed (it can
only be started once per process and would change this process's device list).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from common import net
from train import distributed as dist

REPO = Path(__file__).resolve().parents[1]
_ENV_VARS = (dist.ENV_COORDINATOR, dist.ENV_NUM_PROCESSES, dist.ENV_PROCESS_ID,
             "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE", "JAX_COORDINATOR_BIND_ADDRESS")


@pytest.fixture
def no_jax_distributed(monkeypatch):
    """A clean environment, and jax.distributed.initialize replaced by a recorder."""
    for var in _ENV_VARS:
        monkeypatch.delenv(var, raising=False)
    calls: list[dict] = []
    monkeypatch.setattr(dist.jax.distributed, "initialize", lambda **kw: calls.append(kw))
    monkeypatch.setattr(dist.jax.distributed, "is_initialized", lambda: False)
    return calls


# ----------------------------------------------------------------------------------
# argument checking (in process, jax.distributed never started)
# ----------------------------------------------------------------------------------
def test_single_process_is_a_no_op(no_jax_distributed, tmp_path):
    assert dist.initialize() is False
    assert dist.initialize(num_processes=1) is False
    assert dist.initialize(None, "1", "0") is False
    assert no_jax_distributed == []
    # The helpers work without a process group too.
    assert dist.is_primary() and dist.process_count() == 1
    assert dist.any_process(True) and not dist.any_process(False)
    dist.agree("anything", "a value")
    dist.barrier("alone")
    assert dist.shared_run_dir(tmp_path, "solo").parent == tmp_path


def test_values_from_arguments_then_env_vars():
    env = {dist.ENV_COORDINATOR: "10.0.0.1:1234", dist.ENV_NUM_PROCESSES: "4",
           dist.ENV_PROCESS_ID: "3"}
    assert dist.resolve(environ=env) == dist.ProcessGroup("10.0.0.1:1234", 4, 3)
    assert dist.resolve("[::1]:99", 2, 1, environ=env) == dist.ProcessGroup("[::1]:99", 2, 1)
    assert dist.parse_address("[::1]:99") == ("::1", 99)
    assert net.is_loopback("127.0.0.1") and net.is_loopback("localhost")
    assert not net.is_loopback("10.0.0.1")


@pytest.mark.parametrize("kwargs, env, message", [
    ({"coordinator": "nohost", "num_processes": 2, "process_id": 0}, {}, "is not host:port"),
    ({"coordinator": "h:port", "num_processes": 2, "process_id": 0}, {}, "is not a number"),
    ({"coordinator": "h:70000", "num_processes": 2, "process_id": 0}, {}, "not in 1..65535"),
    ({"coordinator": "::1:5", "num_processes": 2, "process_id": 0}, {}, "in brackets"),
    ({"coordinator": "h:1", "num_processes": 2, "process_id": 2}, {},
     "process_id 2 is out of range for 2 processes (must be 0..1)"),
    ({"coordinator": "h:1", "num_processes": 2, "process_id": -1}, {}, "out of range"),
    ({"coordinator": "h:1", "num_processes": 0, "process_id": 0}, {}, "at least 1"),
    ({"num_processes": 1, "process_id": 1}, {}, "out of range for 1 process"),
    ({}, {dist.ENV_NUM_PROCESSES: "two", dist.ENV_PROCESS_ID: "0"},
     "JAX_NUM_PROCESSES must be an integer, got 'two'"),
    ({"num_processes": 2, "process_id": 1}, {}, "coordinator address is not set"),
    ({"coordinator": "h:1", "process_id": 1}, {}, "num_processes is not set"),
    ({"coordinator": "h:1", "num_processes": 2}, {}, "process_id is not set"),
])
def test_bad_values_are_named(no_jax_distributed, monkeypatch, kwargs, env, message):
    for k, v in env.items():
        monkeypatch.setenv(k, v)
    with pytest.raises(dist.DistributedError) as e:
        dist.initialize(**kwargs)
    assert message in str(e.value)
    assert no_jax_distributed == []


def test_cluster_detection_is_left_to_jax(no_jax_distributed, monkeypatch):
    """Under srun/mpirun nothing is passed: jax reads the job's own variables."""
    monkeypatch.setenv("SLURM_NTASKS", "4")
    assert dist.resolve() == dist.ProcessGroup(None, 4, -1, auto=True)
    assert dist.initialize(timeout_s=7) is True
    assert no_jax_distributed == [{"initialization_timeout": 7}]
    monkeypatch.setenv("SLURM_NTASKS", "1")  # a one-task allocation: single process
    assert dist.resolve() == dist.ProcessGroup(None, 1, 0)


def test_loopback_coordinator_binds_loopback_only(no_jax_distributed, monkeypatch):
    monkeypatch.setattr(dist, "wait_for_coordinator", lambda *a: None)
    assert dist.initialize("127.0.0.1:4321", 2, 1) is True
    assert no_jax_distributed[-1]["coordinator_bind_address"] == "127.0.0.1:4321"
    assert dist.initialize("10.0.0.1:4321", 2, 1) is True  # a real host: jax's default
    assert "coordinator_bind_address" not in no_jax_distributed[-1]


def test_unreachable_coordinator_is_named():
    port = dist.free_loopback_port()
    with pytest.raises(dist.DistributedError, match=f"no coordinator answered at "
                       f"127.0.0.1:{port} within 0.3s"):
        dist.wait_for_coordinator(f"127.0.0.1:{port}", 0.3)


def test_launcher_usage_errors(capsys):
    assert dist.main(["study.baseline"]) == 2  # no "--"
    assert dist.main(["--bogus=1", "--", "x"]) == 2
    assert "unknown option(s) --bogus" in capsys.readouterr().err
    assert dist.main(["--spawn=2", "--"]) == 2
    assert "no module or script after --" in capsys.readouterr().err


# ----------------------------------------------------------------------------------
# two CPU processes
# ----------------------------------------------------------------------------------
# LLVM at -O0: compiling, not running, is most of these runs' time on a 2-core CI
# machine (about a third faster); both sides of every comparison use the same flags.
_FAST_COMPILE = "--xla_backend_optimization_level=0"


def _env(xla_flags: str = "") -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in _ENV_VARS}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(REPO),
               XLA_FLAGS=f"{_FAST_COMPILE} {xla_flags}".strip())
    return env


def _spawn(script: Path, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "train.distributed", "--spawn=2", "--timeout_s=120", "--",
         str(script), *args], cwd=REPO, env=_env(), capture_output=True, text=True,
        timeout=timeout)


def _results(stdout: str) -> dict[int, dict]:
    """The ``RESULT {json}`` line of each process (prefixed ``[p<i>]`` under --spawn)."""
    out = {}
    for line in stdout.splitlines():
        if "RESULT {" in line:
            rec = json.loads(line.split("RESULT ", 1)[1])
            out[rec["process"]] = rec
    return out


_PROBE = textwrap.dedent(
    """
    import sys
    from train import distributed
    assert distributed.initialize()  # already joined by the launcher: a no-op
    import jax
    pid = jax.process_index()
    assert (jax.process_count(), len(jax.devices()), len(jax.local_devices())) == (2, 2, 1)
    assert distributed.any_process(pid == 1) and not distributed.any_process(False)
    distributed.agree("same", "a constant")
    try:
        distributed.agree(f"runs/dir{pid}", "the run directory")
    except distributed.DistributedError as e:
        print("AGREE_ERROR", e, flush=True)
    print("RUN_DIR", distributed.shared_run_dir(sys.argv[1], "probe"), flush=True)
    # A run whose processes were given different configs stops before compiling.
    import dataclasses
    from train import sac
    from train.toy_envs import PointMassEnv
    cfg = dataclasses.replace(sac.tiny_preset(), seed=pid)
    try:
        sac.train(PointMassEnv(), cfg, verbose=False)
    except distributed.DistributedError as e:
        print("CONFIG_ERROR", e, flush=True)
    print("PROBE_OK", pid, flush=True)
    if sys.argv[2:] == ["fail"]:
        if pid == 1:
            sys.exit(3)
        distributed.barrier("process 1 never gets here")
    """
)


@pytest.fixture(scope="module")
def two_cpu_processes(tmp_path_factory):
    """Skip the multi-process tests if this JAX build cannot do CPU collectives."""
    script = tmp_path_factory.mktemp("probe") / "probe.py"
    script.write_text(_PROBE)
    runs = script.parent / "runs"
    proc = _spawn(script, str(runs), timeout=180)
    ok = [ln for ln in proc.stdout.splitlines() if "PROBE_OK" in ln]
    collective_failure = ("Gloo" in proc.stdout or "collectives" in proc.stdout.lower()) \
        and len(ok) < 2
    if collective_failure:
        pytest.skip("this JAX build cannot run CPU multi-process collectives: "
                    + proc.stdout[-1500:])
    assert proc.returncode == 0 and len(ok) == 2, proc.stdout[-4000:]
    return script, runs, proc


def test_processes_agree_and_a_failure_stops_all(two_cpu_processes):
    script, runs, probe = two_cpu_processes
    errors = [ln for ln in probe.stdout.splitlines() if "AGREE_ERROR" in ln]
    assert len(errors) == 2, probe.stdout  # both processes raise, neither hangs
    assert "process 0: 'runs/dir0', process 1: 'runs/dir1'" in errors[0]
    config_errors = [ln for ln in probe.stdout.splitlines() if "CONFIG_ERROR" in ln]
    assert len(config_errors) == 2, probe.stdout
    assert "processes disagree on the run (directory, resume, config hash)" in config_errors[0]
    # One new run directory, created by process 0, named to both.
    dirs = {ln.split("RUN_DIR ", 1)[1] for ln in probe.stdout.splitlines() if "RUN_DIR " in ln}
    assert [str(p) for p in runs.iterdir()] == list(dirs), probe.stdout
    # Process 1 exits 3 while process 0 waits in a barrier: the run ends now (gloo
    # sees the closed peer; --spawn would terminate it after a grace period), not
    # after jax's 5-minute shutdown barrier.
    proc = _spawn(script, str(runs), "fail", timeout=120)
    assert proc.returncode != 0, proc.stdout[-3000:]
    assert "[p1] [distributed] process 1 of 2 failed (exit 3)" in proc.stdout, proc.stdout
    assert "[distributed] exit codes [" in proc.stdout


_TRAIN = textwrap.dedent(
    """
    import dataclasses, hashlib, json, sys
    from train import distributed
    multi = distributed.initialize()
    import jax, numpy as np
    from jax.flatten_util import ravel_pytree
    from train import sac
    from train.toy_envs import PointMassEnv

    class Killed(Exception):
        pass

    def kill_after_first_epoch(step, record):
        if record["epoch"] == 1:
            raise Killed

    env = PointMassEnv()
    # tiny preset, 2 epochs of 16 steps x 4 envs (SGD from step 8), a checkpoint each
    cfg = dataclasses.replace(sac.tiny_preset(), num_timesteps=128, num_evals=2, seed=1,
                              min_replay_size=32, checkpoint_every=1)
    trainer = sac.make_trainer(env, cfg)  # mesh over jax.devices(): every process's
    run_dir = sys.argv[-1]
    if run_dir == "-":
        res = sac.train(env, cfg, trainer=trainer, verbose=False)
    else:  # killed after epoch 1 (its checkpoint saved), then resumed
        try:
            sac.train(env, cfg, run_dir, trainer=trainer, verbose=False,
                      progress_fn=kill_after_first_epoch)
        except Killed:
            pass
        res = sac.train(env, cfg, run_dir, resume=True, trainer=trainer, verbose=True)
    flat = np.asarray(ravel_pytree(res.params)[0])
    print("RESULT " + json.dumps({
        "multi": multi, "process": jax.process_index(), "processes": jax.process_count(),
        "devices": len(jax.devices()), "local_devices": len(jax.local_devices()),
        "replay_devices": len(res.state.replay.data.sharding.device_set),
        "sha256": hashlib.sha256(flat.tobytes()).hexdigest(), "params": flat.tolist(),
        "steps": res.env_steps, "eval_return": res.metrics["eval/return"],
    }), flush=True)
    """
)


def test_two_processes_train_like_one_process_with_two_devices(two_cpu_processes, tmp_path):
    """The same SAC run: 2 processes x 1 device (killed and resumed) vs 1 process x 2.

    With 2 devices either way the program and its reduction order are the same, so
    the final parameters agree to float rounding; in practice they are bitwise
    equal.  The processes themselves must agree exactly: replicated parameters are
    one value held by both.
    """
    script = tmp_path / "train_tiny.py"
    script.write_text(_TRAIN)
    run = tmp_path / "run"
    reference = subprocess.Popen(  # runs alongside the 2-process run
        [sys.executable, "-c", _TRAIN, "-"], cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE, text=True,
        env=_env("--xla_force_host_platform_device_count=2"))
    try:
        proc = _spawn(script, str(run))
        ref_out, ref_err = reference.communicate(timeout=300)
    finally:
        if reference.poll() is None:
            reference.kill()
    assert proc.returncode == 0, proc.stdout[-4000:]
    assert reference.returncode == 0, ref_err[-4000:]

    # (a) both processes finished, one run over both processes' devices
    res = _results(proc.stdout)
    assert sorted(res) == [0, 1], proc.stdout[-4000:]
    for r in res.values():
        assert r["multi"] and r["processes"] == 2 and r["devices"] == 2
        assert r["local_devices"] == 1 and r["replay_devices"] == 2
        assert r["steps"] == 128
    # (b) they hold the same parameters
    assert res[0]["sha256"] == res[1]["sha256"]
    # (c) ... as a single process with two devices, run without interruption
    ref = _results(ref_out)[0]
    assert not ref["multi"] and ref["devices"] == 2 and ref["local_devices"] == 2
    np.testing.assert_allclose(res[0]["params"], ref["params"], rtol=1e-5, atol=1e-6)
    assert res[0]["eval_return"] == pytest.approx(ref["eval_return"], rel=1e-5, abs=1e-5)

    # Process 0 alone wrote the run directory: one config, each epoch logged once
    # (the killed epoch-2 attempt never logged; the resume logged it once).
    assert (run / "config.json").is_file() and (run / "reward_curve.png").is_file()
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(ln)["epoch"] for ln in lines] == [0, 1, 2]
    assert sorted(p.name for p in (run / "checkpoints").iterdir()
                  if p.name.isdigit()) == ["128", "64"]
    assert "[p0] [sac] resumed" in proc.stdout and "[p1] [sac]" not in proc.stdout
