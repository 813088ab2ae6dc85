"""Monte Carlo statistics: order-statistic bounds against the binomial closed form and against repeated batches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from csisynth.batch.statistics import (
    lower_confidence,
    runs_needed,
    statistics,
    upper_confidence,
    upper_rank,
)
from csisynth.batch.table import BatchTable, format_summary, parse_limits
from csisynth.runtime.scenario import ScenarioError

CASES = [(n, k, p) for n in (1, 10, 59, 300, 1109) for k in (1, 2, 5) for p in (0.5, 0.95, 0.9973) if k <= n]


@pytest.mark.parametrize("n,k,p", CASES)
def test_confidences_are_the_binomial_closed_form(n, k, p):
    # the module computes them as incomplete beta functions (order statistics of uniforms); the
    # binomial sums are the other formulation; both are double precision: 1e-12 is round-off
    assert upper_confidence(n, k, p) == pytest.approx(stats.binom.cdf(n - k, n, p), abs=1e-12)
    assert lower_confidence(n, k, p) == pytest.approx(1 - stats.binom.cdf(k - 1, n, p), abs=1e-12)
    if k == 1:
        assert upper_confidence(n, 1, p) == pytest.approx(1 - p**n, abs=1e-12)  # P(max >= x_p)


def test_runs_needed_for_the_3_sigma_level_at_95_percent():
    # ceil(ln 0.05 / ln 0.9973) = ceil(1108.03) = 1109 (often quoted as 1108, which reaches 94.9996 %), 59 for p95
    assert runs_needed(0.9973, 0.95) == 1109 == math.ceil(math.log(0.05) / math.log(0.9973))
    assert 1 - 0.9973**1108 < 0.95 <= 1 - 0.9973**1109
    assert runs_needed(0.95, 0.95) == 59
    for p, k in ((0.9973, 2), (0.9973, 3), (0.95, 5)):
        n = runs_needed(p, 0.95, k)
        assert stats.binom.cdf(n - k, n, p) >= 0.95 > stats.binom.cdf(n - 1 - k, n - 1, p), (p, k, n)
    assert upper_rank(1108, 0.9973, 0.95) is None and upper_rank(1109, 0.9973, 0.95) == 1
    k = upper_rank(1000, 0.95, 0.95)  # the largest k that still reaches 95 %
    assert stats.binom.cdf(1000 - k, 1000, 0.95) >= 0.95 > stats.binom.cdf(1000 - k - 1, 1000, 0.95)


def test_the_bounds_hold_with_their_confidence_over_repeated_batches():
    """20000 batches of 100 standard normal runs: the 95 % upper bound of the p95 must exceed the
    true p95 in 95 % of them (or a little more: ranks are whole numbers), the lower bound fall below it."""
    rng = np.random.default_rng(1)
    batches, n, p = 20000, 100, 0.95
    x = np.sort(rng.standard_normal((batches, n)), axis=1)
    true = stats.norm.ppf(p)
    k_up, k_low = upper_rank(n, p, 0.95), upper_rank(n, 1 - p, 0.95)
    hit_up = (x[:, n - k_up] >= true).mean()
    hit_low = (x[:, k_low - 1] <= true).mean()
    # the exact coverage of the chosen ranks, and 4 standard errors of a fraction over 20000 batches
    # (sqrt(c(1-c)/20000) = 1.5e-3): a correct bound fails this once in ~1e4 seeds; the seed is fixed
    for hit, exact in ((hit_up, upper_confidence(n, k_up, p)), (hit_low, lower_confidence(n, k_low, p))):
        assert exact >= 0.95 and abs(hit - exact) < 4 * math.sqrt(exact * (1 - exact) / batches)


def test_statistics_of_a_metric():
    rng = np.random.default_rng(2)
    values = rng.exponential(2.0, 400)
    s = statistics(values, levels=(50.0, 99.0), confidence=0.9)
    # the module sums the sorted values: another order, round-off only (1e-13 relative)
    assert s.runs == 400 and s.mean == pytest.approx(values.mean(), rel=1e-13)
    assert s.std == pytest.approx(values.std(ddof=1), rel=1e-13)
    assert s.min == values.min() and s.max == values.max()
    median, p99 = s.percentiles
    x = np.sort(values)
    assert median.estimate == np.median(values)
    assert median.upper == x[400 - upper_rank(400, 0.5, 0.9)] and median.lower == x[upper_rank(400, 0.5, 0.9) - 1]
    assert median.lower < median.estimate < median.upper
    assert p99.upper_k == upper_rank(400, 0.99, 0.9) and p99.needed == runs_needed(0.99, 0.9) == 230
    # too few runs for the p99.73 bound at 95 %: NaN, and the number of runs it needs
    few = statistics(values[:50]).percentiles[-1]
    assert few.level == 99.73 and math.isnan(few.upper) and few.upper_k is None and few.needed == 1109


def test_the_summary_lists_failed_runs_and_runs_over_a_limit_with_their_samples():
    rng = np.random.default_rng(3)
    n = 300
    status = np.array(["completed"] * n)
    status[[4, 9]] = "failed"
    mass = rng.normal(100.0, 1.0, n)
    rms = rng.normal(1.0, 0.1, n)
    rms[[4, 9]] = np.nan
    table = BatchTable(
        {"run": np.arange(n), "status": status, "message": np.array(["boom"] * n), "bus.mass": mass, "a:rms": rms},
        {"bus.mass": "kg", "a:rms": "rad"},
        {"scenario": "s", "dispersions": [{"label": "bus.mass"}], "metrics": [{"name": "a:rms"}]},
    )
    text = format_summary(table, limits=parse_limits(["a:rms=1.2"], ["a:rms"]))
    assert text.splitlines()[0] == "s: 300 runs, 298 completed, 2 failed"
    assert f"run 4 failed (bus.mass={float(mass[4])!r}): boom" in text
    over = np.flatnonzero(rms > 1.2)  # NaN compares False: failed runs are not over the limit
    assert 0 < over.size < 10 and f"a:rms > 1.2 rad: {over.size} of 298 completed runs" in text
    for i in over:
        assert f"  run {i}: {rms[i]:.6g} (bus.mass={float(mass[i])!r})" in text
    s = statistics(rms[status == "completed"])
    p95 = s.percentiles[1]
    assert f"{p95.lower:12.4g}{p95.estimate:12.4g}{p95.upper:12.4g}{p95.upper_k:>5}" in text
    assert "(the upper bound needs 1109 runs)" in text  # p99.73 from 298 runs
    with pytest.raises(ScenarioError, match=r"^--limit b:rms=1: give METRIC=VALUE, METRIC one of the --metric names"):
        parse_limits(["b:rms=1"], ["a:rms"])
    with pytest.raises(ScenarioError, match=r"^--limit a:rms=high: 'high' is not a number"):
        parse_limits(["a:rms=high"], ["a:rms"])
