"""Networks and policy: brax's SAC networks for a `SACConfig`, the policy function
(params = (normaliser, policy)), its uniform-random switch and the observation
normaliser.
"""

from __future__ import annotations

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
