"""Networks and policy: brax's SAC networks for a `SACConfig`, the policy function
(params = (normaliser, policy)), its uniform-random switch and the observation
normaliser.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.training.acme import running_statistics, specs
from brax.training.agents.sac import networks as sac_networks

from train.sac.config import SACConfig

PyTree = Any
PolicyFn = Callable[[PyTree, jax.Array, jax.Array, bool], jax.Array]


def make_networks(obs_size: int, action_size: int, config: SACConfig) -> sac_networks.SACNetworks:
    """brax SAC networks (tanh-normal policy, twin Q) for ``config``.

    The Q networks take ``critic_hidden_sizes`` when set (wider critics than the
    policy); with ``network_dtype="bfloat16"`` both networks compute in bfloat16
    (`_compute_in`).
    """
    dtype = jnp.dtype(config.network_dtype)
    base = (running_statistics.normalize if config.normalize_observations
            else (lambda x, _: x))

    def normalize(x: jax.Array, params: Any) -> jax.Array:
        # Normalised in float32 (positions need mm resolution), then cast for the MLP.
        return base(x, params).astype(dtype)

    def build(sizes: tuple[int, ...]) -> sac_networks.SACNetworks:
        return sac_networks.make_sac_networks(
            obs_size, action_size, preprocess_observations_fn=normalize,
            hidden_layer_sizes=tuple(sizes), policy_network_layer_norm=config.layer_norm,
            q_network_layer_norm=config.layer_norm)

    nets = build(config.hidden_sizes)
    if config.critic_hidden_sizes is not None:
        nets = dataclasses.replace(nets, q_network=build(config.critic_hidden_sizes).q_network)
    if dtype == jnp.float32:
        return nets
    return dataclasses.replace(nets, policy_network=_compute_in(nets.policy_network, dtype),
                               q_network=_compute_in(nets.q_network, dtype))


def _compute_in(net: Any, dtype: Any) -> Any:
    """``net`` whose apply casts its weights and non-observation inputs (the Q network's
    actions) to ``dtype`` and its output back to float32: mixed precision with float32
    master weights, since the cast's gradient is float32 again."""
    def apply(processor_params: Any, params: Any, obs: jax.Array, *rest: jax.Array):
        params = jax.tree.map(lambda p: p.astype(dtype), params)
        out = net.apply(processor_params, params, obs, *(x.astype(dtype) for x in rest))
        return out.astype(jnp.float32)

    return dataclasses.replace(net, apply=apply)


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
