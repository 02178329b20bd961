"""The study's tables: Table I (task success), Table II (humanness), the behaviour
measures, Table III (the oracle's upper bound and re-runs against other rater pools)
and the overoptimisation watch, each a header, rows of cells and (Tables I-III) the
tests' statistics.

Pure functions of the results dict (`study.paper.assess`); no file IO. `study.report`
writes them.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np

from common.stats import (
    PAPER,
    format_p,
    mcnemar,
    paired_tests,
    t_tests,
    two_proportion_z_test,
    wilson_interval,
)
from study import layout

POLICY_LABELS = {
    "baseline": "Without human feedback (SAC, hand-coded reward)",
    "rlhf_small": "RLHF, 100 preferences (paper's method)",
    "rlhf_large": "RLHF, 1000 preferences (paper's method)",
    "ours": "Ours: RLHF as fine-tuning of the baseline, hand-coded + learned reward",
    "ours_rounds": "Ours in rounds: the same budget asked over rounds, each round's "
                   "episodes mostly from the last round's policy",
    "scripted": "Scripted pick-and-place (reference, not learned)",
    "oracle": "Oracle: SAC on the raters' hidden score (diagnostic upper bound)",
    "oracle_ft": "Oracle as fine-tuning of the baseline (diagnostic upper bound)",
    "online_uniform": "Online RLHF, pairs of the policy's own episodes chosen uniformly",
    "online_disagreement": "Online RLHF, pairs chosen by the ensemble's disagreement",
    "online_entropy": "Online RLHF, pairs chosen by the entropy of the ensemble's mean "
                      "preference (B-Pref's entropy sampling)",
    "online_clone": "Online RLHF from an offline clone of the scripted controller, its "
                    "demonstrations kept (disagreement pairs)",
    layout.CLONE: "The offline clone of the scripted controller alone, before RL and "
                  "preferences (online_clone's start)",
}


# Each budget family's label (`study.layout.BUDGET_FAMILIES`): its large-budget run's,
# but the paper's, whose runs name their budget.
FAMILY_LABELS = {family: POLICY_LABELS[runs[-1]]
                 for family, runs in layout.BUDGET_FAMILIES.items()}
FAMILY_LABELS["rlhf"] = "RLHF (paper's method)"


def policy_label(name: str) -> str:
    """A policy's label; a re-run against another pool is its variant's, with the pool;
    a budget run its family's, with its preferences (two a labelled pair)."""
    if name in POLICY_LABELS:
        return POLICY_LABELS[name]
    budget = layout.budget_run(name)
    if budget:
        return f"{FAMILY_LABELS[budget[0]]}, {2 * budget[1]} preferences"
    variant, sep, pool = name.partition("_pool_")
    if sep and variant in POLICY_LABELS:
        return f"{POLICY_LABELS[variant]}; labelled by the {pool} pool"
    return name


def table_one(results: dict[str, Any]) -> tuple[list[str], list[list[str]], dict[str, Any]]:
    paper = {"baseline": PAPER["success"]["baseline"], "rlhf_small": PAPER["success"][
        "rlhf_100"], "rlhf_large": PAPER["success"]["rlhf_1000"]}
    # A call that trained no baseline still reports its policies, without the tests.
    base = results.get("baseline")
    some = base or next(iter(results.values()))
    b20 = some["trials"]["successes"], some["trials"]["n"]
    bN = _count(some)
    header = ["policy", "paper (20 trials)", f"first {b20[1]} of the {bN[1]} episodes",
              f"{bN[1]} episodes (95% CI)",
              f"z-test vs baseline, {b20[1]} trials", f"z-test, {bN[1]}",
              f"McNemar vs baseline, same {bN[1]} episodes"]
    rows, stats = [], {}
    for name, res in results.items():
        t = res["trials"]
        k, n = _count(res)
        lo, hi = wilson_interval(k, n)
        p_paper = paper.get(name)
        cells = [policy_label(name),
                 f"{p_paper[0] / p_paper[1]:.0%}" if p_paper else "-",
                 f"{t['successes']}/{t['n']} = {t['successes'] / t['n']:.0%}",
                 f"{k / n:.1%} ({lo:.1%}-{hi:.1%})"]
        if name == "baseline" or base is None:
            cells += ["-", "-", "-"]
        else:
            z20 = two_proportion_z_test(*b20, t["successes"], t["n"])
            zN = two_proportion_z_test(*bN, k, n)
            stats[name] = {"z20": dataclasses.asdict(z20), "zN": dataclasses.asdict(zN)}
            cells += [f"z = {z20.z:.2f}, p {_p(z20.p_value)}",
                      f"z = {zN.z:.2f}, p {_p(zN.p_value)}"]
            mine, theirs = res["success"].get("per_episode"), base["success"].get(
                "per_episode")
            if mine is not None and theirs is not None and len(mine) == len(theirs):
                m = mcnemar(mine, theirs)  # paired: episode i starts alike for both
                stats[name]["mcnemar"] = dataclasses.asdict(m)
                cells.append(f"{m.only_a} vs {m.only_b} episodes, p {_p(m.p_value)}")
            else:
                cells.append("-")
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
    base = results["baseline"]["humanness"]["ratings"] if "baseline" in results else []
    panel = PAPER["humanness_raters"][1]  # the paper's ~24 raters
    header = ["policy", "paper, people: mean (sd)", "simulated raters: mean (sd), n",
              f"simulated raters, first {panel} (the paper's panel): mean (sd)",
              "Student t vs baseline", "Welch t vs baseline",
              "paired t vs baseline, same episodes", "Wilcoxon signed-rank, same episodes",
              "simulated raters' score, rated episodes"]
    rows, stats = [], {}
    for name, res in results.items():
        h = res["humanness"]
        p = paper.get(name)
        paper_cell = f"{p[0]:.2f} ({p[1]:.2f})" if p else "-"
        if name in ("rlhf_small", "rlhf_large"):
            paper_cell += " (its one RLHF policy)"
        first = np.asarray(h["ratings"][:panel], float)
        cells = [policy_label(name), paper_cell,
                 f"{h['mean']:.2f} ({h['sd']:.2f}), {h['n']}",
                 f"{first.mean():.2f} ({first.std(ddof=1):.2f})" if h["n"] > panel else "-"]
        if name == "baseline" or h["n"] < 2 or len(base) < 2:
            cells += ["-", "-", "-", "-"]
        else:
            t = t_tests(h["ratings"], base)
            stats[name] = dataclasses.asdict(t)
            cells += [f"t = {t.student_t:.2f}, p {_p(t.student_p)}",
                      f"t = {t.welch_t:.2f}, p {_p(t.welch_p)}"]
            if len(h["ratings"]) == len(base):  # episode i of each: the same start state
                pt = paired_tests(h["ratings"], base)
                stats[name]["paired"] = dataclasses.asdict(pt)
                cells += [f"t = {pt.paired_t:.2f}, p {_p(pt.paired_p)}",
                          f"W = {pt.wilcoxon_w:.0f}, p {_p(pt.wilcoxon_p)}"]
            else:
                cells += ["-", "-"]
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
        rows.append([policy_label(name)] + [
            fmt.format(b[k]) if _finite(b.get(k)) else "-" for k, _, fmt in keys])
    return header, rows


def table_iii(results: dict[str, Any], names: Sequence[str] | None = None
              ) -> tuple[list[str], list[list[str]], dict[str, Any]]:
    """Table III: where the limit is. The oracle (the raters' score as the reward) next
    to the baseline, the learned variants and the re-runs against other pools.

    Every row is rated by the default pool and, for a re-run against another pool
    (``res["pool"]``), also by that pool, the baseline by the same pool beside it for
    the paired test. ``names``: the rows, in order (default: every result).
    """
    base = results.get("baseline")
    header = ["variant", "labels used", "success (95% CI), episodes", "rated by",
              "humanness mean (sd)", "paired p vs baseline, same episodes",
              "travel lifted", "knocked over", "gripper jerk (m/s^3)"]
    rows, stats = [], {}
    for name in (names if names is not None else list(results)):
        res = results.get(name)
        if res is None:
            continue
        k, n = _count(res)
        lo, hi = wilson_interval(k, n)
        used = res.get("labels_used")
        labels = ("none: the raters' score" if name.startswith("oracle") else
                  "-" if used is None else str(used))
        b = res["behaviour"]
        tail = [pct0(b.get("lifted_fraction")), pct0(b.get("knocked_over")),
                f"{b['gripper_jerk']:.1f}" if _finite(b.get("gripper_jerk")) else "-"]
        pools = [("default", res["humanness"], base and base["humanness"])]
        if res.get("pool"):
            by = res.get("humanness_by_pool", {}).get(res["pool"])
            theirs = base and base.get("humanness_by_pool", {}).get(res["pool"])
            if by is not None:
                pools.append((res["pool"], by, theirs))
        for pool, h, hb in pools:
            p_cell = "-"
            if name != "baseline" and hb and len(hb["ratings"]) == len(h["ratings"]) > 1:
                pt = paired_tests(h["ratings"], hb["ratings"])
                stats.setdefault(name, {})[pool] = dataclasses.asdict(pt)
                p_cell = f"t = {pt.paired_t:.2f}, p {_p(pt.paired_p)}"
            rows.append([policy_label(name), labels, f"{k / n:.1%} ({lo:.1%}-{hi:.1%}), {n}",
                         pool, f"{h['mean']:.2f} ({h['sd']:.2f})", p_cell, *tail])
    return header, rows, stats


def table_iii_order(results: dict[str, Any]) -> list[str]:
    """Table III's rows: the references, then each family by the labels it used (equal
    budgets line up), then the re-runs against other pools."""
    head = [n for n in ("baseline", "scripted", "oracle", "oracle_ft", layout.CLONE)
            if n in results]
    body = []
    for family in layout.BUDGET_FAMILIES:
        members = [n for n in results if layout.family_of(n) == family]
        body += sorted(members, key=lambda n: results[n].get("labels_used") or 0)
    return head + body + sorted(n for n in results if "_pool_" in n)


def table_overoptimisation(watch: dict[str, Sequence[dict[str, Any]]]
                           ) -> tuple[list[str], list[list[str]]]:
    """Proxy (the return SAC maximised) and gold (the raters' score) at each SAC run's
    first and last evaluation, and the evaluations flagged proxy-up-gold-down.

    ``watch``: run label -> its evaluation records (``eval/return``,
    ``eval/reward/gold``, ``warning/overoptimisation``).
    """
    header = ["SAC run", "proxy return, first -> last eval", "gold (raters' score), "
              "first -> last eval", "evaluations flagged: proxy up, gold down"]
    rows = []
    for label, evals in watch.items():
        ev = [r for r in evals if r.get("eval/reward/gold") is not None]
        if not ev:
            continue
        flagged = [f"step {r['step']:,}" for r in ev if r.get("warning/overoptimisation")]
        rows.append([label, f"{ev[0]['eval/return']:.2f} -> {ev[-1]['eval/return']:.2f}",
                     f"{ev[0]['eval/reward/gold']:.3f} -> {ev[-1]['eval/reward/gold']:.3f}",
                     ", ".join(flagged) or "none"])
    return header, rows


def pct0(x: Any) -> str:
    return f"{float(x):.0%}" if _finite(x) else "-"


def _p(p: float) -> str:
    """'= 0.0012' or '< 1e-300' after a p in a table cell."""
    text = format_p(p)
    return text if text.startswith("<") else f"= {text}"


def _finite(x: Any) -> bool:
    return isinstance(x, (int, float)) and bool(np.isfinite(x))


def pct(x: Any) -> str:
    return f"{float(x):.1%}" if _finite(x) else "-"
