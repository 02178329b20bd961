"""SAC's losses: brax's, and the actor's with Q-filtered behaviour cloning added.

Behaviour cloning on the guide's transitions (Nair et al. 2018, "Overcoming Exploration
in Reinforcement Learning with Demonstrations"): guided exploration puts a grasped cup
in the replay, but the actor climbs the critic's gradient from its own actions and
rarely finds the grasp's narrow region, so the grasp is lost as soon as the guide lets
go. The clone term pulls the policy's mean action towards the guide's on the stored
guided transitions (or, relabelling, towards the guide's action at every stored state:
DAgger), and only where the critic rates the guide's action above the
policy's (the Q filter), so a policy that has become better than its guide is not
pulled back. Its weight is relative to the critic's scale (as in TD3+BC, Fujimoto and
Gu 2021), so one setting serves rewards of any size. A critic that has only seen a
policy which cannot finish the task may rate the guide below it everywhere; the warm
start (cloning alone for a while) lets it first see a policy that does.

The clone error is measured before the tanh squash, against the guide's action pulled
inside the bounds (`CLONE_TARGET_LIMIT`): a guide at full speed asks for +-1, which a
tanh policy reaches only as its mean runs off to infinity, and its log-probabilities
(hence the entropy bonus in the critic's target) with it. While the warm start clones
alone the trainer holds the temperature still: a mean at the guide's full-speed actions
cannot reach SAC's target entropy through a tanh, so a free temperature would grow
without limit, and the critic's targets with it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from brax.training.agents.sac import losses as sac_losses
from brax.training.agents.sac import networks as sac_networks

from train.sac.replay import GUIDE_ACTION, GUIDED

Loss = Callable[..., Any]

# The clone's targets are the guide's actions clipped to this magnitude (atanh 2.3).
CLONE_TARGET_LIMIT = 0.98


def make_losses(networks: sac_networks.SACNetworks, *, reward_scaling: float,
                discounting: float, action_size: int, bc_weight: float = 0.0,
                bc_q_filter: bool = True, clone_warm_start: bool = False
                ) -> tuple[Loss, Loss, Loss]:
    """brax's (alpha, critic, actor) losses; the actor's returns ``(loss, aux)`` and
    takes a last argument ``clone_only`` (a bool). With ``bc_weight > 0`` it adds the
    clone term on transitions whose ``state_extras[GUIDED]`` is 1, and ``aux`` reports
    it (`clone_term`). With ``clone_warm_start``, while ``clone_only`` is true the actor
    learns by cloning alone (every guided transition, no critic or entropy term): a
    warm start, so that the critic has seen a policy that carries before the Q filter
    judges the guide.
    """
    alpha_loss, critic_loss, actor_loss = sac_losses.make_losses(
        networks, reward_scaling=reward_scaling, discounting=discounting,
        action_size=action_size)

    def actor_loss_with_aux(policy_params: Any, normalizer_params: Any, q_params: Any,
                            alpha: jax.Array, transitions: Any, key: jax.Array,
                            clone_only: jax.Array | bool = False,
                            demos: tuple[jax.Array, jax.Array] | None = None
                            ) -> tuple[jax.Array, dict[str, jax.Array]]:
        sac = actor_loss(policy_params, normalizer_params, q_params, alpha, transitions, key)
        if bc_weight == 0:
            return sac, {}
        clone, aux, unfiltered = _clone(networks, policy_params, normalizer_params,
                                        q_params, transitions, q_filter=bc_q_filter)
        if demos is not None:
            # Demonstrations are cloned unfiltered, at the replay clone term's scale.
            demo_sq = jnp.mean(clone_error(networks, policy_params, normalizer_params,
                                           *demos)[0])
            clone = clone + aux["clone/scale"] * demo_sq
            unfiltered = unfiltered + demo_sq
            aux = {**aux, "clone/demo_loss": demo_sq}
        loss = sac + bc_weight * clone
        if clone_warm_start:
            loss = jnp.where(clone_only, unfiltered, loss)
        return loss, aux

    return alpha_loss, critic_loss, actor_loss_with_aux


def clone_term(networks: sac_networks.SACNetworks, policy_params: Any,
               normalizer_params: Any, q_params: Any, transitions: Any,
               q_filter: bool = True) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Mean over the batch's guided transitions of the squared distance, before the
    tanh squash, between the policy's mean and the guide's action (clipped to
    `CLONE_TARGET_LIMIT`), kept where min-Q rates the guide's action higher (all of
    them without ``q_filter``), scaled by the critic's mean |Q| (no gradient through
    the scale or the filter). 0 when the batch holds no guided transition. Also
    returns what it did: ``clone/loss`` (the unweighted term), ``clone/mse`` (the
    kept samples' squared error in action space, after the squash),
    ``clone/guided`` (the batch's guided share) and ``clone/kept`` (the share of guided
    transitions the filter kept: near 0 means the critic rejects the guide)."""
    term, aux, _ = _clone(networks, policy_params, normalizer_params, q_params,
                          transitions, q_filter)
    return term, aux


def clone_error(networks: sac_networks.SACNetworks, policy_params: Any,
                normalizer_params: Any, obs: jax.Array, demo: jax.Array
                ) -> tuple[jax.Array, jax.Array]:
    """Per sample: the squared distance before the tanh squash between the policy's
    mean and ``demo`` clipped to `CLONE_TARGET_LIMIT` (what cloning minimises), and the
    policy's mean action (after the squash)."""
    dist_params = networks.policy_network.apply(normalizer_params, policy_params, obs)
    action_dist = networks.parametric_action_distribution
    loc = action_dist.create_dist(dist_params).loc
    return jnp.sum((loc - _clone_target(demo)) ** 2, axis=-1), action_dist.mode(dist_params)


def pretrain_loss(networks: sac_networks.SACNetworks, policy_params: Any,
                  normalizer_params: Any, obs: jax.Array, demo: jax.Array,
                  spread_floor: float = 0.05) -> jax.Array:
    """The offline clone's loss, from one forward pass: the batch mean of
    `clone_error`, plus the squared log-ratio of the policy's spread to the batch's
    root-mean-square clone error in each action (pre-squash, at least
    ``spread_floor``; no gradient through the error). So a fresh clone's spread is as
    wide as it errs, and SAC explores around it there and not at the untrained spread
    (~0.7). (A likelihood term instead pulls the shared layers off the mean as the
    spread shrinks: its gradient grows as one over the spread.)"""
    dist = networks.parametric_action_distribution.create_dist(
        networks.policy_network.apply(normalizer_params, policy_params, obs))
    err = dist.loc - _clone_target(demo)
    rms = jnp.maximum(jnp.sqrt(jnp.mean(jax.lax.stop_gradient(err) ** 2, axis=0)),
                      spread_floor)
    spread = jnp.mean((jnp.log(dist.scale) - jnp.log(rms)) ** 2)
    return jnp.mean(jnp.sum(err**2, axis=-1)) + spread


def _clone_target(demo: jax.Array) -> jax.Array:
    return jnp.arctanh(jnp.clip(demo, -CLONE_TARGET_LIMIT, CLONE_TARGET_LIMIT))


def _clone(networks: sac_networks.SACNetworks, policy_params: Any, normalizer_params: Any,
           q_params: Any, transitions: Any, q_filter: bool
           ) -> tuple[jax.Array, dict[str, jax.Array], jax.Array]:
    """`clone_term` and, from the same forward passes, the unscaled clone error over
    every guided transition (what the warm start minimises)."""
    extras = transitions.extras["state_extras"]
    # The guide's label where the run relabels every state, else its stored action.
    obs, demo = transitions.observation, extras.get(GUIDE_ACTION, transitions.action)
    guided = extras[GUIDED].astype(jnp.float32)
    sq, mean = clone_error(networks, policy_params, normalizer_params, obs, demo)
    q_demo = jnp.min(networks.q_network.apply(normalizer_params, q_params, obs, demo), -1)
    q_pi = jnp.min(networks.q_network.apply(normalizer_params, q_params, obs,
                                            jax.lax.stop_gradient(mean)), -1)
    better = (q_demo > q_pi).astype(jnp.float32) if q_filter else jnp.ones_like(guided)
    keep = jax.lax.stop_gradient(guided * better)
    scale = jax.lax.stop_gradient(jnp.mean(jnp.abs(q_pi)))
    n_guided = jnp.maximum(jnp.sum(guided), 1.0)
    term = scale * jnp.sum(keep * sq) / n_guided
    sq_action = jax.lax.stop_gradient(jnp.sum((mean - demo) ** 2, axis=-1))
    aux = {"clone/loss": term, "clone/guided": jnp.mean(guided), "clone/scale": scale,
           "clone/kept": jnp.sum(keep) / n_guided,
           "clone/mse": jnp.sum(keep * sq_action) / n_guided}
    return term, aux, jnp.sum(guided * sq) / n_guided
