"""jaxlib 0.10 on a CPU with few cores: a rollout of a few hundred envs hung for ever
(batched LAPACK Cholesky inside MJX's solver deadlocking XLA's intra-op pool) until
the entry points (common.process) started turning off XLA:CPU's concurrency-optimised
scheduler."""

import os
import subprocess
import sys

import pytest

from common.process import (
    CPU_FUSION_EMITTERS_FLAG,
    CPU_SCHEDULER_FLAG,
    cpu_compile_speedup,
    cpu_lapack_workaround,
)

# 256 episodes x 3 steps: hung on 2 cores with jaxlib 0.10.2 (64 did not).
_ROLLOUT = """
import jax
from common.process import set_defaults
set_defaults()
from mjx_stretch.env import CupPlacementEnv
from mjx_stretch import rollout as ev
env = CupPlacementEnv()
act = lambda p, obs, rng, det=False: jax.random.uniform(rng, (obs.shape[0], env.action_size),
                                                        minval=-1, maxval=1)
r = ev.evaluate_policy(env, act, (), n_episodes=256, episode_length=3)
print("done", r.n_episodes)
"""


@pytest.mark.parametrize("add, flag", [(cpu_lapack_workaround, CPU_SCHEDULER_FLAG),
                                       (cpu_compile_speedup, CPU_FUSION_EMITTERS_FLAG)])
def test_flag_added_only_for_old_jaxlib_and_never_over_the_users(add, flag) -> None:
    """Each XLA:CPU default (the scheduler that hangs; the fusion emitters that compile
    slowly) is set only for the jaxlib it was measured on, beside other flags, never
    over the user's own setting."""
    env: dict = {}
    assert add(env, "0.10.2")
    assert env["XLA_FLAGS"] == f"{flag}=false"
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert add(env, "0.10.2")
    assert env["XLA_FLAGS"].split() == ["--xla_force_host_platform_device_count=2",
                                        f"{flag}=false"]
    user = {"XLA_FLAGS": f"{flag}=true"}
    assert not add(user, "0.10.2") and user["XLA_FLAGS"].endswith("=true")
    newer: dict = {}
    assert not add(newer, "0.11.2") and "XLA_FLAGS" not in newer
    if add({}, None):  # this jaxlib takes it: tests/conftest.py set it
        assert f"{flag}=false" in os.environ["XLA_FLAGS"]


def test_a_few_hundred_envs_roll_out_on_the_cpu() -> None:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    out = subprocess.run([sys.executable, "-c", _ROLLOUT], env={**env, "JAX_PLATFORMS": "cpu"},
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "done 256" in out.stdout
