"""The whole study end to end at toy size: `make paper`'s driver, then its report.

One study covers the baseline, both paper-style RLHF runs, the fine-tuning variant,
the oracle (from scratch and fine-tuned), both online runs and a re-run of one against
another rater pool, the assessment of every policy (and the scripted reference) and
the report, with every SAC run of a call (the oracle's too) on one compiled program.
It is split over two calls sharing a run root, as a GPU machine with a per-command
time limit needs: the second, a process of its own as there, trains only what the
first left out, and writes the report of the whole.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common import cli
from study import layout, paper, rlhf, tables

TOY = [
    "--env.episode_length=80", "--small_pairs=6", "--large_pairs=10", "--eval_episodes=16",
    "--rated_episodes=6", "--trials=5", "--collect_batch=16",
    "--baseline_sac.num_timesteps=2048", "--baseline_sac.num_evals=2",
    "--rlhf_sac.num_timesteps=1024", "--rlhf_sac.num_evals=1",
    "--finetune_sac.num_timesteps=1024", "--finetune_sac.num_evals=1",
    "--baseline_sac.min_replay_size=256", "--rlhf_sac.min_replay_size=256",
    "--finetune_sac.min_replay_size=256", "--oracle_sac.num_timesteps=1024",
    "--oracle_sac.num_evals=1", "--oracle_sac.min_replay_size=256",
    "--pools=reweighted", "--pool_variant=online_disagreement", "--video_episodes=1",
    # Online: two rounds (6 then 4 pairs: the budget is large_pairs) over 1024 steps.
    "--online.sac.num_timesteps=1024", "--online.query_every=512",
    "--online.sac.min_replay_size=256", "--online.sac.eval_episodes=8",
    "--online.pairs_per_round=6", "--online.query_episodes=8", "--online.candidates=16",
    "--online.final_episodes=8",
]
POLICIES = {"baseline", "rlhf_small", "rlhf_large", "ours", "ours_rounds", "oracle",
            "oracle_ft",
            "online_uniform", "online_disagreement", "online_entropy",
            "online_disagreement_pool_reweighted",
            "scripted",
            "ours_p6"}


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    paper.main(["--preset=cpu", f"--run_root={root}", "--render=false",
                "--policies=baseline,rlhf_large,ours", *TOY])
    assert not (root / "paper" / "rlhf_small").exists()
    # A new process, as a GPU machine's second call is: it lowers the first call's
    # programs as the first did, so the persistent cache has them (within one process
    # JAX may lower a program again with its private functions duplicated: a new key).
    done = subprocess.run(
        [sys.executable, "-m", "study.paper", "--preset=cpu", f"--run_root={root}",
         "--policies=rlhf_small,ours_rounds,oracle,oracle_ft,online_uniform,"
         "online_disagreement,online_entropy,ours_p6",
         *TOY], capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1],
        timeout=3600)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return root / "paper", json.loads((root / "paper" / "results.json").read_text())["results"]


def test_every_policy_is_assessed(study):
    root, results = study
    assert set(results) == POLICIES
    for name, res in results.items():
        s = res["success"]
        assert s["n_episodes"] == 16 and 0.0 <= s["success_rate"] <= 1.0, name
        assert res["trials"]["n"] == 5
        assert all(1 <= r <= 5 for r in res["humanness"]["ratings"])
        assert len(res["humanness"]["ratings"]) == 6
    # The scripted controller is the humanlike, successful reference.
    assert results["scripted"]["success"]["success_rate"] >= 0.8
    assert results["scripted"]["humanness"]["mean"] > results["baseline"]["humanness"]["mean"]


def test_report_has_the_tables_and_figures(study):
    root, _ = study
    md = (root / "report.md").read_text()
    for heading in ("Table I: task success", "Table II: humanness", "held-out accuracy",
                    "How each policy moved the cup", "Versions"):
        assert heading in md
    _check_tables_against_results(md, json.loads((root / "results.json").read_text()))
    html = (root / "report.html").read_text()
    assert "<table>" in html and "<img" in html and "<video" in html
    for name in POLICIES:
        assert (root / "media" / f"{name}_strip.png").stat().st_size > 1000
        assert (root / "media" / f"{name}.mp4").stat().st_size > 1000
    stats = json.loads((root / "results.json").read_text())["stats"]
    assert set(stats["table_one"]) == POLICIES - {"baseline"}
    # The study's wall-clock is the sum of the calls that trained, and the report
    # names the machine that trained.
    timing = json.loads((root / "timing.json").read_text())
    assert [c["policies"] for c in timing["calls"]] == [
        ["baseline", "rlhf_large", "ours"],
        ["rlhf_small", "ours_rounds", "oracle", "oracle_ft", "online_uniform",
         "online_disagreement", "online_entropy", "ours_p6"]]
    assert timing["wall_s"] == pytest.approx(sum(c["wall_s"] for c in timing["calls"]))
    assert f"{timing['wall_s'] / 60:.1f} min for the whole study over 2 calls" in md
    assert "trained on cpu (cpu)" in md


def _md_table(md: str, heading: str) -> list[dict[str, str]]:
    """The rows (as header -> cell) of the first table after ``heading``."""
    lines = md[md.index(heading):].splitlines()
    rows = [ln for ln in lines[1:] if ln.startswith("|")]
    start = next(i for i, ln in enumerate(lines) if ln.startswith("|"))
    rows = []
    for ln in lines[start:]:
        if not ln.startswith("|"):
            break
        rows.append([c.strip() for c in ln.strip("|").split("|")])
    header, body = rows[0], rows[2:]
    return [dict(zip(header, r, strict=True)) for r in body]


def _check_tables_against_results(md: str, saved: dict) -> None:
    """Every cell of Tables I and II is the results file's number, and the paper's
    numbers stand on exactly the rows the paper reported."""
    res = saved["results"]
    label = {tables.policy_label(k): k for k in res}
    t1 = _md_table(md, "Table I: task success")
    assert {label[r["policy"]] for r in t1} == set(res)
    for row in t1:
        name = label[row["policy"]]
        s, t = res[name]["success"], res[name]["trials"]
        lo, hi = s["success_ci95"]
        n = s["n_episodes"]
        assert row[f"{n} episodes (95% CI)"] == f"{s['success_rate']:.1%} ({lo:.1%}-{hi:.1%})"
        assert row[f"first {t['n']} of the {n} episodes"].startswith(
            f"{t['successes']}/{t['n']} = ")
        want = {"baseline": "85%", "rlhf_small": "30%", "rlhf_large": "25%"}.get(name, "-")
        assert row["paper (20 trials)"] == want, (name, row)
    t2 = _md_table(md, "Table II: humanness")
    for row in t2:
        name = label[row["policy"]]
        h = res[name]["humanness"]
        assert row["simulated raters: mean (sd), n"] == f"{h['mean']:.2f} ({h['sd']:.2f}), {h['n']}"
        assert row["simulated raters' score, rated episodes"] == f"{h['score_mean']:.2f}"
        want = {"baseline": "1.21 (0.41)", "rlhf_small": "2.96 (0.86) (its one RLHF policy)",
                "rlhf_large": "2.96 (0.86) (its one RLHF policy)"}.get(name, "-")
        assert row["paper, people: mean (sd)"] == want, (name, row)
        if name != "baseline":
            st = saved["stats"]["table_two"][name]
            assert row["Student t vs baseline"].startswith(f"t = {st['student_t']:.2f}, p ")
            # every policy is rated on the same episodes: the paired tests are there
            pt = st["paired"]
            assert row["paired t vs baseline, same episodes"].startswith(
                f"t = {pt['paired_t']:.2f}, p ")
            assert row["Wilcoxon signed-rank, same episodes"].startswith(
                f"W = {pt['wilcoxon_w']:.0f}, p ")
    for row in t1:
        name = label[row["policy"]]
        if name != "baseline":
            m = saved["stats"]["table_one"][name]["mcnemar"]
            n = res[name]["success"]["n_episodes"]
            assert m["n"] == n == len(res[name]["success"]["per_episode"])
            assert row[f"McNemar vs baseline, same {n} episodes"].startswith(
                f"{m['only_a']} vs {m['only_b']} episodes, p ")


def test_stages_wrote_their_outputs(study):
    root, _ = study
    for run in ("rlhf_small", "rlhf_large"):
        assert (root / run / "dataset" / "manifest.json").exists()
        assert any((root / run / "dataset" / "labels").glob("sim_*.jsonl"))
        assert (root / run / "reward_model" / "accuracy.png").exists()
        assert (root / run / "sac" / "DONE.json").exists()
    # Fine-tuning starts from the baseline's policy, recorded in its run config.
    cfg = json.loads((root / "ours" / "sac" / "config.json").read_text())
    assert cfg["extra"]["init_from"].endswith("baseline")


def test_oracle_gold_watch_and_other_pool(study):
    """The oracle trains on the raters' score and the reach shaping (its return is
    scale x its gold + its shaping), the learned runs on no shaping; every SAC run logs
    gold; the pool re-run is labelled and rated by its pool; Table III and the watch
    table are the results' numbers."""
    root, results = study
    for run in ("oracle", "oracle_ft"):
        cfg = json.loads((root / run / "rlhf_config.json").read_text())
        assert cfg["variant"] == "oracle" and not (root / run / "dataset").exists()
        assert cfg["shaping"] == paper.PaperConfig().oracle_shaping > 0
        evals = [json.loads(ln) for ln in (root / run / "sac" / "metrics.jsonl").open()
                 if "eval/return" in ln]
        for r in evals:
            assert r["eval/return"] == pytest.approx(
                cfg["oracle_scale"] * r["eval/reward/gold"] + r["eval/reward/shaping"],
                rel=1e-3, abs=1e-3)
        assert any(r["eval/reward/shaping"] != 0 for r in evals)
    for run in ("rlhf_large", "ours"):
        assert json.loads((root / run / "rlhf_config.json").read_text())["shaping"] == 0
    ft = json.loads((root / "oracle_ft" / "sac" / "config.json").read_text())
    assert ft["extra"]["init_from"].endswith("baseline")
    for run in ("baseline", "rlhf_large/sac", "ours/sac"):
        lines = (root / run / "metrics.jsonl").read_text().splitlines()
        assert all("eval/reward/gold" in json.loads(ln) for ln in lines if "eval/return" in ln)
    # The pool re-run (of the online variant) asked its pairs of the reweighted pool and
    # was judged by that pool's score, on the first online run's compiled programs.
    run = root / "online_disagreement_pool_reweighted"
    assert json.loads((run / "config.json").read_text())["online"]["pool"] == "reweighted"
    summary = json.loads((run / "summary.json").read_text())
    weights = summary["true_score_weights"]
    assert weights["w_jerk"] == 1.0 and weights["w_progress"] == 0.5
    assert summary["programs_compiled"] == 0 and summary["selection"] == "disagreement"
    pooled = results["online_disagreement_pool_reweighted"]
    assert pooled["pool"] == "reweighted" and pooled["labels_used"] == 10
    assert results["oracle"]["labels_used"] == 0 and results["ours"]["labels_used"] == 10
    for res in results.values():
        assert len(res["humanness_by_pool"]["reweighted"]["ratings"]) == 6
    md = (root / "report.md").read_text()
    t3 = _md_table(md, "Table III")
    by = {(r["variant"], r["rated by"]): r for r in t3}
    lab = tables.policy_label("online_disagreement_pool_reweighted")
    h = pooled["humanness_by_pool"]["reweighted"]
    assert by[(lab, "reweighted")]["humanness mean (sd)"] == f"{h['mean']:.2f} ({h['sd']:.2f})"
    assert by[(tables.policy_label("oracle"), "default")]["labels used"].startswith("none")
    s = results["oracle"]["success"]
    assert by[(tables.policy_label("oracle"), "default")][
        "success (95% CI), episodes"].startswith(f"{s['success_rate']:.1%} (")
    assert "Overoptimisation watch" in md and len(_md_table(md, "Overoptimisation watch")) >= 6


def test_online_runs_are_assessed_at_the_large_budget(study):
    """The online rules train to the large label budget, their final policy is a SAC run
    the assessor loaded, and Table III has their rows with the labels they used; the
    later ones reuse the first one's compiled programs."""
    root, results = study
    md = (root / "report.md").read_text()
    t3 = {r["variant"]: r for r in _md_table(md, "Table III") if r["rated by"] == "default"}
    # online_clone (from the scripted controller's clone) is the GPU preset's alone.
    trained = {n: rule for n, rule in paper.ONLINE.items() if n != "online_clone"}
    assert set(trained) == {"online_uniform", "online_disagreement",
                            "online_entropy"} <= set(results)
    for name, rule in trained.items():
        summary = json.loads((root / name / "summary.json").read_text())
        assert summary["selection"] == rule and summary["pairs_asked"] == 10
        assert results[name]["labels_used"] == 10
        assert results[name]["policy"].endswith(f"{name}/sac")
        assert (root / name / "sac" / "config.json").exists()
        assert t3[tables.policy_label(name)]["labels used"] == "10"
    # One call's online runs share their programs: the second compiles nothing.
    compiled = [json.loads((root / name / "summary.json").read_text())["programs_compiled"]
                for name in trained]
    assert compiled == [4, 0, 0]


def test_a_budget_run_is_its_family_at_its_label_budget(study):
    """ours_p6 is ours (fine-tuning the baseline) on 6 pairs; Table III lists it before
    ours (fewer labels), and the label-budget figure is drawn (ours at two budgets)."""
    root, results = study
    cfg = json.loads((root / "ours_p6" / "rlhf_config.json").read_text())
    assert cfg["variant"] == "finetune" and cfg["n_pairs"] == 6
    # It starts from the labels of the paper's method at its budget (rlhf_small's).
    assert cfg["dataset"].endswith("rlhf_small/dataset")
    assert results["ours_p6"]["labels_used"] == 6
    md = (root / "report.md").read_text()
    rows = [r["variant"] for r in _md_table(md, "Table III") if r["rated by"] == "default"]
    assert rows.index(tables.policy_label("ours_p6")) + 1 == rows.index(
        tables.policy_label("ours"))
    assert tables.policy_label("ours_p6").endswith(", 12 preferences")
    assert (root / "media" / "label_budget.png").stat().st_size > 1000
    assert "media/label_budget.png" in md


def test_rounds_ask_ours_budget_over_their_rounds(study):
    """ours_rounds (Table III's "rounds") asks the large budget, 10 pairs, as two
    rounds of 5: the second collects from the first round's policy and fine-tunes it
    on a reward model of both rounds' labels; labels used equal ours'."""
    root, results = study
    run = root / "ours_rounds"
    cfg = json.loads((run / "rlhf_config.json").read_text())
    assert cfg["variant"] == "finetune" and (cfg["n_pairs"], cfg["rounds"]) == (5, 2)
    assert results["ours_rounds"]["labels_used"] == results["ours"]["labels_used"] == 10
    for r in (0, 1):
        assert layout.is_done(run / f"round{r}" / "sac")
    collected = json.loads((run / "round1" / "dataset" / "manifest.json").read_text())
    assert collected["policies"]["sac"]["run_dir"] == str(run / "round0" / "sac")
    assert "sac" in collected["policy_sources"]
    md = (root / "report.md").read_text()
    rows = [r["variant"] for r in _md_table(md, "Table III") if r["rated by"] == "default"]
    assert tables.policy_label("ours_rounds") in rows


def test_rerun_continues_without_retraining(study, tmp_path):
    # On a copy: the other tests read the study as its two calls left it.
    root = tmp_path / "paper"
    shutil.copytree(study[0], root)
    mtime = (root / "rlhf_large" / "sac" / "DONE.json").stat().st_mtime
    results = paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--render=false",
                          *TOY])
    assert (root / "rlhf_large" / "sac" / "DONE.json").stat().st_mtime == mtime
    assert set(results) == POLICIES


def test_render_only_reports_what_was_assessed(study, tmp_path, monkeypatch):
    """A device call cut during a run's assessment returns records without the run's
    checkpoints: rendering those records reports every assessed policy and leaves the
    unassessed one out, instead of failing on its missing checkpoint; an unassessed run
    whose checkpoint is here is assessed, as before."""
    root = tmp_path / "paper"
    shutil.copytree(study[0], root)
    shutil.rmtree(root / layout.ASSESS / "ours_p6")
    shutil.rmtree(root / "ours_p6" / "sac" / "checkpoints")
    shutil.rmtree(root / layout.ASSESS / "rlhf_small")
    monkeypatch.setattr(paper, "render_media", lambda *a: None)  # no GL needed here
    results = paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--render_only=true",
                          *TOY])
    assert set(results) == POLICIES - {"ours_p6"}
    assert results["baseline"] == study[1]["baseline"]
    assert layout.is_done(layout.assessment(root, "rlhf_small"))


def test_jobs_run_each_run_in_a_worker_and_report_the_whole(study, tmp_path):
    """--jobs=2 on a copy whose three assessments are gone (their runs finished, so
    the workers assess them again without training: the workers' path at little
    cost): each run in a worker of its own with its log under logs/, two at once,
    ours_p6 only after rlhf_small (whose labels it reuses), and the parent's report
    and timing of the whole."""
    root = tmp_path / "paper"
    shutil.copytree(study[0], root)
    redo = ["rlhf_small", "oracle", "ours_p6"]
    for run in redo:
        shutil.rmtree(root / layout.ASSESS / run)
    done = subprocess.run(
        [sys.executable, "-m", "study.paper", "--preset=cpu", f"--run_root={tmp_path}",
         "--render=false", "--jobs=2", f"--policies={','.join(redo)}", *TOY],
        capture_output=True, text=True,
        cwd=Path(__file__).resolve().parents[1], timeout=1800)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    said = done.stdout.splitlines()
    started = [x.split(":")[0].split()[-1] for x in said if ": started (" in x]
    assert sorted(started) == sorted(redo)
    for run in redo:
        assert f"[paper] assess {run}:" in (root / layout.LOGS / f"{run}.log").read_text()
        assert layout.is_done(layout.assessment(root, run))
    at = {x.split(":")[0].split()[-1] + x.split(":")[1].split()[0]: i
          for i, x in enumerate(said) if x.startswith("[paper] ") and ":" in x}
    assert at["ours_p6started"] > at["rlhf_smallfinished"]
    assert any("started (2 running" in x for x in said)
    assert not any("started (3 running" in x for x in said)
    results = json.loads((root / layout.RESULTS_FILE).read_text())["results"]
    assert set(results) == POLICIES
    calls = json.loads((root / layout.TIMING_FILE).read_text())["calls"]
    assert [c["jobs"] for c in calls] == [1, 1, 2]


def test_assess_cli_matches_the_study_and_pairs_policies(study, tmp_path):
    """`python -m eval.assess` on the baseline's run gives the study's own assessment
    (same episodes, same raters), and against the scripted controller adds paired tests
    over the same rated episodes."""
    from eval import assess

    root, results = study
    out = tmp_path / "a.json"
    r = assess.main([f"--run_dir={results['baseline']['policy']}", "--against=scripted",
                     "--n_episodes=16", "--n_rated=6", f"--out={out}"])
    assert json.loads(out.read_text())["success"] == r["success"]
    for key in ("success", "humanness"):
        assert r[key] == results["baseline"][key], key
        assert r["against"]["assessment"][key] == results["scripted"][key], key
    paired = r["against"]["humanness_paired"]
    assert paired["n"] == 6
    diff = np.mean(results["baseline"]["humanness"]["ratings"]) - np.mean(
        results["scripted"]["humanness"]["ratings"])
    assert paired["mean_difference"] == pytest.approx(diff)
    assert r["against"]["success_mcnemar"]["n"] == 16
    # The comparison from the study's records, without simulating: the scripted
    # controller against the baseline, on the study's own rated episodes.
    c = assess.main(["--compare=scripted,baseline", f"--results={root / 'results.json'}",
                     f"--out={tmp_path / 'c.json'}"])
    pt = c["humanness_paired"]
    assert pt["n"] == len(results["baseline"]["humanness"]["ratings"])
    assert pt["mean_difference"] == pytest.approx(
        np.mean(results["scripted"]["humanness"]["ratings"])
        - np.mean(results["baseline"]["humanness"]["ratings"]))
    assert json.loads((tmp_path / "c.json").read_text())["a"] == "scripted"
    with pytest.raises(cli.ConfigError, match="nobody not in"):
        assess.main(["--compare=nobody,baseline", f"--results={root / 'results.json'}"])


def test_assess_cli_refuses_bad_input(tmp_path):
    from eval import assess

    with pytest.raises(FileNotFoundError, match="not a run directory"):
        assess.main([f"--run_dir={tmp_path}"])
    with pytest.raises(ValueError, match="n_rated"):
        assess.main(["--run_dir=scripted", "--n_episodes=4", "--n_rated=5"])
    with pytest.raises(cli.ConfigError, match="run_dir is required"):
        assess.main([])


def test_paper_config_errors_name_the_problem(tmp_path):
    with pytest.raises(cli.ConfigError, match="--policies"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=baseline,magic"])
    # A budget run at a budget another policy already has is that policy.
    with pytest.raises(cli.ConfigError, match="rlhf_p10 is rlhf_small"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=rlhf_p10"])
    with pytest.raises(cli.ConfigError, match="ours_p30 is ours"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=ours_p30"])
    with pytest.raises(cli.ConfigError, match="--policies"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=ours_p0"])
    with pytest.raises(cli.ConfigError, match="split_rounds=4"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=ours_rounds",
                    "--split_rounds=4"])
    with pytest.raises(cli.ConfigError, match="--video_episodes"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--video_episodes=5"])
    # Ours fine-tunes a baseline: with none trained and none given it stops at once.
    with pytest.raises(cli.ConfigError, match="no finished baseline"):
        paper.main(["--preset=cpu", f"--run_root={tmp_path}", "--policies=ours"])


@pytest.mark.parametrize("preset", ["cpu", "gpu"])
def test_online_clone_runs_online_from_the_clone(preset, tmp_path):
    """The study's online_clone (and its budget runs) is the online config started
    from the scripted controller's clone, demonstrations kept, mean-action queries;
    the other online runs are not."""
    cfg = paper.PRESETS[preset]()
    assert ("online_clone" in cfg.policy_list) == (preset == "gpu")
    for name, pairs in (("online_clone", cfg.large_pairs), ("online_clone_p7", 7)):
        o = cfg.online_config(name, tmp_path)
        assert o.out == str(tmp_path / name) and o.label_budget == pairs
        assert o.selection == "disagreement" and o.env == cfg.env
        s = o.sac
        assert s.pretrain_updates > 0 and s.pretrain_rounds == 3 and s.pretrain_noise == 0
        assert s.bc_weight == 1 and not s.bc_q_filter and s.bc_relabel
        assert o.query_guided == 0.25 and o.query_deterministic == 0.25
    # Its re-runs against other pools (the GPU preset's pool_variant) ask that pool.
    pooled = dataclasses.replace(cfg, pools="reweighted,bpref", pool_variant="online_clone")
    assert set(pooled.pool_runs()) == {"online_clone_pool_reweighted", "online_clone_pool_bpref"}
    for name, pool in pooled.pool_runs().items():
        o = pooled.online_config(name, tmp_path)
        assert o.pool == pool and o.out == str(tmp_path / name)
        assert o.selection == "disagreement" and o.label_budget == cfg.large_pairs
        assert o.sac == pooled.online_config("online_clone", tmp_path).sac
    assert cfg.online_config("online_clone", tmp_path).pool == "default"
    assert (paper.gpu_config().pool_variant, paper.gpu_config().pools) == (
        "online_clone", "reweighted,bpref")
    plain = cfg.online_config("online_disagreement", tmp_path)
    assert plain.sac.pretrain_updates == 0 and plain.query_deterministic == 0
    assert tables.policy_label("online_clone_p150").endswith("300 preferences")
    assert tables.table_iii_order({"online_clone_p50": {"labels_used": 50}, "baseline": {},
                                   "online_clone": {"labels_used": 500}, layout.CLONE: {}}) == [
        "baseline", layout.CLONE, "online_clone_p50", "online_clone"]
    assert "before RL" in tables.policy_label(layout.CLONE)


def test_rlhf_config_errors_name_the_problem():
    with pytest.raises(cli.ConfigError, match="baseline_run"):
        rlhf.RLHFConfig(variant="finetune")
    with pytest.raises(cli.ConfigError, match="unknown stage"):
        rlhf.RLHFConfig(stages=("collect", "train"))
    with pytest.raises(cli.ConfigError, match="variant"):
        rlhf.RLHFConfig(variant="magic")
    with pytest.raises(cli.ConfigError, match="unknown option --n_pear"):
        cli.parse_config(["--n_pear=3"], rlhf.PRESETS)
    # Stage names from the command line, as the module docstring shows them.
    cfg, _ = cli.parse_config(["--stages=sac,eval", "--variant=finetune",
                               "--baseline_run=runs/b"], rlhf.PRESETS)
    assert cfg.stages == ("sac", "eval")
    with pytest.raises(cli.ConfigError, match="unknown stage"):
        cli.parse_config(["--stages=sac,train"], rlhf.PRESETS)
