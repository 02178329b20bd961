"""Fault injection (CPU, small): kill -9 at unpredictable points, a file-size limit, a
full disk at a checkpoint.  What must hold: every acknowledged epoch record survives,
none is written twice, a resumed run ends bit-identical to an uninterrupted one, and
every fault ends in one line naming it (exit 2, no traceback).

The run is tests/fault_driver.py (the toy env through `common.cli.run_main`, as every
CLI runs); it prints ``ack <step>`` once an epoch's record is on disk.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from train import run_dir as rd
from train import sac

REPO = Path(__file__).resolve().parents[1]
STEPS = [256 * k for k in range(9)]  # the driver's records: step 0, then 8 epochs


def _env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "STRETCH_DEBUG"}
    return {**env, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(REPO)}


def _driver(run: Path, *flags: str, fsize_kb: int | None = None
            ) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "tests.fault_driver", str(run), *flags]
    if fsize_kb is not None:  # the shell's ulimit: no fork of this (threaded) process
        cmd = ["bash", "-c", f'ulimit -f {fsize_kb} && exec "$@"', "bash", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, env=_env(), timeout=600)


def _kill_after(run: Path, ack: int, delay: float, resume: bool) -> list[int]:
    """Start the driver, SIGKILL it ``delay`` s after its ``ack``-th acknowledgement
    (inside the next epoch, its record or its checkpoint); the steps acknowledged."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.fault_driver", str(run)] + (["--resume"] if resume
                                                                   else []),
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=_env())
    acked: list[int] = []
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("ack "):
            acked.append(int(line.split()[1]))
            if len(acked) == ack:
                time.sleep(delay)
                proc.send_signal(signal.SIGKILL)
                break
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, "the run finished before it was killed"
    return acked


def _steps(run: Path) -> list[int]:
    return [r["step"] for r in rd.read_metrics(run) if "event" not in r]


def _same_policy(a: Path, b: Path) -> None:
    _, pa, _ = sac.load_policy(a)
    _, pb, _ = sac.load_policy(b)
    for x, y in zip(jax.tree.leaves(pa), jax.tree.leaves(pb), strict=True):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("faults") / "reference"
    out = _driver(run)
    assert out.returncode == 0, out.stderr[-2000:]
    assert _steps(run) == STEPS
    return run


def test_kill_9_anywhere_loses_no_acknowledged_record(reference, tmp_path):
    run = tmp_path / "killed"
    # Kills inside an epoch, just after a record, and during a checkpoint save.
    for i, (ack, delay) in enumerate([(2, 0.0), (2, 0.15), (3, 0.6)]):
        acked = _kill_after(run, ack, delay, resume=i > 0)
        steps = _steps(run)
        assert set(acked) <= set(steps), (acked, steps)  # nothing acknowledged is lost
        assert len(steps) == len(set(steps)), steps  # and nothing is written twice
    out = _driver(run, "--resume")
    assert out.returncode == 0, out.stderr[-2000:]
    assert _steps(run) == STEPS
    assert not list(run.glob(".*tmp*")), "a killed write's temp file outlived the resume"
    _same_policy(run, reference)


def test_file_size_limit_ends_in_one_line_and_resume_completes(reference, tmp_path):
    run = tmp_path / "limited"
    out = _driver(run, fsize_kb=60)  # the reward-curve PNG outgrows it within epochs
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    errors = [ln for ln in out.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "File too large" in errors[0], out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    acked = [int(ln.split()[1]) for ln in out.stdout.splitlines() if ln.startswith("ack ")]
    assert set(acked) <= set(_steps(run))
    assert not list(run.glob(".*.tmp*")), "a temp file was left behind"
    done = _driver(run, "--resume")
    assert done.returncode == 0, done.stderr[-2000:]
    assert _steps(run) == STEPS
    _same_policy(run, reference)


def test_full_disk_at_a_checkpoint_names_it_and_keeps_the_previous(reference, tmp_path):
    run = tmp_path / "full"
    out = _driver(run, "--enospc_on_save=2")
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    errors = [ln for ln in out.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1 and "cannot write checkpoint" in errors[0], out.stderr[-2000:]
    assert "No space left on device" in errors[0] and "Traceback" not in out.stderr
    ckpts = rd.Checkpoints(run, read_only=True)
    assert ckpts.all_steps() == [512]
    ckpts.close()
    done = _driver(run, "--resume")
    assert done.returncode == 0, done.stderr[-2000:]
    assert _steps(run) == STEPS
    _same_policy(run, reference)
