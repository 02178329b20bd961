"""How precisely can SAC's policy network clone the scripted controller before RL?

Every guided run lost its carries: the policy's imitation of the guide drops the cup,
and the raters punish a dropped cup more than a pushed one. This bench separates the
imitation from RL: for each setting it builds a SAC trainer whose only work is the
offline clone a fresh run starts with (`SACConfig.pretrain_*`: the noise-free guide's
labels on the guide's own states, executed with noise as DART does, then DAgger rounds
on the clone's own states), runs it, and evaluates the clone's deterministic success
with the trainer's evaluation program. The table says how many updates, which noise
and how many rounds a clone needs before RL starts from it.

    python -m bench.clone_precision                       # CPU-sized
    python -m bench.clone_precision --noise=0,0.1 --updates=8000,32000 --rounds=1,3
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import sys
import time
from pathlib import Path
from typing import Any

import jax

from common import cli
from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.scripted import guide_policy
from train import sac


@dataclasses.dataclass(frozen=True)
class CloneBenchConfig:
    """Options of the clone bench (sizes default to the CPU preset's policy network)."""

    hidden_sizes: tuple[int, ...] = (128, 128)  # the policy MLP's widths
    layer_norm: bool = False  # LayerNorm in the policy MLP (the GPU preset has it)
    episodes: int = 128  # episodes recorded per round (SACConfig.pretrain_episodes)
    # Std of the Gaussian noise on the executed actions (the labels are the noise-free
    # guide's), rounds (1: the guide's episodes only; more: DAgger) and SGD steps a
    # round: the table has a row for every combination.
    noise: tuple[float, ...] = (0.0, 0.1)
    rounds: tuple[int, ...] = (1, 3)
    updates: tuple[int, ...] = (8000, 32000)
    batch_size: int = 256
    eval_episodes: int = 64
    seed: int = 0
    out: str = ""  # a JSON file for the table's rows (optional)

    def __post_init__(self) -> None:
        if min(self.episodes, self.batch_size, self.eval_episodes) < 1:
            raise ValueError("--episodes, --batch_size and --eval_episodes must be >= 1")
        if not self.updates or min(self.updates) < 1 or not self.rounds or min(self.rounds) < 1:
            raise ValueError(f"--updates and --rounds must be counts >= 1, got "
                             f"{self.updates} and {self.rounds}")
        if not self.noise or min(self.noise) < 0:
            raise ValueError(f"--noise must be one or more stds >= 0, got {self.noise}")


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    cfg, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv),
                              {"default": CloneBenchConfig}, "default")
    env = CupPlacementEnv(EnvConfig())
    guide = guide_policy(env)
    rp = env.reward_params
    print(f"clone bench: policy {cfg.hidden_sizes}{' + LayerNorm' if cfg.layer_norm else ''}"
          f", {cfg.episodes} episodes a round, batch {cfg.batch_size}, {cfg.eval_episodes} "
          f"evaluation episodes; device {jax.devices()[0].device_kind}")
    print("| noise | rounds | updates a round | last loss | rollouts' success by round | "
          "success | grasped at end | cup-goal m | s |")
    print("|---|---|---|---|---|---|---|---|---|")
    rows: list[dict[str, Any]] = []
    for noise, rounds, updates in itertools.product(cfg.noise, cfg.rounds, cfg.updates):
        t0 = time.perf_counter()
        sac_cfg = dataclasses.replace(
            sac.tiny_preset(), hidden_sizes=cfg.hidden_sizes, layer_norm=cfg.layer_norm,
            batch_size=cfg.batch_size, eval_episodes=cfg.eval_episodes, seed=cfg.seed,
            pretrain_updates=updates, pretrain_rounds=rounds, pretrain_episodes=cfg.episodes,
            pretrain_noise=noise)
        trainer = sac.make_trainer(env, sac_cfg, guide=guide)
        state = trainer.init(jax.random.PRNGKey(cfg.seed), rp)
        state, rec = sac.run_pretrain(trainer, state, rp)
        res = trainer.evaluation(sac.policy_params(state), rp, cfg.eval_episodes, cfg.seed + 1)
        row = dict(noise=noise, rounds=rounds, updates=updates,
                   loss=rec["pretrain/loss"][-1],
                   rollout_success=rec["pretrain/rollout_success"],
                   success=res.success_rate, grasped=res.final_metrics["grasped"],
                   cup_goal_dist=res.final_metrics["cup_goal_dist"],
                   wall_s=time.perf_counter() - t0)
        rows.append(row)
        by_round = " / ".join(f"{x:.0%}" for x in row["rollout_success"])
        print(f"| {noise:g} | {rounds} | {updates:,} | {row['loss']:.4f} | {by_round} | "
              f"{row['success']:.1%} | {row['grasped']:.1%} | {row['cup_goal_dist']:.3f} | "
              f"{row['wall_s']:.0f} |", flush=True)
    if cfg.out:
        Path(cfg.out).parent.mkdir(parents=True, exist_ok=True)
        Path(cfg.out).write_text(json.dumps({"config": dataclasses.asdict(cfg), "rows": rows,
                                             "device": jax.devices()[0].device_kind},
                                            indent=1))
    return rows


if __name__ == "__main__":
    from common.process import set_defaults

    set_defaults()  # before any JAX computation
    main()
