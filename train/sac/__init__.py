"""Soft Actor-Critic, jitted end to end, from brax's SAC parts.

brax 0.14.2's ``sac.train`` calls ``jax.device_put_replicated`` (removed from JAX;
brax issue #671) and is built on ``pmap``.  This package keeps brax's tested pieces
(networks, losses, ``gradient_update_fn``, ``actor_step``, running statistics) and
replaces the driver, PureJaxRL style:

* One jitted ``epoch`` runs ``steps_per_epoch`` training steps in a ``lax.scan``;
  each step is one batched env step, replay insertion and ``grad_updates_per_step``
  SGD steps.  The host only sees epoch boundaries (eval, metrics, checkpoint).
* Data parallel by ``jax.sharding``: a 1-D ``Mesh`` over ``jax.devices()`` named
  'data'; env states, replay storage and sampled minibatches are sharded on their
  env/batch axis, parameters and optimiser states are replicated, and XLA inserts
  the gradient all-reduce.  The same program runs on 1 CPU, 1 GPU or N devices, and
  its result does not depend on the device count, up to the order of float sums
  (see `EnvMajorReplay`).  After `train.distributed.initialize` ``jax.devices()``
  lists every process's devices, so the same mesh spans hosts (docs/MULTIHOST.md).
* Reward-params protocol (docs/INTERFACES.md): every jitted function takes
  ``reward_params`` as an argument and rebinds the env inside the trace, so a new
  reward (a retrained preference model) reuses the compiled program.

Checkpoints hold the full training state (params, optimiser states, normaliser,
alpha, step counters, RNG key) and, unless ``checkpoint_replay=False``, the replay
buffer and env states, so ``resume`` continues exactly where the run stopped.

The parts, split by concern as brax splits its agents (each imports only those
above it):

* `train.sac.config`: `SACConfig` (and its ``validate``), the presets (`PRESETS`)
  and the names of the fields that set a run's schedule or its networks.
* `train.sac.networks`: brax's networks for a config (`make_networks`), the policy
  function (`make_policy_fn`, `with_random_switch`) and `init_normalizer`.
* `train.sac.replay`: the env-major replay buffer (`EnvMajorReplay`, `ReplayState`).
* `train.sac.trainer`: the jitted init/epoch/eval programs (`make_trainer`,
  `Trainer`), the state they carry (`RunState`, `TrainingState`), the memory check
  made before compiling (`check_memory`, `TooLargeError`) and the reuse of a trainer
  for a run of another length (`reschedule`, `check_trainer_fits`).
* `train.sac.checkpoint`: what goes into a checkpoint and back, starting from another
  run (`check_source_run`), and `load_policy`.
* `train.sac.loop`: the host loop over epochs, `train` (`TrainResult`,
  `NonFiniteError`, `run_description`), and the overoptimisation watch over its
  evaluations (`overoptimisation`: proxy return up while a gold term goes down).
"""

from __future__ import annotations

from train.sac.checkpoint import check_source_run, load_policy
from train.sac.config import (
    PRESETS,
    SACConfig,
    cpu_preset,
    gpu_fixed_length_preset,
    gpu_preset,
    tiny_preset,
)
from train.sac.loop import (
    NonFiniteError,
    TrainResult,
    overoptimisation,
    run_description,
    save_policy_run,
    train,
)
from train.sac.networks import (
    PolicyFn,
    init_normalizer,
    make_networks,
    make_policy_fn,
    with_random_switch,
)
from train.sac.replay import EnvMajorReplay, ReplayState
from train.sac.trainer import (
    RunState,
    TooLargeError,
    Trainer,
    TrainingState,
    check_memory,
    check_trainer_fits,
    estimate_memory,
    make_trainer,
    policy_params,
    reschedule,
    run_pretrain,
    steps_per_epoch,
)

__all__ = [
    "SACConfig", "PRESETS", "cpu_preset", "gpu_preset", "gpu_fixed_length_preset", "tiny_preset",
    "PolicyFn", "make_networks", "make_policy_fn", "with_random_switch", "init_normalizer",
    "ReplayState", "EnvMajorReplay",
    "TrainingState", "RunState", "Trainer", "make_trainer", "TooLargeError", "estimate_memory",
    "check_memory", "steps_per_epoch", "reschedule", "check_trainer_fits", "policy_params",
    "run_pretrain",
    "check_source_run", "load_policy",
    "NonFiniteError", "TrainResult", "run_description", "train", "overoptimisation",
    "save_policy_run",
]
