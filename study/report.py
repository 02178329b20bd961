"""The study's report: ``report.md`` and ``report.html`` side by side (`write_report`,
which also saves ``results.json``), the markdown and HTML tables, the machine's
`versions`, and the media: frame strips (the paper's Figs. 1-2) and videos of each
policy's kept episodes.
"""

from __future__ import annotations

import html
import json
import platform
import shutil
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import cli, io
from common.stats import PAPER
from mjx_stretch.env import EnvConfig
from study import layout
from study.tables import (
    pct,
    policy_label,
    table_behaviour,
    table_iii,
    table_iii_order,
    table_one,
    table_overoptimisation,
    table_two,
)
from train import run_dir as rd


# ------------------------------------------------------------------------------ media
# ``cfg`` below is a `study.paper.PaperConfig`; typed Any, since study.paper imports
# this module and importing it back would be a cycle.
def render_media(cfg: Any, root: Path, results: dict[str, Any]) -> None:
    """Frame strips (the paper's Figs. 1-2) and videos from the kept episodes.

    Needs an OpenGL context (``MUJOCO_GL=egl``); where there is none (the GPU machine
    here) the report is written without them and ``--render_only=true`` adds them later.
    """
    for name, res in results.items():
        data = np.load(root / res["episodes"])
        strip = root / layout.MEDIA / f"{name}_strip.png"
        video = root / layout.MEDIA / f"{name}.mp4"
        frame_strip(data["qpos"][0], data["goal_pos"][0], cfg.env, strip)
        n = cfg.video_episodes
        write_policy_video(data["qpos"][:n], data["goal_pos"][:n], cfg.env, video)


def frame_strip(qpos: np.ndarray, goal: np.ndarray, env_cfg: EnvConfig, path: Path,
                n_frames: int = 6) -> Path:
    """Frames of one rollout side by side."""
    import mediapy

    from mjx_stretch.render import render_trajectory

    idx = np.linspace(0, len(qpos) - 1, n_frames).round().astype(int)
    frames = render_trajectory(qpos[idx], goal, env_cfg, height=180, width=240)
    path.parent.mkdir(parents=True, exist_ok=True)
    io.atomic_write(path, lambda tmp: mediapy.write_image(tmp, np.concatenate(list(frames),
                                                                        axis=1)))
    return path


def write_policy_video(qpos: np.ndarray, goal: np.ndarray, env_cfg: EnvConfig,
                       path: Path) -> Path:
    from mjx_stretch.render import render_trajectories, tile, write_video

    return write_video(path, tile(render_trajectories(qpos, goal, env_cfg)),
                       fps=1.0 / env_cfg.control_dt)


# ------------------------------------------------------------------------------ report
def label_budget_figure(results: dict[str, Any], path: Path) -> bool:
    """Success and humanness against the labels used, a line per family (Table III's
    variants), the references as horizontal lines. Drawn (True) when some family has
    runs at two budgets or more."""
    lines: dict[str, list[tuple[int, float, float]]] = {}
    for name, res in results.items():
        family = layout.family_of(name)
        if family and "_pool_" not in name and res.get("labels_used"):
            k, n = res["success"]["successes"], res["success"]["n_episodes"]
            lines.setdefault(family, []).append(
                (res["labels_used"], k / n, res["humanness"]["mean"]))
    if not any(len(pts) > 1 for pts in lines.values()):
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    # Families often coincide (every one from scratch at 0% success): a marker and a
    # dash of its own each, so a line drawn over another still shows.
    markers, dashes = "osD^vP*X", ("-", "--", "-.", ":")
    for i, (family, pts) in enumerate(lines.items()):
        pts.sort()
        x = [p[0] for p in pts]
        for ax, col in zip(axes, (1, 2), strict=True):
            ax.plot(x, [p[col] for p in pts], marker=markers[i % len(markers)],
                    ls=dashes[i % len(dashes)], mfc="none", ms=7, label=family)
    budgets = sorted({p[0] for pts in lines.values() for p in pts})
    for ref, style in (("baseline", "k--"), ("scripted", "g:"), ("oracle", "r-.")):
        if ref in results:
            r = results[ref]
            s = r["success"]
            axes[0].axhline(s["successes"] / s["n_episodes"], color=style[0],
                            ls=style[1:], lw=1, label=ref)
            axes[1].axhline(r["humanness"]["mean"], color=style[0], ls=style[1:], lw=1,
                            label=ref)
    axes[0].set(xscale="log", xlabel="labels used (pairs)", ylabel="success",
                ylim=(-0.02, 1.02), title="task success")
    axes[1].set(xscale="log", xlabel="labels used (pairs)", ylabel="humanness (1-5)",
                ylim=(1, 5), title="simulated humanness")
    for ax in axes:
        ax.set_xticks(budgets, [f"{b}\n({2 * b} prefs)" for b in budgets])
        ax.minorticks_off()
    axes[1].legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    try:
        io.atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)
    return True


def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def sac_evaluations(runs: dict[str, Path]) -> dict[str, list[dict[str, Any]]]:
    """Each SAC run's evaluation records (metrics.jsonl), by label: the baseline's own
    directory, an RLHF run's ``sac/`` or each round's."""
    out: dict[str, list[dict[str, Any]]] = {}
    for name, run in runs.items():
        dirs = [run] if (run / rd.METRICS_FILE).exists() else sorted(
            p.parent for p in run.glob(f"**/{layout.SAC}/{rd.METRICS_FILE}"))
        for d in dirs:
            inner = d != run and d.parent != run  # a round's run: round<r>/sac
            label = policy_label(name) + (f" ({d.parent.name})" if inner else "")
            out[label] = [r for r in rd.read_metrics(d) if r.get("eval/return") is not None]
    return out


def versions() -> dict[str, str]:
    import importlib.metadata as md

    import jax

    out = {"python": platform.python_version(), "device": jax.devices()[0].device_kind,
           "backend": jax.default_backend()}
    for pkg in ("jax", "mujoco", "mujoco-mjx", "brax", "flax", "optax", "orbax-checkpoint",
                "numpy", "scipy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def write_report(root: Path, cfg: Any, results: dict[str, Any],
                 runs: dict[str, Path], wall_s: float, preset: str,
                 trained_on: Sequence[dict[str, Any]] = (),
                 vers: dict[str, str] | None = None) -> tuple[Path, Path]:
    """report.md and report.html side by side, from the same blocks.

    ``trained_on``: the calls that trained (``timing.json``), whose machine the report
    names - a report re-rendered on a CPU machine still says where the numbers came from.
    ``vers``: this machine's `versions()`.
    """
    media = root / layout.MEDIA
    media.mkdir(parents=True, exist_ok=True)
    figures = []
    for name, run in runs.items():
        for src, label in ((run / "reward_curve.png", "reward and success curve"),
                           (run / "reward_model" / "accuracy.png", "classifier accuracy"),
                           (run / "round0" / "reward_model" / "accuracy.png",
                            "classifier accuracy, round 0"),
                           (run / "sac" / "reward_curve.png", "reward and success curve"),
                           (run / "round1" / "sac" / "reward_curve.png",
                            "reward and success curve, round 1")):
            if src.exists():
                dst = media / f"{name}_{src.parent.name}_{src.name}"
                shutil.copyfile(src, dst)
                figures.append((f"{policy_label(name)}: {label}", dst))
    t1h, t1r, t1s = table_one(results)
    t3h, t3r, t3s = table_iii(results, table_iii_order(results))
    budget_fig = media / "label_budget.png"
    if label_budget_figure(results, budget_fig):
        figures.insert(0, ("Success and humanness against the label budget", budget_fig))
    watch = sac_evaluations(runs)
    toh, tor = table_overoptimisation(watch)
    warnings = [f"{label}: {r['warning/overoptimisation']}" for label, evals in watch.items()
                for r in evals if r.get("warning/overoptimisation")]
    t2h, t2r, t2s = table_two(results)
    tbh, tbr = table_behaviour(results)
    acc_rows = []
    for name, run in runs.items():
        for mpath in sorted(run.glob("**/reward_model/metrics.json")):
            m = json.loads(mpath.read_text())
            n_pairs = m.get("n_pairs", m.get("labels", {}).get("strict", "?"))
            paper_acc = {"rlhf_small": PAPER["classifier_accuracy"][100],
                         "rlhf_large": PAPER["classifier_accuracy"][1000]}.get(name)
            # The raters' own agreement with their noise-free score on the same
            # held-out pairs; else the pool's expected agreement on the dataset.
            held = "heldout" if "heldout_accuracy" in m else "val"  # older models: val
            ceiling = m.get(f"{held}_oracle_accuracy")
            agreement = sorted((mpath.parent.parent / "dataset" / "eval").glob(
                "sim_agreement_s*.json"))
            if ceiling is None and agreement:
                ceiling = json.loads(agreement[0].read_text()).get("agreement_ceiling")
            acc = pct(m.get(f"{held}_accuracy"))
            if held == "heldout":
                lo, hi = m["heldout_accuracy_ci95"]
                acc += f" ({lo:.1%}-{hi:.1%}), {m['heldout_n_strict']} pairs"
            acc_rows.append([
                f"{policy_label(name)} ({mpath.parent.parent.name})", str(n_pairs),
                f"{paper_acc:.1%}" if paper_acc else "-",
                acc if held == "heldout" else "-", pct(m.get("val_accuracy")),
                pct(m.get("train_accuracy")), pct(ceiling)])
    stats = {"table_one": t1s, "table_two": t2s, "table_iii": t3s,
             "overoptimisation_warnings": warnings}
    vers = vers or versions()
    io.write_json(root / layout.RESULTS_FILE, {"results": results, "stats": stats,
                                                 "config": cli.to_dict(cfg),
                                                 "versions": vers, "wall_s": wall_s,
                                                 "calls": list(trained_on)})
    trained = [c["versions"] for c in trained_on]
    devices = sorted({f"{v['device']} ({v['backend']})" for v in trained})
    where = ", ".join(devices) or f"{vers['device']} ({vers['backend']})"
    n_calls = f" over {len(trained_on)} calls" if len(trained_on) > 1 else ""
    blocks: list[tuple[str, Any]] = [
        ("h1", "Reproducing 'RLHF for a Stretch RE1 cup task' in JAX"),
        ("p", f"Preset `{preset}`; trained on {where}; wall-clock {wall_s / 60:.1f} min "
              f"for the whole study{n_calls}; this report written on {vers['device']} "
              f"({vers['backend']}). Every humanness rating here is simulated: people are "
              "modelled by the simulated rater pool of docs/RATERS.md. The paper's 20 "
              "trials are, here, the first 20 of each policy's evaluation episodes; the "
              "paper rated one RLHF policy, so its rating stands beside both of ours."),
        ("h2", "Table I: task success"),
        ("table", (t1h, t1r)),
        ("h2", "Table II: humanness (1-5)"),
        ("table", (t2h, t2r)),
        ("h2", "Preference classifier: held-out accuracy"),
        ("table", (["model", "pairs", "paper",
                    "held-out accuracy (95% CI): pairs no member was fit or stopped on",
                    "out-of-fold (validation)", "training", "raters' own agreement ceiling"],
                   acc_rows)),
        ("h2", "How each policy moved the cup"),
        ("table", (tbh, tbr)),
        ("h2", "Table III: the oracle's upper bound and other rater pools"),
        ("p", "The oracle trains SAC on the simulated raters' hidden score itself (a "
              "diagnostic: no learned run sees it). If even it does not lift the cup, the "
              "limit is on the RL side; if it does, it is the reward model and its data. "
              "Re-runs against other pools are labelled by, and also rated by, that pool "
              "(its own score weights), the baseline beside them rated by it too."),
        ("table", (t3h, t3r)),
        ("h2", "Overoptimisation watch: proxy against gold"),
        ("p", "Gold is the raters' score of each evaluation episode, which every SAC run "
              "reports and only the oracle is paid (Gao et al. 2022); the third panel of "
              "each reward curve below plots it beside the proxy return. "
              + (f"WARNING: the proxy rose while gold fell in {len(warnings)} evaluation "
                 "window(s): " + "; ".join(warnings) if warnings else
                 "No run's proxy rose while its gold fell.")),
        ("table", (toh, tor)),
        ("h2", "Figures"),
    ]
    for caption, path in figures:
        blocks.append(("img", (caption, path.relative_to(root))))
    for name in results:
        strip, video = media / f"{name}_strip.png", media / f"{name}.mp4"
        if strip.exists():
            blocks.append(("img", (f"{policy_label(name)}: one rollout",
                                   strip.relative_to(root))))
        if video.exists():
            blocks.append(("video", (policy_label(name), video.relative_to(root))))
    blocks += [("h2", "Configuration"), ("pre", json.dumps(cli.to_dict(cfg), indent=1)),
               ("h2", "Versions"),
               ("pre", json.dumps({"training": trained[-1] if trained else vers,
                                   "report": vers}, indent=1))]
    md_lines, html_parts = [], []
    for kind, value in blocks:
        if kind in ("h1", "h2"):
            md_lines.append(("# " if kind == "h1" else "## ") + value)
            html_parts.append(f"<{kind}>{html.escape(value)}</{kind}>")
        elif kind == "p":
            md_lines.append(value)
            html_parts.append(f"<p>{html.escape(value)}</p>")
        elif kind == "table":
            md_lines.append(_md_table(*value))
            html_parts.append(_html_table(*value))
        elif kind == "img":
            md_lines.append(f"![{value[0]}]({value[1]})")
            html_parts.append(f"<figure><img src='{value[1]}' alt='{html.escape(value[0])}'>"
                              f"<figcaption>{html.escape(value[0])}</figcaption></figure>")
        elif kind == "video":
            md_lines.append(f"[video: {value[0]}]({value[1]})")
            html_parts.append(f"<figure><video src='{value[1]}' controls loop muted "
                              f"width='480'></video><figcaption>{html.escape(value[0])}"
                              "</figcaption></figure>")
        elif kind == "pre":
            md_lines.append(f"```\n{value}\n```")
            html_parts.append(f"<pre>{html.escape(value)}</pre>")
        md_lines.append("")
    md_path, html_path = root / layout.REPORT_MD, root / layout.REPORT_HTML
    io.write_text(md_path, "\n".join(md_lines))
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
             "padding:4px 8px;font-size:14px}th{background:#eee}img{max-width:100%}"
             "pre{background:#f6f6f6;padding:1em;overflow:auto;font-size:12px}")
    io.write_text(html_path, f"<!doctype html><html><head><meta charset='utf-8'><title>"
                         f"RLHF Stretch report</title><style>{style}</style></head><body>"
                         + "\n".join(html_parts) + "</body></html>")
    return md_path, html_path
