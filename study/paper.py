"""``make paper``: the whole study in one command, and its report.

    python -m study.paper --preset=cpu|gpu --run_root=runs [--name=paper]
        [--baseline_run=runs/...]   # reuse a trained baseline
        [--policies=baseline,rlhf_large]   # train only these in this call

1. the baseline: SAC on the hand-coded reward (`study.baseline`);
2. the paper's RLHF: preference classifiers on 50 and 500 simulated pairs (100 and
   1000 preferences), SAC from scratch on each learned reward (`study.rlhf`);
3. ours: RLHF as fine-tuning of the baseline on hand-coded + learned reward, with a
   second round of preferences on the fine-tuned policy's own behaviour;
4. evaluation of every policy (and of the scripted controller, as a humanlike
   reference): success over the paper's 20 trials and over 1000, two-proportion
   z-tests against the baseline, simulated humanness with Student and Welch t-tests,
   behaviour measures;
5. ``report.md`` and ``report.html`` in the run directory, with each table beside the
   paper's numbers, the figures, the configs and the versions.
"""

from __future__ import annotations

import dataclasses
import html
import json
import platform
import shutil
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import cli, io
from common.stats import PAPER, format_p, t_tests, two_proportion_z_test, wilson_interval
from mjx_stretch.env import EnvConfig
from study import layout
from train import run_dir as rd
from train import sac

# The 100-preference run goes last: it matters least, so a run cut short by a time
# limit loses it first. Ours needs the baseline (and reuses rlhf_large's labels).
TRAIN_ORDER = ("baseline", "rlhf_large", "ours", "rlhf_small")


@dataclasses.dataclass(frozen=True)
class PaperConfig:
    name: str = "paper"
    baseline_run: str = ""  # reuse a trained baseline run directory
    # What this call trains and assesses, trained in the order of TRAIN_ORDER whatever
    # the order here. A study can be split over several calls (machines with a time
    # limit per command) that share one run root: a later call keeps what exists.
    policies: str = "baseline,rlhf_large,ours,rlhf_small"
    small_pairs: int = 50  # the paper's 100 preferences
    large_pairs: int = 500  # the paper's 1000 preferences
    trials: int = 20  # the paper's evaluation
    eval_episodes: int = 1000
    render: bool = True  # frame strips and videos (needs MUJOCO_GL=egl)
    include_scripted: bool = True  # assess the scripted controller as a reference
    render_only: bool = False  # add strips/videos to a finished run, rewrite the report
    rated_episodes: int = 24
    ours_hand_weight: float = 1.0
    ours_learned_weight: float = 1.0
    ours_rounds: int = 2
    env: EnvConfig = dataclasses.field(default_factory=EnvConfig)
    baseline_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    rlhf_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    finetune_sac: sac.SACConfig = dataclasses.field(default_factory=sac.cpu_preset)
    collect_batch: int = 50

    def __post_init__(self) -> None:
        if max(self.trials, self.rated_episodes) > self.eval_episodes:
            raise cli.ConfigError("--trials and --rated_episodes must not exceed "
                                  "--eval_episodes")
        if min(self.small_pairs, self.large_pairs, self.trials, self.rated_episodes) < 1:
            raise cli.ConfigError("pair counts, --trials and --rated_episodes must be >= 1")
        unknown = set(self.policy_list) - set(TRAIN_ORDER)
        if unknown or not self.policy_list:
            raise cli.ConfigError(f"--policies must be a comma list of {TRAIN_ORDER}, got "
                                  f"{self.policies!r}")

    @property
    def policy_list(self) -> tuple[str, ...]:
        return tuple(p.strip() for p in self.policies.split(",") if p.strip())



def _p(p: float) -> str:
    """'= 0.0012' or '< 1e-300' after a p in a table cell."""
    text = format_p(p)
    return text if text.startswith("<") else f"= {text}"

def cpu_config() -> PaperConfig:
    """A full report within minutes on two CPU cores (the numbers mean little)."""
    tiny = dataclasses.replace(sac.cpu_preset(), num_timesteps=8_192, num_evals=2,
                               eval_episodes=8, min_replay_size=512)
    return PaperConfig(
        env=EnvConfig(episode_length=80), small_pairs=10, large_pairs=30,
        eval_episodes=64, rated_episodes=12, trials=20,
        baseline_sac=dataclasses.replace(tiny, num_timesteps=16_384, num_evals=4),
        rlhf_sac=tiny, finetune_sac=tiny, ours_rounds=1,
    )


def gpu_config() -> PaperConfig:
    """One H100: the real study. Every SAC run has 489 steps an epoch of 1024 envs, so
    all of them share one compiled program (`shared_trainer`)."""
    # One checkpoint a run (the latest), so a run directory travels in a few MB.
    base = dataclasses.replace(sac.gpu_preset(), checkpoint_replay=False, checkpoint_every=1,
                               keep_checkpoints=1)
    return PaperConfig(
        baseline_sac=dataclasses.replace(base, num_timesteps=3_500_000, num_evals=7),
        rlhf_sac=dataclasses.replace(base, num_timesteps=1_500_000, num_evals=3),
        finetune_sac=dataclasses.replace(base, num_timesteps=1_000_000, num_evals=2),
        collect_batch=100, ours_rounds=1,
    )


PRESETS = {"cpu": cpu_config, "gpu": gpu_config}


def _log(msg: str) -> None:
    print(f"[paper] {msg}", flush=True)


# ------------------------------------------------------------------------------ running
def shared_trainer(cfg: PaperConfig) -> Any:
    """One compiled SAC program for the baseline and every RLHF run.

    The baseline trains on the hand-coded reward expressed as a learned reward with
    blend (1, 0); every RLHF run swaps in its own reward params. Valid when the SAC
    configs differ only in schedule (see `train.sac.reschedule`); else ``None``.
    """
    from study import rlhf

    env = rlhf.hand_coded_as_learned(rlhf.RLHFConfig(env=cfg.env))
    try:
        trainer = sac.make_trainer(env, cfg.rlhf_sac)
        for other in (cfg.baseline_sac, cfg.finetune_sac):
            sac.check_trainer_fits(sac.reschedule(trainer, env, other), env, other)
    except ValueError as e:
        _log(f"SAC configs differ beyond their schedule, one program each ({e})")
        return None
    return trainer


def train_baseline(cfg: PaperConfig, root: Path, preset: str, trainer: Any) -> Path:
    from study import baseline

    out = root / layout.BASELINE
    if layout.is_done(out):
        _log(f"baseline: {out} finished before, kept")
        return out
    if cfg.baseline_run:
        return Path(cfg.baseline_run)
    bcfg = baseline.BaselineConfig(sac=cfg.baseline_sac, env=cfg.env,
                                   eval_episodes=cfg.eval_episodes)
    # The shared trainer's env is the hand-coded reward as a (1, 0) learned blend.
    baseline.run(bcfg, out, preset=preset, resume=(out / rd.CONFIG_FILE).exists(),
                 env=trainer.env if trainer else None, trainer=trainer)
    layout.mark_done(out)
    return out


def run_rlhf(cfg: PaperConfig, root: Path, name: str, n_pairs: int, variant: str,
             baseline: Path, trainer: Any = None,
             programs: dict[str, Any] | None = None) -> tuple[Path, Any]:
    from study import rlhf

    out = root / name
    is_ours = variant == "finetune"
    rcfg = rlhf.RLHFConfig(
        n_pairs=n_pairs, variant=variant, baseline_run=str(baseline) if is_ours else "",
        hand_weight=cfg.ours_hand_weight if is_ours else 0.0,
        learned_weight=cfg.ours_learned_weight if is_ours else 1.0,
        rounds=cfg.ours_rounds if is_ours else 1, env=cfg.env,
        eval_episodes=cfg.eval_episodes,
        rated_episodes=cfg.rated_episodes,
        collect=dataclasses.replace(rlhf.CollectConfig(), batch_size=cfg.collect_batch),
        sac=cfg.finetune_sac if is_ours else cfg.rlhf_sac,
        stages=("collect", "label", "reward", "sac"),
    )
    large = root / "rlhf_large" / layout.DATASET
    if is_ours and layout.is_done(large / layout.LABELS):
        # Round 0 of ours sees the very preferences the paper's 1000-preference model
        # saw; only what it does with them differs.
        rcfg = dataclasses.replace(rcfg, dataset=str(large), labels=str(
            layout.sim_labels(large, rcfg.seed)))
    _log(f"{name}: {n_pairs} pairs, variant {variant}")
    _, trainer = rlhf.run(rcfg, out, trainer, programs)
    return out, trainer


def existing_baseline(cfg: PaperConfig, root: Path, needed: bool) -> Path:
    """The baseline of an earlier call (or ``--baseline_run``) when this one trains none."""
    if cfg.baseline_run:
        return Path(cfg.baseline_run)
    out = root / layout.BASELINE
    if needed and not layout.is_done(out):
        raise cli.ConfigError(f"ours fine-tunes the baseline, and {out} holds no finished "
                              "baseline: add baseline to --policies or give --baseline_run")
    return out


def record_call(root: Path, preset: str, call: dict[str, Any] | None) -> dict[str, Any]:
    """Append this call's wall-clock and machine to ``timing.json``; the study's
    wall-clock is the sum over the calls that trained (a report-only call adds none)."""
    path = root / layout.TIMING_FILE
    calls = json.loads(path.read_text())["calls"] if path.exists() else []
    timing = {"preset": preset, "wall_s": sum(c["wall_s"] for c in calls), "calls": calls}
    if call is not None:
        calls.append(call)
        timing["wall_s"] += call["wall_s"]
        io.write_json(path, timing)
    return timing


def final_policy(run: Path) -> Path:
    """The SAC directory of an RLHF run (its last round) or the baseline itself."""
    rounds = sorted(run.glob(f"round*/{layout.SAC}"))
    if rounds:
        return rounds[-1]
    return run / layout.SAC if (run / layout.SAC).exists() else run


def assess(assessor: Any, policies: dict[str, Path | None], root: Path) -> dict[str, Any]:
    """Assess policies (kept in ``assess/<name>/``), in the order given; keep 4
    episodes of each for the frame strips and videos."""
    results: dict[str, Any] = {}
    for name, run in policies.items():
        stage = layout.assessment(root, name)
        if layout.is_done(stage):
            results[name] = json.loads((stage / layout.ASSESSMENT_FILE).read_text())
            continue
        res, ds = assessor.assess(run)
        episodes = root / layout.MEDIA / f"{name}_episodes.npz"
        io.atomic_write(episodes, lambda tmp, ds=ds: np.savez_compressed(
            tmp, qpos=ds.arrays["qpos"][:4], goal_pos=ds.arrays["goal_pos"][:4]))
        res["episodes"] = str(episodes.relative_to(root))
        io.write_json(stage / layout.ASSESSMENT_FILE, res)
        layout.mark_done(stage)
        results[name] = res
        _log(f"assess {name}: success {res['success']['success_rate']:.1%} over "
             f"{res['success']['n_episodes']}, humanness {res['humanness']['mean']:.2f}")
    return results


def render_media(cfg: PaperConfig, root: Path, results: dict[str, Any]) -> None:
    """Frame strips (the paper's Figs. 1-2) and videos from the kept episodes.

    Needs an OpenGL context (``MUJOCO_GL=egl``); where there is none (the GPU machine
    here) the report is written without them and ``--render_only=true`` adds them later.
    """
    for name, res in results.items():
        data = np.load(root / res["episodes"])
        strip = root / layout.MEDIA / f"{name}_strip.png"
        video = root / layout.MEDIA / f"{name}.mp4"
        frame_strip(data["qpos"][0], data["goal_pos"][0], cfg.env, strip)
        write_policy_video(data["qpos"], data["goal_pos"], cfg.env, video)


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


# ------------------------------------------------------------------------------ tables
POLICY_LABELS = {
    "baseline": "Without human feedback (SAC, hand-coded reward)",
    "rlhf_small": "RLHF, 100 preferences (paper's method)",
    "rlhf_large": "RLHF, 1000 preferences (paper's method)",
    "ours": "Ours: RLHF as fine-tuning of the baseline, hand-coded + learned reward",
    "scripted": "Scripted pick-and-place (reference, not learned)",
}


def table_one(results: dict[str, Any]) -> tuple[list[str], list[list[str]], dict[str, Any]]:
    paper = {"baseline": PAPER["success"]["baseline"], "rlhf_small": PAPER["success"][
        "rlhf_100"], "rlhf_large": PAPER["success"]["rlhf_1000"]}
    base = results["baseline"]
    b20 = base["trials"]["successes"], base["trials"]["n"]
    bN = _count(base)
    header = ["policy", "paper (20 trials)", f"first {b20[1]} of the {bN[1]} episodes",
              f"{bN[1]} episodes (95% CI)",
              f"z-test vs baseline, {b20[1]} trials", f"z-test, {bN[1]}"]
    rows, stats = [], {}
    for name, res in results.items():
        t = res["trials"]
        k, n = _count(res)
        lo, hi = wilson_interval(k, n)
        p_paper = paper.get(name)
        cells = [POLICY_LABELS.get(name, name),
                 f"{p_paper[0] / p_paper[1]:.0%}" if p_paper else "-",
                 f"{t['successes']}/{t['n']} = {t['successes'] / t['n']:.0%}",
                 f"{k / n:.1%} ({lo:.1%}-{hi:.1%})"]
        if name == "baseline":
            cells += ["-", "-"]
        else:
            z20 = two_proportion_z_test(*b20, t["successes"], t["n"])
            zN = two_proportion_z_test(*bN, k, n)
            stats[name] = {"z20": dataclasses.asdict(z20), "zN": dataclasses.asdict(zN)}
            cells += [f"z = {z20.z:.2f}, p {_p(z20.p_value)}",
                      f"z = {zN.z:.2f}, p {_p(zN.p_value)}"]
        rows.append(cells)
    return header, rows, stats


def _count(res: dict[str, Any]) -> tuple[int, int]:
    s = res["success"]
    return int(s["successes"]), int(s["n_episodes"])


def table_two(results: dict[str, Any]) -> tuple[list[str], list[list[str]], dict[str, Any]]:
    # The paper rated one RLHF policy (people, 1-5); its number stands beside both of
    # ours, marked, and every rating of ours is a simulated rater's.
    paper = {"baseline": PAPER["humanness"]["baseline"], "rlhf_small": PAPER["humanness"][
        "rlhf"], "rlhf_large": PAPER["humanness"]["rlhf"]}
    base = results["baseline"]["humanness"]["ratings"]
    header = ["policy", "paper, people: mean (sd)", "simulated raters: mean (sd), n",
              "Student t vs baseline", "Welch t vs baseline",
              "simulated raters' score, rated episodes"]
    rows, stats = [], {}
    for name, res in results.items():
        h = res["humanness"]
        p = paper.get(name)
        paper_cell = f"{p[0]:.2f} ({p[1]:.2f})" if p else "-"
        if name in ("rlhf_small", "rlhf_large"):
            paper_cell += " (its one RLHF policy)"
        cells = [POLICY_LABELS.get(name, name), paper_cell,
                 f"{h['mean']:.2f} ({h['sd']:.2f}), {h['n']}"]
        if name == "baseline" or h["n"] < 2 or len(base) < 2:
            cells += ["-", "-"]
        else:
            t = t_tests(h["ratings"], base)
            stats[name] = dataclasses.asdict(t)
            cells += [f"t = {t.student_t:.2f}, p {_p(t.student_p)}",
                      f"t = {t.welch_t:.2f}, p {_p(t.welch_p)}"]
        cells.append(f"{h['score_mean']:.2f}")
        rows.append(cells)
    return header, rows, stats


def table_behaviour(results: dict[str, Any]) -> tuple[list[str], list[list[str]]]:
    keys = [("max_tilt_deg", "max tilt (deg)", "{:.1f}"),
            ("lifted_fraction", "travel lifted", "{:.0%}"),
            ("cup_path_m", "cup path (m)", "{:.2f}"),
            ("path_efficiency", "path efficiency", "{:.2f}"),
            ("gripper_jerk", "gripper jerk (m/s^3)", "{:.1f}"),
            ("knocked_over", "knocked over", "{:.0%}"),
            ("time_to_place_s", "time to place (s)", "{:.1f}")]
    header = ["policy"] + [k[1] for k in keys]
    rows = []
    for name, res in results.items():
        b = res["behaviour"]
        rows.append([POLICY_LABELS.get(name, name)] + [
            fmt.format(b[k]) if _finite(b.get(k)) else "-" for k, _, fmt in keys])
    return header, rows


# ------------------------------------------------------------------------------ report
def _md_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>"
                   for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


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


def write_report(root: Path, cfg: PaperConfig, results: dict[str, Any],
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
                figures.append((f"{POLICY_LABELS.get(name, name)}: {label}", dst))
    t1h, t1r, t1s = table_one(results)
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
            ceiling = m.get("val_oracle_accuracy")
            agreement = sorted((mpath.parent.parent / "dataset" / "eval").glob(
                "sim_agreement_s*.json"))
            if ceiling is None and agreement:
                ceiling = json.loads(agreement[0].read_text()).get("agreement_ceiling")
            acc_rows.append([
                f"{POLICY_LABELS.get(name, name)} ({mpath.parent.parent.name})", str(n_pairs),
                f"{paper_acc:.1%}" if paper_acc else "-",
                _pct(m.get("val_accuracy")), _pct(ceiling)])
    stats = {"table_one": t1s, "table_two": t2s}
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
        ("table", (["model", "pairs", "paper", "held-out accuracy",
                    "raters' own agreement ceiling"], acc_rows)),
        ("h2", "How each policy moved the cup"),
        ("table", (tbh, tbr)),
        ("h2", "Figures"),
    ]
    for caption, path in figures:
        blocks.append(("img", (caption, path.relative_to(root))))
    for name in results:
        strip, video = media / f"{name}_strip.png", media / f"{name}.mp4"
        if strip.exists():
            blocks.append(("img", (f"{POLICY_LABELS.get(name, name)}: one rollout",
                                   strip.relative_to(root))))
        if video.exists():
            blocks.append(("video", (POLICY_LABELS.get(name, name), video.relative_to(root))))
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


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and bool(np.isfinite(x))


def _pct(x: Any) -> str:
    return f"{float(x):.1%}" if _finite(x) else "-"


def main(argv: Sequence[str] | None = None) -> dict[str, Any]:
    argv = list(sys.argv[1:] if argv is None else argv)
    values, _ = cli.split_argv(argv)
    preset = values.get("preset", "cpu")
    cfg, extra = cli.parse_config(argv, PRESETS, "cpu", passthrough=("run_root",))
    root = Path(extra.get("run_root", "runs")) / cfg.name
    root.mkdir(parents=True, exist_ok=True)
    _log(f"run directory {root} (re-running continues where it stopped)")
    t0 = time.perf_counter()
    runs = {name: root / name for name in ("baseline", "rlhf_small", "rlhf_large", "ours")}
    wanted = cfg.policy_list
    from eval.assess import AssessConfig, Assessor

    assessor = Assessor(cfg.env, AssessConfig(n_episodes=cfg.eval_episodes,
                                              n_trials=cfg.trials, n_rated=cfg.rated_episodes))
    # Each policy is assessed as soon as it exists, so a run cut short still reports
    # what it finished (re-running, or --render_only, completes the report).
    if not cfg.render_only:
        if "baseline" not in wanted:
            runs["baseline"] = baseline = existing_baseline(cfg, root, needed="ours" in wanted)
        shared = trainer = shared_trainer(cfg)
        if "baseline" in wanted:
            runs["baseline"] = baseline = train_baseline(cfg, root, preset, trainer)
            assess(assessor, {"baseline": baseline}, root)
        programs: dict[str, Any] = {}
        if "rlhf_large" in wanted:
            _, trainer = run_rlhf(cfg, root, "rlhf_large", cfg.large_pairs, "paper",
                                  baseline, trainer, programs)
            assess(assessor, {"rlhf_large": final_policy(runs["rlhf_large"])}, root)
        if "ours" in wanted:
            # Without a shared program, ours (another SAC config) compiles its own.
            run_rlhf(cfg, root, "ours", cfg.large_pairs, "finetune", baseline, shared,
                     programs)
            assess(assessor, {"ours": final_policy(runs["ours"])}, root)
        if "rlhf_small" in wanted:
            run_rlhf(cfg, root, "rlhf_small", cfg.small_pairs, "paper", baseline, trainer,
                     programs)
            assess(assessor, {"rlhf_small": final_policy(runs["rlhf_small"])}, root)
    finals = {name: final_policy(run) for name, run in runs.items()}
    policies: dict[str, Path | None] = {
        name: final for name, final in finals.items()
        if layout.is_done(layout.assessment(root, name)) or layout.is_done(final)}
    if cfg.include_scripted:
        policies["scripted"] = None
    results = assess(assessor, policies, root)
    vers = versions()
    timing = record_call(root, preset, None if cfg.render_only else {
        "wall_s": time.perf_counter() - t0, "policies": list(wanted), "versions": vers})
    wall = timing["wall_s"]
    if cfg.render or cfg.render_only:
        render_media(cfg, root, results)
    md_path, html_path = write_report(root, cfg, results, runs, wall, preset,
                                      trained_on=timing["calls"], vers=vers)
    _log(f"report: {md_path} and {html_path} ({wall / 60:.1f} min)")
    return results


if __name__ == "__main__":
    cli.run_main(main, "study.paper", (rd.RunDirError, FileNotFoundError))
