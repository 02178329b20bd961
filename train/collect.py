"""Collect a trajectory dataset from a stochastic mix of policies.

    python -m train.collect --preset=cpu --out=datasets/pref500 --n_trajectories=1000
    python -m train.collect --preset=gpu --out=datasets/mix --sac_run=runs/baseline \
        --frac_sac=0.3 --frac_scripted=0.5 --frac_random=0.2

The paper's dataset came from a stochastic policy whose behaviour varied: preferences
are only informative if the two trajectories of a pair differ in ways people care
about. The default mix is therefore deliberately uneven in quality:

* ``scripted`` (65 %): the pick-and-place controller plus temporally correlated
  (AR(1)) action noise whose size is drawn per trajectory from ``scripted_noise``. Low
  noise gives clean lifts and placements, medium noise fumbles, drags and pushes the
  cup, high noise knocks it over or never reaches it.
* ``push`` (20 %): :class:`PushController` slides the cup along the floor to the goal
  (plus the same kind of noise) — the "solution" a distance reward invites and people
  rate lower than a lift, so the data must show it.
* ``random`` (15 %): pure AR(1) noise actions; the robot wanders, sometimes bumps the cup.
* ``sac`` (0 % unless ``--sac_run`` is given): a trained SAC policy's own stochastic
  actions plus AR(1) noise — the behaviour the reward model must learn to judge.

Rollouts are one jitted program: ``jit(vmap(episode))`` over a batch, each episode a
``lax.scan`` over the fixed horizon; every source is evaluated and selected per
trajectory with ``where`` (all are cheap next to the physics), so a mix costs one
compilation. Per-trajectory seeds, sources and noise parameters go in the manifest.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jp
import numpy as np

from common import io
from common.cli import ConfigError, parse_config, to_dict
from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.rollout import episode_success, scan_episodes
from mjx_stretch.scripted import ScriptedController, grasp_point_action
from train.dataset import TrajectoryDataset, make_dataset, save_dataset

# A plan draws from the first four; "sac_mean" (the SAC policy's mean action) is for
# callers that mix mean and sampled episodes of one policy in one batch (train.online).
SOURCES = ("random", "scripted", "sac", "push", "sac_mean")


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """What to collect and from which policies (fractions are normalised to sum 1)."""

    out: str = "datasets/pref500"
    n_trajectories: int = 1000
    seed: int = 0
    batch_size: int = 50              # episodes per jitted call (memory, not results)
    frac_random: float = 0.15
    frac_scripted: float = 0.65
    frac_sac: float = 0.0
    frac_push: float = 0.2
    # Per-trajectory AR(1) action noise: std drawn uniformly in (lo, hi), and the
    # step-to-step correlation rho in (lo, hi). rho near 1 = slow drifts (purposeful-
    # looking mistakes), rho 0 = white jitter (jerky motion).
    scripted_noise: tuple[float, float] = (0.0, 0.12)
    scripted_rho: tuple[float, float] = (0.0, 0.95)
    random_noise: tuple[float, float] = (0.4, 1.0)
    random_rho: tuple[float, float] = (0.5, 0.98)
    sac_run: str = ""                 # run directory for train.sac.load_policy
    sac_noise: tuple[float, float] = (0.0, 0.5)
    sac_rho: tuple[float, float] = (0.0, 0.9)
    sac_deterministic: bool = False   # use the policy's mean action (noise still added)
    push_noise: tuple[float, float] = (0.0, 0.1)
    push_rho: tuple[float, float] = (0.0, 0.95)
    overwrite: bool = False
    skip_existing: bool = False       # an existing dataset at --out is kept (exit 0)
    env: EnvConfig = EnvConfig()

    def __post_init__(self) -> None:
        if self.n_trajectories < 1 or self.batch_size < 1:
            raise ConfigError("n_trajectories and batch_size must be >= 1")
        fr = (self.frac_random, self.frac_scripted, self.frac_sac, self.frac_push)
        if min(fr) < 0 or sum(fr) <= 0:
            raise ConfigError(f"policy fractions must be >= 0 and not all 0, got {fr}")
        if self.frac_sac > 0 and not self.sac_run:
            raise ConfigError("--frac_sac > 0 needs --sac_run=<run dir with a SAC checkpoint>")
        for name in ("scripted_noise", "scripted_rho", "random_noise", "random_rho",
                     "sac_noise", "sac_rho", "push_noise", "push_rho"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi or (name.endswith("rho") and hi >= 1):
                raise ConfigError(f"--{name}: need 0 <= lo <= hi (rho < 1), got {(lo, hi)}")


PRESETS: dict[str, Callable[[], CollectConfig]] = {
    "cpu": lambda: CollectConfig(batch_size=50),
    "gpu": lambda: CollectConfig(batch_size=500),
}


@dataclasses.dataclass(frozen=True)
class Plan:
    """Per-trajectory source, noise and seed, fixed before any rollout."""

    seeds: np.ndarray       # [N] uint32
    source: np.ndarray      # [N] int index into SOURCES
    noise_std: np.ndarray   # [N] float32
    noise_rho: np.ndarray   # [N] float32


def source_counts(n: int, fractions: Sequence[float]) -> list[int]:
    """Split ``n`` by ``fractions`` (largest remainders), so the mix is exact, not sampled."""
    f = np.asarray(fractions, np.float64) / np.sum(fractions)
    raw = f * n
    counts = np.floor(raw).astype(int)
    for i in np.argsort(-(raw - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    return counts.tolist()


def make_plan(cfg: CollectConfig) -> Plan:
    """Draw each trajectory's seed, source (shuffled) and noise parameters from cfg.seed."""
    n = cfg.n_trajectories
    rng = np.random.default_rng([cfg.seed, 0xC011])
    counts = source_counts(n, (cfg.frac_random, cfg.frac_scripted, cfg.frac_sac,
                                cfg.frac_push))
    source = rng.permutation(np.repeat(np.arange(len(counts)), counts))
    ranges = {0: (cfg.random_noise, cfg.random_rho), 1: (cfg.scripted_noise, cfg.scripted_rho),
              2: (cfg.sac_noise, cfg.sac_rho), 3: (cfg.push_noise, cfg.push_rho)}
    u = rng.random((n, 2))
    std = np.empty(n)
    rho = np.empty(n)
    for k, (nr, rr) in ranges.items():
        m = source == k
        std[m] = nr[0] + (nr[1] - nr[0]) * u[m, 0]
        rho[m] = rr[0] + (rr[1] - rr[0]) * u[m, 1]
    seeds = np.random.SeedSequence([cfg.seed, 0x5EED]).generate_state(n)
    return Plan(seeds=seeds, source=source.astype(np.int32), noise_std=std.astype(np.float32),
                noise_rho=rho.astype(np.float32))


PolicyFn = Callable[[Any, jax.Array, jax.Array, bool], jax.Array]


@dataclasses.dataclass(frozen=True)
class PushConfig:
    gain: float = 0.8
    hover_height: float = 0.17   # gripper point height while moving around the cup
    push_height: float = 0.05    # gripper point height while pushing (the cup's middle)
    standoff: float = 0.075      # m behind the cup's centre (cup radius 3.5 cm + finger)
    align_tol: float = 0.02      # m off the push line that still counts as behind the cup
    push_step: float = 0.012     # m commanded per step along the push line
    clear_height: float = 0.145  # below this the gripper does not move sideways (empty)


class PushController:
    """Slides the cup to the goal along the floor instead of lifting it.

    The other way to "solve" the task, and the one a distance-reward policy tends to
    find: people rate it lower than a lift (docs/RATERS.md), so a dataset needs such
    trajectories for preferences to teach the difference. Stateless like
    ``mjx_stretch.scripted.ScriptedController``: go high, move behind the cup on the
    goal line, descend, push along the line, rise once the cup is on the goal.
    """

    def __init__(self, env: CupPlacementEnv, config: PushConfig = PushConfig()) -> None:
        self.env = env
        self.config = config

    def act(self, state: Any) -> jax.Array:
        env, cfg, ecfg = self.env, self.config, self.env.config
        f = env.trajectory_features(state)
        grip, cup, goal = f["gripper_pos"], f["cup_pos"], f["goal_pos"]
        to_goal = goal[:2] - cup[:2]
        dist = jp.linalg.norm(to_goal)
        u = to_goal / jp.maximum(dist, 1e-6)
        behind = cup[:2] - cfg.standoff * u
        rel = grip[:2] - cup[:2]
        along = rel @ u
        across = jp.abs(rel @ jp.array([-u[1], u[0]]))
        in_line = (along < -0.5 * cfg.standoff) & (across < cfg.align_tol)
        low = grip[2] < cfg.push_height + 0.02
        at_behind = jp.linalg.norm(grip[:2] - behind) < cfg.align_tol
        done = (f["success"] > 0.5) | (dist < 0.5 * ecfg.goal_radius) | (f["cup_up"][2] < 0.8)
        pushing = in_line & low & ~done
        high = grip[2] > cfg.clear_height
        e_move = jp.where(high, behind - grip[:2], 0.0)
        e_xy = jp.where(pushing, u * jp.minimum(cfg.push_step, dist), e_move)
        e_xy = jp.where(done, 0.0, e_xy)
        z_t = jp.where((at_behind | pushing) & ~done, cfg.push_height, cfg.hover_height)
        return grasp_point_action(env, state, e_xy, z_t, -1.0, cfg.gain)


def make_rollout(env: CupPlacementEnv, sac_policy: PolicyFn | None = None,
                 sac_deterministic: bool = False) -> Callable[..., dict[str, jax.Array]]:
    """``rollout(keys [B,2], source [B], noise_std [B], noise_rho [B], sac_params)``.

    ``source`` indexes `SOURCES`: "sac" samples the SAC policy (its mean when
    ``sac_deterministic``), "sac_mean" always takes its mean. Returns a dict of batched
    arrays in the dataset's layout (docs/DATA_FORMAT.md). Jitted once; noise
    parameters and SAC parameters are data, not constants.
    """
    scripted = ScriptedController(env)
    pusher = PushController(env)
    horizon = env.config.episode_length
    act_size = env.action_size

    def policy_one(z: jax.Array, state: Any, k: jax.Array, source: jax.Array,
                   std: jax.Array, rho: jax.Array, sac_params: Any
                   ) -> tuple[jax.Array, jax.Array]:
        """One episode's action: its source policy plus AR(1) noise ``z``."""
        k_z, k_pol = jax.random.split(k)
        z = rho * z + jp.sqrt(1.0 - rho**2) * jax.random.normal(k_z, (act_size,))
        base = jp.where(source == 1, scripted.act(state), 0.0)
        base = jp.where(source == 3, pusher.act(state), base)
        if sac_policy is not None:
            a_sac = sac_policy(sac_params, state.obs, k_pol, sac_deterministic)
            base = jp.where(source == 2, a_sac, base)
            a_mean = (a_sac if sac_deterministic
                      else sac_policy(sac_params, state.obs, k_pol, True))
            base = jp.where(source == 4, a_mean, base)
        return z, jp.clip(base + std * z, -1.0, 1.0)

    def record(nxt: Any, action: jax.Array) -> dict[str, jax.Array]:
        f = jax.vmap(env.trajectory_features)(nxt)
        out = {
            "obs": nxt.obs, "actions": action, "qpos": f["qpos"], "cup_pos": f["cup_pos"],
            "cup_up": f["cup_up"], "gripper_pos": f["gripper_pos"],
            "grasped": f["grasped"], "success": nxt.metrics["success"],
            "done": nxt.done, "unstable": nxt.metrics["unstable"],
        }
        for name, v in nxt.metrics.items():
            if name.startswith("reward/"):
                out["reward_" + name[len("reward/"):]] = v
        return out

    def episodes(keys: jax.Array, source: jax.Array, std: jax.Array, rho: jax.Array,
                 sac_params: Any) -> dict[str, jax.Array]:
        k_reset, k_noise0, k_run = jax.vmap(lambda k: jax.random.split(k, 3), out_axes=1)(keys)
        state = jax.vmap(env.reset)(k_reset)
        f0 = jax.vmap(env.trajectory_features)(state)
        z0 = jax.vmap(lambda k: jax.random.normal(k, (act_size,)))(k_noise0)
        step_keys = jp.swapaxes(jax.vmap(lambda k: jax.random.split(k, horizon))(k_run), 0, 1)

        def act(z: jax.Array, s: Any, k: jax.Array) -> tuple[jax.Array, jax.Array]:
            return jax.vmap(policy_one, in_axes=(0, 0, 0, 0, 0, 0, None))(
                z, s, k, source, std, rho, sac_params)

        _, recs = scan_episodes(env, state, step_keys, act, record, carry=z0)
        traj = jax.tree.map(lambda x: jp.swapaxes(x, 0, 1), recs)  # [B, T, ...]
        first = {"obs": state.obs, "qpos": f0["qpos"], "cup_pos": f0["cup_pos"],
                 "cup_up": f0["cup_up"], "gripper_pos": f0["gripper_pos"],
                 "grasped": f0["grasped"]}
        for k, v in first.items():
            traj[k] = jp.concatenate([v[:, None], traj[k]], axis=1)
        traj["goal_pos"] = f0["goal_pos"]
        return traj

    return jax.jit(episodes)


def collect(cfg: CollectConfig, log: Callable[[str], None] = print,
            rollout: Callable[..., dict[str, jax.Array]] | None = None) -> TrajectoryDataset:
    """Run the plan in batches and assemble the dataset (not yet saved).

    ``rollout`` may be passed in (from :func:`make_rollout` for ``cfg.env``) to reuse
    a compiled program, e.g. across tests; it must match the config's SAC setting.
    """
    plan = make_plan(cfg)
    sac_policy, sac_params, sac_info = None, None, {}
    if cfg.frac_sac > 0:
        from train.sac import load_policy  # only needed (and importable) with SAC data

        sac_policy, sac_params, sac_conf = load_policy(cfg.sac_run)
        sac_info = {"run_dir": str(cfg.sac_run), "deterministic": cfg.sac_deterministic,
                    "config": io.to_json(sac_conf)}
    if rollout is None:
        rollout = make_rollout(CupPlacementEnv(cfg.env), sac_policy, cfg.sac_deterministic)
    # A batch is the dataset's size rounded up to a power of two (at most batch_size):
    # datasets of nearby sizes then share one compiled program, at under 2x the work.
    n = cfg.n_trajectories
    b = min(cfg.batch_size, 1 << (n - 1).bit_length())
    keys = np.stack([np.asarray(jax.random.PRNGKey(int(s))) for s in plan.seeds])
    chunks: list[dict[str, np.ndarray]] = []
    t0 = time.time()
    for start in range(0, n, b):
        idx = np.arange(start, start + b) % n  # pad the last batch by wrapping around
        out = rollout(jp.asarray(keys[idx]), jp.asarray(plan.source[idx]),
                      jp.asarray(plan.noise_std[idx]), jp.asarray(plan.noise_rho[idx]),
                      sac_params)
        keep = min(b, n - start)
        chunks.append({k: np.asarray(v)[:keep].astype(np.float32) for k, v in out.items()})
        log(f"collect: {start + keep}/{n} trajectories ({time.time() - t0:.1f} s)")
    arrays = {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
    names = [SOURCES[int(s)] for s in plan.source]
    manifest = {
        "name": Path(cfg.out).name,
        "seeds": plan.seeds.tolist(),
        "policy_sources": names,
        "policy_params": [{"noise_std": round(float(s), 4), "noise_rho": round(float(r), 4)}
                          for s, r in zip(plan.noise_std, plan.noise_rho, strict=True)],
        "policies": {
            "random": {"kind": "AR(1) noise actions", "noise": cfg.random_noise,
                       "rho": cfg.random_rho},
            "scripted": {"kind": "mjx_stretch.scripted.ScriptedController + AR(1) noise",
                         "noise": cfg.scripted_noise, "rho": cfg.scripted_rho},
            "sac": {"kind": "train.sac policy + AR(1) noise", "noise": cfg.sac_noise,
                    "rho": cfg.sac_rho, **sac_info},
            "push": {"kind": "train.collect.PushController + AR(1) noise",
                     "noise": cfg.push_noise, "rho": cfg.push_rho},
        },
        "env_config": to_dict(cfg.env),
        "collection": to_dict(cfg),
        "replay": "key = jax.random.PRNGKey(seed); train.collect.make_rollout(env)(key[None], "
                  "source, noise_std, noise_rho, sac_params) with SOURCES.index(source)",
    }
    return make_dataset(arrays, manifest)


def summarize(ds: TrajectoryDataset) -> dict[str, Any]:
    """Quality spread per source: success at the end, knocked over, lifted — the
    diversity that makes preferences informative."""
    a = ds.arrays
    out: dict[str, Any] = {}
    src = np.asarray(ds.policy_sources)
    for name in sorted(set(src.tolist())):
        m = src == name
        # from step 5: skips a settling bounce some resets show (reported to the env)
        lifted = (a["cup_pos"][m, 5:, 2] - a["cup_pos"][m, :1, 2]).max(axis=1) > 0.02
        moved = np.linalg.norm(a["cup_pos"][m, -1, :2] - a["cup_pos"][m, 0, :2], axis=-1) > 0.02
        out[name] = {
            "n": int(m.sum()),
            "success_final": float(episode_success(a["success"][m], a["done"][m]).mean()),
            "knocked_over": float((a["cup_up"][m, :, 2].min(axis=1) < 0.5).mean()),
            "lifted": float(lifted.mean()),
            "cup_moved": float(moved.mean()),
        }
    return out


def main(argv: Sequence[str] | None = None) -> int:
    try:
        cfg, _ = parse_config(sys.argv[1:] if argv is None else argv, PRESETS)
    except (ConfigError, ValueError) as e:
        print(f"train.collect: {e}", file=sys.stderr)
        return 2
    out = Path(cfg.out)
    if (out / "manifest.json").exists() and cfg.skip_existing and not cfg.overwrite:
        print(f"train.collect: {out} already holds a dataset; kept (--skip_existing)")
        return 0
    if (out / "manifest.json").exists() and not cfg.overwrite:
        print(f"train.collect: {out} already holds a dataset (labels may refer to it); "
              f"pass --overwrite=true to replace its trajectories", file=sys.stderr)
        return 2
    ds = collect(cfg)
    save_dataset(ds, out, overwrite=cfg.overwrite)
    print(f"train.collect: wrote {ds.n} trajectories x {ds.horizon} steps to {out}")
    for name, s in summarize(ds).items():
        print(f"  {name:9s} " + "  ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                                        for k, v in s.items()))
    return 0


if __name__ == "__main__":
    from common import cli as _cli

    _cli.run_main(main, "train.collect", (FileNotFoundError,))
