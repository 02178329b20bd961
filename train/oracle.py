"""The raters' hidden score as a per-step reward (B-Pref's oracle), and gold watching.

`OracleReward` pays, at every control step, the step's share of the simulated raters'
"what people prefer" score (`train.raters.step_terms`), so an episode's return is the
score itself. It is a *diagnostic*: an upper bound on what any learned reward can
teach SAC here. If SAC on the oracle does not lift the cup, the limit is on the RL side
(exploration, horizon, actions); if it does, the limit is the reward model and its
data. The learned runs never train on it: they see it only as `WithGold`'s reported
``gold`` term (paid with weight 0), the overoptimisation watch of Gao et al. (2022).

Both are `mjx_stretch.rewards.RewardFn`s: params are data (the `ScoreConfig` weights
and scales), so another weight set runs through the same compiled step.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jp

from mjx_stretch.rewards import RewardContext, RewardFn
from train.raters import TERMS, ScoreConfig

# ScoreConfig fields the per-step score reads (the Likert mapping is not a reward).
_PARAM_FIELDS = tuple(f.name for f in dataclasses.fields(ScoreConfig)
                      if not f.name.startswith("likert_"))


@dataclasses.dataclass(frozen=True)
class OracleReward:
    """Per-step raters' score: the terms of `train.raters.step_terms`, one step at a time.

    ``score``: the weights and scales (as params, so they are data). ``control_dt``
    overrides ``score.control_dt`` (the env's, for jerk). ``scale`` multiplies every
    term: the score sums to order 1 over an episode, so per step it is ~1/horizon;
    SAC with its entropy bonus learns better from O(1) steps (1.0 keeps the score).
    """

    score: ScoreConfig = ScoreConfig()
    control_dt: float | None = None
    scale: float = 1.0

    def init_params(self) -> dict[str, jax.Array]:
        p = {k: jp.float32(getattr(self.score, k)) for k in _PARAM_FIELDS}
        if self.control_dt is not None:
            p["control_dt"] = jp.float32(self.control_dt)
        p["scale"] = jp.float32(self.scale)
        return p

    def __call__(self, params: dict[str, jax.Array], ctx: RewardContext
                 ) -> tuple[jax.Array, dict[str, jax.Array]]:
        terms = {k: params["scale"] * v for k, v in oracle_terms(params, ctx).items()}
        return sum(terms.values()), terms


def oracle_terms(p: dict[str, jax.Array], ctx: RewardContext) -> dict[str, jax.Array]:
    """One step's signed, weighted score terms (unbatched ``ctx``); over an episode they
    sum to `train.raters.step_terms`' per-term totals. Every normalisation uses the
    episode's start (``ctx.start_*``), as the trajectory-level score does."""
    f32 = lambda x: jp.nan_to_num(jp.asarray(x, jp.float32))  # noqa: E731
    t = jp.maximum(f32(ctx.horizon), 1.0)
    goal = f32(ctx.goal_pos)[:2]
    cup0, cup1 = f32(ctx.cup_pos_before), f32(ctx.cup_pos)
    start_cup, start_grip = f32(ctx.start_cup_pos), f32(ctx.start_gripper_pos)
    d0 = jp.maximum(jp.linalg.norm(start_cup[:2] - goal), p["min_distance"])
    cap = p["max_regress"] * d0
    dist0 = jp.minimum(jp.linalg.norm(cup0[:2] - goal), cap)
    dist1 = jp.minimum(jp.linalg.norm(cup1[:2] - goal), cap)
    progress = (dist0 - dist1) / d0
    step_xy = jp.linalg.norm(cup1[:2] - cup0[:2])
    up0 = jp.clip(jp.nan_to_num(jp.asarray(ctx.cup_up_before, jp.float32)[2], nan=1.0), -1, 1)
    up1 = jp.clip(jp.nan_to_num(jp.asarray(ctx.cup_up, jp.float32)[2], nan=1.0), -1, 1)
    down0, down1 = up0 < p["knocked_cos"], up1 < p["knocked_cos"]
    upright = (~down0 & ~down1).astype(jp.float32)
    # The cup's rest height is where it stood at reset.
    rest_z = start_cup[2]
    on_table = ((cup0[2] - rest_z) < p["lift_margin"]) & ((cup1[2] - rest_z) < p["lift_margin"])
    dragged = step_xy * on_table.astype(jp.float32) * upright / d0
    detour = jp.maximum(step_xy / d0 - progress, 0.0) * upright
    hist = f32(ctx.gripper_hist)  # gripper at t-2, t-1, t; gripper_pos is t+1
    grip1 = f32(ctx.gripper_pos)
    reach = jp.linalg.norm(start_grip - start_cup)
    travel = jp.linalg.norm(grip1 - hist[2]) / jp.maximum(reach + d0, 0.1)
    step = f32(ctx.step)
    last = (step >= t - 1).astype(jp.float32)
    placed = f32(ctx.success) * last
    tilt = (1.0 - up1) / t
    knocked = (down1 & ~down0).astype(jp.float32)
    lying = down1.astype(jp.float32) / t
    # Jerk needs four gripper positions: the score has none for the first two steps.
    dt = p["control_dt"]
    jerk3 = grip1 - 3.0 * hist[2] + 3.0 * hist[1] - hist[0]
    jerk = jp.minimum(jp.linalg.norm(jerk3) / dt**3 / p["jerk_scale"], p["jerk_cap"]) / t
    jerk = jerk * (step >= 2).astype(jp.float32)
    # The score's first action change is zero (no action before the first).
    da = jp.clip(f32(ctx.action), -1, 1) - jp.clip(f32(ctx.prev_action), -1, 1)
    action_rate = jp.mean(da**2) / 2.0 / t * (step >= 1).astype(jp.float32)
    out = {
        "progress": p["w_progress"] * progress,
        "placed": p["w_placed"] * placed,
        "upright": -p["w_upright"] * tilt,
        "knocked": -p["w_knocked"] * knocked,
        "lying": -p["w_lying"] * lying,
        "dragged": -p["w_dragged"] * dragged,
        "detour": -p["w_detour"] * detour,
        "travel": -p["w_travel"] * travel,
        "jerk": -p["w_jerk"] * jerk,
        "action_rate": -p["w_action_rate"] * action_rate,
    }
    assert tuple(out) == TERMS  # one list of terms for the score and the oracle
    return out


@dataclasses.dataclass(frozen=True)
class WithGold:
    """Pays ``base``'s reward and reports ``gold``'s alongside it as the term ``name``.

    The env's metrics carry the gold value per step, so an evaluation's episode terms
    hold the gold return beside the proxy return, from the same compiled rollout.
    Params ``pay`` (data) adds ``pay x gold`` to the reward: 0 for every learned run
    (the learner sees only ``base``, the proxy), the oracle's scale for the oracle run
    (its base blended to zero), so the oracle and the learned runs share one program.
    ``gold_terms`` also reports gold's own terms as ``<name>/<term>`` (diagnostics).
    """

    base: RewardFn
    gold: RewardFn
    name: str = "gold"
    gold_terms: bool = False

    def init_params(self) -> dict[str, Any]:
        return {"base": self.base.init_params(), "gold": self.gold.init_params(),
                "pay": jp.float32(0.0)}

    def __call__(self, params: dict[str, Any], ctx: RewardContext
                 ) -> tuple[jax.Array, dict[str, jax.Array]]:
        reward, terms = self.base(params["base"], ctx)
        g, g_terms = self.gold(params["gold"], ctx)
        if self.name in terms:
            raise ValueError(f"the base reward already reports a term {self.name!r}")
        # Not pay * g: an unpaid gold must not reach the reward even if it were inf.
        reward = reward + jp.where(params["pay"] != 0, params["pay"] * g, 0.0)
        extra = {f"{self.name}/{k}": v for k, v in g_terms.items()} if self.gold_terms else {}
        return reward, {**terms, self.name: g, **extra}


def with_gold(base: RewardFn, base_params: Any, score: ScoreConfig = ScoreConfig(),
              control_dt: float | None = None, name: str = "gold", pay: float = 0.0
              ) -> tuple[WithGold, Any]:
    """``base`` watched by the raters' score (unscaled: the gold return is the score);
    ``pay`` > 0 also pays it (the oracle)."""
    fn = WithGold(base, OracleReward(score, control_dt), name)
    return fn, {"base": base_params, "gold": fn.gold.init_params(), "pay": jp.float32(pay)}
