"""Train the preference reward model; save and load it with orbax.

    python -m train.reward --dataset=datasets/NAME [--labels=datasets/NAME/labels]
        --out=runs/.../reward_model [--mode=classifier|bradley_terry] [--model.ensemble=3]
        [--include_ties=false] [--test_labels=...] [--model.hidden_sizes=64,64] ...

What it does, and why:

* **Labels -> pairs.** Each labeller's last answer per pair is kept (a person may change
  their mind), skips are dropped, ties ("indistinguishable") are dropped unless
  ``include_ties`` (then their target is 0.5, B-Pref's "equally preferable"). The paper
  dropped them and found that better.
* **Split by pair, seeded.** All answers about one pair go to the same side, so a pair
  labelled by several raters cannot leak from training into validation. With an
  ensemble (default 5 members) the split is cross-validation: member m validates on
  fold m and trains on the rest, so the ensemble uses every label and every label gets
  an out-of-fold prediction (the held-out accuracy is over all labels, not a 20 %
  slice: with the paper's 50 pairs a single split validates on 10 pairs).
* **Whole epochs are one jitted call** (``lax.scan`` over shuffled minibatches of pairs);
  Python only decides early stopping between epochs.
* **Early stopping on validation loss** (per ensemble member, best weights kept),
  decoupled weight decay (``optax.adamw`` on kernels: L2 that does not fight Adam's
  per-parameter scaling), and an optional bootstrap resample per member.
* **Held-out accuracy on pairs**: for each strict held-out pair, is the trajectory with
  the higher logit the one the labeller preferred? (Out-of-fold member with
  cross-validation, the normalised ensemble, i.e. the ordering SAC's return follows,
  with one split; ``test_*`` metrics always use the ensemble.) The classifier mode also
  reports the paper's per-trajectory accuracy (``sigmoid(logit) > 0.5`` vs the boolean).
* **Reward normalisation** (``NormStats``): each member's step score is standardised
  over all steps of the dataset, the member average is then mapped onto the mean/std
  of the hand-coded reward's per-step total over the same steps (when the dataset
  stores it), so SAC's hyperparameters carry over from the baseline.

A checkpoint directory holds ``reward_model.json`` (format version, architecture,
sizes, the training config), ``params/`` (orbax: MLP weights + normalisation stats),
``metrics.json`` (results and the per-epoch curves) and ``accuracy.png`` (the paper's
Fig. 5). :func:`load_reward_model` checks all of it and says what is wrong.

The parts (each imports only those above it):

* `train.reward.config`: `RewardTrainConfig` (what made a model, saved with it) and
  its presets (`PRESETS`).
* `train.reward.data`: labels -> pairs (`PairTable`, `pair_table`), the seeded split
  by pair (`split_pairs`, `fold_pairs`, `member_masks`), the checks on the arrays, the
  hand-coded reward's per-step statistics (`hand_step_stats`) and synthetic
  preferences with a known hidden score (`synthetic_preferences`).
* `train.reward.metrics`: per-epoch and out-of-fold metrics (`member_evaluation`,
  `out_of_fold_metrics`), the ensemble's held-out metrics (`pair_metrics`,
  `oracle_accuracy`, `evaluate_preferences`) and the curve (`plot_accuracy_curve`).
* `train.reward.loop`: the training loop, `train_reward_model` (`TrainResult`).
* `train.reward.model_file`: the model directory, `save_reward_model`,
  `load_reward_model`, `FORMAT_VERSION` and the file names.
* `train.reward.cli`: the command line, `main` (``python -m train.reward``).
"""

from __future__ import annotations

from train.reward.cli import main
from train.reward.config import PRESETS, RewardTrainConfig
from train.reward.data import (
    PairTable,
    SyntheticPreferences,
    fold_pairs,
    hand_step_stats,
    member_masks,
    pair_table,
    split_pairs,
    synthetic_preferences,
)
from train.reward.loop import TrainResult, input_penalty, train_reward_model
from train.reward.metrics import (
    evaluate_preferences,
    member_evaluation,
    oracle_accuracy,
    out_of_fold_metrics,
    pair_metrics,
    plot_accuracy_curve,
)
from train.reward.model_file import (
    CURVE_PNG,
    FORMAT_VERSION,
    METRICS_JSON,
    MODEL_JSON,
    PARAMS_DIR,
    load_reward_model,
    save_reward_model,
)

__all__ = [
    "RewardTrainConfig", "PRESETS",
    "PairTable", "pair_table", "split_pairs", "fold_pairs", "member_masks", "hand_step_stats",
    "SyntheticPreferences", "synthetic_preferences",
    "member_evaluation", "out_of_fold_metrics", "pair_metrics", "oracle_accuracy",
    "evaluate_preferences", "plot_accuracy_curve",
    "TrainResult", "train_reward_model", "input_penalty",
    "FORMAT_VERSION", "MODEL_JSON", "PARAMS_DIR", "METRICS_JSON", "CURVE_PNG",
    "save_reward_model", "load_reward_model",
    "main",
]
