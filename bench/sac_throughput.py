"""Training throughput: this repo's SAC loop vs brax's own ``sac.train``, same settings.

brax 0.14.2's ``sac.train`` calls ``jax.device_put_replicated``, which this JAX no
longer has (brax issue #671).  Here - and only here, not in the project - that one
function is put back as the drop-in from JAX's pmap-migration guide (stack the
value along a new leading device axis and ``device_put`` it with a NamedSharding
over that axis), which is how current brax code replaces it.  Nothing else in brax
is touched, so the comparison is brax's pmap driver vs our jit/sharding driver on
the same env, networks, losses and hyperparameters.

The replay buffer is sized to be full from the second epoch on (``--full_buffer``),
the regime of most of a real run; brax's queue then rolls its whole buffer on
every insert, our ring buffer does not.  Both runs use 3 epochs (brax:
``num_evals=4``, an initial eval then 3 epochs) and report the env steps/s of the
*last* epoch, which excludes compilation for both; the wall-clock column includes
compilation, prefill and evaluations.

    python -m bench.sac_throughput                    # cup env, GPU preset sizes
    python -m bench.sac_throughput --env=toy --preset=tiny      # seconds on a CPU
    python -m bench.sac_throughput --sac.num_envs=2048 --sac.grad_updates_per_step=16 \
        --steps=2000000
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Sequence
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from common import cli
from train import sac


@dataclasses.dataclass(frozen=True)
class BenchConfig:
    """Options: which env, how long to measure; ``--preset`` picks the SAC sizes."""

    sac: sac.SACConfig = dataclasses.field(default_factory=sac.gpu_preset)
    env: str = "cup"  # cup | toy
    steps: int = 0  # env steps per run; 0: 3 epochs of 64 training steps each
    which: str = "both"  # both | ours | brax
    # Size the replay so it is full from the second epoch on, as it is for most of a
    # real run (20M steps into a 2M buffer); false: the preset's max_replay_size.
    full_buffer: bool = True


PRESETS = {name: (lambda f=f: BenchConfig(sac=f())) for name, f in sac.PRESETS.items()}


def _device_put_replicated(x: Any, devices: Sequence[Any]) -> Any:
    """JAX pmap-migration drop-in for the removed ``jax.device_put_replicated``."""
    mesh = jax.sharding.Mesh(np.array(devices), ("i",))
    sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("i"))
    return jax.tree.map(lambda y: jax.device_put(jnp.stack([y] * len(devices)), sharding), x)


def patch_brax() -> None:
    """Put back ``jax.device_put_replicated`` (only if missing), nothing else."""
    if not hasattr(jax, "device_put_replicated"):
        jax.device_put_replicated = _device_put_replicated  # type: ignore[attr-defined]


def make_env(name: str, impl: str = "jax", warp_naconmax: int = 0,
             warp_njmax: int = 128) -> Any:
    """The benches' env: ``toy``, or ``cup`` on MJX backend ``impl`` (Warp's contact
    capacity is for the whole batch, so ``warp_naconmax`` is set per batch size)."""
    if impl not in ("jax", "warp") or (impl == "warp" and name != "cup"):
        raise cli.ConfigError(f"--env_impl must be jax, or warp with --env=cup, got {impl!r}")
    if name == "toy":
        from train.toy_envs import PointMassEnv

        return PointMassEnv()
    if name == "cup":
        from mjx_stretch.env import CupPlacementEnv, EnvConfig

        if impl == "jax":
            return CupPlacementEnv()
        return CupPlacementEnv(EnvConfig(impl="warp", warp_naconmax=warp_naconmax,
                                         warp_njmax=warp_njmax))
    raise cli.ConfigError(f"--env must be cup or toy, got {name!r}")


def sac_config(bench: BenchConfig, env: Any) -> sac.SACConfig:
    cfg = bench.sac
    steps = bench.steps or 3 * 64 * cfg.num_envs
    max_replay = cfg.max_replay_size
    if bench.full_buffer:
        max_replay = max(2 * cfg.num_envs, (steps // 3) // cfg.num_envs * cfg.num_envs)
    min_replay = min(cfg.min_replay_size, steps // 4, max_replay)
    return dataclasses.replace(
        cfg, num_timesteps=steps, num_evals=3, min_replay_size=min_replay,
        max_replay_size=max_replay,
        eval_episodes=min(cfg.eval_episodes, 128), checkpoint_every=10**9,
    )


def run_ours(env: Any, cfg: sac.SACConfig) -> dict[str, float]:
    t0 = time.perf_counter()
    result = sac.train(env, cfg, verbose=False)
    wall = time.perf_counter() - t0
    last = result.history[-1]
    return {"sps": last["train/sps"], "wall_s": wall, "steps": result.env_steps}


def run_brax(env: Any, cfg: sac.SACConfig) -> dict[str, float]:
    patch_brax()
    from brax.training.agents.sac import networks as sac_networks
    from brax.training.agents.sac import train as brax_sac

    episode_length = cfg.episode_length or env.config.episode_length
    sps: list[float] = []

    def progress(step: int, metrics: dict) -> None:
        if "training/sps" in metrics:
            sps.append(float(metrics["training/sps"]))
        # One line per eval, to stderr: where the time goes if a time limit cuts the run.
        print(f"# brax: step {step:,} at {time.perf_counter() - t0:.1f} s", file=sys.stderr,
              flush=True)

    network_factory = functools.partial(
        sac_networks.make_sac_networks, hidden_layer_sizes=tuple(cfg.hidden_sizes),
        policy_network_layer_norm=cfg.layer_norm, q_network_layer_norm=cfg.layer_norm,
    )
    t0 = time.perf_counter()
    _, params, _ = brax_sac.train(
        environment=env, num_timesteps=cfg.num_timesteps, episode_length=episode_length,
        num_envs=cfg.num_envs, num_eval_envs=min(cfg.eval_episodes, 128),
        learning_rate=cfg.learning_rate, discounting=cfg.discounting, seed=cfg.seed,
        batch_size=cfg.batch_size, num_evals=cfg.num_evals + 1,
        normalize_observations=cfg.normalize_observations, reward_scaling=cfg.reward_scaling,
        tau=cfg.tau, min_replay_size=cfg.min_replay_size, max_replay_size=cfg.max_replay_size,
        grad_updates_per_step=cfg.grad_updates_per_step, network_factory=network_factory,
        progress_fn=progress, deterministic_eval=cfg.deterministic_eval,
    )
    jax.block_until_ready(params)
    wall = time.perf_counter() - t0
    return {"sps": sps[-1] if sps else float("nan"), "wall_s": wall,
            "steps": float(cfg.num_timesteps)}


def main(argv: Sequence[str] | None = None) -> dict[str, dict[str, float]]:
    bench, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv),
                                PRESETS, "gpu")
    env = make_env(bench.env)
    cfg = sac_config(bench, env)
    dev = jax.devices()
    print(f"# device: {len(dev)} x {dev[0].device_kind} ({dev[0].platform}); env: {bench.env}; "
          f"num_envs={cfg.num_envs} batch={cfg.batch_size} "
          f"updates/step={cfg.grad_updates_per_step} hidden={cfg.hidden_sizes} "
          f"replay={cfg.max_replay_size:,} steps={cfg.num_timesteps:,}", flush=True)
    # Rows print as each run finishes, so a run cut short by a time limit keeps them.
    print(f"| {'implementation':<28} | {'env steps/s':>12} | {'x brax':>7} | "
          f"{'wall s (incl. compile)':>22} | {'env steps':>11} |")
    print(f"|{'-' * 30}|{'-' * 14}|{'-' * 9}|{'-' * 24}|{'-' * 13}|", flush=True)
    results: dict[str, dict[str, float]] = {}
    runs = {"brax": ("brax sac.train (patched)", run_brax),
            "ours": ("this repo (jit + sharding)", run_ours)}
    for which, (name, run) in runs.items():
        if bench.which not in ("both", which):
            continue
        r = results[name] = run(env, cfg)
        base = results.get(runs["brax"][0], {}).get("sps")
        ratio = f"{r['sps'] / base:7.2f}" if base else f"{'-':>7}"
        print(f"| {name:<28} | {r['sps']:>12,.0f} | {ratio} | {r['wall_s']:>22.1f} | "
              f"{int(r['steps']):>11,} |", flush=True)
    return results


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
