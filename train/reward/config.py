"""The reward model's training config, `RewardTrainConfig` (saved with the model), and
its presets."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from common.cli import ConfigError
from models.reward_model import MODES, RewardModelConfig


@dataclasses.dataclass(frozen=True)
class RewardTrainConfig:
    """Everything that made a reward model (saved with it). Paths are for the CLI.

    The architecture is ``model``, the :class:`models.reward_model.RewardModelConfig`
    stored with the model: ``--model.ensemble=3``, ``--model.hidden_sizes=64,64``.
    """

    dataset: str = ""
    labels: str = ""  # default: <dataset>/labels
    out: str = ""  # default: runs/reward_models/<dataset name>
    test_labels: str = ""  # optional extra held-out labels, reported as test_*
    # bradley_terry (Christiano et al.: P(a > b) = sigmoid(R_a - R_b), the pair's own
    # likelihood) | classifier (the paper: each trajectory "preferred or not" alone).
    # bench.reward_personas: with input_sparsity, Bradley-Terry learns rules about one
    # quantity the classifier does not (docs/REWARD_MODEL.md).
    mode: str = "bradley_terry"
    include_ties: bool = False
    model: RewardModelConfig = dataclasses.field(default_factory=RewardModelConfig)
    bootstrap: bool = False  # resample each member's training pairs (Christiano et al.)
    # Pairs set aside before anything is fit: no member trains or early-stops on them,
    # so their accuracy (with its interval) is the one reported; 0 turns it off.
    heldout_fraction: float = 0.2
    val_fraction: float = 0.2  # used by one shared split (ensemble 1 or cross_validate=false)
    cross_validate: bool = True  # ensemble > 1: member m validates on fold m of `ensemble`
    min_pairs: int = 4  # fewer strict pairs than this cannot be split meaningfully
    seed: int = 0
    learning_rate: float = 1e-3
    weight_decay: float = 1e-2
    batch_size: int = 32  # pairs per minibatch
    max_epochs: int = 300
    patience: int = 30
    # Group-lasso weight on each input feature's first-layer weights (train.reward.loop
    # `input_penalty`): 0 off; larger keeps fewer inputs (docs/REWARD_MODEL.md: how the
    # default was chosen).
    input_sparsity: float = 0.03
    # Values of input_sparsity to choose from by cross-validation: one fit per value, the
    # one with the lowest out-of-fold loss is kept (empty: input_sparsity as given). How
    # strongly to prune inputs depends on the rule and the label count.
    sparsity_grid: tuple[float, ...] = ()
    match_hand_scale: bool = True  # map the learned reward onto the hand-coded reward's stats

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {MODES}, got {self.mode!r}")
        if not 0.0 <= self.heldout_fraction < 1.0:
            raise ConfigError(f"--heldout_fraction must be in [0, 1), got "
                              f"{self.heldout_fraction}")
        if not 0.0 < self.val_fraction < 1.0:
            raise ConfigError(f"--val_fraction must be in (0, 1), got {self.val_fraction}")
        for name in ("batch_size", "max_epochs", "patience", "min_pairs"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"--{name} must be >= 1, got {getattr(self, name)}")
        if (self.learning_rate <= 0 or self.weight_decay < 0 or self.input_sparsity < 0
                or any(v < 0 for v in self.sparsity_grid)):
            raise ConfigError("--learning_rate must be > 0, --weight_decay, "
                              "--input_sparsity and --sparsity_grid >= 0")

    @property
    def folds(self) -> int:
        """Number of cross-validation folds (0: one shared train/validation split)."""
        return self.model.ensemble if self.cross_validate and self.model.ensemble >= 2 else 0


PRESETS: dict[str, Callable[[], RewardTrainConfig]] = {
    # The model is tiny either way; the presets differ in how long training may run.
    "cpu": RewardTrainConfig,
    "gpu": lambda: RewardTrainConfig(max_epochs=500, patience=50),
}
