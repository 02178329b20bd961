"""Bad input on the command line: one line naming the problem, exit status 2, no
traceback, and nothing expensive (no collection, no compile) before it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest


def _cli(*args: str, cwd) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "STRETCH_DEBUG"}
    return subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True,
                          cwd=cwd, env={**env, "JAX_PLATFORMS": "cpu"}, timeout=300)


@pytest.mark.parametrize("args, named", [
    (("eval.evaluate", "--run_dir=nowhere", "--n_episodes=0"), "--n_episodes must be positive"),
    (("study.rlhf", "--variant=finetune", "--baseline_run=nowhere", "--run_dir=r"),
     "nowhere"),
    (("study.rlhf", "--dataset=no/such/dataset", "--run_dir=r"), "--dataset=no/such/dataset"),
    (("study.rlhf", "--reward.model.ensemble=0", "--run_dir=r"),
     "in --reward.*: in --model.*: ensemble must be >= 1, got 0"),
    (("study.baseline", "--sac.learning_rate=-1", "--run_root=r"), "learning_rate"),
    (("study.baseline", "--sac.num_envs=1073741824", "--sac.max_replay_size=2147483648",
      "--sac.batch_size=1024", "--run_root=r"), "GiB free"),
    (("study.rlhf", "--sac.num_envs=1073741824", "--sac.max_replay_size=2147483648",
      "--sac.batch_size=1024", "--run_dir=r"), "GiB free"),
    (("study.baseline", "--resume=r/none"), "r/none does not exist"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, args, named):
    out = _cli(*args, cwd=tmp_path)
    assert out.returncode == 2, (out.returncode, out.stderr[-2000:])
    lines = [ln for ln in out.stderr.splitlines() if "error:" in ln]
    assert len(lines) == 1 and named in lines[0], out.stderr[-2000:]
    assert "Traceback" not in out.stderr
    assert not (tmp_path / "r" / "dataset").exists()  # refused before collecting
    assert not list((tmp_path / "r").glob("baseline-*"))  # no run directory left behind
