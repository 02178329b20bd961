"""`OnlineConfig`, the config of an online preference-learning run, and its presets."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from common.cli import ConfigError
from mjx_stretch.env import EnvConfig
from models.reward_model import RewardModelConfig
from train.online.queries import SELECTIONS
from train.reward.config import RewardTrainConfig
from train.sac.config import SACConfig, cpu_preset, gpu_fixed_length_preset, tiny_preset

LABELLERS = ("sim", "people")


def _reward_defaults(**kw: object) -> RewardTrainConfig:
    # Online every label should pay for the reward: none is held out (the run's own
    # measure of the reward is its agreement with the raters' hidden score on fresh
    # episodes, see train.online.loop), and refits are short since they start warm.
    base = dict(heldout_fraction=0.0, max_epochs=100, patience=10, min_pairs=4)
    base.update(kw)
    return RewardTrainConfig(**base)  # type: ignore[arg-type]


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Everything that defines an online run (all fields are command-line overridable).

    The run alternates SAC and queries: every ``query_every`` env steps (one SAC epoch:
    ``sac.num_evals`` is set to ``sac.num_timesteps // query_every``) it rolls out
    ``query_episodes`` episodes of the current policy, asks about the pairs ``selection``
    picks from ``candidates`` random pairs of them, refits the reward warm-started on
    every label so far, relabels the replay buffer, and goes on. Round 0 runs before
    the first SAC step, on the initial policy, so the first epoch already trains on a
    fitted reward (if round 0 brings enough strict pairs to fit one).
    """

    out: str = ""  # run directory; default runs/online-<selection>-<time>
    sac: SACConfig = dataclasses.field(default_factory=cpu_preset)
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    reward: RewardTrainConfig = dataclasses.field(default_factory=_reward_defaults)
    query_every: int = 6_144  # env steps between query rounds (whole SAC epochs)
    pairs_per_round: int = 16  # pairs asked in round 0; later rounds follow `decay`
    decay: float = 0.0  # round k asks round(pairs_per_round / (1 + decay * k)) pairs
    label_budget: int = 64  # pairs asked over the whole run; no round goes past it
    candidates: int = 128  # random candidate pairs per round, the selection's pool
    query_episodes: int = 32  # episodes of the current policy rolled out per round
    # Share of each round's query episodes driven by the scripted controller with
    # ``sac.guide_noise`` noise instead of the policy, so labels can compare the policy
    # with carries it has not found yet (the guide ``sac.guide_fraction`` explores
    # with); 0: the policy's own episodes only, as in Christiano et al. and PEBBLE.
    query_guided: float = 0.0
    # Share of each round's query episodes driven by the policy's mean action instead
    # of its samples: a sampled policy may never finish the task its mean finishes, so
    # the raters would only ever compare failures (the rest stay sampled, for variety).
    query_deterministic: float = 0.0
    selection: str = "disagreement"  # uniform | disagreement | entropy (train.online.queries)
    labeller: str = "sim"  # sim: the simulated pool; people: the labelling page's store
    pool: str = "default"  # sim: default | bpref | oracle | train/pools/ stem | JSON file
    people_wait_s: float = 3600.0  # people: how long one round waits for its answers
    people_poll_s: float = 10.0  # people: seconds between looks at the store
    hand_weight: float = 0.0  # env reward = hand_weight * hand-coded + learned_weight *
    learned_weight: float = 1.0  # learned: (0, 1) Christiano/PEBBLE, (1, 1) the blend
    final_episodes: int = 64  # fresh policy episodes scored at the end (true score, agreement)
    seed: int = 0  # SAC, rollouts, candidates, tie-breaking and the simulated raters

    def __post_init__(self) -> None:
        problems = []
        if self.selection not in SELECTIONS:
            problems.append(f"--selection must be one of {SELECTIONS}, got {self.selection!r}")
        if self.labeller not in LABELLERS:
            problems.append(f"--labeller must be one of {LABELLERS}, got {self.labeller!r}")
        for name in ("query_every", "pairs_per_round", "label_budget", "candidates",
                     "final_episodes"):
            if getattr(self, name) < 1:
                problems.append(f"--{name} must be >= 1, got {getattr(self, name)}")
        if self.query_episodes < 2:
            problems.append(f"--query_episodes must be >= 2, got {self.query_episodes}")
        if not 0.0 <= self.query_guided < 1.0:
            problems.append(f"--query_guided must be in [0, 1), got {self.query_guided}")
        if not 0.0 <= self.query_deterministic <= 1.0:
            problems.append(f"--query_deterministic must be in [0, 1], got "
                            f"{self.query_deterministic}")
        elif self.query_guided + self.query_deterministic > 1.0:
            problems.append(f"--query_guided + --query_deterministic = "
                            f"{self.query_guided + self.query_deterministic:g} > 1: they are "
                            f"shares of the same query episodes")
        if self.decay < 0:
            problems.append(f"--decay must be >= 0, got {self.decay}")
        if self.candidates < self.pairs_per_round:
            problems.append(f"--candidates={self.candidates} < --pairs_per_round="
                            f"{self.pairs_per_round}: the selection needs a pool to choose from")
        n_possible = self.query_episodes * (self.query_episodes - 1) // 2
        if self.pairs_per_round > n_possible:
            problems.append(f"--pairs_per_round={self.pairs_per_round} but "
                            f"{self.query_episodes} episodes make only {n_possible} pairs")
        if self.query_every % self.sac.num_envs:
            problems.append(f"--query_every={self.query_every} is not a multiple of "
                            f"--sac.num_envs={self.sac.num_envs}")
        elif self.sac.num_timesteps % self.query_every:
            problems.append(f"--sac.num_timesteps={self.sac.num_timesteps} is not a multiple "
                            f"of --query_every={self.query_every}")
        if self.people_wait_s < 0 or self.people_poll_s <= 0:
            problems.append("--people_wait_s must be >= 0 and --people_poll_s > 0")
        if problems:
            raise ConfigError("; ".join(problems))

    @property
    def num_epochs(self) -> int:
        """SAC epochs, one query round after each (while the budget lasts)."""
        return self.sac.num_timesteps // self.query_every

    def sac_config(self) -> SACConfig:
        """The SAC config the run uses: one epoch per query interval."""
        return dataclasses.replace(self.sac, num_evals=self.num_epochs)


def tiny() -> OnlineConfig:
    """Tests: seconds of SAC on a CPU, 20-step episodes, 3 rounds of 4 pairs."""
    return OnlineConfig(
        sac=dataclasses.replace(tiny_preset(), num_timesteps=320, min_replay_size=40,
                                eval_episodes=4),
        env=EnvConfig(episode_length=20),
        reward=_reward_defaults(model=RewardModelConfig(hidden_sizes=(16,), ensemble=3),
                                max_epochs=20, patience=5, batch_size=8),
        query_every=160, pairs_per_round=4, label_budget=12, candidates=16,
        query_episodes=8, final_episodes=8)


def cpu() -> OnlineConfig:
    """A few minutes on 2 CPU cores: 4 rounds of 16 pairs at 50-step episodes."""
    sac = dataclasses.replace(cpu_preset(), num_timesteps=24_576, eval_episodes=16)
    return OnlineConfig(sac=sac, env=EnvConfig(episode_length=50), query_every=6_144,
                        pairs_per_round=16, label_budget=64, candidates=128,
                        query_episodes=32, final_episodes=64)


def gpu() -> OnlineConfig:
    """One GPU: SAC's fixed-length GPU preset (a schedule of set length pays per env
    step) at 4M steps, 20 rounds, 1000 pairs (the paper's largest label set) asked 50 a
    round."""
    sac = dataclasses.replace(gpu_fixed_length_preset(), num_timesteps=4_096_000,
                              eval_episodes=256)
    return OnlineConfig(
        sac=sac, reward=_reward_defaults(max_epochs=200, patience=20),
        query_every=204_800, pairs_per_round=50, label_budget=1000, candidates=1000,
        query_episodes=256, final_episodes=512)


def from_clone(online: OnlineConfig, pretrain_updates: int, pretrain_episodes: int,
               bc_only_until: int = 0, query_deterministic: float = 0.25) -> OnlineConfig:
    """``online`` started from an offline clone of the noise-free scripted controller
    (3 rounds, DAgger after the first) whose demonstrations its clone term keeps
    sampling, unfiltered, beside SAC's loss; a quarter of each round's query episodes
    are the guide's and another quarter the policy's mean action's, so the raters
    compare finished carries (BENCHMARKS.md, "The clone before RL")."""
    sac_cfg = dataclasses.replace(
        online.sac, guide_noise=0.0, bc_weight=1.0, bc_q_filter=False, bc_relabel=True,
        bc_only_until=bc_only_until, pretrain_updates=pretrain_updates, pretrain_rounds=3,
        pretrain_episodes=pretrain_episodes, pretrain_noise=0.0, init_alpha=0.1)
    return dataclasses.replace(online, sac=sac_cfg, query_guided=0.25,
                               query_deterministic=query_deterministic)


def gpu_clone() -> OnlineConfig:
    """`gpu` from the clone (3 x 24k updates on 1024 episodes a round, clone-only for
    the first round): the clone alone already places the cup, so it trains half as long
    (2M steps): 10 rounds of 50 pairs, 500 pairs (1000 preferences)."""
    g = gpu()
    return from_clone(dataclasses.replace(g, sac=dataclasses.replace(g.sac,
                                                                     num_timesteps=2_048_000),
                                          label_budget=500),
                      pretrain_updates=24_000, pretrain_episodes=1024, bc_only_until=204_800)


PRESETS: dict[str, Callable[[], OnlineConfig]] = {"tiny": tiny, "cpu": cpu, "gpu": gpu,
                                                  "gpu_clone": gpu_clone}
