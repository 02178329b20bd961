"""Online preference learning: labels asked for during SAC training, on the current
policy's own episodes (Christiano et al. 2017; PEBBLE, Lee et al. 2021), with active
query selection (B-Pref's disagreement and entropy against uniform).

    python -m train.online --preset=cpu --selection=entropy --out=runs/online-entropy
    python -m train.online --preset=gpu --label_budget=1000 --selection=disagreement
    python -m train.online --preset=gpu_clone   # from the scripted controller's clone

docs/ONLINE.md has the design and what the run writes. The parts (each imports only
those above it):

* `train.online.queries`: candidate pairs, the ensemble's pair probabilities and the
  selection rules (`select`, `SELECTIONS`), the per-round schedule (`pairs_in_round`).
* `train.online.config`: `OnlineConfig` and its presets (`PRESETS`: tiny, cpu, gpu,
  gpu_clone), `from_clone` (a config started from the scripted controller's clone).
* `train.online.loop`: the loop, `run_online` (`OnlineResult`).
* `train.online.cli`: the command line, `main` (``python -m train.online``).
"""

from train.online.config import PRESETS, OnlineConfig, from_clone
from train.online.queries import SELECTIONS, candidate_pairs, pair_probabilities, select

__all__ = ["OnlineConfig", "PRESETS", "SELECTIONS", "candidate_pairs", "from_clone",
           "pair_probabilities", "select"]
