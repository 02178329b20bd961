"""Test personas: preference rules a labelling team might hold, unlike the raters' score.

The simulated raters (``train.raters``) judge trajectories by one weighted sum of many
terms, the score the reward model was designed around. A real labelling team may hold a
much simpler, lopsided rule. These personas are such rules, written the way a team
would write labelling instructions, each a pure function of what a viewer of the video
sees (the dataset's stored arrays, ``train.dataset``): cup, gripper and goal positions,
the cup's tilt, whether it is on the goal, and the commands' smoothness. Each gives a
per-trajectory score, higher is better, in units where one unit is a difference a
labeller notices:

* ``outcome``: only how it ends. Final cup-goal distance (one unit per 5 cm closer),
  +1 if the cup ends standing upright, +1 if it ends placed (the env's success test).
* ``smoothness``: only how smoothly the commands change: minus the log of the mean
  squared action change per step (one unit is a factor e, about 2.7x, in jitter).
* ``safety``: never tilt the cup. Knocked over (tilt past 60 degrees at any time) is
  worst by far (-10); tilt beyond a 3-degree tolerance costs a unit per 3 degrees; then
  progress to the goal (the fraction of the start distance covered) breaks ties.
* ``speed``: how early the cup first reached the goal marker (its base within the goal
  radius): a reaching trajectory scores 1 + 2 (1 - t_reach / T), so it beats any that
  never reached, which score their progress (at most 1).

How a persona answers (:func:`answer`): Boltzmann-rational, P(left) =
sigmoid((s_left - s_right) / temperature) (temperature 0: always the higher score),
and "tie" when the scores differ by less than ``tie_threshold``. The noise-free score
is the persona's ground truth; its agreement with the persona's own noisy labels on
held-out pairs is the ceiling no learner can beat (``noise_free_agreement``).

:func:`trajectory_features` is the library of single per-trajectory features (each
persona's own primary feature among them, plus the raters' terms), and
:func:`best_single_feature` the best of them, with sign, on a set of labelled pairs:
the rule a learner should at least match.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

from common import io
from train.dataset import Pair
from train.labels import PreferenceLabel, append_records, read_labels
from train.raters import ScoreConfig, step_terms

Arrays = Mapping[str, np.ndarray]

KNOCKED_COS = 0.5         # cos(tilt) below this (tilt > 60 degrees): knocked over
UPRIGHT_COS = 0.9         # cos(tilt) above this (tilt < 26 degrees): standing (env's test)
OUTCOME_DIST_UNIT = 0.05  # m of final cup-goal distance a labeller counts as one unit
SAFETY_TOL_DEG = 3.0      # tilt a safety-first labeller does not notice (a cup settling)
SAFETY_DEG_UNIT = 3.0     # degrees of tilt beyond the tolerance that count as one unit
MIN_START_DIST = 0.05     # m; floor on the start distance when progress is a fraction


# ----------------------------------------------------------------------------- what a viewer sees


def _dist_xy(arrays: Arrays) -> np.ndarray:
    """Horizontal cup-goal distance ``[N, T+1]`` (the goal is a marker on the floor)."""
    cup = np.nan_to_num(np.asarray(arrays["cup_pos"], np.float64))
    goal = np.nan_to_num(np.asarray(arrays["goal_pos"], np.float64))
    return np.linalg.norm(cup[..., :2] - goal[:, None, :2], axis=-1)


def _up_z(arrays: Arrays) -> np.ndarray:
    """cos(tilt) of the cup ``[N, T+1]`` (1 upright); NaN counts as upright (no evidence)."""
    return np.clip(np.nan_to_num(np.asarray(arrays["cup_up"], np.float64)[..., 2], nan=1.0),
                   -1.0, 1.0)


def _progress(arrays: Arrays) -> np.ndarray:
    """Fraction of the start distance covered by the end, in [-1, 1] ``[N]``."""
    d = _dist_xy(arrays)
    d0 = np.maximum(d[:, 0], MIN_START_DIST)
    return np.clip((d[:, 0] - d[:, -1]) / d0, -1.0, 1.0)


def _max_tilt_deg(arrays: Arrays) -> np.ndarray:
    return np.degrees(np.arccos(_up_z(arrays).min(axis=1)))


def _action_change(arrays: Arrays) -> np.ndarray:
    """Mean over steps and joints of the squared command change ``[N]``."""
    act = np.nan_to_num(np.asarray(arrays["actions"], np.float64))
    if act.shape[1] < 2:
        return np.zeros(act.shape[0])
    return np.mean(np.square(np.diff(act, axis=1)), axis=(1, 2))


def _reach_step(arrays: Arrays, goal_radius: float) -> np.ndarray:
    """First index t >= 1 at which the cup's base is within the goal radius; T+1 if never."""
    inside = _dist_xy(arrays)[:, 1:] < goal_radius
    t = inside.shape[1]
    return np.where(inside.any(axis=1), inside.argmax(axis=1) + 1, t + 1)


# ----------------------------------------------------------------------------- the personas' scores


def outcome_score(arrays: Arrays, goal_radius: float = 0.06) -> np.ndarray:
    """How it ends: -final distance / 5 cm, +1 standing at the end, +1 placed at the end."""
    final = _dist_xy(arrays)[:, -1]
    upright = (_up_z(arrays)[:, -1] > UPRIGHT_COS).astype(np.float64)
    placed = np.nan_to_num(np.asarray(arrays["success"], np.float64))[:, -1]
    return -final / OUTCOME_DIST_UNIT + upright + placed


def smoothness_score(arrays: Arrays, goal_radius: float = 0.06) -> np.ndarray:
    """Smooth commands: -log(mean squared action change + 1e-3); the floor keeps two
    nearly still trajectories from differing by a large log ratio of tiny numbers."""
    return -np.log(_action_change(arrays) + 1e-3)


def safety_score(arrays: Arrays, goal_radius: float = 0.06) -> np.ndarray:
    """Never tilt the cup: knocked over -10, each 3 degrees of tilt past 3 degrees -1,
    then progress (at most 1, so it only decides between equally safe trajectories)."""
    up = _up_z(arrays)
    knocked = (up.min(axis=1) < KNOCKED_COS).astype(np.float64)
    excess = np.maximum(_max_tilt_deg(arrays) - SAFETY_TOL_DEG, 0.0) / SAFETY_DEG_UNIT
    return -10.0 * knocked - excess + _progress(arrays)


def speed_score(arrays: Arrays, goal_radius: float = 0.06) -> np.ndarray:
    """Get there early: reached at step t of T scores 1 + 2 (1 - t / T); never reached
    scores its progress (< 1), so any arrival beats any near miss."""
    reach = _reach_step(arrays, goal_radius)
    t = np.asarray(arrays["actions"]).shape[1]
    reached = reach <= t
    return np.where(reached, 1.0 + 2.0 * (1.0 - reach / t), _progress(arrays))


ScoreFn = Callable[..., np.ndarray]


@dataclasses.dataclass(frozen=True)
class Persona:
    """One labelling rule and how its labeller answers."""

    name: str
    score: ScoreFn          # (arrays, goal_radius) -> [N] noise-free score, higher better
    temperature: float      # Boltzmann temperature in score units; 0 = always the higher
    primary: str            # the library feature the rule is mostly about
    tie_threshold: float = 0.0  # answer "tie" when the scores differ by less
    description: str = ""

    def __post_init__(self) -> None:
        if self.temperature < 0 or self.tie_threshold < 0:
            raise ValueError(f"{self.name}: temperature and tie_threshold must be >= 0")

    @property
    def labeller(self) -> str:
        return f"sim:persona_{self.name}"


# Temperatures: a small fraction of a unit, so near pairs are coin flips and clear ones
# almost never wrong; chosen so each persona's noisy labels agree with its own noise-free
# score on about 9 pairs in 10 of a collected mixed dataset (BENCHMARKS.md, "Reward
# model against test personas").
PERSONAS: dict[str, Persona] = {
    "outcome": Persona("outcome", outcome_score, 0.3, "final_distance",
                       description="final distance, standing and placed at the end"),
    "smoothness": Persona("smoothness", smoothness_score, 0.15, "action_change",
                          description="smooth commands only"),
    "safety": Persona("safety", safety_score, 0.2, "max_tilt",
                      description="never tilt the cup; progress breaks ties"),
    "speed": Persona("speed", speed_score, 0.08, "time_to_goal",
                     description="reach the goal early; else progress"),
}


def persona_scores(persona: Persona, arrays: Arrays, goal_radius: float = 0.06) -> np.ndarray:
    """The persona's noise-free score per trajectory ``[N]`` (float64, finite)."""
    return np.nan_to_num(np.asarray(persona.score(arrays, goal_radius), np.float64),
                         nan=-1e6, posinf=1e6, neginf=-1e6)


# ----------------------------------------------------------------------------- answering


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def answer(persona: Persona, s_left: np.ndarray, s_right: np.ndarray,
           u: np.ndarray) -> np.ndarray:
    """The persona's answers for arrays of pairs: "left", "right" or "tie" (object array).

    ``u`` are uniform draws (the caller owns the randomness). Temperature 0 picks the
    higher score (a coin, ``u < 0.5``, on an exact tie of scores when no tie threshold
    catches it).
    """
    diff = np.asarray(s_left, np.float64) - np.asarray(s_right, np.float64)
    if persona.temperature == 0:
        left = np.where(diff == 0, u < 0.5, diff > 0)
    else:
        left = u < _sigmoid(diff / persona.temperature)
    out = np.where(left, "left", "right").astype(object)
    out[np.abs(diff) < persona.tie_threshold] = "tie"
    return out


def label_pairs(persona: Persona, scores: np.ndarray, ids: Sequence[str],
                pairs: Sequence[Pair], seed: int = 0,
                start_time: _dt.datetime | None = None) -> list[PreferenceLabel]:
    """One label record per pair, in the documented format (``train.labels``).

    Seeded per pair (``[seed, pair index]``): the side each trajectory is shown on and
    the noise draw of pair i do not depend on how many pairs are labelled. Timestamps
    are a simulated session (10 s an answer from ``start_time``, default a fixed
    date), so files are byte-identical across reruns.
    """
    index = {t: i for i, t in enumerate(ids)}
    clock = start_time or _dt.datetime(2026, 1, 1, tzinfo=_dt.UTC)
    out = []
    for i, p in enumerate(pairs):
        rng = np.random.default_rng([seed, 0x9E25, i])
        swap, u = rng.random(2)
        left, right = (p.b, p.a) if swap < 0.5 else (p.a, p.b)
        choice = answer(persona, scores[index[left]:index[left] + 1],
                        scores[index[right]:index[right] + 1], np.asarray([u]))[0]
        shown, clock = clock, clock + _dt.timedelta(seconds=10)
        out.append(PreferenceLabel(
            pair_id=p.pair_id, left=left, right=right, label=choice, labeller=persona.labeller,
            source="sim", shown_at=io.iso_ms(shown), answered_at=io.iso_ms(clock)))
    return out


def write_labels(path: str | Path, labels: Sequence[PreferenceLabel]) -> Path:
    """Write a label file atomically (replacing any old one) and check it reads back."""
    path = Path(path)

    def write(tmp: Path) -> None:
        append_records(tmp, labels)
        read_labels(tmp)

    io.atomic_write(path, write)
    return path


def expected_agreement(persona: Persona, s_left: np.ndarray, s_right: np.ndarray) -> float:
    """Expected agreement of the persona's strict answers with its noise-free ordering
    (pairs of equal score or under the tie threshold excluded)."""
    d = np.abs(np.asarray(s_left, np.float64) - np.asarray(s_right, np.float64))
    keep = (d > 0) & (d >= persona.tie_threshold)
    if not keep.any():
        return float("nan")
    if persona.temperature == 0:
        return 1.0
    return float(_sigmoid(d[keep] / persona.temperature).mean())


# ----------------------------------------------------------------------------- single features


def trajectory_features(arrays: Arrays, goal_radius: float = 0.06,
                        control_dt: float = 0.1) -> dict[str, np.ndarray]:
    """Candidate single features, one scalar per trajectory ``[N]`` each.

    The personas' own primary features (final distance, action change, max tilt, time
    to goal), other plain summaries of the video (progress, placed, upright and knocked
    at the end or ever, path lengths, gripper jerk, lift) and the raters' score terms
    (``rater_<term>``, summed over the episode, and their total ``rater_score``). The
    sign is not fixed here: :func:`best_single_feature` tries both.
    """
    d = _dist_xy(arrays)
    up = _up_z(arrays)
    cup = np.nan_to_num(np.asarray(arrays["cup_pos"], np.float64))
    grip = np.nan_to_num(np.asarray(arrays["gripper_pos"], np.float64))
    success = np.nan_to_num(np.asarray(arrays["success"], np.float64))
    grasped = np.nan_to_num(np.asarray(arrays["grasped"], np.float64))
    t = success.shape[1]
    jerk = (np.linalg.norm(np.diff(grip, n=3, axis=1), axis=-1).mean(axis=1) / control_dt**3
            if grip.shape[1] >= 4 else np.zeros(len(d)))
    feats = {
        "final_distance": d[:, -1],
        "min_distance": d.min(axis=1),
        "mean_distance": d.mean(axis=1),
        "progress": _progress(arrays),
        "placed_final": success[:, -1],
        "success_fraction": success.mean(axis=1),
        "upright_final": up[:, -1],
        "max_tilt": _max_tilt_deg(arrays),
        "mean_tilt": np.degrees(np.arccos(up)).mean(axis=1),
        "knocked": (up.min(axis=1) < KNOCKED_COS).astype(np.float64),
        "action_change": _action_change(arrays),
        "action_magnitude": np.mean(np.square(np.nan_to_num(
            np.asarray(arrays["actions"], np.float64))), axis=(1, 2)),
        "gripper_jerk": jerk,
        "gripper_path": np.linalg.norm(np.diff(grip, axis=1), axis=-1).sum(axis=1),
        "cup_path": np.linalg.norm(np.diff(cup[..., :2], axis=1), axis=-1).sum(axis=1),
        "cup_lift": (cup[:, :, 2] - cup[:, :1, 2]).max(axis=1),
        "grasped_fraction": grasped.mean(axis=1),
        "time_to_goal": _reach_step(arrays, goal_radius) / t,
    }
    terms = step_terms(arrays, ScoreConfig(), control_dt)
    for k, v in terms.items():
        feats[f"rater_{k}"] = v.sum(axis=1)
    feats["rater_score"] = sum(v.sum(axis=1) for v in terms.values())
    return {k: np.nan_to_num(np.asarray(v, np.float64)) for k, v in feats.items()}


def _credit(diff: np.ndarray, want_left: np.ndarray) -> np.ndarray:
    """1 for the preferred side scored higher, 0 lower, 0.5 equal (chance for a constant)."""
    return np.where(diff == 0, 0.5, ((diff > 0) == want_left).astype(np.float64))


def pair_accuracy(values: np.ndarray, left: np.ndarray, right: np.ndarray,
                  want_left: np.ndarray) -> float:
    """Accuracy of "the higher value is preferred" on strict pairs (index arrays)."""
    if len(left) == 0:
        return float("nan")
    return float(_credit(values[left] - values[right], want_left).mean())


@dataclasses.dataclass(frozen=True)
class FeatureRule:
    """A single-feature rule: prefer the trajectory with the larger ``sign * feature``."""

    feature: str
    sign: int
    train_accuracy: float

    def accuracy(self, features: Mapping[str, np.ndarray], left: np.ndarray,
                 right: np.ndarray, want_left: np.ndarray) -> float:
        return pair_accuracy(self.sign * features[self.feature], left, right, want_left)


def best_single_feature(features: Mapping[str, np.ndarray], left: np.ndarray,
                        right: np.ndarray, want_left: np.ndarray) -> FeatureRule:
    """The feature and sign with the best accuracy on these (training) pairs.

    Ties go to the name first in sorted order, then ``+``, so the choice is
    deterministic. Evaluate the returned rule on held-out pairs, never on these.
    """
    if len(left) == 0:
        raise ValueError("no strict pairs to choose a feature on")
    best: FeatureRule | None = None
    for name in sorted(features):
        for sign in (1, -1):
            acc = pair_accuracy(sign * features[name], left, right, want_left)
            if best is None or acc > best.train_accuracy:
                best = FeatureRule(name, sign, acc)
    assert best is not None
    return best


def strict_index(labels: Sequence[PreferenceLabel], ids: Sequence[str]
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Index arrays (left, right, left preferred) of the strict answers in ``labels``."""
    index = {t: i for i, t in enumerate(ids)}
    rows = [lab for lab in labels if lab.label in ("left", "right")]
    return (np.asarray([index[r.left] for r in rows], np.int64),
            np.asarray([index[r.right] for r in rows], np.int64),
            np.asarray([r.label == "left" for r in rows], bool))


def noise_free_agreement(labels: Sequence[PreferenceLabel], ids: Sequence[str],
                         scores: np.ndarray) -> float:
    """Agreement of strict ``labels`` with the noise-free ``scores`` (equal scores: 0.5).

    The ceiling on these labels: a learner that knew the persona's rule exactly would
    score this, and no learner can do better in expectation.
    """
    left, right, want = strict_index(labels, ids)
    return pair_accuracy(np.asarray(scores, np.float64), left, right, want)
