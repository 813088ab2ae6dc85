"""Statistics of a Monte Carlo metric: mean, standard deviation, percentiles and their order-statistic bounds.

A percentile estimated from N runs is itself random. Distribution-free bounds come from order
statistics: with X_(1) <= ... <= X_(N) the sorted runs and x_p the p-quantile of the metric
(P(X <= x_p) = p, a continuous distribution), the number of runs below x_p is Binomial(N, p), so

* the k-th largest run, X_(N-k+1), is an **upper bound** of x_p with confidence
  ``C_up(N, k, p) = P(X_(N-k+1) >= x_p) = P(Binomial(N, p) <= N - k) = BinomialCDF(N - k; N, p)``;
* the k-th smallest run, X_(k), is a **lower bound** of x_p with confidence
  ``C_low(N, k, p) = P(Binomial(N, p) >= k) = 1 - BinomialCDF(k - 1; N, p)``.

They are evaluated here through the equivalent order-statistic form (U_(j), the j-th smallest of
N uniforms, is Beta(j, N - j + 1)): ``C_up = 1 - I_p(N - k + 1, k)``, ``C_low = I_p(k, N - k + 1)``,
I the regularised incomplete beta function. The bound reported at confidence C is the tightest
one that reaches C (the largest k); the two-sided interval at C uses each side at (1 + C) / 2.
With k = 1 (the largest run bounds x_p), ``C_up = 1 - p^N``, so at least
``N = ceil(ln(1 - C) / ln p)`` runs are needed: 1109 for p = 99.73 % at C = 95 % (ln 0.05 / ln 0.9973
= 1108.03; 1108 runs reach 94.9996 %), 59 for p = 95 %.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special

PERCENTILES = (50.0, 95.0, 99.73)  # %: median, 2 sigma one-sided, the ECSS 3-sigma level
CONFIDENCE = 0.95


def upper_confidence(runs: int, k: int, p: float) -> float:
    """Confidence that the ``k``-th largest of ``runs`` samples is >= the ``p``-quantile (0 < p < 1)."""
    return float(special.betaincc(runs - k + 1, k, p))


def lower_confidence(runs: int, k: int, p: float) -> float:
    """Confidence that the ``k``-th smallest of ``runs`` samples is <= the ``p``-quantile (0 < p < 1)."""
    return float(special.betainc(k, runs - k + 1, p))


def upper_rank(runs: int, p: float, confidence: float) -> int | None:
    """The largest k whose k-th largest run bounds the ``p``-quantile from above with at least
    ``confidence``; None when even the largest run does not (too few runs)."""
    k = np.arange(1, runs + 1)
    ok = special.betaincc(runs - k + 1, k, p) >= confidence  # decreasing in k
    return int(k[ok][-1]) if ok.any() else None


def runs_needed(p: float, confidence: float, k: int = 1) -> int:
    """The fewest runs whose ``k``-th largest bounds the ``p``-quantile with ``confidence``."""
    if k == 1:
        n = math.ceil(math.log1p(-confidence) / math.log(p))
        return n if upper_confidence(n, 1, p) >= confidence else n + 1  # guards round-off at the ceiling
    hi = runs_needed(p, confidence) * k + k  # C_up(n, k, p) grows with n; this one reaches it
    lo = k
    while lo < hi:  # bisection for the first n that reaches the confidence
        mid = (lo + hi) // 2
        lo, hi = (mid + 1, hi) if upper_confidence(mid, k, p) < confidence else (lo, mid)
    return lo


@dataclass(frozen=True)
class Percentile:
    """The ``level`` % percentile: its estimate and order-statistic bounds at ``confidence`` (NaN
    when the runs are too few for that bound); ``upper_k`` is the rank of the run that bounds it
    (the k-th largest), ``needed`` the runs a bound by the largest run needs."""

    level: float
    estimate: float
    upper: float
    lower: float
    upper_k: int | None
    needed: int


@dataclass(frozen=True)
class MetricStatistics:
    """Mean, sample standard deviation (ddof 1), min, max and percentiles of one metric over ``runs``."""

    runs: int
    mean: float
    std: float
    min: float
    max: float
    confidence: float
    percentiles: tuple[Percentile, ...]


def statistics(
    values: np.ndarray, levels: tuple[float, ...] = PERCENTILES, confidence: float = CONFIDENCE
) -> MetricStatistics:
    """The statistics of ``values`` (one metric over the completed runs); ``levels`` in per cent,
    the one-sided bounds each at ``confidence`` (0 < confidence < 1)."""
    x = np.sort(np.asarray(values, dtype=float))
    n = x.size
    nan = float("nan")
    rows = []
    for level in levels:
        p = level / 100
        k_up = upper_rank(n, p, confidence) if n else None
        k_low = upper_rank(n, 1 - p, confidence) if n else None  # the k-th smallest, by symmetry
        rows.append(
            Percentile(
                level,
                float(np.percentile(x, level)) if n else nan,
                float(x[n - k_up]) if k_up else nan,
                float(x[k_low - 1]) if k_low else nan,
                k_up,
                runs_needed(p, confidence),
            )
        )
    return MetricStatistics(
        n,
        float(x.mean()) if n else nan,
        float(x.std(ddof=1)) if n > 1 else nan,
        float(x[0]) if n else nan,
        float(x[-1]) if n else nan,
        confidence,
        tuple(rows),
    )
