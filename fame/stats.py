"""Success rates with 95 % intervals: Wilson's for one rate, Newcombe's for the paired difference of two policies."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

Z95 = 1.959963984540054  # the standard normal's 97.5 % quantile: two-sided 95 %


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval (lo, hi) for a success rate of successes/n; (0, 1) without episodes.

    Unlike the Wald interval it stays inside [0, 1] and does not collapse to a point at 0/n or n/n, which is where
    a policy's cells with 15 or 5 episodes often are.
    """
    if not 0 <= successes <= n:
        raise ValueError(f"successes must lie in 0..n, got {successes} of {n}")
    if n == 0:
        return 0.0, 1.0
    p, z2 = successes / n, z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    # At 0/n and n/n the bound is exactly 0 or 1; rounding would leave it a hair inside.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    return lo, 1.0 if successes == n else min(1.0, centre + half)


def paired_counts(baseline: Sequence[bool], other: Sequence[bool]) -> dict[str, int]:
    """The 2x2 table of paired outcomes: both succeeded, only `other`, only `baseline`, neither."""
    if len(baseline) != len(other):
        raise ValueError(f"paired outcomes need equal lengths, got {len(baseline)} and {len(other)}")
    pairs = [(bool(b), bool(o)) for b, o in zip(baseline, other)]
    return {
        "both": pairs.count((True, True)),
        "only_other": pairs.count((False, True)),
        "only_baseline": pairs.count((True, False)),
        "neither": pairs.count((False, False)),
    }


def paired_difference_interval(
    baseline: Sequence[bool], other: Sequence[bool], z: float = Z95
) -> tuple[float, float, float]:
    """(d, lo, hi): the difference of success rates other - baseline over paired episodes (the same draws for both),
    with Newcombe's square-and-add interval for paired proportions (Newcombe 1998, Stat Med 17:2635, method 10):
    each rate's Wilson interval, combined with the correlation of the pairs (phi, with his n/2 correction).

    Pairing is what makes it narrower than comparing the two Wilson intervals: episodes both policies solve, or both
    fail, say nothing about which is better.
    """
    t = paired_counts(baseline, other)
    n = len(baseline)
    if n == 0:
        return 0.0, -1.0, 1.0
    a, b, c, d = t["both"], t["only_other"], t["only_baseline"], t["neither"]
    p1, p2 = (a + b) / n, (a + c) / n  # other's rate, baseline's rate
    l1, u1 = wilson_interval(a + b, n, z)
    l2, u2 = wilson_interval(a + c, n, z)
    margins = (a + b) * (c + d) * (a + c) * (b + d)
    phi = 0.0
    if margins > 0:
        cross = a * d - b * c
        phi = (cross - n / 2 if cross > n / 2 else min(cross, 0)) / math.sqrt(margins)
    diff = p1 - p2
    below = (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2
    above = (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2
    return diff, max(-1.0, diff - math.sqrt(max(below, 0.0))), min(1.0, diff + math.sqrt(max(above, 0.0)))


def rate_record(successes: int, n: int) -> dict[str, Any]:
    """A cell's success as the JSON results store it: successes, episodes, rate and its 95 % Wilson interval."""
    lo, hi = wilson_interval(successes, n)
    return {"successes": successes, "episodes": n, "success_rate": successes / n if n else 0.0, "ci95": [lo, hi]}


def format_rate(successes: int, n: int) -> str:
    """A success rate for a table, in percent: "87 (13/15, 62-96)" (the 95 % Wilson interval after the count)."""
    lo, hi = wilson_interval(successes, n)
    rate = 100 * successes / n if n else 0.0
    return f"{rate:.0f} ({successes}/{n}, {100 * lo:.0f}-{100 * hi:.0f})"


def format_difference(diff: float, lo: float, hi: float) -> str:
    """A paired difference for a table, in percentage points: "+13 (-5 to +30)"."""
    return f"{100 * diff:+.0f} ({100 * lo:+.0f} to {100 * hi:+.0f})"
