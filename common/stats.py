"""The paper's statistics (two-proportion z-tests, two-sample t-tests) and the paired
tests its design allows: every policy is assessed on the same start states, so episode
i of two policies is a pair (paired t and Wilcoxon signed-rank on ratings, McNemar on
success).

Kept tiny and explicit (scipy only for the distributions) so that each number in the
report can be checked by hand against the paper's own counts (tests/test_stats.py).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import numpy as np
from scipy import stats as sps


@dataclasses.dataclass(frozen=True)
class ZTest:
    successes_a: int
    n_a: int
    successes_b: int
    n_b: int
    z: float
    p_value: float  # two-sided

    @property
    def rate_a(self) -> float:
        return self.successes_a / self.n_a

    @property
    def rate_b(self) -> float:
        return self.successes_b / self.n_b


def _check_count(name: str, k: float, n: float) -> None:
    """Successes and episodes must be whole numbers with 0 <= k <= n."""
    for what, v in (("successes", k), ("n", n)):
        if isinstance(v, bool) or not (isinstance(v, (int, np.integer)) or (
                isinstance(v, (float, np.floating)) and math.isfinite(v) and v == int(v))):
            raise ValueError(f"{name}: {what} must be a whole number, got {v!r}")
    if n < 0 or not 0 <= k <= n:
        raise ValueError(f"{name}: need 0 <= successes <= n, got {k}/{n}")


def format_p(p: float) -> str:
    """A p-value for a table: two significant digits, and never a bare 0 (a p-value
    that underflows double precision is reported as below its smallest value)."""
    if not math.isfinite(p):
        return "nan"
    return f"{p:.2g}" if p >= 1e-300 else "< 1e-300"


def two_proportion_z_test(successes_a: int, n_a: int, successes_b: int, n_b: int) -> ZTest:
    """Pooled two-proportion z-test, two-sided (the test the paper reports).

    Sign convention, everywhere in this project: z > 0 when group a's rate is higher.
    """
    for name, k, n in (("group a", successes_a, n_a), ("group b", successes_b, n_b)):
        _check_count(name, k, n)
        if n == 0:
            raise ValueError(f"{name}: no episodes")
    pooled = (successes_a + successes_b) / (n_a + n_b)
    se = math.sqrt(pooled * (1 - pooled) * (1 / n_a + 1 / n_b))
    diff = successes_a / n_a - successes_b / n_b
    if se == 0:
        z = 0.0 if diff == 0 else math.copysign(math.inf, diff)
    else:
        z = diff / se
    p = 2 * sps.norm.sf(abs(z))
    return ZTest(successes_a, n_a, successes_b, n_b, float(z), float(p))


@dataclasses.dataclass(frozen=True)
class TTest:
    mean_a: float
    sd_a: float
    n_a: int
    mean_b: float
    sd_b: float
    n_b: int
    student_t: float
    student_p: float
    welch_t: float
    welch_p: float
    welch_df: float


def t_tests_from_summary(mean_a: float, sd_a: float, n_a: int,
                         mean_b: float, sd_b: float, n_b: int) -> TTest:
    """Student (pooled variance) and Welch two-sample t-tests, two-sided.

    Degenerate samples get defined results: two groups without spread give t = 0 and
    p = 1 when their means agree, and t = +-inf with p = 0 when they differ.
    """
    if n_a < 2 or n_b < 2:
        raise ValueError(f"t-tests need at least 2 ratings a group, got {n_a} and {n_b}")
    for name, v in (("mean_a", mean_a), ("sd_a", sd_a), ("mean_b", mean_b), ("sd_b", sd_b)):
        if not math.isfinite(v):
            raise ValueError(f"t-tests: {name} is not finite ({v})")
    if sd_a < 0 or sd_b < 0:
        raise ValueError(f"t-tests: a standard deviation cannot be negative ({sd_a}, {sd_b})")
    if sd_a == 0 and sd_b == 0:
        same = mean_a == mean_b
        t = 0.0 if same else math.copysign(math.inf, mean_a - mean_b)
        p = 1.0 if same else 0.0
        return TTest(mean_a, sd_a, n_a, mean_b, sd_b, n_b, t, p, t, p, math.nan)
    s = sps.ttest_ind_from_stats(mean_a, sd_a, n_a, mean_b, sd_b, n_b, equal_var=True)
    w = sps.ttest_ind_from_stats(mean_a, sd_a, n_a, mean_b, sd_b, n_b, equal_var=False)
    va, vb = sd_a**2 / n_a, sd_b**2 / n_b
    df = (va + vb) ** 2 / (va**2 / (n_a - 1) + vb**2 / (n_b - 1)) if va + vb > 0 else math.nan
    return TTest(mean_a, sd_a, n_a, mean_b, sd_b, n_b, float(s.statistic), float(s.pvalue),
                 float(w.statistic), float(w.pvalue), float(df))


def t_tests(a: Sequence[float], b: Sequence[float]) -> TTest:
    """Both t-tests on raw ratings (sample standard deviations, ddof=1)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("t-tests: ratings must be finite numbers")
    return t_tests_from_summary(float(a.mean()), float(a.std(ddof=1)), len(a),
                                float(b.mean()), float(b.std(ddof=1)), len(b))


@dataclasses.dataclass(frozen=True)
class PairedTests:
    """Ratings of two policies on the same episodes (a minus b)."""

    n: int
    mean_difference: float
    paired_t: float
    paired_p: float
    wilcoxon_w: float  # the signed-rank statistic (sum of the smaller ranks)
    wilcoxon_p: float  # nan when every difference is zero


def paired_tests(a: Sequence[float], b: Sequence[float]) -> PairedTests:
    """Paired t and Wilcoxon signed-rank tests, two-sided, on ratings of the same
    episodes.  Zero differences are dropped by Wilcoxon (its "wilcox" convention);
    with no difference at all the tests have nothing to test: t = 0, p = 1."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired tests need two ratings per episode, got {a.shape} and "
                         f"{b.shape}")
    if len(a) < 2:
        raise ValueError(f"paired tests need at least 2 episodes, got {len(a)}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("paired tests: ratings must be finite numbers")
    d = a - b
    if not d.any():
        return PairedTests(len(d), 0.0, 0.0, 1.0, 0.0, 1.0)
    if d.std(ddof=1) == 0:  # every difference the same, non-zero
        t, p_t = math.copysign(math.inf, d.mean()), 0.0
    else:
        r = sps.ttest_rel(a, b)
        t, p_t = float(r.statistic), float(r.pvalue)
    w = sps.wilcoxon(a, b, zero_method="wilcox")
    return PairedTests(len(d), float(d.mean()), t, p_t, float(w.statistic), float(w.pvalue))


@dataclasses.dataclass(frozen=True)
class McNemar:
    """Success of two policies on the same episodes."""

    n: int
    only_a: int  # episodes a solved and b did not
    only_b: int
    p_value: float  # exact two-sided binomial test on the discordant episodes


def mcnemar(success_a: Sequence[bool], success_b: Sequence[bool]) -> McNemar:
    """McNemar's exact test: of the episodes where the two policies disagree, is the
    split further from 50:50 than chance?"""
    a, b = np.asarray(success_a, bool), np.asarray(success_b, bool)
    if a.shape != b.shape or a.ndim != 1 or len(a) == 0:
        raise ValueError(f"McNemar needs one outcome per episode for both, got {a.shape} "
                         f"and {b.shape}")
    only_a, only_b = int(np.sum(a & ~b)), int(np.sum(~a & b))
    k = only_a + only_b
    p = 1.0 if k == 0 else float(sps.binomtest(min(only_a, only_b), k, 0.5).pvalue)
    return McNemar(len(a), only_a, only_b, p)


def wilson_interval(successes: float, n: int, z: float = 1.959964) -> tuple[float, float]:
    """95% Wilson score interval of a success rate; (nan, nan) for no episodes.

    Chosen over the normal (Wald) interval because it stays inside [0, 1] and keeps
    its coverage at rates near 0 or 1, which is where a good policy lives.  Counts that
    are not whole numbers with 0 <= successes <= n are refused.
    """
    _check_count("wilson_interval", successes, n)
    if n == 0:
        return (float("nan"), float("nan"))
    p = successes / n
    denom = 1 + z**2 / n
    centre = (p + z**2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


# The paper's reported numbers, for the report's side-by-side columns and the tests.
PAPER = {
    "classifier_accuracy": {100: 0.611, 1000: 0.755},
    "success": {"baseline": (17, 20), "rlhf_100": (6, 20), "rlhf_1000": (5, 20)},
    "success_p_value": 0.00044,
    "humanness": {"baseline": (1.21, 0.41), "rlhf": (2.96, 0.86)},
    "humanness_raters": (23, 24),
}
