"""Draws docs/media/architecture.png, the picture in docs/ARCHITECTURE.md:
``python docs/architecture_figure.py``."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

# (package, what it holds, colour), bottom layer first.
LAYERS = [
    ("common", "cli (configs, entry points) · io (atomic writes, JSON, clock) · stats",
     "#e8e8e8"),
    ("mjx_stretch", "env (MJX cup task; the reward is an argument of the step) · rewards\n"
     "scripted · rollout (evaluation, success) · render · fidelity", "#cfe2f3"),
    ("models", "reward_model (preference MLP ensemble, Bradley-Terry, LearnedReward)",
     "#d9ead3"),
    ("train", "RL: sac · run_dir · distributed  |  reward/\nhuman feedback: collect · "
     "dataset · pairs · labels · raters · label_sim · labelling/", "#fff2cc"),
    ("eval", "evaluate (a run's success rate) · assess (success, simulated humanness, "
     "behaviour)", "#fce5cd"),
    ("study", "baseline · rlhf · paper (the study) · tables · report · layout (run dirs, "
     "DONE.json)", "#f4cccc"),
]

# Data flow of one RLHF run, drawn beside the layers: (label, layer index).
FLOW = [
    ("env + policy -> trajectories", 1),
    ("trajectories -> pairs -> labels\n(simulated raters or people)", 3),
    ("labels -> reward model params", 3),
    ("reward params -> the same\ncompiled env step -> SAC", 3),
    ("policy -> success, humanness", 4),
    ("runs -> tables and report", 5),
]


def main(out: Path = Path(__file__).parent / "media" / "architecture.png") -> Path:
    fig, ax = plt.subplots(figsize=(13, 6.2))
    ax.set_xlim(0, 13)
    ax.set_ylim(-0.4, len(LAYERS) + 0.2)
    ax.axis("off")
    for i, (name, desc, colour) in enumerate(LAYERS):
        ax.add_patch(FancyBboxPatch((0.1, i + 0.1), 8.6, 0.8, boxstyle="round,pad=0.02",
                                    fc=colour, ec="#555"))
        ax.text(0.3, i + 0.7, f"{name}/", fontsize=13, weight="bold", va="center")
        ax.text(0.3, i + 0.33, desc, fontsize=8.3, va="center")
    ax.annotate("", xy=(8.95, 0.2), xytext=(8.95, len(LAYERS) - 0.2),
                arrowprops=dict(arrowstyle="-|>", lw=2, color="#333"))
    ax.text(9.1, len(LAYERS) / 2, "imports\ngo down\nonly", fontsize=9, va="center")
    prev = None
    for k, (label, layer) in enumerate(FLOW):
        y = len(LAYERS) - 0.45 - k * (len(LAYERS) - 0.3) / len(FLOW)
        ax.text(10.3, y, label, fontsize=8.5, va="center",
                bbox=dict(boxstyle="round", fc=LAYERS[layer][2], ec="#777"))
        if prev is not None:
            ax.add_patch(FancyArrowPatch((10.2, prev - 0.18), (10.2, y + 0.18),
                                         arrowstyle="-|>", mutation_scale=12, color="#555"))
        prev = y
    ax.text(10.2, len(LAYERS) - 0.05, "data of one RLHF round", fontsize=10, weight="bold")
    ax.text(0.1, -0.25, "A learned reward changes data, not the program: the env step, "
            "SAC and evaluation compile once for every reward.", fontsize=9, style="italic")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return out


if __name__ == "__main__":
    print(main())
