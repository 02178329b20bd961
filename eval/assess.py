"""Assess a trained policy the way the paper did, and with the measures it lacked.

For one SAC run directory (or the scripted controller): task success over N fresh
episodes with a Wilson 95% interval (and over the paper's first 20), "humanness" on
the 1-5 scale from the simulated rater pool (the paper's Table II; 23-24 people
there), the raters' noise-free score, and the behaviour measures of `eval.behaviour`
(tilt, lifted or slid, path, jerk, time to place).

Everything comes from one jitted batch rollout per policy: the deterministic policy,
no added noise, recorded in the dataset layout (`train.collect.make_rollout`).  An
`Assessor` keeps that compiled rollout, so every policy with the same network shape
(the baseline and all RLHF policies) is assessed by one program.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np

from common.stats import wilson_interval
from eval.behaviour import episode_measures, summarise_measures
from mjx_stretch.env import CupPlacementEnv, EnvConfig
from mjx_stretch.rollout import episode_success


@dataclasses.dataclass(frozen=True)
class AssessConfig:
    n_episodes: int = 1000  # success rate and behaviour
    n_trials: int = 20  # the paper's evaluation: the first 20 of them
    n_rated: int = 24  # ratings per policy, as the paper's ~24 people
    seed: int = 12345  # fresh episodes, distinct from training seeds
    batch_size: int = 500  # episodes per compiled call (memory only)
    # Other simulated pools that also rate every policy (names of train.raters'
    # NAMED_POOLS or pool files, each with its own score weights): a result tuned to
    # the default pool's taste shows in humanness_by_pool.
    extra_pools: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if min(self.n_episodes, self.n_trials, self.n_rated, self.batch_size) < 1:
            raise ValueError("AssessConfig: every count must be >= 1")
        if max(self.n_trials, self.n_rated) > self.n_episodes:
            raise ValueError("AssessConfig: n_trials and n_rated must not exceed n_episodes")


class Assessor:
    """Assesses policies on one env config, reusing compiled rollouts across them."""

    def __init__(self, env_config: EnvConfig = EnvConfig(),
                 config: AssessConfig = AssessConfig()) -> None:
        self.env_config = env_config
        self.config = config
        self._rollouts: dict[Any, Any] = {}

    def _collect_config(self, sac_run: str | Path | None) -> Any:
        from train.collect import CollectConfig

        c = self.config
        common = dict(out="assess", n_trajectories=c.n_episodes, seed=c.seed,
                      batch_size=min(c.n_episodes, c.batch_size), env=self.env_config)
        if sac_run is None:
            return CollectConfig(frac_random=0.0, frac_scripted=1.0, frac_sac=0.0,
                                 frac_push=0.0, scripted_noise=(0.0, 0.0),
                                 scripted_rho=(0.0, 0.0), **common)
        return CollectConfig(frac_random=0.0, frac_scripted=0.0, frac_sac=1.0, frac_push=0.0,
                             sac_run=str(sac_run), sac_noise=(0.0, 0.0), sac_rho=(0.0, 0.0),
                             sac_deterministic=True, **common)

    def rollouts(self, sac_run: str | Path | None) -> Any:
        """The policy's noise-free episodes as a dataset (``None``: scripted)."""
        from train.collect import collect, make_rollout

        key: Any = "scripted"
        policy_fn = None
        if sac_run is not None:
            from train.run_dir import read_config
            from train.sac import load_policy

            policy_fn, _, sac_cfg = load_policy(sac_run)
            key = ("sac", tuple(sac_cfg.hidden_sizes), sac_cfg.layer_norm,
                   sac_cfg.normalize_observations, read_config(sac_run).get(
                       "observation_size"))
        if key not in self._rollouts:
            env = CupPlacementEnv(self.env_config)
            self._rollouts[key] = make_rollout(env, policy_fn, sac_deterministic=True)
        return collect(self._collect_config(sac_run), log=lambda _: None,
                       rollout=self._rollouts[key])

    def assess(self, sac_run: str | Path | None) -> tuple[dict[str, Any], Any]:
        """(summary dict, the rollouts dataset) for one policy."""
        c = self.config
        ds = self.rollouts(sac_run)
        final = episode_success(ds.arrays["success"], ds.arrays["done"])
        k = int(final.sum())
        out: dict[str, Any] = {
            "policy": str(sac_run) if sac_run else "scripted",
            "success": {"n_episodes": len(final), "successes": k,
                        "success_rate": k / len(final),
                        "success_ci95": list(wilson_interval(k, len(final))),
                        # episode i starts alike for every policy: for paired tests
                        "per_episode": final.astype(int).tolist()},
            "trials": {"n": c.n_trials, "successes": int(final[:c.n_trials].sum())},
            "behaviour": summarise_measures(episode_measures(
                ds.arrays, control_dt=float(self.env_config.control_dt))),
            "humanness": humanness(ds, c.n_rated, c.seed),
        }
        if c.extra_pools:
            out["humanness_by_pool"] = {pool_name(p): humanness(ds, c.n_rated, c.seed, p)
                                        for p in c.extra_pools}
        return out, ds


def pool_name(spec: str) -> str:
    """A pool's short name: a named pool's own, a pool file's stem."""
    return Path(spec).stem if spec.endswith(".json") else spec


def humanness(ds: Any, n_rated: int, seed: int, pool: str = "default") -> dict[str, Any]:
    """Simulated 1-5 ratings of the first ``n_rated`` rollouts, one rater each, by
    ``pool`` (a named pool or a pool file, judging by its own score weights if it has
    them)."""
    from train.raters import ScoreConfig, rate_trajectories, resolve_pool, score_dataset

    raters, weights = resolve_pool(pool, float(ds.manifest["env_config"]["control_dt"]))
    score = weights or ScoreConfig()
    scores = score_dataset(ds, score)
    ratings = rate_trajectories(scores, ds.ids[:n_rated], raters, seed=seed, cfg=score)
    values = np.array([r.rating for r in ratings], float)
    return {
        "ratings": values.astype(int).tolist(),
        "mean": float(values.mean()),
        "sd": float(values.std(ddof=1)) if len(values) > 1 else 0.0,
        "n": len(values),
        # The rated episodes' own score (what the ratings were drawn from), and the
        # mean over every assessed episode beside it: two different numbers.
        "score_mean": float(scores.total[:n_rated].mean()),
        "score_mean_all": float(scores.total.mean()),
        "score_terms": {k: float(v[:n_rated].mean()) for k, v in scores.terms.items()},
    }


def assess_policy(sac_run: str | Path | None, env_config: EnvConfig = EnvConfig(),
                  config: AssessConfig = AssessConfig()) -> dict[str, Any]:
    """One-off `Assessor(...).assess(sac_run)` summary."""
    return Assessor(env_config, config).assess(sac_run)[0]


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class AssessCLIConfig:
    """Options of ``python -m eval.assess``: one policy assessed the way the study
    assesses its policies, optionally against another on the same episodes."""

    run_dir: str = ""  # a SAC run directory, or "scripted" for the scripted controller
    # Another run directory (or "scripted") assessed on the same start states: adds
    # paired tests (t and Wilcoxon on ratings, McNemar on success) of run_dir against it.
    against: str = ""
    # Instead of assessing: "A,B", two policies of a study's results.json (--results)
    # compared on their recorded episodes (the study assesses all on the same starts).
    compare: str = ""
    results: str = ""  # a study's results.json (study.paper), for --compare
    n_episodes: int = 1000
    n_rated: int = 200
    seed: int = 12345
    out: str = ""  # default: <run_dir>/assessment.json (scripted: assessment_scripted.json)

    def __post_init__(self) -> None:
        if self.n_episodes < 1 or not 1 <= self.n_rated <= self.n_episodes:
            raise ValueError(f"--n_episodes must be >= 1 and --n_rated in [1, n_episodes], "
                             f"got {self.n_episodes} and {self.n_rated}")


def _policy_arg(spec: str) -> Path | None:
    if spec == "scripted":
        return None
    path = Path(spec)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(f"{spec}: not a run directory (no config.json)")
    return path


def _summary_line(name: str, r: dict[str, Any]) -> str:
    s, h, b = r["success"], r["humanness"], r["behaviour"]
    return (f"[assess] {name}: success {s['success_rate']:.1%} over {s['n_episodes']}, "
            f"humanness {h['mean']:.2f} (sd {h['sd']:.2f}, n={h['n']}), lifted "
            f"{b['lifted_fraction']:.0%} of travel, knocked over {b['knocked_over']:.1%}")


def paired_comparison(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Paired tests of assessment ``a`` against ``b`` on the same episodes: t and
    Wilcoxon on the ratings, McNemar on success (None where an assessment kept no
    per-episode success, as older study records did not)."""
    from common.stats import mcnemar, paired_tests

    pt = paired_tests(a["humanness"]["ratings"], b["humanness"]["ratings"])
    per = [x["success"].get("per_episode") for x in (a, b)]
    mc = mcnemar(*per) if per[0] is not None and per[1] is not None else None
    return {"humanness_paired": dataclasses.asdict(pt),
            "success_mcnemar": dataclasses.asdict(mc) if mc is not None else None}


def _comparison_line(a: str, b: str, c: dict[str, Any]) -> str:
    pt, mc = c["humanness_paired"], c["success_mcnemar"]
    success = ("no per-episode success recorded" if mc is None else
               f"McNemar p={mc['p_value']:.3g} ({mc['only_a']} only {a}, {mc['only_b']} "
               f"only {b})")
    return (f"[assess] {a} against {b}: humanness difference {pt['mean_difference']:+.2f}, "
            f"paired t p={pt['paired_p']:.3g}, Wilcoxon p={pt['wilcoxon_p']:.3g}; success "
            + success)


def _compare_recorded(cfg: AssessCLIConfig) -> dict[str, Any]:
    import json

    from common import cli, io

    names = [n.strip() for n in cfg.compare.split(",")]
    if len(names) != 2 or names[0] == names[1] or not cfg.results or cfg.run_dir:
        raise cli.ConfigError("--compare takes two different policy names A,B and "
                              "--results (a study's results.json), not --run_dir")
    path = Path(cfg.results)
    if not path.is_file():
        raise cli.ConfigError(f"--results: {path} is not a file")
    recorded = json.loads(path.read_text()).get("results")
    if not isinstance(recorded, dict):
        raise cli.ConfigError(f"--results: {path} is not a study's results.json "
                              "(no 'results' record)")
    missing = [n for n in names if n not in recorded]
    if missing:
        raise cli.ConfigError(f"--compare: {', '.join(missing)} not in {cfg.results} "
                              f"(it has {', '.join(sorted(recorded))})")
    sizes = [len(recorded[n]["humanness"]["ratings"]) for n in names]
    if sizes[0] != sizes[1]:
        raise cli.ConfigError(f"--compare: {names[0]} has {sizes[0]} ratings and "
                              f"{names[1]} {sizes[1]}: not rated on the same episodes")
    c = {"a": names[0], "b": names[1], "results": cfg.results,
         **paired_comparison(recorded[names[0]], recorded[names[1]])}
    print(_comparison_line(names[0], names[1], c), flush=True)
    if cfg.out:
        io.write_json(cfg.out, c)
    return c


def main(argv: Any = None) -> dict[str, Any]:
    """Assess ``--run_dir`` (and ``--against``) and write the summary JSON; or, with
    ``--compare``, compare two recorded assessments."""
    import sys

    from common import cli, io
    from train import run_dir as rd

    cfg, _ = cli.parse_config(list(sys.argv[1:] if argv is None else argv),
                              {"default": AssessCLIConfig}, "default")
    if cfg.compare:
        return _compare_recorded(cfg)
    if cfg.results:
        raise cli.ConfigError("--results is read only with --compare=A,B")
    if not cfg.run_dir:
        raise cli.ConfigError("--run_dir is required (a run directory or 'scripted')")
    policy = _policy_arg(cfg.run_dir)
    other = _policy_arg(cfg.against) if cfg.against else None
    # Every policy is assessed on the env its run trained on; the first run's decides.
    source = policy if policy is not None else other
    env_config = (rd.dataclass_from_dict(EnvConfig, rd.read_config(source).get("env") or {})
                  if source is not None else EnvConfig())
    out = Path(cfg.out) if cfg.out else (policy / "assessment.json" if policy else
                                         Path("assessment_scripted.json"))
    assessor = Assessor(env_config, AssessConfig(
        n_episodes=cfg.n_episodes, n_rated=cfg.n_rated, seed=cfg.seed,
        n_trials=min(20, cfg.n_episodes)))
    result, _ = assessor.assess(policy)
    print(_summary_line(cfg.run_dir, result), flush=True)
    if cfg.against:
        base, _ = assessor.assess(other)
        print(_summary_line(cfg.against, base), flush=True)
        c = paired_comparison(result, base)
        result["against"] = {"policy": cfg.against, "assessment": base, **c}
        print(_comparison_line(cfg.run_dir, cfg.against, c), flush=True)
    io.write_json(out, result)
    print(f"[assess] -> {out}", flush=True)
    return result


if __name__ == "__main__":
    from common.cli import run_main

    run_main(main, "eval.assess", (FileNotFoundError, ValueError))
