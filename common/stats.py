"""The paper's statistics: two-proportion z-tests and two-sample t-tests.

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
