"""Soft Actor-Critic, jitted end to end, from brax's SAC parts.

brax 0.14.2's ``sac.train`` calls ``jax.device_put_replicated`` (removed from JAX;
brax issue #671) and is built on ``pmap``.  This module keeps brax's tested pieces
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
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.wrappers import training as brax_wrappers
from brax.training import acting, gradients
from brax.training import types as brax_types
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import losses as sac_losses
from brax.training.agents.sac import networks as sac_networks
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from common import io
from mjx_stretch import rollout as ro
from train import distributed as dist
from train import run_dir as rd

PyTree = Any
Transition = brax_types.Transition
PolicyFn = Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]

# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Everything that defines a SAC run (all fields are command-line overridable).

    A training step is one env step of all ``num_envs`` envs followed by
    ``grad_updates_per_step`` SGD steps on minibatches of ``batch_size``; so the
    replay ratio is ``grad_updates_per_step * batch_size / num_envs`` samples per
    collected transition.  The run is split into ``num_evals`` jitted epochs, each
    followed by an evaluation, a metrics record and a progress line.
    """

    num_envs: int = 16
    num_timesteps: int = 30_000
    episode_length: int | None = None  # None: the env's config.episode_length
    batch_size: int = 256
    grad_updates_per_step: int = 4
    learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    init_alpha: float = 1.0
    discounting: float = 0.97
    reward_scaling: float = 1.0
    tau: float = 0.005
    min_replay_size: int = 1024  # no SGD until this many transitions are stored
    max_replay_size: int = 100_000
    hidden_sizes: tuple[int, ...] = (256, 256)
    layer_norm: bool = False  # LayerNorm in policy and Q MLPs (steadier at high replay ratio)
    normalize_observations: bool = True
    seed: int = 0
    num_evals: int = 10  # epochs; one evaluation after each
    eval_episodes: int = 64
    deterministic_eval: bool = True
    checkpoint_every: int = 1  # epochs between checkpoints; the last epoch is always saved
    keep_checkpoints: int = 3
    checkpoint_replay: bool = True  # save replay buffer + env states (exact resume)

    def validate(self, num_devices: int = 1) -> None:
        """Refuse configs the loop cannot run, with the reason."""
        problems = []
        for name in ("num_envs", "num_timesteps", "batch_size", "grad_updates_per_step",
                     "max_replay_size", "num_evals", "eval_episodes", "checkpoint_every"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be positive (got {getattr(self, name)})")
        if self.num_envs % num_devices:
            problems.append(f"num_envs={self.num_envs} is not divisible by {num_devices} "
                            "devices")
        if self.batch_size % num_devices:
            problems.append(f"batch_size={self.batch_size} is not divisible by {num_devices} "
                            "devices")
        if self.num_envs > 0 and self.batch_size > 0 and (
            self.num_envs % self.batch_size and self.batch_size % self.num_envs
        ):
            problems.append(
                f"batch_size={self.batch_size} and num_envs={self.num_envs}: one must divide "
                "the other (the replay samples evenly across envs)"
            )
        if self.max_replay_size < self.num_envs:
            problems.append(f"max_replay_size={self.max_replay_size} < num_envs={self.num_envs}")
        cap = (self.max_replay_size // max(self.num_envs, 1)) * self.num_envs
        if self.min_replay_size > cap:
            problems.append(f"min_replay_size={self.min_replay_size} > replay capacity {cap}")
        if self.num_timesteps >= 2**31 - 2**24:
            problems.append("num_timesteps must stay below 2**31 (int32 step counters)")
        if not 0.0 < self.tau <= 1.0:
            problems.append(f"tau must be in (0, 1] (got {self.tau})")
        if self.init_alpha <= 0:
            problems.append(f"init_alpha must be positive (got {self.init_alpha})")
        if self.episode_length is not None and self.episode_length <= 0:
            problems.append(f"episode_length must be positive (got {self.episode_length})")
        for name in ("learning_rate", "alpha_learning_rate", "reward_scaling"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{name} must be a positive number (got {v})")
        if not (math.isfinite(self.discounting) and 0.0 < self.discounting <= 1.0):
            problems.append(f"discounting must be in (0, 1] (got {self.discounting})")
        if not self.hidden_sizes or any(int(h) <= 0 for h in self.hidden_sizes):
            problems.append(f"hidden_sizes must be one or more positive widths (got "
                            f"{tuple(self.hidden_sizes)})")
        if problems:
            raise ValueError("invalid SACConfig: " + "; ".join(problems))


def cpu_preset() -> SACConfig:
    """CI-sized: 16 envs, ~25k steps; about a minute at ~700 cup-env steps/s."""
    return SACConfig(
        num_envs=16, num_timesteps=24_576, batch_size=256, grad_updates_per_step=2,
        min_replay_size=1024, max_replay_size=32_768, hidden_sizes=(128, 128),
        num_evals=4, eval_episodes=16, checkpoint_every=2,
    )


def gpu_preset() -> SACConfig:
    """One H100, ~10 minutes: 1024 envs, replay ratio 8 (8 x 1024 samples per 1024 new).

    Sized so one batched env step and its 8 updates take similar time.
    """
    return SACConfig(
        num_envs=1024, num_timesteps=12_000_000, batch_size=1024, grad_updates_per_step=8,
        learning_rate=3e-4, discounting=0.97, reward_scaling=1.0, min_replay_size=32_768,
        max_replay_size=2_097_152, hidden_sizes=(256, 256, 256), layer_norm=True,
        num_evals=20, eval_episodes=512, checkpoint_every=5,
    )


def tiny_preset() -> SACConfig:
    """Smoke tests: seconds on a CPU."""
    return SACConfig(
        num_envs=4, num_timesteps=512, batch_size=32, grad_updates_per_step=1,
        min_replay_size=64, max_replay_size=1024, hidden_sizes=(16, 16), num_evals=2,
        eval_episodes=4,
    )


PRESETS: dict[str, Callable[[], SACConfig]] = {
    "cpu": cpu_preset, "gpu": gpu_preset, "tiny": tiny_preset,
}


# --------------------------------------------------------------------------------------
# State records
# --------------------------------------------------------------------------------------
@flax.struct.dataclass
class TrainingState:
    """Learner state; replicated across devices."""

    policy_params: PyTree
    policy_opt_state: PyTree
    q_params: PyTree
    target_q_params: PyTree
    q_opt_state: PyTree
    log_alpha: jax.Array
    alpha_opt_state: PyTree
    normalizer: running_statistics.RunningStatisticsState
    env_steps: jax.Array  # int32, transitions collected (all envs)
    grad_steps: jax.Array  # int32, SGD steps applied
    epoch: jax.Array  # int32, epochs completed


@flax.struct.dataclass
class ReplayState:
    """Env-major ring buffer: ``data[t, e]`` is env e's transition at its t-th row."""

    data: jax.Array  # [rows, num_envs, width] float32, sharded on the env axis
    position: jax.Array  # int32, next row to write
    size: jax.Array  # int32, filled rows


@flax.struct.dataclass
class RunState:
    """Everything an epoch carries: the whole state of a run."""

    training: TrainingState
    env_state: Any
    replay: ReplayState
    key: jax.Array


@dataclasses.dataclass(frozen=True)
class EnvMajorReplay:
    """Uniform replay stored per env, so inserts and samples never cross devices.

    brax's ``UniformSamplingQueue`` keeps one flat ``[size, width]`` array; with the
    env batch sharded, its ``dynamic_update_slice`` insert and global random gather
    would move data between devices every step.  Here row ``t`` holds one step of
    every env (``[rows, num_envs, width]``, env axis sharded).  A minibatch is
    stratified over fixed env groups: with ``G = min(num_envs, batch)`` groups of
    ``num_envs / G`` envs, each group contributes ``batch / G`` samples drawn
    uniformly from its own rows.  Every env holds the same number of transitions,
    so each sample is still uniform over the buffer, each device only reads its own
    shard, and the draws do not depend on the number of devices.
    """

    rows: int
    num_envs: int
    width: int
    batch_size: int
    updates: int
    unravel: Callable[[jax.Array], Transition]

    @property
    def groups(self) -> int:
        return min(self.num_envs, self.batch_size)

    def init(self) -> ReplayState:
        return ReplayState(
            data=jnp.zeros((self.rows, self.num_envs, self.width), jnp.float32),
            position=jnp.zeros((), jnp.int32),
            size=jnp.zeros((), jnp.int32),
        )

    def insert(self, state: ReplayState, transitions: Transition) -> ReplayState:
        flat = jax.vmap(lambda t: ravel_pytree(t)[0])(transitions).astype(jnp.float32)
        data = jax.lax.dynamic_update_index_in_dim(state.data, flat, state.position, axis=0)
        return ReplayState(
            data=data,
            position=(state.position + 1) % self.rows,
            size=jnp.minimum(state.size + 1, self.rows),
        )

    def sample(self, state: ReplayState, key: jax.Array) -> Transition:
        """``updates`` minibatches of ``batch_size``: leaves ``[updates, batch, ...]``."""
        g = self.groups
        per_group_envs = self.num_envs // g
        k = self.batch_size // g
        k_t, k_e = jax.random.split(key)
        rows = jax.random.randint(k_t, (g, self.updates, k), 0, jnp.maximum(state.size, 1))
        envs = jax.random.randint(k_e, (g, self.updates, k), 0, per_group_envs)
        grouped = state.data.reshape(self.rows, g, per_group_envs, self.width)
        picked = jax.vmap(lambda d, t, e: d[t, e], in_axes=(1, 0, 0))(grouped, rows, envs)
        flat = jnp.swapaxes(picked, 0, 1).reshape(self.updates, self.batch_size, self.width)
        return jax.vmap(jax.vmap(self.unravel))(flat)


# --------------------------------------------------------------------------------------
# Networks and policy
# --------------------------------------------------------------------------------------
def make_networks(obs_size: int, action_size: int, config: SACConfig) -> sac_networks.SACNetworks:
    """brax SAC networks (tanh-normal policy, twin Q) for ``config``."""
    normalize = (
        running_statistics.normalize if config.normalize_observations else (lambda x, _: x)
    )
    return sac_networks.make_sac_networks(
        obs_size, action_size, preprocess_observations_fn=normalize,
        hidden_layer_sizes=tuple(config.hidden_sizes),
        policy_network_layer_norm=config.layer_norm, q_network_layer_norm=config.layer_norm,
    )


def make_policy_fn(networks: sac_networks.SACNetworks) -> PolicyFn:
    """``policy_fn(params, obs, rng, deterministic) -> action``, params = (normaliser, policy).

    ``deterministic`` must be a Python bool (it picks the program: tanh of the mean
    vs a sample).
    """
    make_policy = sac_networks.make_inference_fn(networks)

    def policy_fn(params: PyTree, obs: jax.Array, rng: jax.Array, deterministic: bool = False):
        return make_policy(params, deterministic=deterministic)(obs, rng)[0]

    return policy_fn


def with_random_switch(policy_fn: PolicyFn) -> PolicyFn:
    """``policy_fn`` taking ``(random, params)``: uniform actions where ``random > 0``.

    The evaluation program is compiled once per run; passing the switch as data lets
    the same program also measure the uniform-random reference policy.
    """

    def fn(params: PyTree, obs: jax.Array, rng: jax.Array, deterministic: bool) -> jax.Array:
        random, inner = params
        k_policy, k_uniform = jax.random.split(rng)
        action = policy_fn(inner, obs, k_policy, deterministic)
        uniform = jax.random.uniform(k_uniform, action.shape, minval=-1.0, maxval=1.0)
        return jnp.where(random > 0, uniform, action)

    return fn


def init_normalizer(obs_size: int) -> running_statistics.RunningStatisticsState:
    """Running obs statistics with every leaf an array (orbax-friendly)."""
    state = running_statistics.init_state(specs.Array((obs_size,), jnp.dtype("float32")))
    return state.replace(std_eps=jnp.zeros((), jnp.float32))


# --------------------------------------------------------------------------------------
# The trainer: compiled functions for one (env, config, mesh)
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Trainer:
    """The jitted functions of a run, built once per (env, config, devices).

    Holding one lets a caller train again with other reward params (e.g. each round
    of RLHF) without recompiling: reward params are an argument of every function.
    ``_compiled`` memoises ahead-of-time compilations per reward-params shape.
    """

    env: Any
    config: SACConfig  # episode_length resolved
    mesh: Mesh
    networks: sac_networks.SACNetworks
    policy_fn: PolicyFn
    steps_per_epoch: int
    init: Callable[[jax.Array, PyTree], RunState]
    epoch: Callable[[RunState, PyTree], tuple[RunState, dict[str, Any]]]
    evaluate: Callable[[PyTree, PyTree, jax.Array], dict[str, Any]]
    state_sharding: Any
    abstract_state: RunState  # shapes, dtypes and shardings of a run's state
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

    @property
    def num_epochs(self) -> int:
        return self.config.num_evals

    @property
    def total_steps(self) -> int:
        return self.config.num_evals * self.steps_per_epoch * self.config.num_envs

    def evaluation(self, params: PyTree, reward_params: PyTree, n_episodes: int, seed: int,
                   random: bool = False) -> ro.EvalResult:
        """`EvalResult` of ``n_episodes`` with the run's compiled eval program (no new
        compilation): the policy ``params`` = (normaliser, policy), or with
        ``random=True`` the uniform-random reference policy."""
        eval_params = (jnp.float32(1.0 if random else 0.0), params)
        fn, _ = self.compiled("evaluate", eval_params, reward_params, jax.random.PRNGKey(0))
        t0 = time.perf_counter()
        merged, _ = ro.run_rollouts(fn, eval_params, reward_params, n_episodes, seed)
        res = ro.summarize(merged, deterministic=self.config.deterministic_eval and not random,
                           seed=seed, episode_length=int(self.config.episode_length))
        return dataclasses.replace(res, wall_s=time.perf_counter() - t0)

    def compiled(self, name: str, *args: Any) -> tuple[Any, float]:
        """AOT-compiled ``name`` for these argument shapes, and seconds spent compiling.

        Arguments may be arrays or ``jax.ShapeDtypeStruct``s (see `precompile`).
        """
        sig = _signature(name, args)
        if sig not in self._compiled:
            t0 = time.perf_counter()
            self._compiled[sig] = getattr(self, name).lower(*args).compile()
            return self._compiled[sig], time.perf_counter() - t0
        return self._compiled[sig], 0.0

    def precompile(self, reward_params: PyTree) -> float:
        """Compile init, epoch and evaluation ahead of time; returns the seconds spent.

        Compiling up front keeps compilation out of every epoch's steps/s.  (Compiling
        the three in threads was tried: on a 2-core CPU it was 4x slower.)
        """
        key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        ts = self.abstract_state.training
        eval_params = (jax.ShapeDtypeStruct((), jnp.float32), (ts.normalizer, ts.policy_params))
        jobs = [("init", (key, reward_params)),
                ("epoch", (self.abstract_state, reward_params)),
                ("evaluate", (eval_params, reward_params, key))]
        return sum(self.compiled(name, *args)[1] for name, args in jobs)


def _signature(name: str, args: Any) -> tuple:
    """Memo key: the program and its arguments' tree structure, shapes and dtypes."""
    def leaf(x: Any) -> tuple:
        if hasattr(x, "shape") and hasattr(x, "dtype"):
            return tuple(x.shape), str(x.dtype)
        return tuple(np.shape(x)), str(jnp.result_type(x))

    return name, jax.tree.structure(args), tuple(leaf(x) for x in jax.tree.leaves(args))


class TooLargeError(ValueError):
    """A config whose arrays cannot fit the devices' memory (refused before compiling)."""


def _available_bytes(device: Any) -> int | None:
    """Memory one device may allocate: its allocator's limit (GPU), else the host's
    available memory (CPU devices share it)."""
    try:
        stats = device.memory_stats() or {}
    except Exception:  # some backends do not implement memory_stats
        stats = {}
    if stats.get("bytes_limit"):
        return int(stats["bytes_limit"])
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError):
        return None


def estimate_memory(env: Any, config: SACConfig) -> dict[str, int]:
    """A lower bound, in bytes, on what a run holds at once: the replay buffer, the
    env batch (twice: a step's input and output) and the evaluation batch.  Networks,
    optimiser state and XLA's temporaries come on top."""
    obs, act = int(env.observation_size), int(env.action_size)
    per_env = sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree.leaves(
        jax.eval_shape(env.reset, jax.random.PRNGKey(0))))
    rows = config.max_replay_size // max(config.num_envs, 1)
    out = {"replay": rows * config.num_envs * (2 * obs + act + 4) * 4,
           "env_states": 2 * config.num_envs * per_env,
           "eval_states": config.eval_episodes * per_env}
    out["total"] = sum(out.values())
    return out


def check_memory(env: Any, config: SACConfig, devices: Any = None) -> None:
    """Refuse (`TooLargeError`, with the estimate) a run whose arrays alone exceed the
    memory there is: otherwise it compiles for minutes and dies in an allocator."""
    devices = list(jax.devices() if devices is None else devices)
    est = estimate_memory(env, config)
    on_host = devices[0].platform == "cpu"
    need = est["total"] if on_host else est["total"] / len(devices)
    have = _available_bytes(devices[0])
    if have is not None and need > have:
        gib = 2.0**30
        where = "the host" if on_host else f"each of {len(devices)} {devices[0].device_kind}"
        raise TooLargeError(
            f"this run needs at least {need / gib:.1f} GiB (replay {est['replay'] / gib:.1f}, "
            f"env states {est['env_states'] / gib:.1f}, eval {est['eval_states'] / gib:.1f}) "
            f"where {where} has {have / gib:.1f} GiB free: lower num_envs, max_replay_size "
            "or eval_episodes")


def make_trainer(env: Any, config: SACConfig, devices: Any = None) -> Trainer:
    """Build the jitted init/epoch/eval functions of SAC on ``env``.

    ``env`` is any unbatched brax ``Env``; it is wrapped here with brax's training
    wrappers (vmap, episode length, auto-reset).
    """
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("data",))
    config = dataclasses.replace(
        config, episode_length=ro.resolve_episode_length(env, config.episode_length)
    )
    config.validate(len(devices))
    check_memory(env, config, devices)
    obs_size, act_size = env.observation_size, env.action_size
    if not isinstance(obs_size, int):
        raise NotImplementedError("SAC here needs a flat observation vector")
    E, T = config.num_envs, config.episode_length
    steps_per_epoch = _steps_per_epoch(config)

    networks = make_networks(obs_size, act_size, config)
    policy_fn = make_policy_fn(networks)
    make_policy = sac_networks.make_inference_fn(networks)
    policy_opt = optax.adam(config.learning_rate)
    q_opt = optax.adam(config.learning_rate)
    alpha_opt = optax.adam(config.alpha_learning_rate)
    alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
        networks, reward_scaling=config.reward_scaling, discounting=config.discounting,
        action_size=act_size,
    )
    alpha_update = gradients.gradient_update_fn(alpha_loss, alpha_opt, pmap_axis_name=None)
    critic_update = gradients.gradient_update_fn(critic_loss, q_opt, pmap_axis_name=None)
    actor_update = gradients.gradient_update_fn(actor_loss, policy_opt, pmap_axis_name=None)

    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    dummy = Transition(
        observation=zeros_obs, action=jnp.zeros((act_size,), jnp.float32),
        reward=jnp.zeros((), jnp.float32), discount=jnp.zeros((), jnp.float32),
        next_observation=zeros_obs,
        extras={"state_extras": {"truncation": jnp.zeros((), jnp.float32)}, "policy_extras": {}},
    )
    flat_dummy, unravel = ravel_pytree(dummy)
    replay = EnvMajorReplay(
        rows=config.max_replay_size // E, num_envs=E, width=int(flat_dummy.shape[0]),
        batch_size=config.batch_size, updates=config.grad_updates_per_step, unravel=unravel,
    )

    replicated = NamedSharding(mesh, P())
    batch_sh = NamedSharding(mesh, P("data"))
    minibatch_sh = NamedSharding(mesh, P(None, "data"))

    def wrapped_env(reward_params: PyTree) -> Any:
        return brax_wrappers.wrap(ro.bind_reward_params(env, reward_params), episode_length=T)

    def shard_envs(tree: PyTree) -> PyTree:
        return jax.tree.map(
            lambda x: jax.lax.with_sharding_constraint(x, batch_sh)
            if x.ndim and x.shape[0] == E else x, tree)

    # ---- init --------------------------------------------------------------------
    def init(key: jax.Array, reward_params: PyTree) -> RunState:
        key, k_pol, k_q, k_env = jax.random.split(key, 4)
        policy_params = networks.policy_network.init(k_pol)
        q_params = networks.q_network.init(k_q)
        log_alpha = jnp.log(jnp.asarray(config.init_alpha, jnp.float32))
        zero = jnp.zeros((), jnp.int32)
        training = TrainingState(
            policy_params=policy_params, policy_opt_state=policy_opt.init(policy_params),
            q_params=q_params, target_q_params=q_params, q_opt_state=q_opt.init(q_params),
            log_alpha=log_alpha, alpha_opt_state=alpha_opt.init(log_alpha),
            normalizer=init_normalizer(obs_size), env_steps=zero, grad_steps=zero, epoch=zero,
        )
        env_state = shard_envs(wrapped_env(reward_params).reset(jax.random.split(k_env, E)))
        return RunState(training=training, env_state=env_state, replay=replay.init(), key=key)

    # ---- one SGD step (brax's, with pmap_axis_name=None: XLA does the all-reduce) --
    def sgd_step(carry: tuple[TrainingState, jax.Array], batch: Transition):
        ts, key = carry
        key, k_alpha, k_critic, k_actor = jax.random.split(key, 4)
        a_loss, log_alpha, alpha_state = alpha_update(
            ts.log_alpha, ts.policy_params, ts.normalizer, batch, k_alpha,
            optimizer_state=ts.alpha_opt_state)
        alpha = jnp.exp(ts.log_alpha)
        c_loss, q_params, q_state = critic_update(
            ts.q_params, ts.policy_params, ts.normalizer, ts.target_q_params, alpha, batch,
            k_critic, optimizer_state=ts.q_opt_state)
        p_loss, policy_params, policy_state = actor_update(
            ts.policy_params, ts.normalizer, ts.q_params, alpha, batch, k_actor,
            optimizer_state=ts.policy_opt_state)
        target = jax.tree.map(lambda t, q: t * (1 - config.tau) + q * config.tau,
                              ts.target_q_params, q_params)
        ts = ts.replace(
            policy_params=policy_params, policy_opt_state=policy_state, q_params=q_params,
            target_q_params=target, q_opt_state=q_state, log_alpha=log_alpha,
            alpha_opt_state=alpha_state, grad_steps=ts.grad_steps + 1)
        losses = {"critic_loss": c_loss, "actor_loss": p_loss, "alpha_loss": a_loss,
                  "alpha": jnp.exp(log_alpha)}
        return (ts, key), losses

    # ---- one training step: env step, insert, SGD -----------------------------------
    def train_step(env: Any, state: RunState, _: Any) -> tuple[RunState, dict[str, Any]]:
        ts = state.training
        key, k_act, k_sample, k_sgd = jax.random.split(state.key, 4)
        policy = make_policy((ts.normalizer, ts.policy_params), deterministic=False)
        env_state, tr = acting.actor_step(env, state.env_state, policy, k_act,
                                          extra_fields=("truncation",))
        env_state = shard_envs(env_state)
        tr = tr._replace(reward=tr.reward.astype(jnp.float32),
                         discount=tr.discount.astype(jnp.float32))
        normalizer = ts.normalizer
        if config.normalize_observations:
            normalizer = running_statistics.update(normalizer, tr.observation)
        buf = replay.insert(state.replay, tr)
        ts = ts.replace(normalizer=normalizer, env_steps=ts.env_steps + E)

        # No SGD until the buffer is warm. A lax.cond, not a where over the whole
        # learner state: the where kept the old state alive across the SGD scan, about
        # 160 extra copies and selects every step (3% of the GPU preset's throughput
        # on an H100), and computed the cold steps' updates only to drop them.
        warm = buf.size * E >= config.min_replay_size

        def run_sgd(ts: TrainingState) -> tuple[TrainingState, dict[str, jax.Array]]:
            batch = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, minibatch_sh),
                                 replay.sample(buf, k_sample))
            (ts, _), losses = jax.lax.scan(sgd_step, (ts, k_sgd), batch)
            return ts, losses

        def skip_sgd(ts: TrainingState) -> tuple[TrainingState, dict[str, jax.Array]]:
            shapes = jax.eval_shape(run_sgd, ts)[1]
            return ts, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        ts, losses = jax.lax.cond(warm, run_sgd, skip_sgd, ts)

        done = env_state.done.astype(jnp.float32)
        step_m: dict[str, Any] = {
            "train/reward": jnp.mean(tr.reward),
            **{f"train/{k}": jnp.mean(v.astype(jnp.float32))
               for k, v in env_state.metrics.items()},
            "episodes": jnp.sum(done),
            "episode_return_sum": jnp.sum(done * env_state.info["episode_metrics"]["sum_reward"]),
            **{f"final_sum/{k}": jnp.sum(done * v.astype(jnp.float32))
               for k, v in env_state.metrics.items()},
            "warm": warm.astype(jnp.float32),
            **{k: jnp.mean(v) for k, v in losses.items()},
        }
        bad = {k: jnp.any(~jnp.isfinite(v)) & warm for k, v in losses.items() if k != "alpha"}
        bad["reward"] = jnp.any(~jnp.isfinite(tr.reward))
        bad["observation"] = jnp.any(~jnp.isfinite(tr.next_observation))
        step_m["bad"] = bad
        return RunState(training=ts, env_state=env_state, replay=buf, key=key), step_m

    # ---- one epoch -------------------------------------------------------------------
    def epoch(state: RunState, reward_params: PyTree) -> tuple[RunState, dict[str, Any]]:
        env_ = wrapped_env(reward_params)
        state, m = jax.lax.scan(lambda s, x: train_step(env_, s, x), state, None,
                                length=steps_per_epoch)
        warm = m.pop("warm")
        bad = m.pop("bad")
        out: dict[str, Any] = {}
        n_warm = jnp.sum(warm)
        for k in ("critic_loss", "actor_loss", "alpha_loss", "alpha"):
            v = m.pop(k)
            out[k] = jnp.where(n_warm > 0, jnp.sum(jnp.where(warm > 0, v, 0.0)) /
                               jnp.maximum(n_warm, 1), jnp.nan)
        for k, v in m.items():
            out[k] = jnp.sum(v) if k == "episodes" or k.startswith(("final_sum/", "episode_"))\
                else jnp.mean(v)
        steps = jnp.arange(steps_per_epoch)
        out["first_bad"] = {k: jnp.where(jnp.any(b), jnp.min(jnp.where(b, steps, steps_per_epoch)),
                                         -1) for k, b in bad.items()}
        ts = state.training
        out["params_finite"] = jnp.all(jnp.stack([
            jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(
                (ts.policy_params, ts.q_params, ts.target_q_params, ts.log_alpha))]))
        out["warm_steps"] = n_warm
        out["buffer_size"] = state.replay.size * E
        state = state.replace(training=ts.replace(epoch=ts.epoch + 1))
        return state, out

    # ---- shardings ---------------------------------------------------------------------
    abstract = jax.eval_shape(init, jax.random.PRNGKey(0), ro.reward_params_of(env))

    def leaf_sharding(x: Any) -> NamedSharding:
        return batch_sh if x.ndim and x.shape[0] == E else replicated

    state_sharding = RunState(
        training=jax.tree.map(lambda _: replicated, abstract.training),
        env_state=jax.tree.map(leaf_sharding, abstract.env_state),
        replay=ReplayState(data=NamedSharding(mesh, P(None, "data")), position=replicated,
                           size=replicated),
        key=replicated,
    )
    rollout = ro.make_rollout(env, with_random_switch(policy_fn), config.eval_episodes, T,
                              config.deterministic_eval, mesh=mesh)
    return Trainer(
        env=env, config=config, mesh=mesh, networks=networks, policy_fn=policy_fn,
        steps_per_epoch=steps_per_epoch,
        init=jax.jit(init, in_shardings=(replicated, replicated), out_shardings=state_sharding),
        epoch=jax.jit(epoch, in_shardings=(state_sharding, replicated),
                      out_shardings=(state_sharding, replicated), donate_argnums=(0,)),
        evaluate=jax.jit(rollout, in_shardings=(replicated, replicated, replicated),
                         out_shardings=replicated),
        state_sharding=state_sharding,
        abstract_state=jax.tree.map(
            lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
            abstract, state_sharding),
    )


# --------------------------------------------------------------------------------------
# Training driver (host loop over epochs)
# --------------------------------------------------------------------------------------
class NonFiniteError(FloatingPointError):
    """A loss (or collected reward/observation) became NaN/inf; training stopped."""


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What `train` returns; ``params`` = (normaliser, policy params) for ``policy_fn``."""

    policy_fn: PolicyFn
    params: PyTree
    config: SACConfig
    env_steps: int
    metrics: dict[str, Any]
    history: list[dict[str, Any]]
    run_dir: Path | None
    state: RunState | None = dataclasses.field(default=None, repr=False)


def policy_params(state: RunState) -> tuple[Any, Any]:
    """(normaliser, policy params): what ``policy_fn`` and checkpoints' 'policy' hold."""
    return state.training.normalizer, state.training.policy_params


def _nonempty(tree: PyTree) -> list[Any]:
    """Leaves with data: orbax refuses zero-size arrays (MJX Data has some)."""
    return [x for x in jax.tree.leaves(tree) if x.size]


def _fill_nonempty(template: PyTree, saved: list[Any]) -> PyTree:
    """Inverse of `_nonempty`: saved leaves back into ``template``'s structure."""
    it = iter(saved)
    leaves = [next(it) if x.size else x for x in jax.tree.leaves(template)]
    return jax.tree.unflatten(jax.tree.structure(template), leaves)


def _checkpoint_items(state: RunState, with_replay: bool) -> dict[str, Any]:
    items = {
        "policy": {"normalizer": state.training.normalizer,
                   "policy_params": state.training.policy_params},
        "train": {"training": _nonempty(state.training), "key": state.key},
    }
    if with_replay:
        items["rollout"] = {"env_state": _nonempty(state.env_state),
                            "replay": _nonempty(state.replay)}
    return items


def _restore_state(ckpts: rd.Checkpoints, state: RunState, with_replay: bool) -> RunState:
    """The run's newest intact checkpoint.  An unreadable newer one is set aside and
    named (single process only: processes sharing a run directory must not each move
    files, so there a bad checkpoint is an error naming it)."""
    items = _checkpoint_items(state, with_replay)
    if jax.process_count() == 1:
        _, restored = ckpts.restore_newest_intact(
            items, log=lambda m: print(f"[sac] {m}", file=sys.stderr, flush=True))
    else:
        restored = ckpts.restore(None, items)
    out = state.replace(training=_fill_nonempty(state.training, restored["train"]["training"]),
                        key=restored["train"]["key"])
    if with_replay:
        out = out.replace(
            env_state=_fill_nonempty(state.env_state, restored["rollout"]["env_state"]),
            replay=_fill_nonempty(state.replay, restored["rollout"]["replay"]))
    return out


# Fields that change how long a run is, not what its compiled programs compute.
_SCHEDULE_FIELDS = ("num_timesteps", "num_evals", "seed", "checkpoint_every",
                    "keep_checkpoints", "checkpoint_replay")


def _steps_per_epoch(config: SACConfig) -> int:
    """Env steps per epoch: the run's steps over its evaluations, rounded up."""
    return -(-config.num_timesteps // (config.num_evals * config.num_envs))


def _reschedule(trainer: Trainer, env: Any, config: SACConfig) -> Trainer:
    """The same compiled trainer for a run of another length, where that is sound.

    A run that differs only in `_SCHEDULE_FIELDS` and has the same ``steps_per_epoch``
    runs the very same programs (e.g. a 3.5M-step baseline and 2M-step RLHF runs of
    489 steps an epoch), so it shares the trainer's compilations.
    """
    resolved = dataclasses.replace(
        config, episode_length=ro.resolve_episode_length(env, config.episode_length))
    if resolved == trainer.config:
        return trainer
    same_programs = dataclasses.replace(
        resolved, **{f: getattr(trainer.config, f) for f in _SCHEDULE_FIELDS})
    if same_programs == trainer.config and _steps_per_epoch(resolved) == trainer.steps_per_epoch:
        resolved.validate(trainer.mesh.devices.size)  # as make_trainer would
        return dataclasses.replace(trainer, config=resolved)
    return trainer  # _check_trainer_fits names what differs


def _check_trainer_fits(trainer: Trainer, env: Any, config: SACConfig) -> None:
    """A reused trainer must have been built for this env class/config and SAC config.

    Its compiled programs close over its own env (rebinding only reward params), so a
    different env config or reward function class would silently train the wrong task.
    """
    resolved = dataclasses.replace(
        config, episode_length=ro.resolve_episode_length(env, config.episode_length))
    problems = []
    if resolved != trainer.config:
        diffs = rd.config_differences({"sac": dataclasses.asdict(trainer.config)},
                                      {"sac": dataclasses.asdict(resolved)}, ["sac"])
        problems.append("config differs: " + "; ".join(diffs))
    if type(env) is not type(trainer.env):
        problems.append(f"env is a {type(env).__name__}, trainer's a {type(trainer.env).__name__}")
    elif getattr(env, "config", None) != getattr(trainer.env, "config", None):
        problems.append("env config differs")
    if type(getattr(env, "reward_fn", None)) is not type(getattr(trainer.env, "reward_fn", None)):
        problems.append("reward function class differs")
    if problems:
        raise ValueError("the trainer was built for another setup: " + "; ".join(problems))


_NETWORK_FIELDS = ("hidden_sizes", "layer_norm", "normalize_observations")


def check_source_run(source: Path, cfg: SACConfig, env: Any) -> None:
    """Refuse, before anything runs, a run to start from that has no checkpoint or
    whose networks do not fit (a fine-tune's source, checked by its callers up front)."""
    _check_init_from(source, cfg, env)
    ckpts = rd.Checkpoints(source, read_only=True)
    try:
        if ckpts.latest_step() is None:
            raise rd.RunDirError(f"cannot initialise from {source}: it has no checkpoint")
    finally:
        ckpts.close()


def _check_init_from(source: Path, cfg: SACConfig, env: Any) -> None:
    """Refuse (before compiling anything) a source run whose networks do not fit."""
    desc = rd.read_config(source)
    problems = [f"{k}: {source} has {desc.get(k)}, this env {getattr(env, k)}"
                for k in ("observation_size", "action_size") if desc.get(k) != getattr(env, k)]
    theirs = desc.get("sac", {})
    for f in _NETWORK_FIELDS:
        mine = getattr(cfg, f)
        other = tuple(theirs.get(f, ())) if isinstance(mine, tuple) else theirs.get(f)
        if other != mine:
            problems.append(f"sac.{f}: {source} has {theirs.get(f)!r}, this run {mine!r}")
    if problems:
        raise rd.RunDirError(f"cannot initialise from {source}: " + "; ".join(problems))


def _init_from_run(state: RunState, source: Path) -> RunState:
    """``state`` with the learner parameters of another run's latest checkpoint."""
    ckpts = rd.Checkpoints(source, read_only=True)
    try:
        restored = ckpts.restore(None, {"train": {"training": _nonempty(state.training),
                                                  "key": state.key}})["train"]
    finally:
        ckpts.close()
    old = _fill_nonempty(state.training, restored["training"])
    training = state.training.replace(
        policy_params=old.policy_params, q_params=old.q_params,
        target_q_params=old.target_q_params, log_alpha=old.log_alpha, normalizer=old.normalizer)
    return state.replace(training=training)


def _run_description(env: Any, config: SACConfig, extra: Mapping[str, Any] | None) -> dict:
    return {"format_version": rd.FORMAT_VERSION, "sac": dataclasses.asdict(config),
            **rd.env_description(env), "extra": dict(extra or {})}


_RESUME_KEYS = ("sac", "env", "env_type", "env_config_type", "observation_size", "action_size")


def _eval_record(trainer: Trainer, state: RunState, reward_params: PyTree, epoch: int) -> dict:
    cfg = trainer.config
    res = trainer.evaluation(policy_params(state), reward_params, cfg.eval_episodes,
                             seed=cfg.seed * 100_003 + 7919 * (epoch + 1))
    rec = {"eval/return": res.mean_return, "eval/success": res.success_rate,
           "eval/success_lo": res.success_ci95[0], "eval/success_hi": res.success_ci95[1],
           "eval/episodes": res.n_episodes}
    rec.update({f"eval/{k}": v for k, v in res.reward_terms.items()})
    rec.update({f"eval/final/{k}": v for k, v in res.final_metrics.items()})
    return rec


def _epoch_record(m: Mapping[str, Any]) -> dict[str, Any]:
    """Host-side: turn the epoch's reduced arrays into named metrics."""
    rec: dict[str, Any] = {}
    n_ep = float(m["episodes"])
    for k, v in m.items():
        if k in ("first_bad", "params_finite", "episodes", "episode_return_sum"):
            continue
        if k.startswith("final_sum/"):
            rec[f"train/final/{k[len('final_sum/'):]}"] = float(v) / n_ep if n_ep else None
        elif k in ("critic_loss", "actor_loss", "alpha_loss"):
            rec[f"loss/{k[:-5]}"] = float(v)
        else:
            rec[k] = float(v)
    rec["train/episodes"] = n_ep
    rec["train/episode_return"] = float(m["episode_return_sum"]) / n_ep if n_ep else None
    return rec


def _nonfinite_message(m: Mapping[str, Any], epoch: int, start_step: int, trainer: Trainer,
                       last_ckpt: int | None, run_dir: Path | None) -> str | None:
    firsts = {k: int(v) for k, v in m["first_bad"].items() if int(v) >= 0}
    if not firsts and bool(m["params_finite"]):
        return None
    E = trainer.config.num_envs
    parts = [
        f"{k} non-finite first at env step {start_step + (i + 1) * E:,} "
        f"(training step {i + 1}/{trainer.steps_per_epoch} of epoch {epoch + 1})"
        for k, i in sorted(firsts.items(), key=lambda kv: kv[1])
    ]
    if not bool(m["params_finite"]):
        parts.append(f"parameters non-finite at the end of epoch {epoch + 1}")
    where = (f"last good checkpoint (step {last_ckpt:,}) kept in {run_dir / rd.CHECKPOINT_DIR}"
             if run_dir is not None and last_ckpt is not None else "no checkpoint was written")
    hint = ""
    if "reward" in firsts or "observation" in firsts:
        hint = " The env produced non-finite rewards/observations: check the env or reward model."
    return "training stopped: " + "; ".join(parts) + f". The {where}; nothing was saved after it." \
        + hint


def train(
    env: Any,
    config: SACConfig,
    run_dir: str | Path | None = None,
    *,
    resume: bool = False,
    trainer: Trainer | None = None,
    progress_fn: Callable[[int, dict[str, Any]], None] | None = None,
    extra_config: Mapping[str, Any] | None = None,
    verbose: bool = True,
    init_from: str | Path | None = None,
) -> TrainResult:
    """Train SAC on ``env`` (its current reward params) and return the policy.

    With ``run_dir`` the run writes config.json, metrics.jsonl, reward_curve.png and
    checkpoints there.  ``resume=True`` continues from the latest checkpoint after
    checking the config matches (`rd.ConfigMismatchError` names the differences); a
    run killed before its first checkpoint starts over.  ``trainer`` reuses compiled
    functions across calls (same env class and config; new reward params are fine).
    ``init_from`` (another run directory) starts a new run from that run's policy,
    Q functions, alpha and normaliser (fresh optimisers, counters and replay): the
    fine-tuning used by RLHF.  ``progress_fn(step, record)`` is called after every
    epoch (and may raise to stop).  A non-finite loss raises `NonFiniteError` before
    anything is saved for that epoch.
    """
    t_start = time.perf_counter()
    trainer = make_trainer(env, config) if trainer is None else _reschedule(
        trainer, env, config)
    cfg = trainer.config
    _check_trainer_fits(trainer, env, config)
    if init_from is not None and not resume:
        _check_init_from(Path(init_from), cfg, env)
    reward_params = ro.reward_params_of(env)
    run_path = Path(run_dir) if run_dir is not None else None
    # Multi-process (train/distributed.py): every process runs this loop on one shared
    # run directory; all take part in checkpoint saves, process 0 alone writes files.
    primary = dist.is_primary()
    log_path = run_path if primary else None
    verbose = verbose and primary
    description = _run_description(env, cfg, extra_config)
    digest = hashlib.sha256(json.dumps(description, sort_keys=True, default=str).encode())
    dist.agree(f"run_dir={run_path and run_path.absolute()} resume={resume} "
               f"config={digest.hexdigest()[:12]}", "the run (directory, resume, config hash)")
    ckpts: rd.Checkpoints | None = None
    if run_path is not None:
        if resume:
            rd.check_resume_config(run_path, description, _RESUME_KEYS)
            if primary:
                rd.remove_stale_temps(run_path)
        elif dist.any_process((run_path / rd.CONFIG_FILE).exists()):  # before anyone writes
            raise rd.RunDirError(f"{run_path} already holds a run; resume it or pick a new dir")
        elif primary:
            run_path.mkdir(parents=True, exist_ok=True)
            io.write_json(run_path / rd.CONFIG_FILE, description)
        ckpts = rd.Checkpoints(run_path, max_to_keep=cfg.keep_checkpoints)
    elif resume:
        raise ValueError("resume=True needs a run_dir")

    # From here on orbax holds threads: every exit (NaN, a kill via progress_fn, a failed
    # restore or compile) closes them.
    try:
        compile_s = trainer.precompile(reward_params)
        init_fn, _ = trainer.compiled("init", jax.random.PRNGKey(cfg.seed), reward_params)
        state = init_fn(jax.random.PRNGKey(cfg.seed), reward_params)
        history: list[dict[str, Any]] = []
        wall_offset = 0.0
        last_ckpt: int | None = None
        if resume:
            assert ckpts is not None and run_path is not None
            last_ckpt = ckpts.latest_step()
            if last_ckpt is None:  # killed before its first checkpoint: start over
                if primary:
                    rd.truncate_metrics(run_path, -1)
                resume = False
                if init_from is not None:  # a fine-tune starts over from its source again
                    _check_init_from(Path(init_from), cfg, env)
                if verbose:
                    print(f"[sac] {run_path} has no checkpoint yet; starting it over", flush=True)
        if init_from is not None and not resume:
            state = _init_from_run(state, Path(init_from))
        if resume:
            assert ckpts is not None and run_path is not None
            state = _restore_state(ckpts, state, cfg.checkpoint_replay)
            last_ckpt = ckpts.latest_step()
            steps = int(state.training.env_steps)
            history = rd.truncate_metrics(run_path, steps) if primary else [
                r for r in rd.read_metrics(run_path) if r.get("step", 0) <= steps]
            wall_offset = max((r.get("walltime", 0.0) for r in history), default=0.0)
            if verbose:
                print(f"[sac] resumed {run_path} at step {int(state.training.env_steps):,} "
                      f"(epoch {int(state.training.epoch)})", flush=True)

        epoch_fn, _ = trainer.compiled("epoch", state, reward_params)
        start_epoch = int(state.training.epoch)
        if start_epoch == 0 and not resume:
            rec = {"step": 0, "epoch": 0, **_eval_record(trainer, state, reward_params, 0)}
            rec["walltime"] = time.perf_counter() - t_start
            rec["time/compile_s"] = compile_s
            history.append(rec)
            if log_path is not None:
                rd.append_metrics(log_path, rec)

        total = trainer.total_steps
        loop_start = time.perf_counter()
        epochs_done = 0
        record: dict[str, Any] = history[-1] if history else {}
        for epoch in range(start_epoch, trainer.num_epochs):
            start_step = int(state.training.env_steps)
            t0 = time.perf_counter()
            state, m = epoch_fn(state, reward_params)
            m = jax.device_get(m)
            epoch_s = time.perf_counter() - t0
            msg = _nonfinite_message(m, epoch, start_step, trainer, last_ckpt, run_path)
            if msg is not None:
                if log_path is not None:
                    rd.append_metrics(log_path, {"event": "non_finite", "step": start_step,
                                                 "epoch": epoch + 1, "message": msg})
                raise NonFiniteError(msg)
            step = int(state.training.env_steps)
            record = {"step": step, "epoch": epoch + 1, **_epoch_record(m),
                      "train/sps": (step - start_step) / epoch_s, "time/epoch_s": epoch_s,
                      "grad_steps": int(state.training.grad_steps)}
            t_eval = time.perf_counter()
            record.update(_eval_record(trainer, state, reward_params, epoch + 1))
            record["time/eval_s"] = time.perf_counter() - t_eval
            save = run_path is not None and ckpts is not None and (
                (epoch + 1) % cfg.checkpoint_every == 0 or epoch + 1 == trainer.num_epochs)
            if save:
                record["checkpoint"] = step
            record["walltime"] = wall_offset + time.perf_counter() - t_start
            history.append(record)
            # The record is written before its checkpoint: a kill between the two leaves
            # a record past the last checkpoint, which a resume drops and writes again;
            # the other order lost the epoch's record for good.
            if log_path is not None:
                rd.append_metrics(log_path, record)
            if save:
                ckpts.save(step, _checkpoint_items(state, cfg.checkpoint_replay))
                last_ckpt = step
            if log_path is not None:
                rd.plot_curves(log_path, history)
            epochs_done += 1
            if verbose:
                eta = (time.perf_counter() - loop_start) / epochs_done * (
                    trainer.num_epochs - epoch - 1)
                print(rd.progress_line(step, total, record["train/sps"], record["walltime"], eta,
                                       record.get("eval/return"), record.get("eval/success")),
                      flush=True)
            if progress_fn is not None:
                progress_fn(step, record)
    finally:
        if ckpts is not None:
            ckpts.close()
    return TrainResult(
        policy_fn=trainer.policy_fn, params=policy_params(state), config=cfg,
        env_steps=int(state.training.env_steps), metrics=record, history=history,
        run_dir=run_path, state=state,
    )


# --------------------------------------------------------------------------------------
# Loading a trained policy
# --------------------------------------------------------------------------------------
def load_policy(run_dir: str | Path, step: int | None = None) -> tuple[PolicyFn, PyTree, SACConfig]:
    """``(policy_fn, params, config)`` from a run directory's latest (or given) checkpoint.

    Raises `train.run_dir.RunDirError` / `CheckpointError` naming the path when the
    directory, its config or its checkpoint is missing or unreadable.
    """
    desc = rd.read_config(run_dir)
    try:
        config = rd.dataclass_from_dict(SACConfig, desc["sac"])
        obs_size, act_size = int(desc["observation_size"]), int(desc["action_size"])
    except (KeyError, TypeError, ValueError) as e:
        raise rd.RunDirError(f"{Path(run_dir) / rd.CONFIG_FILE} is not a SAC run config: {e}") \
            from None
    networks = make_networks(obs_size, act_size, config)
    target = {"normalizer": init_normalizer(obs_size),
              "policy_params": networks.policy_network.init(jax.random.PRNGKey(0))}
    try:
        ckpts = rd.Checkpoints(run_dir, read_only=True)
    except rd.CheckpointError:
        raise
    except Exception as e:
        raise rd.CheckpointError(f"cannot open checkpoints of {run_dir}: {e}") from e
    try:
        restored = ckpts.restore(step, {"policy": target})["policy"]
    finally:
        ckpts.close()
    params = (restored["normalizer"], restored["policy_params"])
    finite = all(bool(np.all(np.isfinite(np.asarray(x)))) for x in jax.tree.leaves(params)
                 if np.issubdtype(np.asarray(x).dtype, np.floating))
    if not finite:
        raise rd.CheckpointError(f"checkpoint in {ckpts.path} holds non-finite policy params")
    return make_policy_fn(networks), params, config


__all__ = [
    "SACConfig", "PRESETS", "TrainingState", "ReplayState", "RunState", "EnvMajorReplay",
    "Trainer", "TrainResult", "NonFiniteError", "make_trainer", "make_networks",
    "make_policy_fn", "with_random_switch", "train", "load_policy", "policy_params",
]
