"""Simulated raters standing in for the paper's Mechanical Turk workers.

Two parts, documented in docs/RATERS.md:

1. **What people prefer** — a hand-written score of a trajectory computed from the
   features a viewer can see in the video (cup, gripper and goal positions, the cup's
   tilt, the actions' effect on motion). It is the *ground truth* of the simulation
   and must never reach the learner: the reward model sees only labels. The score is
   a sum of per-step terms, so a myopic rater can weight late steps more (B-Pref).
2. **How people answer** — the noise models of B-Pref (Lee et al. 2021): perfectly
   rational, Boltzmann-rational (beta), myopic (gamma), skip threshold, equal (tie)
   threshold and mistake probability (epsilon), as a pool of raters with their own
   parameters. The same model answers the paper's 1-5 Likert "humanness" question.

Everything is a pure function of arrays, parameters and a seed: the same inputs give
the same labels, and which rater labels which pair is drawn from the seed.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common import io
from train.dataset import Pair, TrajectoryDataset
from train.labels import PreferenceLabel, Rating

# ----------------------------------------------------------------------------- the score


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    """Weights and scales of the "what people prefer" score (see docs/RATERS.md).

    Every term is dimensionless and roughly horizon-independent (progress and drag are
    fractions of the start-to-goal distance, tilt/jerk/action-rate are per-step means),
    so one set of thresholds works for any episode length.
    """

    w_progress: float = 1.0     # fraction of the start-goal distance the cup covered
    w_placed: float = 1.0       # the cup is on the goal (paper's success test) at the end
    w_upright: float = 1.0      # mean tilt (1 - cos) of the cup
    w_knocked: float = 1.5      # each time the cup tips past knocked_cos
    w_lying: float = 1.0        # fraction of the episode the cup lies tipped over
    w_dragged: float = 0.75     # cup distance moved while on the table / start-goal dist
    w_detour: float = 0.5       # cup path beyond its progress / start-goal distance
    w_travel: float = 0.25      # gripper path / (reach + carry distance)
    w_jerk: float = 0.5         # mean gripper jerk / jerk_scale (clipped at jerk_cap)
    w_action_rate: float = 0.5  # mean squared action change / 2 (0 smooth, 2 bang-bang)
    lift_margin: float = 0.015  # m above the cup's rest height that counts as lifted
    knocked_cos: float = 0.5    # cos(tilt) below this (tilt > 60 deg) is knocked over
    jerk_scale: float = 10.0    # m/s^3 that counts as one unit of jerk
    jerk_cap: float = 3.0       # one physics glitch must not dominate a trajectory
    min_distance: float = 0.05  # m; floor on the start-goal distance used to normalise
    max_regress: float = 2.0    # progress counts cup-goal distance up to this x the start's
    control_dt: float = 0.1     # s; used only if the dataset's env_config lacks it
    likert_lo: float = -0.5     # score that maps to Likert 1 (clearly robotic)
    likert_hi: float = 1.5      # score that maps to Likert 5 (clearly human-like)


TERMS = ("progress", "placed", "upright", "knocked", "lying", "dragged", "detour", "travel",
         "jerk", "action_rate")


def step_terms(arrays: Mapping[str, np.ndarray], cfg: ScoreConfig = ScoreConfig(),
               control_dt: float | None = None) -> dict[str, np.ndarray]:
    """Signed, weighted per-step score terms ``[N, T]``; their sum over terms and steps
    is the score. Needs ``cup_pos``, ``cup_up``, ``gripper_pos`` ``[N, T+1, 3]``,
    ``goal_pos [N, 3]``, ``success [N, T]`` and ``actions [N, T, A]``.

    Why each term: viewers of the paper's videos reward the cup getting to the goal and
    staying upright, dislike it being pushed or dragged instead of lifted, dislike
    wandering and jittery motion, and strongly dislike a knocked-over cup.
    """
    dt = float(control_dt if control_dt is not None else cfg.control_dt)
    cup = np.nan_to_num(np.asarray(arrays["cup_pos"], np.float64))
    up_z = np.clip(np.nan_to_num(np.asarray(arrays["cup_up"], np.float64)[..., 2], nan=1.0),
                   -1.0, 1.0)
    grip = np.nan_to_num(np.asarray(arrays["gripper_pos"], np.float64))
    goal = np.nan_to_num(np.asarray(arrays["goal_pos"], np.float64))
    success = np.nan_to_num(np.asarray(arrays["success"], np.float64))
    act = np.nan_to_num(np.asarray(arrays["actions"], np.float64))
    n, t1, _ = cup.shape
    t = t1 - 1

    dist = np.linalg.norm(cup[..., :2] - goal[:, None, :2], axis=-1)       # [N, T+1]
    d0 = np.maximum(dist[:, :1], cfg.min_distance)                           # [N, 1]
    # Distances beyond max_regress x d0 count as d0 x max_regress: sending the cup far
    # away is bad, but not ten times worse than knocking it over next to the goal.
    capped = np.minimum(dist, cfg.max_regress * d0)
    progress = (capped[:, :-1] - capped[:, 1:]) / d0
    step_xy = np.linalg.norm(np.diff(cup[..., :2], axis=1), axis=-1)         # [N, T]
    down = up_z < cfg.knocked_cos                                            # [N, T+1]
    upright_step = ~down[:, :-1] & ~down[:, 1:]
    rest_z = cup[:, :1, 2]
    on_table = (cup[..., 2] - rest_z) < cfg.lift_margin                     # [N, T+1]
    # A tipped cup rolling about is already "knocked"/"lying"; drag and detour judge how
    # an upright cup was moved, so a knock is not counted three times.
    dragged = step_xy * (on_table[:, :-1] & on_table[:, 1:] & upright_step) / d0
    detour = np.maximum(step_xy / d0 - progress, 0.0) * upright_step
    reach = np.linalg.norm(grip[:, 0] - cup[:, 0], axis=-1)[:, None]
    travel = np.linalg.norm(np.diff(grip, axis=1), axis=-1) / np.maximum(reach + d0, 0.1)
    placed = np.zeros((n, t))
    placed[:, -1] = success[:, -1]
    tilt = (1.0 - up_z[:, 1:]) / t
    knocked = (down[:, 1:] & ~down[:, :-1]).astype(np.float64)
    lying = down[:, 1:].astype(np.float64) / t
    jerk = np.zeros((n, t))
    if t1 >= 4:
        j = np.linalg.norm(np.diff(grip, n=3, axis=1), axis=-1) / dt**3     # [N, T-2]
        jerk[:, 2:] = np.minimum(j / cfg.jerk_scale, cfg.jerk_cap) / t
    da = np.diff(act, axis=1, prepend=act[:, :1])
    action_rate = np.mean(da**2, axis=-1) / 2.0 / t
    return {
        "progress": cfg.w_progress * progress,
        "placed": cfg.w_placed * placed,
        "upright": -cfg.w_upright * tilt,
        "knocked": -cfg.w_knocked * knocked,
        "lying": -cfg.w_lying * lying,
        "dragged": -cfg.w_dragged * dragged,
        "detour": -cfg.w_detour * detour,
        "travel": -cfg.w_travel * travel,
        "jerk": -cfg.w_jerk * jerk,
        "action_rate": -cfg.w_action_rate * action_rate,
    }


@dataclasses.dataclass(frozen=True)
class Scores:
    """The noise-free score of each trajectory. ``steps [N, T]`` sums to ``total [N]``;
    ``terms`` is each term's total ``[N]`` (for diagnostics, never for training)."""

    ids: tuple[str, ...]
    steps: np.ndarray
    total: np.ndarray
    terms: Mapping[str, np.ndarray]

    def by_id(self) -> dict[str, float]:
        return {t: float(s) for t, s in zip(self.ids, self.total, strict=True)}


def score_arrays(arrays: Mapping[str, np.ndarray], ids: Sequence[str],
                 cfg: ScoreConfig = ScoreConfig(), control_dt: float | None = None) -> Scores:
    """Score trajectories given their arrays (see :func:`step_terms`)."""
    terms = step_terms(arrays, cfg, control_dt)
    steps = sum(terms.values())
    return Scores(ids=tuple(ids), steps=steps, total=steps.sum(axis=1),
                  terms={k: v.sum(axis=1) for k, v in terms.items()})


def score_dataset(ds: TrajectoryDataset, cfg: ScoreConfig = ScoreConfig()) -> Scores:
    """Score every trajectory of a dataset, using its env_config's control_dt."""
    dt = ds.manifest.get("env_config", {}).get("control_dt")
    return score_arrays(ds.arrays, ds.ids, cfg, None if dt is None else float(dt))


# ----------------------------------------------------------------------------- raters


@dataclasses.dataclass(frozen=True)
class RaterParams:
    """One simulated rater, in B-Pref's terms.

    ``beta``: Boltzmann rationality, P(left) = sigmoid(beta * (G_left - G_right)); None
    is perfectly rational (always the higher score). ``gamma``: myopia per control
    step, step t weighs gamma^(T-1-t) (renormalised to mean 1, so beta keeps its
    meaning); 1 is not myopic. ``eps``: probability of flipping a strict answer.
    ``skip_threshold``: skip when both (undiscounted) scores are below it; None never
    skips. ``tie_threshold``: answer "tie" when the scores differ by less. ``likert_*``:
    this rater's offset and noise on the 1-5 humanness scale.
    """

    name: str
    beta: float | None = None
    gamma: float = 1.0
    eps: float = 0.0
    skip_threshold: float | None = None
    tie_threshold: float = 0.0
    likert_bias: float = 0.0
    likert_noise: float = 0.0

    def __post_init__(self) -> None:
        if self.beta is not None and not self.beta > 0:
            raise ValueError(f"{self.name}: beta must be > 0 or None (rational)")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"{self.name}: gamma must be in (0, 1]")
        if not 0 <= self.eps <= 1:
            raise ValueError(f"{self.name}: eps must be in [0, 1]")
        if self.tie_threshold < 0 or self.likert_noise < 0:
            raise ValueError(f"{self.name}: tie_threshold and likert_noise must be >= 0")

    @property
    def labeller(self) -> str:
        return f"sim:{self.name}"


ORACLE = RaterParams("oracle")


def default_pool(control_dt: float = 0.1) -> tuple[RaterParams, ...]:
    """Ten raters that roughly mimic a Mechanical Turk crowd (docs/RATERS.md).

    Mostly attentive but noisy workers, two who remember mainly the end of a video
    (memory ~3 s), one who calls close pairs equal, one who skips when both are bad,
    and one careless worker. Myopia is given in seconds of video and converted to a
    per-step gamma with ``control_dt``, so the pool means the same at any control rate.
    """
    myopic = math.exp(-control_dt / 3.0)
    return (
        RaterParams("r00", beta=None, eps=0.0, tie_threshold=0.02, likert_noise=0.3),
        RaterParams("r01", beta=20.0, eps=0.02, tie_threshold=0.05, likert_noise=0.4),
        RaterParams("r02", beta=10.0, eps=0.05, tie_threshold=0.05, likert_noise=0.5),
        RaterParams("r03", beta=10.0, eps=0.05, tie_threshold=0.05, likert_bias=-0.3,
                    likert_noise=0.5),
        RaterParams("r04", beta=5.0, eps=0.05, tie_threshold=0.1, likert_bias=0.3,
                    likert_noise=0.6),
        RaterParams("r05", beta=10.0, gamma=myopic, eps=0.05, tie_threshold=0.05,
                    likert_noise=0.5),
        RaterParams("r06", beta=5.0, gamma=myopic, eps=0.1, tie_threshold=0.1,
                    likert_noise=0.6),
        RaterParams("r07", beta=10.0, eps=0.05, tie_threshold=0.3, likert_noise=0.5),
        RaterParams("r08", beta=10.0, eps=0.05, skip_threshold=-2.5, tie_threshold=0.05,
                    likert_noise=0.5),
        RaterParams("r09", beta=2.0, eps=0.25, tie_threshold=0.0, likert_bias=0.5,
                    likert_noise=1.0),
    )


def pool_to_json(pool: Sequence[RaterParams]) -> list[dict[str, Any]]:
    return [dataclasses.asdict(r) for r in pool]


def pool_from_json(obj: Sequence[Mapping[str, Any]]) -> tuple[RaterParams, ...]:
    return tuple(RaterParams(**dict(r)) for r in obj)


def bpref_pool(control_dt: float = 0.1) -> tuple[RaterParams, ...]:
    """One rater per B-Pref teacher type (Lee et al. 2021, section 4.2), on this score's
    scale (an episode's score spans about -2..2, a pair typically differs by 0.1-1).

    Oracle (perfectly rational), Stoc (Boltzmann, beta = 10), Myopic (gamma 0.9 per
    B-Pref step of 0.1 s: about 1 s of memory, converted with ``control_dt``), Skip
    (skips when both scores are below -1.0), Equal (a tie below a difference of 0.1)
    and Mistake (eps = 0.1). Humanness noise is the default pool's attentive worker's.
    """
    myopic = 0.9 ** (control_dt / 0.1)
    return (
        RaterParams("oracle", likert_noise=0.3),
        RaterParams("stoc", beta=10.0, likert_noise=0.3),
        RaterParams("myopic", gamma=myopic, likert_noise=0.3),
        RaterParams("skip", skip_threshold=-1.0, likert_noise=0.3),
        RaterParams("equal", tie_threshold=0.1, likert_noise=0.3),
        RaterParams("mistake", eps=0.1, likert_noise=0.3),
    )


NAMED_POOLS = {"default": default_pool, "bpref": bpref_pool,
               "oracle": lambda control_dt=0.1: (ORACLE,)}


def score_from_json(obj: Mapping[str, Any], where: str = "score") -> ScoreConfig:
    """A ScoreConfig from a dict of some of its fields (the rest keep their defaults)."""
    names = {f.name for f in dataclasses.fields(ScoreConfig)}
    unknown = sorted(set(obj) - names)
    if unknown:
        raise ValueError(f"{where}: ScoreConfig has no field(s) {', '.join(unknown)}")
    return ScoreConfig(**{k: float(v) for k, v in obj.items()})


def load_score(path: str) -> ScoreConfig:
    """Score weights from a JSON object of ScoreConfig fields."""
    with open(path, encoding="utf-8") as f:
        return score_from_json(json.load(f), path)


def load_pool_file(path: str, control_dt: float = 0.1
                   ) -> tuple[tuple[RaterParams, ...], ScoreConfig | None]:
    """A pool and, if the file gives them, the score weights its raters judge by.

    The file is either a JSON list of RaterParams fields (the score stays the caller's)
    or an object ``{"score": {ScoreConfig fields}, "raters": [...] | "default" |
    "bpref"}``: a pool whose people value other things (e.g. drag and jerk doubled),
    so a result can be checked for being tuned to one pool's taste.
    """
    with open(path, encoding="utf-8") as f:
        obj = json.load(f)
    score = None
    raters: Any = obj
    if isinstance(obj, Mapping):
        unknown = sorted(set(obj) - {"score", "raters", "note"})
        if unknown or "raters" not in obj:
            raise ValueError(f"{path}: a pool object has keys raters, score (optional) and "
                             f"note (optional); got {sorted(obj)}")
        raters = obj["raters"]
        if "score" in obj:
            score = score_from_json(obj["score"], f"{path}: score")
    if isinstance(raters, str):
        if raters not in NAMED_POOLS:
            raise ValueError(f"{path}: raters {raters!r} is not one of {sorted(NAMED_POOLS)}")
        pool = tuple(NAMED_POOLS[raters](control_dt))
    else:
        pool = pool_from_json(raters)
    if not pool or len({r.name for r in pool}) != len(pool):
        raise ValueError(f"{path}: a pool needs raters with unique names")
    return pool, score


# Pool files that ship with the code, found by their stem ("reweighted").
POOL_DIR = Path(__file__).resolve().parent / "pools"


def pool_file(spec: str) -> Path | None:
    """The JSON file ``spec`` names: a path, or the stem of a file in `POOL_DIR`; None
    for a named pool or a file that does not exist."""
    if spec in NAMED_POOLS:
        return None
    for path in (Path(spec), POOL_DIR / f"{spec}.json"):
        if path.is_file():
            return path
    return None


def resolve_pool(spec: str, control_dt: float = 0.1
                 ) -> tuple[tuple[RaterParams, ...], ScoreConfig | None]:
    """A pool by name (`NAMED_POOLS`), shipped file stem (`POOL_DIR`) or JSON file
    (`load_pool_file`), and the score weights it carries (None: the caller's)."""
    if spec in NAMED_POOLS:
        return tuple(NAMED_POOLS[spec](control_dt)), None
    path = pool_file(spec)
    if path is None:
        raise ValueError(f"pool {spec!r}: not one of {sorted(NAMED_POOLS)}, a file in "
                         f"{POOL_DIR} or an existing JSON file")
    return load_pool_file(str(path), control_dt)


def discount_weights(horizon: int, gamma: float) -> np.ndarray:
    """Per-step weights gamma^(T-1-t), renormalised to mean 1 (all ones if gamma == 1)."""
    w = gamma ** np.arange(horizon - 1, -1, -1, dtype=np.float64)
    return w * (horizon / w.sum())


def perceived(steps: np.ndarray, rater: RaterParams) -> np.ndarray:
    """The score as this rater perceives it: myopically discounted sum of step terms."""
    return steps @ discount_weights(steps.shape[-1], rater.gamma)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def decide(s_left: np.ndarray, s_right: np.ndarray, g_left: np.ndarray, g_right: np.ndarray,
           rater: RaterParams, u_choice: np.ndarray, u_mistake: np.ndarray) -> np.ndarray:
    """B-Pref's answer for arrays of pairs: codes 0 left, 1 right, 2 tie, 3 skip.

    ``s_*`` are true (undiscounted) scores, used for skip and tie as in B-Pref;
    ``g_*`` the myopic ones, used for the choice. ``u_*`` are uniform draws so the
    caller controls the randomness. Order as in B-Pref: choose, then mistake flip,
    then ties override, then skips override.
    """
    diff = g_left - g_right
    if rater.beta is None:
        left = np.where(diff == 0, u_choice < 0.5, diff > 0)
    else:
        left = u_choice < _sigmoid(rater.beta * diff)
    left = np.where(u_mistake < rater.eps, ~left, left)
    code = np.where(left, 0, 1)
    code = np.where(np.abs(s_left - s_right) < rater.tie_threshold, 2, code)
    if rater.skip_threshold is not None:
        code = np.where(np.maximum(s_left, s_right) < rater.skip_threshold, 3, code)
    return code


_CHOICES = ("left", "right", "tie", "skip")


@dataclasses.dataclass(frozen=True)
class Assignment:
    """Who labelled which pair, and which side each trajectory was shown on."""

    pair_index: np.ndarray   # [M] index into pairs
    rater_index: np.ndarray  # [M] index into pool
    swapped: np.ndarray      # [M] bool: b shown on the left


def assign(n_pairs: int, pool_size: int, seed: int, labels_per_pair: int = 1) -> Assignment:
    """Draw raters for each pair (distinct raters within a pair) and a random side order.

    Seeded per pair (``[seed, pair]``), so pair i's rater does not depend on how many
    pairs there are: the first 50 pairs of a 500-pair run get the same raters as a
    50-pair run with the same seed.
    """
    if not 1 <= labels_per_pair <= pool_size:
        raise ValueError(f"labels_per_pair must be 1..{pool_size}")
    pi, ri, sw = [], [], []
    for i in range(n_pairs):
        rng = np.random.default_rng([seed, 0x5A17, i])
        raters = rng.choice(pool_size, size=labels_per_pair, replace=False)
        for r in raters:
            pi.append(i)
            ri.append(int(r))
            sw.append(bool(rng.random() < 0.5))
    return Assignment(np.asarray(pi, np.int64), np.asarray(ri, np.int64), np.asarray(sw, bool))


def label_pairs(scores: Scores, pairs: Sequence[Pair], pool: Sequence[RaterParams],
                seed: int = 0, labels_per_pair: int = 1,
                start_time: _dt.datetime | None = None) -> list[PreferenceLabel]:
    """Simulated preference labels for ``pairs``, one record per (pair, rater).

    Randomness (rater, side order, Boltzmann draw, mistake, response time) comes from
    ``seed`` alone, per pair. Timestamps are simulated (a session starting at
    ``start_time``, default now, with 5-40 s per answer) so records look like a
    person's; pass a fixed ``start_time`` for byte-identical reruns.
    """
    index = {t: i for i, t in enumerate(scores.ids)}
    asg = assign(len(pairs), len(pool), seed, labels_per_pair)
    clock = start_time or io.utc_now().replace(microsecond=0)
    if clock.tzinfo is None:
        clock = clock.replace(tzinfo=_dt.UTC)
    perceived_cache = {r.name: perceived(scores.steps, r) for r in pool}
    out = []
    for m in range(len(asg.pair_index)):
        p = pairs[int(asg.pair_index[m])]
        rater = pool[int(asg.rater_index[m])]
        left, right = (p.b, p.a) if asg.swapped[m] else (p.a, p.b)
        li, ri = index[left], index[right]
        rng = np.random.default_rng([seed, 0x1AB, int(asg.pair_index[m]),
                                     int(asg.rater_index[m])])
        u = rng.random(3)
        g = perceived_cache[rater.name]
        code = int(decide(scores.total[li], scores.total[ri], g[li], g[ri], rater,
                          u[0], u[1]))
        shown = clock
        clock = clock + _dt.timedelta(seconds=5.0 + 35.0 * float(u[2]))
        out.append(PreferenceLabel(
            pair_id=p.pair_id, left=left, right=right, label=_CHOICES[code],  # type: ignore[arg-type]
            labeller=rater.labeller, source="sim", shown_at=io.iso_ms(shown),
            answered_at=io.iso_ms(clock)))
    return out


def likert_latent(score: np.ndarray, cfg: ScoreConfig = ScoreConfig()) -> np.ndarray:
    """Map a score linearly onto [1, 5]: likert_lo -> 1, likert_hi -> 5 (clipped)."""
    x = (np.asarray(score, np.float64) - cfg.likert_lo) / (cfg.likert_hi - cfg.likert_lo)
    return 1.0 + 4.0 * np.clip(x, 0.0, 1.0)


def rate_trajectories(scores: Scores, traj_ids: Sequence[str], pool: Sequence[RaterParams],
                      seed: int = 0, ratings_per_traj: int = 1, cfg: ScoreConfig = ScoreConfig(),
                      start_time: _dt.datetime | None = None) -> list[Rating]:
    """Simulated 1-5 Likert "how human-like is the motion" ratings (paper Table II).

    Each rater rounds ``likert_latent(perceived score) + likert_bias + N(0,
    likert_noise)`` to an integer in 1..5; with probability ``eps`` (careless) it
    answers uniformly at random instead. Seeded per trajectory.
    """
    index = {t: i for i, t in enumerate(scores.ids)}
    clock = start_time or io.utc_now().replace(microsecond=0)
    if clock.tzinfo is None:
        clock = clock.replace(tzinfo=_dt.UTC)
    if not 1 <= ratings_per_traj <= len(pool):
        raise ValueError(f"ratings_per_traj must be 1..{len(pool)}")
    out = []
    for tid in traj_ids:
        i = index[tid]
        rng = np.random.default_rng([seed, 0x11C, int(tid[1:])])
        for r in rng.choice(len(pool), size=ratings_per_traj, replace=False):
            rater = pool[int(r)]
            g = float(perceived(scores.steps[i:i + 1], rater)[0])
            x = float(likert_latent(np.asarray(g), cfg)) + rater.likert_bias \
                + rater.likert_noise * float(rng.standard_normal())
            value = int(np.clip(np.rint(x), 1, 5))
            if rng.random() < rater.eps:
                value = int(rng.integers(1, 6))
            shown = clock
            clock = clock + _dt.timedelta(seconds=5.0 + 20.0 * float(rng.random()))
            out.append(Rating(traj_id=tid, rating=value, labeller=rater.labeller, source="sim",
                              shown_at=io.iso_ms(shown), answered_at=io.iso_ms(clock)))
    return out


# ----------------------------------------------------------------------------- agreement


def label_agreement(labels: Sequence[PreferenceLabel], scores: Scores) -> dict[str, float]:
    """Empirical agreement of strict labels with the noise-free score ordering.

    Counts left/right labels whose two trajectories have different true scores; the
    fraction whose preferred trajectory has the higher score is what a reward model
    that learned the true score perfectly would achieve on these labels.
    """
    s = scores.by_id()
    agree = n = 0
    for lab in labels:
        if lab.preferred is None or s[lab.left] == s[lab.right]:
            continue
        other = lab.right if lab.preferred == lab.left else lab.left
        n += 1
        agree += s[lab.preferred] > s[other]
    return {"n_strict": n, "agreement": agree / n if n else float("nan")}


def expected_agreement(scores: Scores, pairs: Sequence[Pair], pool: Sequence[RaterParams]
                       ) -> dict[str, Any]:
    """The pool's agreement ceiling, in expectation over noise and rater assignment.

    For each pair and rater whose answer would be strict (not skipped, not a tie; both
    deterministic in the scores), P(the answer agrees with the true ordering) is
    ``(1-eps) q + eps (1-q)`` with ``q`` the Boltzmann (or rational) probability of
    choosing the truly better trajectory on the rater's myopic scores. Averaged over
    raters (uniform assignment) and pairs, weighted by how often the answer is
    strict. Also returns each rater's own ceiling and the strict/tie/skip fractions.
    """
    index = {t: i for i, t in enumerate(scores.ids)}
    a = np.asarray([index[p.a] for p in pairs], np.int64)
    b = np.asarray([index[p.b] for p in pairs], np.int64)
    sa, sb = scores.total[a], scores.total[b]
    valid = sa != sb
    win_a = sa > sb
    per_rater: dict[str, dict[str, float]] = {}
    num = den = 0.0
    for r in pool:
        g = perceived(scores.steps, r)
        gd = np.where(win_a, g[a] - g[b], g[b] - g[a])
        q = (np.where(gd > 0, 1.0, np.where(gd == 0, 0.5, 0.0)) if r.beta is None
             else _sigmoid(r.beta * gd))
        p = (1 - r.eps) * q + r.eps * (1 - q)
        tie = np.abs(sa - sb) < r.tie_threshold
        skip = (np.maximum(sa, sb) < r.skip_threshold if r.skip_threshold is not None
                else np.zeros_like(tie))
        strict = valid & ~tie & ~skip
        per_rater[r.name] = {
            "ceiling": float(p[strict].mean()) if strict.any() else float("nan"),
            "strict_frac": float(strict.mean()) if len(pairs) else float("nan"),
            "tie_frac": float((tie & ~skip).mean()) if len(pairs) else float("nan"),
            "skip_frac": float(skip.mean()) if len(pairs) else float("nan")}
        num += float(p[strict].sum())
        den += float(strict.sum())
    return {"ceiling": num / den if den else float("nan"),
            "strict_frac": den / (len(pool) * len(pairs)) if len(pairs) else float("nan"),
            "per_rater": per_rater}


# ----------------------------------------------------------------------------- evaluation


def arrays_from_rollout(traj: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """Adapt ``mjx_stretch.rollout.rollout`` output (``features/...``, ``metrics/...``)
    to the dataset layout the score reads (``cup_pos`` ..., ``goal_pos [N, 3]``)."""
    if "cup_pos" in traj:  # already dataset-shaped
        return {k: np.asarray(v) for k, v in traj.items()}
    out = {k: np.asarray(traj[f"features/{k}"]) for k in ("cup_pos", "cup_up", "gripper_pos")}
    goal = np.asarray(traj["features/goal_pos"])
    out["goal_pos"] = goal[:, 0] if goal.ndim == 3 else goal
    out["success"] = np.asarray(traj["metrics/success"])
    out["actions"] = np.asarray(traj["actions"])
    return out


def likert_summary(traj: Mapping[str, Any], control_dt: float,
                   pool: Sequence[RaterParams] | None = None, seed: int = 0,
                   ratings_per_traj: int = 3, cfg: ScoreConfig = ScoreConfig()
                   ) -> dict[str, Any]:
    """Simulated humanness ratings of a batch of rollouts, for the paper's Table II.

    ``traj`` is a rollout (``mjx_stretch.rollout``) or dataset-shaped arrays. Each
    trajectory is rated by ``ratings_per_traj`` distinct raters of ``pool`` (default
    pool if None); returns mean and sd over all ratings (the paper reports these),
    the per-trajectory means, and the noise-free scores.
    """
    arrays = arrays_from_rollout(traj)
    n = arrays["cup_pos"].shape[0]
    ids = [f"t{i:05d}" for i in range(n)]
    pool = default_pool(control_dt) if pool is None else pool
    scores = score_arrays(arrays, ids, cfg, control_dt)
    ratings = rate_trajectories(scores, ids, pool, seed=seed,
                                ratings_per_traj=ratings_per_traj, cfg=cfg)
    values = np.asarray([r.rating for r in ratings], np.float64)
    per_traj = values.reshape(n, ratings_per_traj).mean(axis=1)
    return {"mean": float(values.mean()), "sd": float(values.std(ddof=1)) if len(values) > 1
            else 0.0, "n_ratings": int(len(values)), "per_trajectory": per_traj.tolist(),
            "scores": scores.total.tolist(), "ratings": ratings}
