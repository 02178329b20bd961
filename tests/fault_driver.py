"""A tiny SAC run on the toy env through the CLIs' error handling, for the fault tests
(tests/test_faults.py): ``python -m tests.fault_driver RUN_DIR [--resume]``.

It prints one ``ack <step>`` line after each epoch's record is on disk, so the parent
knows what was acknowledged before it kills the process.
"""

from __future__ import annotations

import dataclasses
import sys

from common import cli
from train import run_dir as rd
from train import sac
from train.toy_envs import PointMassEnv


def config() -> sac.SACConfig:
    """4 envs x 64 steps per epoch, 8 epochs, a checkpoint every 2."""
    return dataclasses.replace(sac.tiny_preset(), num_timesteps=2048, num_evals=8,
                               checkpoint_every=2, seed=5)


def _fail_checkpoint_save(n: int) -> None:
    """Make the ``n``-th checkpoint save hit a full disk (ENOSPC), as orbax sees it."""
    import errno

    import orbax.checkpoint as ocp

    real, calls = ocp.CheckpointManager.save, []

    def save(self, *args, **kwargs):
        calls.append(1)
        if len(calls) == n:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, *args, **kwargs)

    ocp.CheckpointManager.save = save


def main() -> None:
    run, flags = sys.argv[1], sys.argv[2:]
    resume = "--resume" in flags
    for flag in flags:
        if flag.startswith("--enospc_on_save="):
            _fail_checkpoint_save(int(flag.partition("=")[2]))
    sac.train(PointMassEnv(), config(), run, resume=resume, verbose=False,
              progress_fn=lambda step, rec: print(f"ack {step}", flush=True))
    print("done", flush=True)


if __name__ == "__main__":
    cli.run_main(main, "fault_driver", (rd.RunDirError,))
