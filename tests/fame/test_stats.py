"""The intervals the evaluations report, against independent references: scipy's Wilson interval and a published
paired example (Newcombe's method 10 as in Fagerland, Lydersen and Laake's `contingencytables`, Chapter 8)."""

import math

import pytest
from scipy.stats import binomtest

from fame.stats import format_difference, format_rate, paired_difference_interval, rate_record, wilson_interval


@pytest.mark.parametrize(("k", "n"), [(0, 10), (5, 10), (10, 10), (47, 50), (13, 15), (1, 5)])
def test_wilson_matches_scipy(k, n):
    ref = binomtest(k, n).proportion_ci(0.95, method="wilson")
    assert wilson_interval(k, n) == pytest.approx((ref.low, ref.high), abs=1e-12)


def test_wilson_by_hand_and_at_the_edges():
    # 5/10, z = 1.96: centre (0.5 + 1.9208/10) / 1.38416 = 0.5, half 1.96 sqrt(0.025 + 0.0096040) / 1.38416.
    lo, hi = wilson_interval(5, 10, z=1.96)
    half = 1.96 * math.sqrt(0.025 + 1.96**2 / 400) / (1 + 1.96**2 / 10)
    assert (lo, hi) == pytest.approx((0.5 - half, 0.5 + half), abs=1e-12)
    assert (round(lo, 4), round(hi, 4)) == (0.2366, 0.7634)
    assert wilson_interval(0, 10)[0] == 0.0 and wilson_interval(10, 10)[1] == 1.0  # no collapse to a point:
    assert wilson_interval(0, 10)[1] > 0.25 and wilson_interval(10, 10)[0] < 0.75
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError, match=r"0\.\.n"):
        wilson_interval(6, 5)


def _pairs(both, only_other, only_baseline, neither):
    other = [True] * (both + only_other) + [False] * (only_baseline + neither)
    baseline = [True] * both + [False] * only_other + [True] * only_baseline + [False] * neither
    return baseline, other


def test_newcombe_paired_difference_matches_the_published_example():
    # Cavo et al. 2012 (contingencytables' Chapter 8 test): a 59, b 6, c 16, d 80 -> -0.0621 (-0.1186 to -0.0046).
    d, lo, hi = paired_difference_interval(*_pairs(59, 6, 16, 80))
    assert d == pytest.approx(-10 / 161)
    assert (round(lo, 4), round(hi, 4)) == (-0.1186, -0.0046)
    # Swapping the policies mirrors the interval.
    assert paired_difference_interval(*reversed(_pairs(59, 6, 16, 80))) == pytest.approx((-d, -hi, -lo))


def test_pairing_narrows_the_interval_and_equal_policies_differ_by_nothing():
    # Concordant pairs (both solve, both fail) say nothing about which policy is better: strongly paired outcomes
    # give a narrower interval than the same margins with no correlation.
    d1, lo1, hi1 = paired_difference_interval(*_pairs(5, 8, 0, 7))
    d2, lo2, hi2 = paired_difference_interval(*_pairs(3, 10, 2, 5))
    assert d1 == d2 == pytest.approx(0.4)
    assert hi1 - lo1 < hi2 - lo2
    assert lo1 > 0  # eight wins and no loss in 20 pairs: the better policy, at 95 %
    assert paired_difference_interval(*_pairs(10, 3, 0, 7))[1] < 0  # three wins and no loss: not enough to tell
    same = [True, False, True, True, False]
    d, lo, hi = paired_difference_interval(same, same)
    assert d == 0 and lo < 0 < hi
    assert paired_difference_interval([], []) == (0.0, -1.0, 1.0)
    with pytest.raises(ValueError, match="equal lengths"):
        paired_difference_interval([True], [True, False])


def test_records_and_table_text():
    assert format_rate(13, 15) == "87 (13/15, 62-96)"
    r = rate_record(13, 15)
    assert r["successes"] == 13 and r["episodes"] == 15 and r["ci95"] == pytest.approx(list(wilson_interval(13, 15)))
    assert format_difference(0.15, -0.05, 0.3) == "+15 (-5 to +30)"
