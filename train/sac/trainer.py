"""The trainer: the jitted init/epoch/eval programs of one (env, config, mesh), the
state they carry, the memory check made before compiling them, and the reuse of a
trainer for a run of another length.
"""

from __future__ import annotations

import dataclasses
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax
import jax
import jax.numpy as jnp
import numpy as np
import optax
from brax.envs.wrappers import training as brax_wrappers
from brax.training import gradients
from brax.training.acme import running_statistics
from brax.training.agents.sac import networks as sac_networks
from jax.flatten_util import ravel_pytree
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from mjx_stretch import rollout as ro
from train import run_dir as rd
from train.sac import losses as sac_losses
from train.sac.config import _SCHEDULE_FIELDS, SACConfig
from train.sac.networks import (
    PolicyFn,
    PyTree,
    init_normalizer,
    make_networks,
    make_policy_fn,
    with_random_switch,
)
from train.sac.replay import GUIDE_ACTION, GUIDED, EnvMajorReplay, ReplayState, Transition

# The least observation spread the pretraining's normaliser divides by.
PRETRAIN_STD_FLOOR = 0.01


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
class RunState:
    """Everything an epoch carries: the whole state of a run."""

    training: TrainingState
    env_state: Any
    replay: ReplayState
    key: jax.Array
    # [num_envs] int32: steps of each env's episode the guide still drives (all 0
    # without guided exploration; see SACConfig.guide_fraction).
    guide: jax.Array
    # (obs [N, D], labels [N, A]): the pretraining's labelled states, which the clone
    # term keeps sampling beside SAC's loss (Nair et al.'s demonstration buffer: fitted
    # on the replay alone, the clone forgets them); one zero row without pretraining.
    demos: tuple[jax.Array, jax.Array]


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
    # (state, reward_params) -> state with every stored reward recomputed; None unless
    # make_trainer was given a relabel function (see `EnvMajorReplay.relabel`).
    relabel: Callable[[RunState, PyTree], RunState] | None = None
    replay: EnvMajorReplay | None = None  # the buffer's layout (to read stored transitions)
    # (state, reward_params) -> (state, metrics): the offline clone of the guide a fresh
    # run starts with (`SACConfig.pretrain_updates`); None when the config has none.
    pretrain: Callable[[RunState, PyTree], tuple[RunState, dict[str, Any]]] | None = None
    _compiled: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)
    # Seconds each program (by name) spent tracing and lowering in Python, the part of
    # compiling that a persistent cache does not skip.
    lower_times: dict = dataclasses.field(default_factory=dict, repr=False, compare=False)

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
            lowered = getattr(self, name).lower(*args)
            t1 = time.perf_counter()
            self._compiled[sig] = lowered.compile()
            self.lower_times[name] = self.lower_times.get(name, 0.0) + t1 - t0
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


def estimate_memory(env: Any, config: SACConfig,
                    replay_extras: tuple[str, ...] = ()) -> dict[str, int]:
    """A lower bound, in bytes, on what a run holds at once: the replay buffer (with
    the ``replay_extras`` info fields each transition keeps), the env batch (twice: a
    step's input and output) and the evaluation batch.  Networks, optimiser state and
    XLA's temporaries come on top."""
    obs, act = int(env.observation_size), int(env.action_size)
    reset = jax.eval_shape(env.reset, jax.random.PRNGKey(0))
    # On Warp some fields (the contact buffer) are one per batch, not one per env.
    impl = getattr(getattr(env, "config", None), "impl", "jax")
    per_env = shared = 0
    for x, axis in zip(jax.tree.leaves(reset), ro.batch_axes(reset, impl), strict=True):
        nbytes = int(np.prod(x.shape)) * x.dtype.itemsize
        if axis is None:
            shared += nbytes
        else:
            per_env += nbytes
    extra = sum(int(np.prod(x.shape)) for k in replay_extras
                for x in jax.tree.leaves(reset.info[k]))
    rows = config.max_replay_size // max(config.num_envs, 1)
    out = {"replay": rows * config.num_envs * (2 * obs + act + 4 + extra) * 4,
           "env_states": 2 * (config.num_envs * per_env + shared),
           "eval_states": config.eval_episodes * per_env + shared}
    out["total"] = sum(out.values())
    return out


def check_memory(env: Any, config: SACConfig, devices: Any = None,
                 replay_extras: tuple[str, ...] = ()) -> None:
    """Refuse (`TooLargeError`, with the estimate) a run whose arrays alone exceed the
    memory there is: otherwise it compiles for minutes and dies in an allocator."""
    devices = list(jax.devices() if devices is None else devices)
    est = estimate_memory(env, config, replay_extras)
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


def make_trainer(env: Any, config: SACConfig, devices: Any = None, *,
                 replay_extras: tuple[str, ...] = (),
                 relabel_fn: Callable[[PyTree, Any], jax.Array] | None = None,
                 guide: Callable[[Any], jax.Array] | None = None) -> Trainer:
    """Build the jitted init/epoch/eval functions of SAC on ``env``.

    ``env`` is any unbatched brax ``Env``; it is wrapped here with brax's training
    wrappers (vmap, episode length, auto-reset).  ``replay_extras`` names fields of
    the env state's ``info`` that every stored transition keeps (under
    ``extras['state_extras']``); with ``relabel_fn(reward_params, extras) -> reward``
    (one transition's) the trainer gets a ``relabel`` program that recomputes every
    stored reward, so a changed reward applies to the old experience too.
    ``guide(state) -> action`` (one env's state, deterministic) drives the first steps
    of a share of training episodes when ``config.guide_fraction > 0``, and labels
    every stored state when ``config.bc_relabel``.
    """
    devices = list(jax.devices() if devices is None else devices)
    mesh = Mesh(np.array(devices), ("data",))
    config = dataclasses.replace(
        config, episode_length=ro.resolve_episode_length(env, config.episode_length)
    )
    config.validate(len(devices))
    guided = config.guide_fraction > 0
    relabel_guide = config.bc_relabel
    pretraining = config.pretrain_updates > 0
    # The clone term also samples the pretraining's demonstrations (RunState.demos).
    clone_demos = pretraining and config.bc_weight > 0
    if (guided or relabel_guide or pretraining) and guide is None:
        what = (f"guide_fraction={config.guide_fraction}" if guided else "bc_relabel"
                if relabel_guide else f"pretrain_updates={config.pretrain_updates}")
        raise ValueError(f"{what} needs a guide policy (make_trainer's guide=...): "
                         "this caller has none")
    check_memory(env, config, devices, replay_extras)
    obs_size, act_size = env.observation_size, env.action_size
    if not isinstance(obs_size, int):
        raise NotImplementedError("SAC here needs a flat observation vector")
    E, T = config.num_envs, config.episode_length
    epoch_steps = steps_per_epoch(config)

    networks = make_networks(obs_size, act_size, config)
    policy_fn = make_policy_fn(networks)
    make_policy = sac_networks.make_inference_fn(networks)
    policy_opt = optax.adam(config.learning_rate)
    q_opt = optax.adam(config.learning_rate)
    alpha_opt = optax.adam(config.alpha_learning_rate)
    alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
        networks, reward_scaling=config.reward_scaling, discounting=config.discounting,
        action_size=act_size, bc_weight=config.bc_weight, bc_q_filter=config.bc_q_filter,
        clone_warm_start=config.bc_only_until > 0,
    )
    # The clone term needs to know which stored actions the guide chose; only runs that
    # clone store the flag, so every other run's replay rows stay as they were.
    mark_guided = config.bc_weight > 0
    alpha_update = gradients.gradient_update_fn(alpha_loss, alpha_opt, pmap_axis_name=None)
    critic_update = gradients.gradient_update_fn(critic_loss, q_opt, pmap_axis_name=None)
    actor_update = gradients.gradient_update_fn(actor_loss, policy_opt, pmap_axis_name=None,
                                                has_aux=True)

    zeros_obs = jnp.zeros((obs_size,), jnp.float32)
    reset_info = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).info
    dummy = Transition(
        observation=zeros_obs, action=jnp.zeros((act_size,), jnp.float32),
        reward=jnp.zeros((), jnp.float32), discount=jnp.zeros((), jnp.float32),
        next_observation=zeros_obs,
        extras={"state_extras": {"truncation": jnp.zeros((), jnp.float32), **{
            k: jax.tree.map(lambda x: jnp.zeros(x.shape, jnp.float32), reset_info[k])
            for k in replay_extras},
            **({GUIDED: jnp.zeros((), jnp.float32)} if mark_guided else {}),
            **({GUIDE_ACTION: jnp.zeros((act_size,), jnp.float32)} if relabel_guide
               else {})},
            "policy_extras": {}},
    )
    flat_dummy, unravel = ravel_pytree(dummy)
    replay = EnvMajorReplay(
        rows=config.max_replay_size // E, num_envs=E, width=int(flat_dummy.shape[0]),
        batch_size=config.batch_size, updates=config.grad_updates_per_step, unravel=unravel,
        n_step=config.n_step, discounting=config.discounting,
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

    def draw_guide(key: jax.Array, env_steps: jax.Array) -> jax.Array:
        """Each env's guided steps for a new episode: with probability guide_fraction,
        uniform in 1 .. the longest hand-over, which falls from T to 0 by guide_until."""
        if not guided:
            return jnp.zeros((E,), jnp.int32)
        k_on, k_len = jax.random.split(key)
        left = 1.0 - env_steps.astype(jnp.float32) / config.guide_until
        longest = jnp.clip(jnp.ceil(T * left), 0, T).astype(jnp.int32)
        steps = 1 + jnp.floor(jax.random.uniform(k_len, (E,)) * longest).astype(jnp.int32)
        on = jax.random.uniform(k_on, (E,)) < config.guide_fraction
        return jnp.where(on & (longest > 0), jnp.minimum(steps, longest), 0)

    # ---- init --------------------------------------------------------------------
    def init(key: jax.Array, reward_params: PyTree) -> RunState:
        key, k_pol, k_q, k_env, k_guide = jax.random.split(key, 5)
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
        n_demos = config.pretrain_rounds * config.pretrain_episodes * T if pretraining else 1
        demos = (jnp.zeros((n_demos, obs_size), jnp.float32),
                 jnp.zeros((n_demos, act_size), jnp.float32))
        return RunState(training=training, env_state=env_state, replay=replay.init(), key=key,
                        guide=draw_guide(k_guide, zero), demos=demos)

    # ---- the offline clone before RL (SACConfig.pretrain_*) -------------------------
    def pretrain(state: RunState, reward_params: PyTree) -> tuple[RunState, dict[str, Any]]:
        R, P = config.pretrain_rounds, config.pretrain_episodes
        env_ = ro.bind_reward_params(env, reward_params)  # fixed horizon T, no resets
        labeller = jax.vmap(guide)
        rows = P * T
        ts = state.training

        def record_round(ts: TrainingState, r: jax.Array, key: jax.Array):
            """Round r's (obs, labels) [P * T, ...] and its episodes' final success:
            the guide acts in round 0, the clone's mean after; both with noise."""
            k_reset, k_steps = jax.random.split(key)
            s0 = jax.vmap(env_.reset)(jax.random.split(k_reset, P))
            clone = make_policy((ts.normalizer, ts.policy_params), deterministic=True)

            def policy_step(c: Any, s: Any, k: jax.Array) -> tuple[Any, jax.Array]:
                # One of the two runs (r is the same for every env).
                mean = jax.lax.cond(r == 0, lambda: labeller(s), lambda: clone(s.obs, k)[0])
                noise = config.pretrain_noise * jax.random.normal(k, mean.shape)
                return c, jnp.clip(mean + noise, -1.0, 1.0)

            def record(s2: Any, _: jax.Array) -> dict[str, jax.Array]:
                return {"obs": s2.obs, "label": labeller(s2), "success": s2.metrics["success"]}

            _, recs = ro.scan_episodes(env_, s0, jax.random.split(k_steps, T), policy_step,
                                       record)
            obs = jnp.concatenate([s0.obs[None], recs["obs"][:-1]]).reshape(rows, obs_size)
            label = jnp.concatenate([labeller(s0)[None], recs["label"][:-1]])
            return obs, label.reshape(rows, act_size), jnp.mean(recs["success"][-1])

        def one_round(carry: tuple, r: jax.Array) -> tuple[tuple, dict[str, jax.Array]]:
            ts, data_obs, data_label, key = carry
            key, k_round, k_sgd = jax.random.split(key, 3)
            obs, label, success = record_round(ts, r, k_round)
            data_obs = jax.lax.dynamic_update_slice_in_dim(data_obs, obs, r * rows, 0)
            data_label = jax.lax.dynamic_update_slice_in_dim(data_label, label, r * rows, 0)
            # A floor under the spread: the guide holds some inputs (the wrist) nearly
            # constant, and dividing a clone's deviation there by ~0 derails it.
            norm = running_statistics.update(ts.normalizer, obs, std_min_value=PRETRAIN_STD_FLOOR)

            def sgd(c: tuple, k: jax.Array) -> tuple[tuple, jax.Array]:
                params, opt_state = c
                i = jax.random.randint(k, (config.batch_size,), 0, (r + 1) * rows)
                loss, grad = jax.value_and_grad(sac_losses.pretrain_loss, argnums=1)(
                    networks, params, norm, data_obs[i], data_label[i])
                updates, opt_state = policy_opt.update(grad, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), loss

            (params, opt_state), losses = jax.lax.scan(
                sgd, (ts.policy_params, ts.policy_opt_state),
                jax.random.split(k_sgd, config.pretrain_updates))
            ts = ts.replace(policy_params=params, policy_opt_state=opt_state, normalizer=norm)
            return (ts, data_obs, data_label, key), {"loss": losses[-1],
                                                     "rollout_success": success}

        # The rounds fill the demonstrations `init` sized (R * P * T rows), in order.
        key, k_pre = jax.random.split(state.key)
        (ts, obs, label, _), per_round = jax.lax.scan(one_round, (ts, *state.demos, k_pre),
                                                      jnp.arange(R))
        metrics = {f"pretrain/{k}": v for k, v in per_round.items()}
        return state.replace(training=ts, key=key, demos=(obs, label)), metrics

    # ---- one SGD step (brax's, with pmap_axis_name=None: XLA does the all-reduce) --
    def sgd_step(demos: tuple[jax.Array, jax.Array], carry: tuple[TrainingState, jax.Array],
                 batch: Transition):
        ts, key = carry
        key, k_alpha, k_critic, k_actor = jax.random.split(key, 4)
        demo_batch = None
        if clone_demos:  # a key of its own: every other run keeps its random stream
            key, k_demo = jax.random.split(key)
            i = jax.random.randint(k_demo, (config.batch_size,), 0, demos[0].shape[0])
            demo_batch = (demos[0][i], demos[1][i])
        a_loss, log_alpha, alpha_state = alpha_update(
            ts.log_alpha, ts.policy_params, ts.normalizer, batch, k_alpha,
            optimizer_state=ts.alpha_opt_state)
        alpha = jnp.exp(ts.log_alpha)
        c_loss, q_params, q_state = critic_update(
            ts.q_params, ts.policy_params, ts.normalizer, ts.target_q_params, alpha, batch,
            k_critic, optimizer_state=ts.q_opt_state)
        clone_only = ts.env_steps < config.bc_only_until
        (p_loss, p_aux), policy_params, policy_state = actor_update(
            ts.policy_params, ts.normalizer, ts.q_params, alpha, batch, k_actor,
            clone_only, demo_batch, optimizer_state=ts.policy_opt_state)
        if config.bc_only_until > 0:
            # Cloning alone, the temperature holds (train.sac.losses says why).
            log_alpha, alpha_state = jax.tree.map(
                lambda old, new: jnp.where(clone_only, old, new),
                (ts.log_alpha, ts.alpha_opt_state), (log_alpha, alpha_state))
        target = jax.tree.map(lambda t, q: t * (1 - config.tau) + q * config.tau,
                              ts.target_q_params, q_params)
        ts = ts.replace(
            policy_params=policy_params, policy_opt_state=policy_state, q_params=q_params,
            target_q_params=target, q_opt_state=q_state, log_alpha=log_alpha,
            alpha_opt_state=alpha_state, grad_steps=ts.grad_steps + 1)
        losses = {"critic_loss": c_loss, "actor_loss": p_loss, "alpha_loss": a_loss,
                  "alpha": jnp.exp(log_alpha), **p_aux}
        return (ts, key), losses

    # ---- one env step of every env: the policy's actions, or the guide's -------------
    def actor_step(env: Any, state: RunState, key: jax.Array
                   ) -> tuple[Any, Transition, jax.Array]:
        ts, env_state = state.training, state.env_state
        k_pol, k_noise = jax.random.split(key)
        policy = make_policy((ts.normalizer, ts.policy_params), deterministic=False)
        actions, _ = policy(env_state.obs, k_pol)
        under_guide = state.guide > 0
        labels = jax.vmap(guide)(env_state) if relabel_guide else None
        if guided:
            def guided_actions(policy_actions: jax.Array) -> jax.Array:
                shown = jax.vmap(guide)(env_state) if labels is None else labels
                shown = shown + config.guide_noise * jax.random.normal(k_noise, shown.shape)
                return jnp.where(under_guide[:, None], jnp.clip(shown, -1.0, 1.0),
                                 policy_actions)

            # The guide runs only while some env is under it (none after guide_until).
            actions = jax.lax.cond(jnp.any(under_guide), guided_actions, lambda a: a, actions)
        # Relabelling clones the guide at every state: each row is marked for the clone.
        marked = jnp.ones_like(under_guide) if relabel_guide else under_guide
        nstate = env.step(env_state, actions)
        tr = Transition(
            observation=env_state.obs, action=actions, reward=nstate.reward,
            discount=1 - nstate.done, next_observation=nstate.obs,
            extras={"policy_extras": {}, "state_extras": {
                **{k: nstate.info[k] for k in ("truncation", *replay_extras)},
                **({GUIDED: marked.astype(jnp.float32)} if mark_guided else {}),
                **({GUIDE_ACTION: labels} if relabel_guide else {})}})
        return nstate, tr, under_guide

    # ---- one training step: env step, insert, SGD -----------------------------------
    def train_step(env: Any, state: RunState, _: Any) -> tuple[RunState, dict[str, Any]]:
        ts = state.training
        key, k_act, k_sample, k_sgd, k_guide = jax.random.split(state.key, 5)
        env_state, tr, under_guide = actor_step(env, state, k_act)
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
        if config.n_step > 1:  # an n-step sample needs n stored rows an env
            warm = warm & (buf.size >= config.n_step)

        def run_sgd(ts: TrainingState) -> tuple[TrainingState, dict[str, jax.Array]]:
            batch = jax.tree.map(lambda x: jax.lax.with_sharding_constraint(x, minibatch_sh),
                                 replay.sample(buf, k_sample))
            (ts, _), losses = jax.lax.scan(lambda c, b: sgd_step(state.demos, c, b),
                                           (ts, k_sgd), batch)
            return ts, losses

        def skip_sgd(ts: TrainingState) -> tuple[TrainingState, dict[str, jax.Array]]:
            shapes = jax.eval_shape(run_sgd, ts)[1]
            return ts, jax.tree.map(lambda x: jnp.zeros(x.shape, x.dtype), shapes)

        ts, losses = jax.lax.cond(warm, run_sgd, skip_sgd, ts)

        done = env_state.done.astype(jnp.float32)
        guide_left = jnp.where(env_state.done > 0, draw_guide(k_guide, ts.env_steps),
                               jnp.maximum(state.guide - 1, 0))
        step_m: dict[str, Any] = {
            "train/guided": jnp.mean(under_guide.astype(jnp.float32)),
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
        return RunState(training=ts, env_state=env_state, replay=buf, key=key,
                        guide=shard_envs(guide_left), demos=state.demos), step_m

    # ---- one epoch -------------------------------------------------------------------
    def epoch(state: RunState, reward_params: PyTree) -> tuple[RunState, dict[str, Any]]:
        env_ = wrapped_env(reward_params)
        state, m = jax.lax.scan(lambda s, x: train_step(env_, s, x), state, None,
                                length=epoch_steps)
        warm = m.pop("warm")
        bad = m.pop("bad")
        out: dict[str, Any] = {}
        n_warm = jnp.sum(warm)
        sgd_keys = [k for k in m if k.endswith("_loss") or k == "alpha" or
                    k.startswith("clone/")]
        for k in sgd_keys:  # means over the steps that ran SGD
            v = m.pop(k)
            out[k] = jnp.where(n_warm > 0, jnp.sum(jnp.where(warm > 0, v, 0.0)) /
                               jnp.maximum(n_warm, 1), jnp.nan)
        for k, v in m.items():
            out[k] = jnp.sum(v) if k == "episodes" or k.startswith(("final_sum/", "episode_"))\
                else jnp.mean(v)
        steps = jnp.arange(epoch_steps)
        out["first_bad"] = {k: jnp.where(jnp.any(b), jnp.min(jnp.where(b, steps, epoch_steps)),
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
        guide=batch_sh,
        demos=(replicated, replicated),
    )
    rollout = ro.make_rollout(env, with_random_switch(policy_fn), config.eval_episodes, T,
                              config.deterministic_eval, mesh=mesh)

    def relabel(state: RunState, reward_params: PyTree) -> RunState:
        assert relabel_fn is not None
        buf = replay.relabel(state.replay, lambda tr: relabel_fn(
            reward_params, tr.extras["state_extras"]))
        return state.replace(replay=buf)

    return Trainer(
        env=env, config=config, mesh=mesh, networks=networks, policy_fn=policy_fn,
        steps_per_epoch=epoch_steps,
        init=jax.jit(init, in_shardings=(replicated, replicated), out_shardings=state_sharding),
        epoch=jax.jit(epoch, in_shardings=(state_sharding, replicated),
                      out_shardings=(state_sharding, replicated), donate_argnums=(0,)),
        evaluate=jax.jit(rollout, in_shardings=(replicated, replicated, replicated),
                         out_shardings=replicated),
        state_sharding=state_sharding,
        abstract_state=jax.tree.map(
            lambda a, sh: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sh),
            abstract, state_sharding),
        relabel=None if relabel_fn is None else jax.jit(
            relabel, in_shardings=(state_sharding, replicated), out_shardings=state_sharding,
            donate_argnums=(0,)),
        replay=replay,
        pretrain=None if not pretraining else jax.jit(
            pretrain, in_shardings=(state_sharding, replicated),
            out_shardings=(state_sharding, replicated), donate_argnums=(0,)),
    )


def run_pretrain(trainer: Trainer, state: RunState, reward_params: PyTree
                 ) -> tuple[RunState, dict[str, Any]]:
    """A fresh run's state after the offline clone (`SACConfig.pretrain_updates`), and
    a record of it: each round's last clone loss and its rollouts' success (round 0:
    the noisy guide; later rounds: the noisy clone). Unchanged without pretraining."""
    if trainer.pretrain is None:
        return state, {}
    t0 = time.perf_counter()
    fn, compile_s = trainer.compiled("pretrain", state, reward_params)
    state, m = fn(state, reward_params)
    m = jax.device_get(m)
    return state, {"pretrain/loss": [float(x) for x in m["pretrain/loss"]],
                   "pretrain/rollout_success": [float(x) for x in m["pretrain/rollout_success"]],
                   "time/pretrain_s": time.perf_counter() - t0,
                   "time/pretrain_compile_s": compile_s}


def policy_params(state: RunState) -> tuple[Any, Any]:
    """(normaliser, policy params): what ``policy_fn`` and checkpoints' 'policy' hold."""
    return state.training.normalizer, state.training.policy_params


def steps_per_epoch(config: SACConfig) -> int:
    """Env steps per epoch: the run's steps over its evaluations, rounded up."""
    return -(-config.num_timesteps // (config.num_evals * config.num_envs))


def reschedule(trainer: Trainer, env: Any, config: SACConfig) -> Trainer:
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
    if same_programs == trainer.config and steps_per_epoch(resolved) == trainer.steps_per_epoch:
        resolved.validate(trainer.mesh.devices.size)  # as make_trainer would
        return dataclasses.replace(trainer, config=resolved)
    return trainer  # check_trainer_fits names what differs


def _reward_classes(fn: Any) -> tuple[type, ...]:
    """A reward's class and, for a reward that wraps others (a dataclass whose fields
    are rewards), theirs: a wrapper of another reward computes something else."""
    if fn is None:
        return (type(None),)
    inner = [getattr(fn, f.name) for f in dataclasses.fields(fn)] if (
        dataclasses.is_dataclass(fn) and not isinstance(fn, type)) else []
    return (type(fn), *(c for x in inner if hasattr(x, "init_params")
                        for c in _reward_classes(x)))


def check_trainer_fits(trainer: Trainer, env: Any, config: SACConfig) -> None:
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
    if _reward_classes(getattr(env, "reward_fn", None)) != _reward_classes(
            getattr(trainer.env, "reward_fn", None)):
        problems.append("reward function class differs")
    if problems:
        raise ValueError("the trainer was built for another setup: " + "; ".join(problems))
