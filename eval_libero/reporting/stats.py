"""Paired comparisons of two methods run on the same episodes.

Every method of a study runs on the same (task, init state, seed, P) episodes, so two methods are compared on the
episodes both completed, pair by pair, never through two overlapping per-method intervals. For a pair of methods
A and R over n paired episodes the outcome table is

=============  ===============  ===============
               R succeeded      R failed
=============  ===============  ===============
A succeeded    ``both``         ``a_only``
A failed       ``r_only``       ``neither``
=============  ===============  ===============

and the quantities reported are

* the paired difference of success rates ``Δ = (a_only − r_only) / n`` (in [−1, 1]);
* its 95 % interval by Newcombe's hybrid score method for paired proportions (Newcombe 1998, *Statistics in
  Medicine* 17:2635, method 10): the Wilson intervals of the two marginal rates combined with the φ correlation of
  the pairs. It needs no random numbers, so a regenerated page is identical, and it stays inside [−1, 1];
* the exact two-sided McNemar p-value: under "no difference" each discordant pair is A's or R's with probability
  1/2, so ``p = min(1, 2 · P[Bin(a_only + r_only, 1/2) ≤ min(a_only, r_only)])``.

Invariants: swapping A and R negates Δ and mirrors the interval; with no discordant pair Δ = 0 and p = 1.

The interval and the test are two methods: at the margin one can exclude "no difference" while the other does not
(e.g. an interval just above 0 with p = 0.052). A difference is called *better* / *worse* only when both agree
(:func:`agreed_direction`); otherwise it is *at the margin*. A study makes many paired comparisons (every arm
against each reference at every P), so the page gives beside each raw p its Holm-adjusted value over all of the
study's comparisons (:func:`holm_adjust`: step-down Bonferroni, which controls the family-wise error rate under any
dependence between the tests).

A continuous outcome (Push-T's coverage in [0, 1]) is compared the same way, pair by pair
(:func:`paired_mean_difference`): the mean of the n paired differences ``d_i = a_i − r_i``, its 95 % Student t
interval ``mean ± t(0.975, n − 1) · sd / √n`` and the two-sided paired t p-value (deterministic; with n = 300 and
differences bounded in [−1, 1] the t approximation is accurate). :func:`mean_interval` is one method's own mean
with the same t interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from eval_libero.reporting.summary import wilson_interval

__all__ = [
    "ALPHA",
    "PairedComparison",
    "PairedMean",
    "agreed_direction",
    "holm_adjust",
    "mcnemar_exact_p",
    "mean_interval",
    "newcombe_paired_interval",
    "paired_comparison",
    "paired_mean_difference",
]


ALPHA = 0.05
"""The level of the tests and the complement of the intervals' coverage (95 %)."""


def holm_adjust(p_values: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of ``p_values`` (in their order; a NaN stays NaN and is not counted): the i-th
    smallest of m p-values becomes ``max_{j ≤ i} min(1, (m − j + 1) · p_(j))``."""
    ranked = sorted((p, i) for i, p in enumerate(p_values) if not math.isnan(p))
    m = len(ranked)
    out = [math.nan] * len(p_values)
    running = 0.0
    for j, (p, i) in enumerate(ranked):
        running = max(running, min(1.0, (m - j) * p))
        out[i] = running
    return out


def agreed_direction(interval: tuple[float, float], p_value: float) -> int:
    """+1 / −1 when the 95 % interval excludes 0 on that side *and* the test's p < :data:`ALPHA`; 0 when neither
    does; NaN-free ``2`` when they disagree (one excludes "no difference", the other does not)."""
    low, high = interval
    side = 1 if low > 0 else -1 if high < 0 else 0
    significant = not math.isnan(p_value) and p_value < ALPHA
    if side == 0 and not significant:
        return 0
    if side != 0 and significant:
        return side
    return 2


def mcnemar_exact_p(a_only: int, r_only: int) -> float:
    """Exact two-sided McNemar p-value from the two discordant counts (ints >= 0)."""
    for name, value in (("a_only", a_only), ("r_only", r_only)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise ValueError(f"{name} must be an int >= 0, got {value!r}")
    m = a_only + r_only
    if m == 0:
        return 1.0
    k = min(a_only, r_only)
    tail = sum(math.comb(m, i) for i in range(k + 1)) / 2.0**m
    return min(1.0, 2.0 * tail)


def newcombe_paired_interval(both: int, a_only: int, r_only: int, neither: int) -> tuple[float, float]:
    """95 % interval of ``(a_only − r_only) / n`` by Newcombe's method 10 (see the module docstring)."""
    counts = (both, a_only, r_only, neither)
    if any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in counts):
        raise ValueError(f"paired counts must be ints >= 0, got {counts!r}")
    n = sum(counts)
    if n == 0:
        return -1.0, 1.0
    p1, p2 = (both + a_only) / n, (both + r_only) / n
    l1, u1 = wilson_interval(both + a_only, n)
    l2, u2 = wilson_interval(both + r_only, n)
    margins = (both + a_only) * (r_only + neither) * (both + r_only) * (a_only + neither)
    phi = 0.0 if margins == 0 else (both * neither - a_only * r_only) / math.sqrt(margins)
    delta = p1 - p2
    low = delta - math.sqrt(max(0.0, (p1 - l1) ** 2 - 2 * phi * (p1 - l1) * (u2 - p2) + (u2 - p2) ** 2))
    high = delta + math.sqrt(max(0.0, (u1 - p1) ** 2 - 2 * phi * (u1 - p1) * (p2 - l2) + (p2 - l2) ** 2))
    return max(-1.0, low), min(1.0, high)


@dataclass(frozen=True)
class PairedComparison:
    """Method A against reference R on their common episodes (see the module docstring for the fields)."""

    both: int
    a_only: int
    r_only: int
    neither: int

    @property
    def n(self) -> int:
        """Paired episodes."""
        return self.both + self.a_only + self.r_only + self.neither

    @property
    def delta(self) -> float:
        """A's success rate minus R's on the paired episodes (NaN when there are none)."""
        return (self.a_only - self.r_only) / self.n if self.n else math.nan

    @property
    def interval(self) -> tuple[float, float]:
        """95 % Newcombe interval of :attr:`delta`."""
        return newcombe_paired_interval(self.both, self.a_only, self.r_only, self.neither)

    @property
    def p_value(self) -> float:
        """Exact two-sided McNemar p-value."""
        return mcnemar_exact_p(self.a_only, self.r_only)


def paired_comparison(a: dict[object, bool], r: dict[object, bool]) -> PairedComparison:
    """Compare outcomes ``a`` and ``r`` (episode id → success) on the ids both contain."""
    common = a.keys() & r.keys()
    both = sum(1 for k in common if a[k] and r[k])
    a_only = sum(1 for k in common if a[k] and not r[k])
    r_only = sum(1 for k in common if r[k] and not a[k])
    return PairedComparison(both=both, a_only=a_only, r_only=r_only, neither=len(common) - both - a_only - r_only)


def mean_interval(values: list[float]) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of ``values`` and its 95 % Student t interval (NaN bounds for n < 2, all NaN
    for n = 0)."""
    from scipy import stats

    n = len(values)
    if n == 0:
        return math.nan, math.nan, math.nan
    mean = math.fsum(values) / n
    if n < 2:
        return mean, math.nan, math.nan
    sd = math.sqrt(math.fsum((v - mean) ** 2 for v in values) / (n - 1))
    half = float(stats.t.ppf(0.975, n - 1)) * sd / math.sqrt(n)
    return mean, mean - half, mean + half


@dataclass(frozen=True)
class PairedMean:
    """Mean paired difference A − R of a continuous outcome on ``n`` common episodes, its 95 % t interval and the
    paired t p-value (NaN where undefined: n < 2, or p when every difference is equal)."""

    n: int
    delta: float
    interval: tuple[float, float]
    p_value: float


def paired_mean_difference(a: dict[object, float], r: dict[object, float]) -> PairedMean:
    """Compare values ``a`` and ``r`` (episode id → outcome) on the ids both contain (see the module docstring)."""
    from scipy import stats

    common = sorted(a.keys() & r.keys(), key=repr)
    diffs = [float(a[k]) - float(r[k]) for k in common]
    mean, low, high = mean_interval(diffs)
    p = math.nan
    if len(diffs) >= 2:
        sd = math.sqrt(math.fsum((d - mean) ** 2 for d in diffs) / (len(diffs) - 1))
        if sd > 0:
            t = mean / (sd / math.sqrt(len(diffs)))
            p = float(2 * stats.t.sf(abs(t), len(diffs) - 1))
        else:
            p = 1.0 if mean == 0 else 0.0
    return PairedMean(n=len(diffs), delta=mean, interval=(low, high), p_value=p)
