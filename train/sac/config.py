"""`SACConfig`, the config of a SAC run, with its presets, and the names of the
fields that set a run's schedule or its networks.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable


# --------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Everything that defines a SAC run (all fields are command-line overridable).

    A training step is one env step of all ``num_envs`` envs followed by
    ``grad_updates_per_step`` SGD steps on minibatches of ``batch_size``; so the
    replay ratio is ``grad_updates_per_step * batch_size / num_envs`` samples per
    collected transition.  The run is split into ``num_evals`` jitted epochs, each
    followed by an evaluation, a metrics record and a progress line.
    """

    num_envs: int = 16
    num_timesteps: int = 30_000
    episode_length: int | None = None  # None: the env's config.episode_length
    batch_size: int = 256
    grad_updates_per_step: int = 4
    learning_rate: float = 3e-4
    alpha_learning_rate: float = 3e-4
    init_alpha: float = 1.0
    discounting: float = 0.97
    reward_scaling: float = 1.0
    tau: float = 0.005
    min_replay_size: int = 1024  # no SGD until this many transitions are stored
    max_replay_size: int = 100_000
    hidden_sizes: tuple[int, ...] = (256, 256)
    critic_hidden_sizes: tuple[int, ...] | None = None  # Q MLP widths; None: hidden_sizes
    layer_norm: bool = False  # LayerNorm in policy and Q MLPs (steadier at high replay ratio)
    # Networks' matmuls and activations: float32, or bfloat16 (weights, Adam state and
    # the observation normaliser stay float32; the cast is inside each network's apply).
    network_dtype: str = "float32"
    # n-step returns: the critic's target sums up to n rewards (cut at an episode's end)
    # before bootstrapping with discounting**n; 1 is ordinary one-step SAC.
    n_step: int = 1
    normalize_observations: bool = True
    # Guided exploration (jump-start RL, Uchendu et al. 2023): this share of training
    # episodes begins under the caller's guide policy (make_trainer's ``guide``, e.g. a
    # scripted controller) for a random number of steps before SAC's policy takes over,
    # so the replay holds states SAC's own noise rarely reaches (a cup in the gripper).
    # 0 turns it off. Evaluation never uses the guide.
    guide_fraction: float = 0.0
    # Env steps (all envs) over which the longest hand-over falls linearly from a whole
    # episode to none, so the policy learns to finish, then to start, the task.
    guide_until: int = 1_000_000
    guide_noise: float = 0.1  # std of the Gaussian noise on the guide's actions
    # Q-filtered behaviour cloning on the guide's stored transitions (train.sac.losses):
    # the actor's loss adds this x mean|Q| x the squared distance between its mean action
    # and the guide's where the critic prefers the guide's. Needs guide_fraction > 0;
    # 0 turns it off (plain SAC).
    bc_weight: float = 0.0
    # Clone only where the critic rates the guide's action above the policy's (Nair et
    # al.'s Q filter); False clones every guided transition, for a critic that has not
    # yet learned what the guide's actions are worth.
    bc_q_filter: bool = True
    # Env steps (all envs) during which the actor learns by cloning the guide alone
    # (a behaviour-cloning warm start; needs bc_weight > 0): a critic that has only
    # seen a policy that cannot carry rates the guide's first steps of a carry below
    # keeping still, so the Q filter alone would drop them. 0: no warm start.
    bc_only_until: int = 0
    # Clone the guide's action at every stored state, the policy's own included (DAgger,
    # Ross et al. 2011): a cloned carry drifts off the guide's states, and only labels
    # on the states the policy reaches teach it to recover. Needs a stateless guide
    # (a pure function of the env state, as the scripted controller is) and bc_weight > 0.
    bc_relabel: bool = False
    # Offline cloning of the guide before RL's first step (the supervised stage of
    # InstructGPT's recipe; DART and DAgger against compounding error): round 0 records
    # pretrain_episodes of the guide acting with pretrain_noise, each later round as many
    # of the clone's own, all labelled with the noise-free guide, and every round adds
    # pretrain_updates SGD steps on all labels so far. A clone fitted beside SAC gets
    # too few updates to place the cup. With bc_weight > 0 the clone term keeps
    # sampling these labels beside SAC's loss. 0 updates: no pretraining. Needs a
    # guide. A fine-tune (init_from) starts from its source and does not pretrain.
    pretrain_updates: int = 0
    pretrain_rounds: int = 3
    pretrain_episodes: int = 128
    pretrain_noise: float = 0.3
    seed: int = 0
    num_evals: int = 10  # epochs; one evaluation after each
    eval_episodes: int = 64
    deterministic_eval: bool = True
    checkpoint_every: int = 1  # epochs between checkpoints; the last epoch is always saved
    keep_checkpoints: int = 3
    checkpoint_replay: bool = True  # save replay buffer + env states (exact resume)

    def validate(self, num_devices: int = 1) -> None:
        """Refuse configs the loop cannot run, with the reason."""
        problems = []
        for name in ("num_envs", "num_timesteps", "batch_size", "grad_updates_per_step",
                     "max_replay_size", "num_evals", "eval_episodes", "checkpoint_every"):
            if getattr(self, name) <= 0:
                problems.append(f"{name} must be positive (got {getattr(self, name)})")
        if self.num_envs % num_devices:
            problems.append(f"num_envs={self.num_envs} is not divisible by {num_devices} "
                            "devices")
        if self.batch_size % num_devices:
            problems.append(f"batch_size={self.batch_size} is not divisible by {num_devices} "
                            "devices")
        if self.num_envs > 0 and self.batch_size > 0 and (
            self.num_envs % self.batch_size and self.batch_size % self.num_envs
        ):
            problems.append(
                f"batch_size={self.batch_size} and num_envs={self.num_envs}: one must divide "
                "the other (the replay samples evenly across envs)"
            )
        if self.max_replay_size < self.num_envs:
            problems.append(f"max_replay_size={self.max_replay_size} < num_envs={self.num_envs}")
        cap = (self.max_replay_size // max(self.num_envs, 1)) * self.num_envs
        if self.min_replay_size > cap:
            problems.append(f"min_replay_size={self.min_replay_size} > replay capacity {cap}")
        if self.num_timesteps >= 2**31 - 2**24:
            problems.append("num_timesteps must stay below 2**31 (int32 step counters)")
        if not 0.0 < self.tau <= 1.0:
            problems.append(f"tau must be in (0, 1] (got {self.tau})")
        if self.bc_only_until < 0:
            problems.append(f"bc_only_until must be >= 0 (got {self.bc_only_until})")
        if self.init_alpha <= 0:
            problems.append(f"init_alpha must be positive (got {self.init_alpha})")
        if self.episode_length is not None and self.episode_length <= 0:
            problems.append(f"episode_length must be positive (got {self.episode_length})")
        for name in ("learning_rate", "alpha_learning_rate", "reward_scaling"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                problems.append(f"{name} must be a positive number (got {v})")
        if not (math.isfinite(self.discounting) and 0.0 < self.discounting <= 1.0):
            problems.append(f"discounting must be in (0, 1] (got {self.discounting})")
        for name in ("hidden_sizes", "critic_hidden_sizes"):
            sizes = getattr(self, name)
            if sizes is None and name == "critic_hidden_sizes":
                continue
            if not sizes or any(int(h) <= 0 for h in sizes):
                problems.append(f"{name} must be one or more positive widths (got "
                                f"{None if sizes is None else tuple(sizes)})")
        if not (math.isfinite(self.guide_fraction) and 0.0 <= self.guide_fraction <= 1.0):
            problems.append(f"guide_fraction must be in [0, 1] (got {self.guide_fraction})")
        if self.guide_until <= 0:
            problems.append(f"guide_until must be positive (got {self.guide_until})")
        if not (math.isfinite(self.guide_noise) and self.guide_noise >= 0):
            problems.append(f"guide_noise must be >= 0 (got {self.guide_noise})")
        if not (math.isfinite(self.bc_weight) and self.bc_weight >= 0):
            problems.append(f"bc_weight must be >= 0 (got {self.bc_weight})")
        elif self.bc_only_until and not self.bc_weight > 0:
            problems.append(f"bc_only_until={self.bc_only_until} needs bc_weight > 0")
        elif self.bc_relabel and not self.bc_weight > 0:
            problems.append("bc_relabel clones the guide's labels: it needs bc_weight > 0")
        elif (self.bc_weight > 0 and self.guide_fraction == 0 and not self.bc_relabel
              and not self.pretrain_updates):
            problems.append(f"bc_weight={self.bc_weight} clones the guide's transitions: "
                            "it needs guide_fraction > 0 (or bc_relabel, or pretraining)")
        if self.pretrain_updates < 0 or self.pretrain_rounds < 1 or self.pretrain_episodes < 1:
            problems.append(f"pretrain_updates must be >= 0 and pretrain_rounds and "
                            f"pretrain_episodes >= 1 (got {self.pretrain_updates}, "
                            f"{self.pretrain_rounds}, {self.pretrain_episodes})")
        if not (math.isfinite(self.pretrain_noise) and self.pretrain_noise >= 0):
            problems.append(f"pretrain_noise must be >= 0 (got {self.pretrain_noise})")
        if self.network_dtype not in ("float32", "bfloat16"):
            problems.append(f"network_dtype must be float32 or bfloat16 (got "
                            f"{self.network_dtype!r})")
        rows = self.max_replay_size // max(self.num_envs, 1)
        if not (isinstance(self.n_step, int) and 1 <= self.n_step <= max(rows, 1)):
            problems.append(f"n_step must be an int from 1 to the replay's {rows} rows a "
                            f"env (got {self.n_step!r})")
        if problems:
            raise ValueError("invalid SACConfig: " + "; ".join(problems))


def cpu_preset() -> SACConfig:
    """CI-sized: 16 envs, ~25k steps; about a minute at ~700 cup-env steps/s."""
    return SACConfig(
        num_envs=16, num_timesteps=24_576, batch_size=256, grad_updates_per_step=2,
        min_replay_size=1024, max_replay_size=32_768, hidden_sizes=(128, 128),
        num_evals=4, eval_episodes=16, checkpoint_every=2,
    )


def gpu_fixed_length_preset() -> SACConfig:
    """One GPU, for runs of a set length (the study's baseline, fine-tunes and online
    schedules), which pay per env step: 1024 envs, 8 updates of 1024 samples per 1024
    new (replay ratio 8), the highest step rate (acting, not the updates, is most of its
    step: BENCHMARKS.md, "The profile on one H100"). Evaluated every 600k of its 6M steps."""
    return SACConfig(
        num_envs=1024, num_timesteps=6_000_000, batch_size=1024, grad_updates_per_step=8,
        learning_rate=3e-4, discounting=0.97, reward_scaling=1.0, min_replay_size=32_768,
        max_replay_size=2_097_152, hidden_sizes=(256, 256, 256), layer_norm=True,
        num_evals=10, eval_episodes=512, checkpoint_every=5,
    )


def gpu_preset() -> SACConfig:
    """One GPU, for a run trained until it succeeds (`make train-baseline PRESET=gpu`):
    the setting of `bench.sac_sweep` that reached 95% success soonest in wall-clock
    (BENCHMARKS.md, "Time to result on one GPU"). Batches of 8192 cost about a fifth of
    the step rate but reach 95% on fewer samples; its 3.6M steps (evaluated every 360k)
    leave room past the samples it first passed 95% on, so a run ends above it."""
    return dataclasses.replace(gpu_fixed_length_preset(), batch_size=8192,
                               num_timesteps=3_600_000)


def tiny_preset() -> SACConfig:
    """Smoke tests: seconds on a CPU."""
    return SACConfig(
        num_envs=4, num_timesteps=512, batch_size=32, grad_updates_per_step=1,
        min_replay_size=64, max_replay_size=1024, hidden_sizes=(16, 16), num_evals=2,
        eval_episodes=4,
    )


PRESETS: dict[str, Callable[[], SACConfig]] = {
    "cpu": cpu_preset, "gpu": gpu_preset, "tiny": tiny_preset,
}


# Fields that change how long a run is, not what its compiled programs compute.
_SCHEDULE_FIELDS = ("num_timesteps", "num_evals", "seed", "checkpoint_every",
                    "keep_checkpoints", "checkpoint_replay")


_NETWORK_FIELDS = ("hidden_sizes", "critic_hidden_sizes", "layer_norm",
                   "normalize_observations")
