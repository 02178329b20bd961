"""Replay sampling alone: our env-group-stratified gather vs a flat ``take`` (brax's way).

Times a jitted scan of 64 draws of ``updates x batch`` transitions from a full
buffer at the fixed-length GPU preset's sizes (1024 envs, batch 1024, 8 updates a step,
64 rows; `sac.gpu_fixed_length_preset`):
the part of a SAC step where the two loops' replay code differs.

- ``grouped (ours)``: `train.sac.EnvMajorReplay.sample`, checked here to draw exactly
  what the class draws;
- ``flat 2-index``: the same draws as one gather on ``data[row, env]`` (no grouping,
  which on several devices would read across shards);
- ``brax take``: uniform indices into the flattened buffer and ``jnp.take``, as brax's
  ``UniformSamplingQueue`` samples.

    python -m bench.replay_sampler
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp

from train import sac

E, B, U, W, ROWS = 1024, 1024, 8, 100, 64
G = min(E, B)
PER_GROUP, K = E // G, B // G


def _draws(size: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
    k_t, k_e = jax.random.split(key)
    return (jax.random.randint(k_t, (G, U, K), 0, jnp.maximum(size, 1)),
            jax.random.randint(k_e, (G, U, K), 0, PER_GROUP))


def flat(data: jax.Array, size: jax.Array, key: jax.Array) -> jax.Array:
    rows, envs = _draws(size, key)
    env = jnp.arange(G)[:, None, None] * PER_GROUP + envs
    return jnp.swapaxes(data[rows, env], 0, 1).reshape(U, B, W)


def brax_take(data: jax.Array, size: jax.Array, key: jax.Array) -> jax.Array:
    idx = jax.random.randint(key, (U * B,), 0, size * E)
    return jnp.take(data.reshape(-1, W), idx, axis=0, mode="wrap").reshape(U, B, W)


def main() -> None:
    replay = sac.EnvMajorReplay(rows=ROWS, num_envs=E, width=W, batch_size=B, updates=U,
                                unravel=lambda x: x)
    data = jax.random.normal(jax.random.PRNGKey(0), (ROWS, E, W))
    state = replay.init().replace(data=data, size=jnp.asarray(ROWS, jnp.int32))

    def ours(data: jax.Array, size: jax.Array, key: jax.Array) -> jax.Array:
        return replay.sample(state.replace(data=data, size=size), key)

    key = jax.random.PRNGKey(1)
    if not bool(jnp.array_equal(ours(data, state.size, key), flat(data, state.size, key))):
        raise RuntimeError("the flat gather no longer draws what EnvMajorReplay.sample draws")

    def scan_of(fn):
        @jax.jit
        def run(data: jax.Array, key: jax.Array) -> jax.Array:
            def body(c: jax.Array, k: jax.Array) -> tuple[jax.Array, None]:
                return c + jnp.sum(fn(data, jnp.asarray(ROWS), k)[:, :, 0]), None
            return jax.lax.scan(body, 0.0, jax.random.split(key, 64))[0]
        return run

    print(f"# device: {jax.devices()[0].device_kind}; buffer {ROWS * E:,} x {W} floats; "
          f"a draw is {U} x {B} transitions; fastest of 3 scans of 64 draws")
    print(f"| {'sampler':<16} | {'ms a draw':>9} |")
    print(f"|{'-' * 18}|{'-' * 11}|")
    for name, fn in [("grouped (ours)", ours), ("flat 2-index", flat), ("brax take", brax_take)]:
        run = scan_of(fn)
        jax.block_until_ready(run(data, key))
        best = float("inf")
        for i in range(3):
            t0 = time.perf_counter()
            jax.block_until_ready(run(data, jax.random.fold_in(key, i)))
            best = min(best, time.perf_counter() - t0)
        print(f"| {name:<16} | {best / 64 * 1e3:>9.3f} |", flush=True)


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
