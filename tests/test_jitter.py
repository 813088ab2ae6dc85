"""Tests of csisynth.analysis.jitter: time-domain metrics against closed forms and frequency-domain weights."""

import math

import numpy as np
import pytest
from scipy import signal

from csisynth.analysis import jitter
from csisynth.analysis.jitter import Weight

METRICS = ("ape", "mpe", "rpe", "stability", "pde")


def _weight(metric, window, ts):
    return Weight(
        metric,
        window=window if metric in ("mpe", "rpe", "pde") else None,
        ts=ts if metric in ("stability", "pde") else None,
    )


def _time_rms(metric, t, y, window, ts):
    if metric == "ape":
        return jitter.ape(t, y).rms
    if metric in ("mpe", "rpe"):
        return getattr(jitter, metric)(t, y, window).rms
    if metric == "stability":
        return jitter.stability(t, y, ts).rms
    return jitter.pde(t, y, window, ts).rms


# --------------------------------------------------------------------------- peak-to-peak


@pytest.mark.parametrize("steps", [1, 2, 7, 50, 199])
def test_windowed_peak_to_peak_matches_brute_force_at_edges(steps):
    rng = np.random.default_rng(1)
    h = 0.1
    t = 3.0 + h * np.arange(200)
    y = rng.standard_normal(200)
    tc, pp = jitter.windowed_peak_to_peak(t, y, steps * h)
    expected = [np.ptp(y[s : s + steps + 1]) for s in range(200 - steps)]
    np.testing.assert_array_equal(pp, expected)
    np.testing.assert_allclose(tc, t[: 200 - steps] + steps * h / 2, rtol=0, atol=1e-12)


@pytest.mark.parametrize("window", [0.05, 0.2, 0.45, 0.5, 0.7, 1.5])
def test_peak_to_peak_of_sinusoid_closed_form(window):
    a, w, h = 2e-5, 2 * np.pi, 1e-3  # 1 Hz, half period 0.5 s
    t = h * np.arange(5001)
    y = a * np.sin(w * t + 0.3)
    exact = 2 * a * abs(math.sin(w * window / 2)) if window < np.pi / w else 2 * a
    # The best discrete window (or the crest/trough samples) is within h/2 of the continuous optimum,
    # where p-p is flat to second order: exact * cos(w h / 2) <= discrete <= exact.
    got = jitter.peak_to_peak(t, y, window)
    assert exact * (1 - (w * h) ** 2 / 8) <= got <= exact * (1 + 1e-12)


# --------------------------------------------------------------------------- window moments


def test_peak_to_peak_about_trend_removes_a_drift_exactly():
    """A ramp has no jitter about its trend; a parabola c t^2 has, in every window of length W
    (an odd number of samples), the residual c (tau^2 - mean tau^2) of its line fit: c (W/2)^2."""
    t = np.arange(0.0, 10.0 + 1e-9, 0.01)
    assert jitter.peak_to_peak_about_trend(t, 3.0 * t + 1.0, 2.0) < 1e-12
    c = 2e-5
    assert jitter.peak_to_peak_about_trend(t, 3.0 * t + c * t**2, 2.0) == pytest.approx(c, rel=1e-9)
    # with a step inside, at least the step's height less what the line absorbs, never more than it
    y = 3.0 * t + 1e-4 * (t > 5.0)
    assert 0.4e-4 < jitter.peak_to_peak_about_trend(t, y, 2.0) <= 1e-4 + 1e-12


def test_window_metrics_match_brute_force_and_survive_bias():
    rng = np.random.default_rng(2)
    h, n = 0.01, 37
    t = h * np.arange(1000)
    e = 1e-6 * rng.standard_normal(1000)
    windows = np.lib.stride_tricks.sliding_window_view(e, n)
    tc, m = jitter.window_mean(t, e, n * h)
    np.testing.assert_allclose(m, windows.mean(axis=1), rtol=1e-10, atol=1e-22)
    np.testing.assert_allclose(tc, t[: m.size] + (n - 1) * h / 2, atol=1e-12)
    r = jitter.rpe(t, e, n * h)
    assert r.rms == pytest.approx(math.sqrt(np.mean(windows.var(axis=1))), rel=1e-10)
    assert r.peak == pytest.approx(np.max(np.abs(windows - windows.mean(axis=1, keepdims=True))), rel=1e-10)
    # A 0.1 rad drift plus a 1 rad bias over a 1e-6 rad jitter: plain running sums of e² would lose
    # about eps * N * (1 / 1e-6)² ~ 1e-1 relative; the blocked sums keep ~1e-6.
    biased = jitter.rpe(t, e + 1.0 + 0.01 * t, n * h)
    drift_rpe = math.sqrt(np.mean(np.lib.stride_tricks.sliding_window_view(e + 0.01 * t, n).var(axis=1)))
    assert biased.rms == pytest.approx(drift_rpe, rel=1e-5)


# --------------------------------------------------------------------------- sinusoid: time vs frequency


@pytest.mark.parametrize("freq", [2.3, 5.1])
def test_sinusoid_time_domain_equals_frequency_domain(freq):
    # Error budget (relative, on the RMS):
    # - finite record: each squared metric is mean + c cos(2ωt + ψ) with |c| <= mean (about); its
    #   average over M window positions is off by at most 1/(M |sin ωh|) ≈ 1/(ωL) in rms², i.e.
    #   1/(2ωL) <= 3.5e-4 in rms for ω >= 2π·2.3 rad/s and L = 100 s;
    # - midpoint-rule window means: gain off by ≈ (ωh)²/24 <= 3e-6 for ωh <= 8e-3.
    a, w, h, window, ts = 3e-6, 2 * np.pi * freq, 2.5e-4, 0.3, 0.45
    t = h * np.arange(400_001)
    y = a * np.sin(w * t + 0.4)
    for metric in METRICS:
        weight = _weight(metric, window, ts)
        expected = jitter.rms_of_sinusoids([a], [w], weight)
        assert _time_rms(metric, t, y, window, ts) == pytest.approx(expected, rel=1e-3), metric


# --------------------------------------------------------------------------- random: time vs frequency


def test_filtered_white_noise_time_domain_within_statistical_error():
    # x' = -a x + w, white w of two-sided intensity q: S(ω) = q / (ω² + a²), var q / (2a). Sampled exactly
    # as an AR(1) process, stationary from the first sample.
    a, sigma, h, window, ts, n = 1.0, 1e-5, 0.01, 1.0, 2.0, 200_000
    q = 2 * a * sigma**2
    phi = math.exp(-a * h)
    rng = np.random.default_rng(12345)
    x, _ = signal.lfilter(
        [sigma * math.sqrt(1 - phi**2)], [1, -phi], rng.standard_normal(n), zi=[phi * sigma * rng.standard_normal()]
    )
    t = h * np.arange(n)
    omega = np.concatenate(([0.0], np.geomspace(1e-4, 1e4, 3000)))
    psd = q / (omega**2 + a**2)
    dense = np.linspace(0, 300, 300_001)  # for the standard error; (S W)² ~ ω⁻⁴, tail negligible
    s_dense = q / (dense**2 + a**2)
    for metric in METRICS:
        weight = _weight(metric, window, ts)
        expected = jitter.rms_from_psd(omega, psd, weight, sides="two")
        # Gaussian z with PSD S W averaged over duration L: Var(mean z²) = (2/L) ∫ R_z² dτ
        # = (2/L)(1/π) ∫_0^∞ (S W)² dω (Parseval); the RPE statistic, a mean of e² − m², gives the same
        # expression with W = 1 − sinc². Standard error of the RMS = sqrt(Var) / (2 rms). Checked over 60
        # seeds: (estimate − expected) / se had a standard deviation of 0.95–1.02 (Welch: 0.96–1.07).
        lags = {"ape": 0, "mpe": window, "rpe": window, "stability": ts, "pde": window + ts}[metric]
        duration = (n - 1) * h - lags
        var = 2 / duration / np.pi * np.trapz((s_dense * weight(dense)) ** 2, dense)
        se = math.sqrt(var) / (2 * expected)
        assert se < 0.05 * expected  # the check below is not vacuous
        # The midpoint-rule window means add a bias ~ (a h)² / 12 ~ 1e-5, far below the 3-sigma band.
        assert abs(_time_rms(metric, t, x, window, ts) - expected) < 3 * se, metric
        # Welch (Hann, 50 % overlap) integrates nearly the same data with nearly the same variance.
        assert abs(jitter.rms_from_welch(t, x, weight) - expected) < 3 * se, metric


# --------------------------------------------------------------------------- frequency-domain quadrature


def test_frequency_response_quadrature_against_closed_forms():
    a, q, window, ts = 1.0, 3e-10, 1.0, 2.0  # PDE closed form below needs ts >= window
    var = q / (2 * a)
    mean_var = var * 2 * (a * window - 1 + math.exp(-a * window)) / (a * window) ** 2
    exact = {
        "ape": var,
        "mpe": mean_var,
        "rpe": var - mean_var,
        "stability": 2 * var * (1 - math.exp(-a * ts)),
        "pde": 2 * (mean_var - var * math.exp(-a * ts) * 2 * (math.cosh(a * window) - 1) / (a * window) ** 2),
    }
    # Log grid to 1e5 rad/s: the truncated tail of q/ω² is ≲ 2a/(π·1e5) ~ 6e-6 of the variance.
    omega = np.concatenate(([0.0], np.geomspace(1e-3, 1e5, 400)))
    h = 1 / (1j * omega + a)
    for metric in METRICS:
        got = jitter.rms_from_frequency_response(omega, h, q, _weight(metric, window, ts))
        assert got == pytest.approx(math.sqrt(exact[metric]), rel=1e-4), metric


def test_lightly_damped_mode_quadrature():
    # H = 1/(s² + 2ζω_n s + ω_n²) driven by white noise q: σ² = q / (4 ζ ω_n³). With 3 log nodes per
    # half-power bandwidth 2ζω_n the docstring promises ~2e-4 (3e-5 of it is the part below the grid).
    wn, zeta, q = 2 * np.pi * 3.0, 0.005, 1e-9

    def rms(nodes_per_bandwidth, weight):
        nodes = int(math.log(1e4) / (2 * zeta / nodes_per_bandwidth))
        omega = np.concatenate(([0.0], wn * np.geomspace(1e-2, 1e2, nodes)))
        s = 1j * omega
        return jitter.rms_from_frequency_response(omega, 1 / (s**2 + 2 * zeta * wn * s + wn**2), q, weight)

    assert rms(3, Weight("ape")) == pytest.approx(math.sqrt(q / (4 * zeta * wn**3)), rel=3e-4)
    stab = Weight("stability", ts=2.0)  # no closed form: converged against a 4x finer grid
    assert rms(3, stab) == pytest.approx(rms(12, stab), rel=3e-4)


def test_psd_sides_and_validation():
    omega = np.linspace(0, 50, 501)
    s = 1 / (1 + omega**2)
    weight = Weight("rpe", window=0.5)
    assert jitter.rms_from_psd(omega, 2 * s, weight, sides="one") == pytest.approx(
        jitter.rms_from_psd(omega, s, weight, sides="two"), rel=1e-14
    )
    with pytest.raises(ValueError, match="sides"):
        jitter.rms_from_psd(omega, s, weight, sides="both")
    with pytest.raises(ValueError, match="omega must be strictly increasing"):
        jitter.rms_from_psd(-omega[::-1], s, weight, sides="two")
    with pytest.raises(ValueError, match="pde needs ts"):
        Weight("pde", window=1.0)
    with pytest.raises(ValueError, match="distinct"):
        jitter.rms_of_sinusoids([1, 1], [2.0, 2.0], weight)


# --------------------------------------------------------------------------- sampling and edge cases


def test_nonuniform_and_non_dividing_steps_are_resampled():
    # UARS-like: 0.128 s samples and a 2 s window (15.625 steps) -> resampled at 2/16 = 0.125 s onto the
    # grid a record sampled at 0.125 s would have, so the two differ only by the linear interpolation:
    # samples off by <= A (ωh)²/8 = 2.6e-4 A (h = 0.128 s) and the RPE rms is a norm bounded by max |.|,
    # so the two RPEs (0.127 A) differ by <= 2.1e-3 relative.
    w, a = 2 * np.pi * 0.05, 1e-5
    t = 0.128 * np.arange(6000)
    tc, _ = jitter.window_mean(t, a * np.sin(w * t), 2.0)
    np.testing.assert_allclose(np.diff(tc), 0.125, rtol=1e-9)
    t_native = 0.125 * np.arange(6143)
    assert jitter.rpe(t, a * np.sin(w * t), 2.0).rms == pytest.approx(
        jitter.rpe(t_native, a * np.sin(w * t_native), 2.0).rms, rel=2.1e-3
    )
    rng = np.random.default_rng(3)
    t_irregular = np.sort(np.concatenate(([0.0, t[-1]], rng.uniform(0, t[-1], 6000))))
    # p-p of a 2 s window centred on a zero crossing; the resampled step (2/16 s) puts a window within
    # h/2 of it and interpolation costs <= (ω · 0.128)² / 8 ~ 2.6e-4: 5e-4 in all.
    assert jitter.peak_to_peak(t_irregular, a * np.sin(w * t_irregular), 2.0) == pytest.approx(
        2 * a * math.sin(w * 1.0), rel=5e-4
    )


def test_edge_cases_raise_clear_errors():
    t = 0.1 * np.arange(11)
    y = np.zeros(11)
    with pytest.raises(ValueError, match="longer than the record"):
        jitter.peak_to_peak(t, y, 1.5)
    with pytest.raises(ValueError, match="longer than the record"):
        jitter.rpe(t, y, 1.1)
    with pytest.raises(ValueError, match="longer than the record"):
        jitter.pde(t, y, 0.6, 0.6)
    t_bad = t.copy()
    t_bad[5] = t_bad[3]
    with pytest.raises(ValueError, match=r"time t must be strictly increasing: t\[5\]"):
        jitter.ape(t_bad, y)
    with pytest.raises(ValueError, match="equal length"):
        jitter.ape(t, y[:-1])


def test_report_and_table():
    h = 1e-3
    t = h * np.arange(20_001)
    y = 4e-6 * np.sin(2 * np.pi * 1.7 * t) + 1e-6
    rep = jitter.report(t, y, 0.25, ts=0.5)
    assert rep.peak_to_peak == jitter.peak_to_peak(t, y, 0.25)
    assert (rep.ape_rms, rep.ape_max) == jitter.ape(t, y)
    assert rep.mpe_rms == jitter.mpe(t, y, 0.25).rms
    assert (rep.rpe_rms, rep.rpe_peak) == jitter.rpe(t, y, 0.25)
    assert rep.stability_rms == jitter.stability(t, y, 0.5).rms
    assert rep.pde_rms == jitter.pde(t, y, 0.25, 0.5).rms
    assert jitter.report(t, y, 0.25).pde_rms is None
    table = jitter.format_table({"roll": rep, "pitch": jitter.report(t, y, 0.25)})
    assert "roll" in table and "pitch" in table
    assert f"{rep.ape_max * 206264.806:12.4g}" in table


def test_table_rows_name_the_signals_unit():
    """Angles in arcsec, rates in arcsec/s, any other unit as it is (a displacement in m, unscaled)."""
    t = 1e-2 * np.arange(1001)
    y = 3e-6 * np.sin(2 * np.pi * 0.7 * t)
    rows = {
        unit: jitter.format_table(jitter.report(t, y, 2.0, unit=unit)).splitlines() for unit in ("rad", "rad/s", "m")
    }
    pp = jitter.peak_to_peak(t, y, 2.0)
    assert rows["rad"][3].split() == ["peak-to-peak", "in", "window", "[arcsec]", f"{pp * 206264.806:.4g}"]
    assert rows["rad/s"][3].split() == ["peak-to-peak", "in", "window", "[arcsec/s]", f"{pp * 206264.806:.4g}"]
    assert rows["m"][3].split() == ["peak-to-peak", "in", "window", "[m]", f"{pp:.4g}"]
    assert all("arcsec" not in line for line in rows["m"])
    with pytest.raises(ValueError, match="one table shows one unit; these reports are in m, rad"):
        jitter.format_table({"a": jitter.report(t, y, 2.0), "b": jitter.report(t, y, 2.0, unit="m")})


def test_table_columns_are_as_wide_as_their_labels():
    """Labels longer than the 12-character cells ran into each other (hrdi.los_reference[0]hrdi.los_...)."""
    t = 1e-2 * np.arange(1001)
    r = jitter.report(t, 3e-6 * np.sin(2 * np.pi * 0.7 * t), 2.0)
    labels = [f"hrdi.los_reference[{i}]" for i in range(3)]
    lines = jitter.format_table(dict.fromkeys(labels, r)).splitlines()
    assert lines[0].split() == labels
    assert len({len(line) for line in lines}) == 1  # every row ends under its label
