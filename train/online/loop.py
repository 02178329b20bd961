"""The online loop (Christiano et al. 2017; PEBBLE, Lee et al. 2021): SAC on the learned
reward, with labels asked for during training on the current policy's own episodes.

    round 0 (initial policy), then after every SAC epoch while the budget lasts:
      roll out episodes of the current policy (its own stochastic actions)
      choose pairs among random candidates (train.online.queries)
      have them labelled: the simulated pool, or people through the labelling page
      refit the reward ensemble on every label so far, warm-started
      relabel every reward in the replay buffer with the new params

Why it is built this way:

* **One compiled SAC program.** The reward params are data of the epoch (and of the
  relabel program), so a refit changes no program: the trainer compiles init, epoch,
  evaluation and relabel once (the summary records how many programs it holds).
* **Relabelling is exact.** The env records each step's reward inputs (its
  `RewardContext` and unstable flag, ``record_reward_inputs``) and the replay keeps
  them with the transition, so a relabelled reward is what the env would have paid
  under the new params (`CupPlacementEnv.reward_from_inputs`, the step's own rule).
* **Queries are standard datasets.** Each round's chosen pairs are written as a dataset
  (train/dataset.py) with its ``pairs.json`` under ``<out>/queries/round_NNN/``, so the
  simulated raters (`train.raters`) and the labelling page read them as they read any
  dataset, and the labels land in the usual files: ``labels/`` (simulated) or
  ``people/labels/`` (the page's store). Segments are whole episodes: the raters'
  score and the page judge whole episodes, as the study did.
* **Warm-started refits** (`train.reward.train_reward_model(..., warm_start=)`) on all
  labels so far, so each round refines the reward instead of refitting from scratch;
  the input statistics are recomputed on the growing data each time.

Ground truth (the raters' hidden score) is read only to report: each round's
episodes' mean score and success, and at the end fresh episodes' score and the
learned reward's agreement with that score over their pairs.

Not done here: resuming a killed run (nothing is checkpointed but the reward model at
the end).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jp
import numpy as np

from common import io
from common.cli import ConfigError, to_dict
from mjx_stretch.env import ACTION_NAMES, OBS_SIZE, REWARD_INPUTS, CupPlacementEnv
from mjx_stretch.rewards import HandCodedReward
from mjx_stretch.rollout import episode_success
from mjx_stretch.scripted import guide_policy
from models.reward_model import (
    LearnedReward,
    LearnedRewardParams,
    RewardModelError,
    member_trajectory_logits,
    trajectory_features,
)
from train import collect
from train.dataset import Pair, make_dataset, pair_id, save_dataset, save_pairs, traj_id
from train.labels import PreferenceLabel, append_records, read_labels
from train.online import queries as q
from train.online.config import OnlineConfig
from train.raters import ScoreConfig, label_pairs, resolve_pool, score_arrays
from train.reward import TrainResult as RewardResult
from train.reward import hand_step_stats, save_reward_model, train_reward_model
from train.sac import Trainer, make_trainer, policy_params, run_pretrain, save_policy_run

# Dataset arrays the query rollouts record that the reward refit does not need to see
# as a reward term: the learned term was computed with the env's initial params.
_STALE_ARRAYS = ("reward_learned",)
# Where a run keeps its final policy (a SAC run directory), and its final record.
POLICY_DIR = "sac"
# Where a run from a clone keeps the clone as it was before RL and any preference (a
# SAC run directory): the control that says what the preferences and SAC added.
CLONE_DIR = "clone"
SUMMARY_FILE = "summary.json"


@dataclasses.dataclass
class OnlineResult:
    """What `run_online` returns: the last reward, the SAC state and every record."""

    out: Path
    reward: LearnedReward
    reward_params: LearnedRewardParams
    rounds: list[dict[str, Any]]
    epochs: list[dict[str, Any]]
    summary: dict[str, Any]
    trainer: Trainer
    state: Any = dataclasses.field(repr=False, default=None)


@dataclasses.dataclass
class _Labels:
    """Every trajectory asked about so far and the labels it got (global ids)."""

    arrays: dict[str, list[np.ndarray]] = dataclasses.field(default_factory=dict)
    ids: list[str] = dataclasses.field(default_factory=list)
    labels: list[PreferenceLabel] = dataclasses.field(default_factory=list)
    pairs_asked: int = 0

    def add(self, arrays: Mapping[str, np.ndarray]) -> list[str]:
        """Append trajectories; returns their global ids."""
        new = [traj_id(len(self.ids) + i) for i in range(len(arrays["obs"]))]
        for k, v in arrays.items():
            self.arrays.setdefault(k, []).append(np.asarray(v))
        self.ids.extend(new)
        return new

    def stacked(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate(v) for k, v in self.arrays.items()}


def make_reward(cfg: OnlineConfig) -> LearnedReward:
    """The run's reward: the learned ensemble blended with the env's hand-coded reward."""
    return LearnedReward(cfg.reward.model, obs_size=OBS_SIZE, action_size=len(ACTION_NAMES),
                         hand=HandCodedReward(cfg.env.reward), hand_weight=cfg.hand_weight,
                         learned_weight=cfg.learned_weight, seed=cfg.seed)


def _episode_seeds(seed: int, stream: int, n: int) -> np.ndarray:
    return np.random.SeedSequence([seed, 0x0711, stream]).generate_state(n)


def episode_sources(n: int, guided: int = 0, mean: int = 0) -> list[str]:
    """Who drives each of ``n`` query episodes (`train.collect.SOURCES` names): the
    first ``guided`` the scripted controller, the next ``mean`` the SAC policy's mean
    action, the rest its samples."""
    return ["scripted" if i < guided else "sac_mean" if i < guided + mean else "sac"
            for i in range(n)]


def rollout_episodes(rollout: Callable[..., dict[str, jax.Array]], seeds: np.ndarray,
                     sac_params: Any, guided: int = 0, guide_noise: float = 0.0,
                     mean: int = 0) -> dict[str, np.ndarray]:
    """Episodes in dataset layout, one per seed (`train.collect.make_rollout`'s program),
    driven as `episode_sources` says: the scripted controller's with ``guide_noise``
    white noise, the SAC policy's with none."""
    n = len(seeds)
    keys = jp.stack([jax.random.PRNGKey(int(s)) for s in seeds])
    names = episode_sources(n, guided, mean)
    by_guide = np.asarray([s == "scripted" for s in names])
    src = jp.asarray([collect.SOURCES.index(s) for s in names], jp.int32)
    std = jp.asarray(np.where(by_guide, guide_noise, 0.0), jp.float32)
    out = rollout(keys, src, std, jp.zeros((n,), jp.float32), sac_params)
    return {k: np.asarray(v, np.float32) for k, v in out.items() if k not in _STALE_ARRAYS}


def hidden_score(cfg: OnlineConfig) -> ScoreConfig:
    """The score the run's simulated pool judges by: a pool that carries its own weights
    (train/pools/*.json) by them, else the default. The run's "true score" and its
    reward's agreement are measured against it, so a re-run against another pool is
    judged by that pool."""
    return resolve_pool(cfg.pool, cfg.env.control_dt)[1] or ScoreConfig()


def ask_simulated(round_dir: Path, ds_arrays: Mapping[str, np.ndarray], ids: Sequence[str],
                  pairs: Sequence[Pair], cfg: OnlineConfig, round_index: int,
                  weights: ScoreConfig) -> list[PreferenceLabel]:
    """Label a round's pairs with the simulated pool, judging by ``weights``
    (`hidden_score`); written to ``<round>/labels/`` and read back from there, the path
    people's labels take too."""
    pool, _ = resolve_pool(cfg.pool, cfg.env.control_dt)
    scores = score_arrays(ds_arrays, ids, weights, cfg.env.control_dt)
    labels = label_pairs(scores, pairs, pool, seed=cfg.seed * 100_003 + round_index)
    path = round_dir / "labels" / "sim.jsonl"
    io.atomic_write(path, lambda tmp: append_records(tmp, labels))
    return read_labels(round_dir / "labels")


def ask_people(round_dir: Path, pairs: Sequence[Pair], cfg: OnlineConfig,
               log: Callable[[str], None]) -> list[PreferenceLabel]:
    """Wait (at most ``people_wait_s``) until every pair of the round has an answer in
    the labelling page's store (``<round>/people/labels``); return what arrived."""
    store = round_dir / "people" / "labels"
    log(f"online: round waiting for people: python -m train.videos --dataset={round_dir} "
        f"--pairs=false && python -m train.labelling --dataset={round_dir}")
    wanted = {p.pair_id for p in pairs}
    deadline = time.monotonic() + cfg.people_wait_s
    while True:
        got = read_labels(store) if store.is_dir() and any(store.glob("*.jsonl")) else []
        if wanted <= {lab.pair_id for lab in got} or time.monotonic() >= deadline:
            return got
        time.sleep(cfg.people_poll_s)


def _agreement(logits: np.ndarray, truth: np.ndarray) -> float | None:
    """Fraction of pairs (distinct true scores) the learned return orders as the truth."""
    i, j = np.triu_indices(len(truth), k=1)
    dt = truth[i] - truth[j]
    keep = dt != 0
    if not keep.any():
        return None
    dl = logits[i] - logits[j]
    credit = np.where(dl == 0, 0.5, (np.sign(dl) == np.sign(dt)).astype(float))
    return float(credit[keep].mean())


def _reward_arrays(eps: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The episodes' arrays a reward model may read (dataset layout): the float arrays."""
    return {k: v for k, v in eps.items() if np.asarray(v).dtype.kind == "f"}


@dataclasses.dataclass(frozen=True)
class _Programs:
    """What a run compiles: the SAC trainer (on the env it was built for), the query
    rollout and the ensemble's trajectory logits."""

    trainer: Trainer
    query_rollout: Callable[..., dict[str, jax.Array]]
    logits_fn: Callable[..., jax.Array]


def _program_key(cfg: OnlineConfig) -> OnlineConfig:
    """The part of a config its programs depend on: not where it writes, how it picks
    pairs, how many it may ask for or who labels them (those are data of the loop, not
    of a program)."""
    return dataclasses.replace(cfg, out="", selection="uniform", label_budget=1,
                               pool="default")


def _make_programs(cfg: OnlineConfig) -> _Programs:
    reward = make_reward(cfg)
    env = CupPlacementEnv(cfg.env, reward, reward.init_params(), record_reward_inputs=True)
    trainer = make_trainer(env, cfg.sac_config(), replay_extras=(REWARD_INPUTS,),
                           relabel_fn=lambda p, extras: env.reward_from_inputs(
                               p, extras[REWARD_INPUTS]),
                           guide=guide_policy(env))
    model_cfg = cfg.reward.model
    return _Programs(
        trainer=trainer,
        query_rollout=collect.make_rollout(env, trainer.policy_fn, sac_deterministic=False),
        logits_fn=jax.jit(lambda mlp, norm, arrs: member_trajectory_logits(
            model_cfg, mlp, norm, trajectory_features(model_cfg, arrs["obs"],
                                                      arrs["actions"], arrs))))


def run_online(cfg: OnlineConfig, log: Callable[[str], None] = print,
               programs: dict[Any, Any] | None = None) -> OnlineResult:
    """Run online preference learning as configured; writes everything under ``out``.

    ``programs`` keeps what this run compiles for the next run whose config differs
    only in its output, selection rule or label budget (a study's online runs), which
    then compiles nothing.
    """
    t_start = time.perf_counter()
    weights = hidden_score(cfg)  # a pool that cannot be read stops here, before any output
    out = Path(cfg.out) if cfg.out else Path("runs") / f"online-{cfg.selection}-{io.stamp()}"
    if (out / "config.json").exists():
        raise ConfigError(f"{out} already holds a run; pick a new --out")
    io.write_json(out / "config.json", {"online": to_dict(cfg)})
    sac_cfg = cfg.sac_config()
    reward = make_reward(cfg)
    params = reward.init_params()
    cache = programs if programs is not None else {}
    key_cfg = ("online", _program_key(cfg))
    if key_cfg not in cache:
        cache[key_cfg] = _make_programs(cfg)
    progs: _Programs = cache[key_cfg]
    trainer, query_rollout, logits_fn = progs.trainer, progs.query_rollout, progs.logits_fn
    env = trainer.env
    compiled_before = len(trainer._compiled)
    compile_s = trainer.precompile(params)
    key = jax.random.PRNGKey(sac_cfg.seed)
    init_fn, _ = trainer.compiled("init", key, params)
    state = init_fn(key, params)
    state, pretrain_record = run_pretrain(trainer, state, params)
    if pretrain_record:
        clone = trainer.evaluation(policy_params(state), params, sac_cfg.eval_episodes,
                                   seed=sac_cfg.seed * 100_003 + 1)
        pretrain_record["pretrain/eval"] = clone.to_dict()
        log(f"online: cloned the guide offline: its rollouts' success "
            f"{pretrain_record['pretrain/rollout_success']} by round, the clone's own "
            f"{clone.success_rate:.2f} ({pretrain_record['time/pretrain_s']:.0f} s)")
        # Without its demonstrations (tens of MB at GPU sizes): assessing needs the policy.
        no_demos = state.replace(demos=tuple(x[:1] for x in state.demos))
        save_policy_run(out / CLONE_DIR, env, trainer, no_demos,
                        {"command": "train.online", "stage": "offline clone, before RL"})
    data = _Labels()
    rounds: list[dict[str, Any]] = []
    epochs: list[dict[str, Any]] = []
    last_fit: RewardResult | None = None
    rng = np.random.default_rng([cfg.seed, 0x9E11])
    # At least one episode of the policy's own, so each round still reports it.
    n_guided = min(int(round(cfg.query_guided * cfg.query_episodes)), cfg.query_episodes - 1)
    n_mean = min(int(round(cfg.query_deterministic * cfg.query_episodes)),
                 cfg.query_episodes - n_guided)
    sources = episode_sources(cfg.query_episodes, n_guided, n_mean)

    def query_round(k: int) -> None:
        nonlocal params, state, last_fit
        t0 = time.perf_counter()
        n_ask = q.pairs_in_round(k, cfg.pairs_per_round, cfg.decay,
                                 cfg.label_budget - data.pairs_asked)
        seeds = _episode_seeds(cfg.seed, k, cfg.query_episodes)
        eps = rollout_episodes(query_rollout, seeds, policy_params(state), n_guided,
                               sac_cfg.guide_noise, n_mean)
        t_roll = time.perf_counter() - t0
        cand = q.candidate_pairs(cfg.query_episodes, cfg.candidates, rng)
        member = np.asarray(logits_fn(params.mlp, params.norm, _reward_arrays(eps)))
        chosen, score = q.select(cfg.selection, q.pair_probabilities(member, cand), n_ask, rng)
        picked = cand[chosen]
        rows = list(dict.fromkeys(int(r) for r in picked.ravel()))  # first-seen order
        local = {r: traj_id(i) for i, r in enumerate(rows)}
        pairs = [Pair(pair_id(i), local[int(a)], local[int(b)]) for i, (a, b) in
                 enumerate(picked)]
        arrays = {name: v[rows] for name, v in eps.items()}
        step = int(state.training.env_steps)
        round_dir = out / "queries" / f"round_{k:03d}"
        ds = make_dataset(arrays, {
            "name": round_dir.name, "seeds": [int(seeds[r]) for r in rows],
            "policy_sources": [sources[r] for r in rows],
            "env_config": to_dict(cfg.env),
            "online": {"round": k, "env_step": step, "selection": cfg.selection,
                       "episode_rows": rows}})
        save_dataset(ds, round_dir, overwrite=True)
        save_pairs(round_dir, pairs, meta={"method": f"online {cfg.selection}", "round": k})
        t1 = time.perf_counter()
        if cfg.labeller == "sim":
            got = ask_simulated(round_dir, arrays, ds.ids, pairs, cfg, k, weights)
        else:
            got = ask_people(round_dir, pairs, cfg, log)
        t_label = time.perf_counter() - t1
        # Local ids -> the run's global ids (trajectories and pairs are numbered run-wide).
        gids = dict(zip(ds.ids, data.add(arrays), strict=True))
        gpairs = {p.pair_id: pair_id(data.pairs_asked + i) for i, p in enumerate(pairs)}
        data.pairs_asked += len(pairs)
        data.labels.extend(dataclasses.replace(
            lab, pair_id=gpairs[lab.pair_id], left=gids[lab.left], right=gids[lab.right])
            for lab in got if lab.pair_id in gpairs)
        t2 = time.perf_counter()
        fit_note = "refit"
        try:
            all_arrays = data.stacked()
            last_fit = train_reward_model(
                all_arrays["obs"], all_arrays["actions"], data.ids, data.labels, cfg.reward,
                hand=reward.hand, hand_stats=hand_step_stats(all_arrays), log=None,
                arrays=all_arrays, warm_start=params.mlp)
            params = reward.make_params(last_fit.params.mlp, last_fit.params.norm)
        except RewardModelError as e:  # too few strict pairs yet: keep the last reward
            fit_note = f"kept the previous reward: {e}"
        t_fit = time.perf_counter() - t2
        t3 = time.perf_counter()
        relabel_fn, _ = trainer.compiled("relabel", state, params)
        state = relabel_fn(state, params)
        jax.block_until_ready(state.replay.data)
        # The round's record describes the policy: its own episodes only.
        truth = score_arrays(eps, [traj_id(i) for i in range(len(seeds))], weights,
                             cfg.env.control_dt).total[n_guided:]
        own_success = episode_success(eps["success"], eps["done"])[n_guided:]
        rec = {"round": k, "env_step": step, "pairs_asked": len(pairs),
               "pairs_total": data.pairs_asked, "labels_total": len(data.labels),
               "labels_answered": sum(lab.label in ("left", "right") for lab in got),
               **q.summary(score, chosen), "refit": fit_note,
               "episodes_true_score": float(truth.mean()),
               "episodes_success": float(own_success.mean()), "episodes_guided": n_guided,
               "episodes_mean": n_mean,
               "episodes_success_mean": (float(own_success[:n_mean].mean()) if n_mean
                                         else None),
               "time/rollout_s": t_roll, "time/label_s": t_label, "time/refit_s": t_fit,
               "time/relabel_s": time.perf_counter() - t3,
               "time/round_s": time.perf_counter() - t0}
        if last_fit is not None:
            rec.update({f"reward/{m}": last_fit.metrics[m] for m in (
                "train_accuracy", "val_accuracy", "epochs_run") if m in last_fit.metrics})
        rounds.append(rec)
        io.write_jsonl(out / "rounds.jsonl", rounds)
        log(f"online: round {k} at step {step:,}: {len(pairs)} pairs ({data.pairs_asked}/"
            f"{cfg.label_budget}), episodes' true score {rec['episodes_true_score']:.2f}, "
            f"success {rec['episodes_success']:.2f}; {fit_note.split(':')[0]} "
            f"({rec['time/round_s']:.1f} s)")

    query_round(0)
    epoch_fn, _ = trainer.compiled("epoch", state, params)
    for e in range(cfg.num_epochs):
        t0 = time.perf_counter()
        start = int(state.training.env_steps)
        state, m = epoch_fn(state, params)
        m = jax.device_get(m)
        if not bool(m["params_finite"]) or any(int(v) >= 0 for v in m["first_bad"].values()):
            raise FloatingPointError(f"online: non-finite values in SAC epoch {e + 1}: "
                                     f"{ {k: int(v) for k, v in m['first_bad'].items()} }")
        step = int(state.training.env_steps)
        epoch_s = time.perf_counter() - t0
        res = trainer.evaluation(policy_params(state), params, sac_cfg.eval_episodes,
                                 seed=sac_cfg.seed * 100_003 + 7919 * (e + 1))
        epochs.append({"epoch": e + 1, "env_step": step, "train/sps": (step - start) / epoch_s,
                       "train/reward": float(m["train/reward"]),
                       "train/guided": float(m["train/guided"]),
                       "loss/critic": float(m["critic_loss"]),
                       "eval/return": res.mean_return, "eval/success": res.success_rate,
                       "time/epoch_s": epoch_s})
        io.write_jsonl(out / "epochs.jsonl", epochs)
        log(f"online: epoch {e + 1}/{cfg.num_epochs} step {step:,}: eval success "
            f"{res.success_rate:.2f}, return {res.mean_return:.2f} ({epoch_s:.1f} s)")
        if e + 1 < cfg.num_epochs and data.pairs_asked < cfg.label_budget:
            query_round(len(rounds))

    # Fresh episodes of the final policy, judged by the raters' hidden score.
    n_batches = -(-cfg.final_episodes // cfg.query_episodes)
    parts = [rollout_episodes(query_rollout, _episode_seeds(cfg.seed, 10_000 + b,
                                                            cfg.query_episodes),
                              policy_params(state)) for b in range(n_batches)]
    fin = {k: np.concatenate([p[k] for p in parts])[:cfg.final_episodes] for k in parts[0]}
    truth = score_arrays(fin, [traj_id(i) for i in range(len(fin["obs"]))], weights,
                         cfg.env.control_dt).total
    learned = np.asarray(jax.jit(reward.trajectory_logits)(params, fin["obs"], fin["actions"],
                                                           _reward_arrays(fin)))
    final_eval = trainer.evaluation(policy_params(state), params, sac_cfg.eval_episodes,
                                    seed=sac_cfg.seed * 100_003 + 1)
    summary = {
        "selection": cfg.selection, "label_budget": cfg.label_budget,
        "pairs_asked": data.pairs_asked, "labels": len(data.labels), "rounds": len(rounds),
        "env_steps": int(state.training.env_steps),
        "final_true_score": float(truth.mean()),
        # The weights the true score (and the simulated labels) judged by.
        "true_score_weights": to_dict(weights),
        "final_success_stochastic": float(episode_success(fin["success"], fin["done"]).mean()),
        "final_eval": final_eval.to_dict(),
        "final_reward_agreement": _agreement(learned, truth),
        # Compiled by this run (0 when an earlier run's programs were reused).
        "programs_compiled": len(trainer._compiled) - compiled_before,
        "time/compile_s": compile_s, "time/total_s": time.perf_counter() - t_start,
        **pretrain_record,
    }
    if last_fit is not None:
        save_reward_model(out / "reward_model", dataclasses.replace(
            last_fit, reward=reward, params=params), plot=False)
    # The final policy as a SAC run directory: evaluation and the study load it.
    save_policy_run(out / POLICY_DIR, env, trainer, state,
                    {"command": "train.online", "selection": cfg.selection})
    io.write_json(out / SUMMARY_FILE, summary)
    log(f"online: done, {data.pairs_asked} pairs; final policy's true score "
        f"{summary['final_true_score']:.2f}, eval success {final_eval.success_rate:.2f}, "
        f"reward agreement {summary['final_reward_agreement']}; {summary['time/total_s']:.0f} s"
        f" -> {out}")
    return OnlineResult(out=out, reward=reward, reward_params=params, rounds=rounds,
                        epochs=epochs, summary=summary, trainer=trainer, state=state)
