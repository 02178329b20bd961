"""The env-major replay buffer: inserts and samples that never cross devices.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import flax
import jax
import jax.numpy as jnp
import numpy as np
from brax.training import types as brax_types
from jax.flatten_util import ravel_pytree

# The state_extras key that marks a stored action the exploration guide chose (stored
# only by runs that clone the guide, SACConfig.bc_weight > 0).
GUIDED = "guided"
# The state_extras key holding the guide's own action at the stored state, whoever
# acted (stored only by runs that relabel, SACConfig.bc_relabel).
GUIDE_ACTION = "guide_action"

Transition = brax_types.Transition


@flax.struct.dataclass
class ReplayState:
    """Env-major ring buffer: ``data[t, e]`` is env e's transition at its t-th row."""

    data: jax.Array  # [rows, num_envs, width] float32, sharded on the env axis
    position: jax.Array  # int32, next row to write
    size: jax.Array  # int32, filled rows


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

    With ``n_step > 1`` a sample starts at a row with ``n_step - 1`` newer rows after
    it and folds them in (`_n_step`): consecutive rows of one env are that env's
    consecutive steps, so n-step returns need no second buffer.
    """

    rows: int
    num_envs: int
    width: int
    batch_size: int
    updates: int
    unravel: Callable[[jax.Array], Transition]
    n_step: int = 1
    discounting: float = 1.0  # the per-step discount, for n-step returns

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

    def relabel(self, state: ReplayState, reward_of: Callable[[Transition], jax.Array]
                ) -> ReplayState:
        """Every stored transition's reward replaced by ``reward_of(transition)`` (one
        unbatched transition in, a scalar out; its extras hold what it needs).

        Only the reward column is written; rows not yet filled stay as they are.  Rows
        are mapped one at a time (all envs of a row together) so the temporaries are
        one row of the buffer, not a second buffer.
        """
        col = self._reward_column()

        def one_row(row: jax.Array) -> jax.Array:
            return jax.vmap(lambda flat: reward_of(self.unravel(flat)))(row)

        new = jax.lax.map(one_row, state.data).astype(jnp.float32)  # [rows, num_envs]
        filled = (jnp.arange(self.rows) < state.size)[:, None]
        data = state.data.at[:, :, col].set(jnp.where(filled, new, state.data[:, :, col]))
        return state.replace(data=data)

    def _reward_column(self) -> int:
        """Index of ``reward`` in a flattened transition (from the unravel's layout)."""
        with jax.ensure_compile_time_eval():  # concrete even while a caller traces
            zeros = self.unravel(jnp.zeros((self.width,), jnp.float32))
            marked = zeros._replace(reward=jnp.ones((), jnp.float32))
            return int(np.argmax(np.asarray(ravel_pytree(marked)[0])))

    def sample(self, state: ReplayState, key: jax.Array) -> Transition:
        """``updates`` minibatches of ``batch_size``: leaves ``[updates, batch, ...]``."""
        g = self.groups
        per_group_envs = self.num_envs // g
        k = self.batch_size // g
        k_t, k_e = jax.random.split(key)
        envs = jax.random.randint(k_e, (g, self.updates, k), 0, per_group_envs)
        grouped = state.data.reshape(self.rows, g, per_group_envs, self.width)
        if self.n_step == 1:
            rows = jax.random.randint(k_t, (g, self.updates, k), 0, jnp.maximum(state.size, 1))
            picked = jax.vmap(lambda d, t, e: d[t, e], in_axes=(1, 0, 0))(grouped, rows, envs)
            flat = jnp.swapaxes(picked, 0, 1).reshape(self.updates, self.batch_size, self.width)
            return jax.vmap(jax.vmap(self.unravel))(flat)
        # Start rows: offsets 0 .. size - n from the oldest row, so all n rows are stored.
        n = self.n_step
        oldest = (state.position - state.size) % self.rows
        offset = jax.random.randint(k_t, (g, self.updates, k), 0,
                                    jnp.maximum(state.size - n + 1, 1))
        rows = (oldest + offset)[..., None] + jnp.arange(n)  # [g, U, k, n]
        rows = rows % self.rows
        picked = jax.vmap(lambda d, t, e: d[t, e[..., None]], in_axes=(1, 0, 0))(
            grouped, rows, envs)  # [g, U, k, n, width]
        flat = jnp.swapaxes(picked, 0, 1).reshape(self.updates, self.batch_size, n, self.width)
        steps = jax.vmap(jax.vmap(jax.vmap(self.unravel)))(flat)
        return jax.vmap(jax.vmap(lambda tr: _n_step(tr, self.discounting)))(steps)


def _n_step(steps: Transition, discounting: float) -> Transition:
    """One n-step transition from ``n`` consecutive one-step transitions of one env.

    It stops at the first step that ends an episode (terminal: discount 0, or time
    limit: truncation 1), step m: reward sum_{j<=m} gamma^j r_j, the next observation,
    truncation of step m, and discount d_m * gamma^m, so the critic's
    ``reward + discount * gamma * V(next)`` bootstraps with gamma^(m+1).  A truncated
    step's next observation is already the next episode's (auto-reset); its sample is
    masked by the critic loss, as a one-step one would be.
    """
    n = steps.reward.shape[0]
    trunc = steps.extras["state_extras"]["truncation"]
    ends = (steps.discount == 0) | (trunc > 0)
    # Step j is included while no earlier step ended the episode.
    ended_before = jnp.concatenate([jnp.zeros((1,), bool), jnp.cumsum(ends[:-1]) > 0])
    last = jnp.minimum(jnp.argmax(jnp.concatenate([ends[:-1], jnp.ones((1,), bool)])), n - 1)
    powers = discounting ** jnp.arange(n, dtype=jnp.float32)
    reward = jnp.sum(jnp.where(ended_before, 0.0, powers * steps.reward))
    at_last = jax.tree.map(lambda x: x[last], steps)
    extras = at_last.extras
    # Who chose the first step's action, and what the guide would have done there.
    first = {k: v[0] for k, v in steps.extras["state_extras"].items()
             if k in (GUIDED, GUIDE_ACTION)}
    if first:
        extras = {**extras, "state_extras": {**extras["state_extras"], **first}}
    return at_last._replace(extras=extras,
        observation=steps.observation[0], action=steps.action[0], reward=reward,
        discount=at_last.discount * powers[last])
