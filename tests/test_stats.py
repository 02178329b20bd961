"""The paper's statistics, checked against its own counts."""

import math

import numpy as np
import pytest

from common.stats import (
    PAPER,
    format_p,
    t_tests,
    t_tests_from_summary,
    two_proportion_z_test,
    wilson_interval,
)


def test_z_test_reproduces_the_papers_p_value():
    # 85% (17/20) without human feedback vs 30% (6/20) with it: the paper's p = 0.00044.
    k_base, n = PAPER["success"]["baseline"]
    k_rlhf, _ = PAPER["success"]["rlhf_100"]
    z = two_proportion_z_test(k_base, n, k_rlhf, n)
    assert z.z == pytest.approx(3.518, abs=1e-3)
    assert z.p_value == pytest.approx(PAPER["success_p_value"], abs=1e-5)  # 0.000434
    # 85% vs 25% is stronger still.
    assert two_proportion_z_test(17, 20, 5, 20).p_value < z.p_value


def test_z_test_edge_cases():
    assert two_proportion_z_test(10, 10, 10, 10).p_value == pytest.approx(1.0)
    assert two_proportion_z_test(10, 10, 0, 10).p_value < 1e-4
    with pytest.raises(ValueError, match="group b"):
        two_proportion_z_test(3, 10, 11, 10)


def test_t_tests_on_the_papers_humanness_summary():
    (m1, s1), (m2, s2) = PAPER["humanness"]["baseline"], PAPER["humanness"]["rlhf"]
    t = t_tests_from_summary(m1, s1, 24, m2, s2, 23)
    # Welch by hand: (1.21 - 2.96) / sqrt(.41^2/24 + .86^2/23)
    welch = (m1 - m2) / math.sqrt(s1**2 / 24 + s2**2 / 23)
    assert t.welch_t == pytest.approx(welch, rel=1e-9)
    assert t.student_p < 1e-10 and t.welch_p < 1e-9
    assert 30 < t.welch_df < 45


def test_t_tests_from_raw_match_summary():
    a, b = [1, 1, 2, 1, 1, 2], [3, 2, 4, 3, 3]
    raw = t_tests(a, b)
    summary = t_tests_from_summary(float(np.mean(a)), float(np.std(a, ddof=1)), len(a),
                                   float(np.mean(b)), float(np.std(b, ddof=1)), len(b))
    for field in ("student_t", "student_p", "welch_t", "welch_p", "welch_df"):
        assert getattr(raw, field) == pytest.approx(getattr(summary, field), rel=1e-12), field
    assert raw.mean_a == pytest.approx(8 / 6)
    assert raw.student_p < 0.01
    with pytest.raises(ValueError, match="at least 2"):
        t_tests([1], [2, 3])


def test_degenerate_samples_get_defined_results_or_a_clear_error():
    same = t_tests([3, 3, 3], [3, 3])
    assert (same.student_t, same.student_p, same.welch_p) == (0.0, 1.0, 1.0)
    apart = t_tests([4, 4, 4], [2, 2])
    assert apart.student_t == math.inf and apart.student_p == 0.0
    with pytest.raises(ValueError, match="finite"):
        t_tests([1, float("nan"), 2], [1, 2])
    with pytest.raises(ValueError, match="negative"):
        t_tests_from_summary(1.0, -0.5, 10, 2.0, 0.5, 10)
    for k, n, named in ((11, 10, "0 <= successes <= n"), (2.5, 10, "whole number"),
                        (float("nan"), 10, "whole number"), (-1, 10, "0 <= successes")):
        with pytest.raises(ValueError, match=named):
            wilson_interval(k, n)
    with pytest.raises(ValueError, match="whole number"):
        two_proportion_z_test(3, 10.5, 4, 10)


def test_p_values_never_print_as_zero():
    assert format_p(0.0) == "< 1e-300" and format_p(1e-320) == "< 1e-300"
    assert format_p(2.5e-15) == "2.5e-15" and format_p(0.76) == "0.76"
    z = two_proportion_z_test(999, 1000, 1, 1000)  # z > 0: group a's rate is higher
    assert z.z > 0 and format_p(z.p_value) == "< 1e-300"


def test_wilson_interval():
    lo, hi = wilson_interval(17, 20)
    assert lo == pytest.approx(0.640, abs=2e-3) and hi == pytest.approx(0.948, abs=2e-3)
    assert wilson_interval(0, 20)[0] == 0.0 and wilson_interval(20, 20)[1] == 1.0


def test_paired_tests_match_scipy_and_handle_no_difference():
    import numpy as np
    from scipy import stats as sps

    from common.stats import paired_tests

    rng = np.random.default_rng(0)
    a = rng.integers(1, 6, 40).astype(float)
    b = np.clip(a - rng.integers(0, 2, 40), 1, 5)
    r = paired_tests(a, b)
    assert r.paired_t == pytest.approx(sps.ttest_rel(a, b).statistic)
    assert r.paired_p == pytest.approx(sps.ttest_rel(a, b).pvalue)
    assert r.wilcoxon_p == pytest.approx(sps.wilcoxon(a, b).pvalue)
    assert r.mean_difference == pytest.approx(float(np.mean(a - b))) and r.mean_difference > 0
    same = paired_tests([3, 4, 5], [3, 4, 5])
    assert (same.paired_t, same.paired_p, same.wilcoxon_p) == (0.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="two ratings per episode"):
        paired_tests([1, 2, 3], [1, 2])
    with pytest.raises(ValueError, match="finite"):
        paired_tests([1, float("nan")], [1, 2])


def test_mcnemar_exact_on_discordant_episodes():
    from common.stats import mcnemar

    # 10 episodes only a solved, 2 only b: binomial(2; 12, 1/2) two-sided = 0.0386
    a = [True] * 10 + [False] * 2 + [True] * 30
    b = [False] * 10 + [True] * 2 + [True] * 30
    r = mcnemar(a, b)
    assert (r.only_a, r.only_b, r.n) == (10, 2, 42)
    assert r.p_value == pytest.approx(0.03857, abs=1e-4)
    assert mcnemar([True, False], [True, False]).p_value == 1.0
    with pytest.raises(ValueError, match="one outcome per episode"):
        mcnemar([True], [True, False])
