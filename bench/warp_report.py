"""Tables of a `bench/gpu_warp.sh` run: MJX's Warp backend against its JAX backend.

    python -m bench.warp_report results/warp_h100

Reads the run's JSON (``warp_jax.json`` and ``warp.json`` from `bench.warp_physics`,
``sweep_*.json`` from `bench.sac_sweep`) and prints, as markdown: env steps/s per
backend and batch, the scripted controller's success with how far each backend leaves
the cups from where JAX leaves them (same seeds, so the same starts), the held cup,
and each SAC run's time to 90% and 95% success.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import cli


def _load(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def merged(run_dir: Path) -> dict[str, Any]:
    """Rows, scripted and held results of every ``warp*.json`` of the run, by backend."""
    out: dict[str, Any] = {"device": None, "rows": [], "scripted": {}, "held": {}}
    for path in sorted(run_dir.glob("warp*.json")):
        d = _load(path)
        out["device"] = out["device"] or d.get("device")
        out["rows"] += d.get("rows", [])
        out["scripted"].update(d.get("scripted", {}))
        out["held"].update(d.get("held", {}))
    return out


def cup_distance_mm(scripted: dict[str, Any], name: str, ref: str = "jax") -> dict[str, float]:
    """Median, 90th percentile and largest distance (mm) between where ``name`` and
    ``ref`` leave the cups after the same scripted episodes."""
    a = np.asarray(scripted[name]["cup_final"])
    b = np.asarray(scripted[ref]["cup_final"])
    d = 1000.0 * np.linalg.norm(a - b, axis=-1)
    return {"median": float(np.median(d)), "p90": float(np.quantile(d, 0.9)),
            "max": float(d.max())}


def report(run_dir: Path) -> str:
    m = merged(run_dir)
    sweeps = [(path, _load(path)) for path in sorted(run_dir.glob("sweep_*.json"))]
    device = m["device"] or next((d.get("device") for _, d in sweeps if d.get("device")), None)
    # A table with no rows is left out: a run of some stages (STAGES=sac) has only sweeps.
    lines = [f"device: {device}"]
    if m["rows"]:
        lines += ["", "| backend | batch | compile s | control steps/s | vs JAX |",
                  "|---|---|---|---|---|"]
    jax_sps = {r["batch"]: r["control_steps_per_s"] for r in m["rows"]
               if r["impl"] == "jax" and "control_steps_per_s" in r}
    for r in m["rows"]:
        if "control_steps_per_s" not in r:
            lines.append(f"| {r['impl']} | {r['batch']:,} | | error: {r.get('error', '?')} | |")
            continue
        ratio = (f"{r['control_steps_per_s'] / jax_sps[r['batch']]:.2f}x"
                 if r["batch"] in jax_sps else "")
        lines.append(f"| {r['impl']} | {r['batch']:,} | {r['compile_s']:.1f} | "
                     f"{r['control_steps_per_s']:,.0f} | {ratio} |")
    if m["scripted"]:
        lines += ["", "| backend | scripted success | 95% interval | unstable | cups vs JAX: "
                  "median mm | p90 mm | max mm |", "|---|---|---|---|---|---|---|"]
    for name, s in m["scripted"].items():
        if "error" in s:
            lines.append(f"| {name} | error: {s['error']} | | | | | |")
            continue
        lo, hi = s["success_ci95"]
        dist = (cup_distance_mm(m["scripted"], name) if name != "jax" and "jax" in m["scripted"]
                else None)
        cols = (f"{dist['median']:.1f} | {dist['p90']:.1f} | {dist['max']:.1f}" if dist
                else "| |")
        lines.append(f"| {name} | {s['successes']}/{s['episodes']} = {s['success_rate']:.1%} | "
                     f"{lo:.1%}-{hi:.1%} | {s['unstable']} | {cols} |")
    if m["held"]:
        lines += ["", "| backend | motion | grips | worst slip mm | median slip mm | "
                  "holding at end |", "|---|---|---|---|---|---|"]
    for name, h in m["held"].items():
        for motion, r in h.items():
            if not isinstance(r, dict):
                lines.append(f"| {name} | {motion} | error: {r} | | | |")
                continue
            lines.append(f"| {name} | {motion} ({r['hold_s']:.0f} s) | {r['seeds']} | "
                         f"{r['worst_slip_mm']:.1f} | {r['median_slip_mm']:.1f} | "
                         f"{r['holding_at_end']}/{r['seeds']} |")
    if sweeps:
        lines += ["", "| file | run | trainer | compile s | to 90% s | to 95% s | final success | "
                  "env steps | env steps/s (most) |", "|---|---|---|---|---|---|---|---|---|"]
    to95: dict[tuple[str, str], list[tuple[str, float]]] = {}  # (env impl, run) -> times
    for path, d in sweeps:
        impl = d.get("sweep", {}).get("env_impl", "?")
        for r in d["rows"]:
            reached = r.get("reached", {})
            if "0.95" in reached:
                run = r["run"].removeprefix("brax:")
                to95.setdefault((impl, run), []).append(
                    (f"{r['impl']} ({path.name})", reached["0.95"]["wall_s"]))
            t = [f"{reached[k]['wall_s']:.1f}" if k in reached else "-" for k in ("0.90", "0.95")]
            comp = f"{r['compile_s']:.1f}" if r.get("compile_s") is not None else "-"
            sps = max((e["sps"] for e in r.get("evals", []) if e.get("sps")), default=None)
            final = r.get("final_success")
            lines.append(f"| {path.name} ({impl}) | {r['run']} | {r['impl']} | {comp} | {t[0]} | "
                         f"{t[1]} | {'-' if final is None else f'{final:.1%}'} | "
                         f"{r['env_steps']:,} | {'-' if sps is None else f'{sps:,.0f}'} |")
    # brax's sac.train against ours on the same settings and backend: the time ratio.
    lines.append("")
    for (impl, run), times in sorted(to95.items()):
        brax = [t for who, t in times if who.startswith("brax")]
        for who, t in times:
            if brax and not who.startswith("brax"):
                lines.append(f"time to 95%, {run} on {impl}: brax {brax[0]:.1f} s, ours "
                             f"{t:.1f} s [{who}]: brax / ours = {brax[0] / t:.2f}x  ")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> str:
    args = list(sys.argv[1:] if argv is None else argv)
    if len(args) != 1 or not Path(args[0]).is_dir():
        raise cli.ConfigError("usage: python -m bench.warp_report RUN_DIR "
                              "(a folder of bench/gpu_warp.sh's JSON)")
    text = report(Path(args[0]))
    print(text)
    return text


if __name__ == "__main__":
    cli.run_main(main, "bench.warp_report")
