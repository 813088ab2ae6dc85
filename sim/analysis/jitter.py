"""Pointing jitter: the reference study's windowed peak-to-peak excursion and the ECSS-E-ST-60-10C
(ESA pointing error engineering handbook) error indices, in the time and the frequency domain.

Units: signals in rad, time in s, angular frequency in rad/s (arcsec only in `format_table`). Every
index is linear in the signal, so a signal in another SI unit (a rate in rad/s, a displacement in m)
gives its indices in that unit: `JitterReport.unit` carries it to the table.
``window`` is the ECSS averaging window Δt, ``ts`` the stability time Ts.

Statistics. Every RMS returned by a time-domain function is the root of the mean square over all
positions of the window(s) inside the record: a time average, which for a stationary ergodic error
estimates the ensemble RMS. That is the quantity a `Weight` gives from a two-sided PSD S(ω):
rms² = (1/2π) ∫_{-∞}^{∞} S(ω) W(ω) dω. The mean square is taken about zero, so a bias counts
(it is the ω = 0 line of the PSD).

Sampling. Time-domain metrics work on uniform samples. A record whose steps are not uniform (to 1e-6
relative), or whose step does not divide ``window`` and ``ts``, is resampled by linear interpolation
(`numpy.interp`) onto t0 + k h with h = window / K, K the smallest integer >= window / (mean step) that
also makes ``ts`` a whole number of steps. Linear interpolation low-passes the data (a tone at ω keeps
between sinc²(ωh/2) and 1 of its amplitude); sample at a step that divides the windows to avoid it.

Discrete windows. A sample stands for a cell of length h, so an ECSS window Δt is n = Δt/h consecutive
samples and its mean is the midpoint rule: for a tone its gain is sinc(ωΔt/2)/sinc(ωh/2), relative
error ≈ (ωh)²/24 against the continuous mean. The peak-to-peak window [t, t + T] is closed: n + 1
samples. Window time stamps are window centres.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Literal, NamedTuple

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view
from scipy import linalg

from csisynth.lazy import lazy_module

signal = lazy_module("scipy.signal")  # for welch only: 1.4 s of imports the other metrics do not need
# the metrics' quadrature, spline and window filters: 0.3 s of imports (loaded 2 cores) that the analyses
# importing this module for its weights (margins, tuning, the environment) do not need
integrate = lazy_module("scipy.integrate")
interpolate = lazy_module("scipy.interpolate")
ndimage = lazy_module("scipy.ndimage")

__all__ = [
    "ARCSEC_PER_RAD",
    "METRIC_CHOICES",
    "NEEDS_TS",
    "PEAKS",
    "REPORT_METRICS",
    "WEIGHTED",
    "JitterReport",
    "Stat",
    "Weight",
    "ape",
    "display_unit",
    "error_index",
    "format_table",
    "mpe",
    "pde",
    "peak_to_peak",
    "peak_to_peak_about_trend",
    "report",
    "report_metric",
    "rms_from_frequency_response",
    "rms_from_psd",
    "rms_from_state_space",
    "rms_from_welch",
    "rms_of_sinusoids",
    "rpe",
    "stability",
    "weight_of",
    "window_mean",
    "windowed_peak_to_peak",
    "windowed_peak_to_peak_about_trend",
]

ARCSEC_PER_RAD = 206264.806
_REL_TOL = 1e-6  # uniformity of steps, and "duration is a whole number of steps"
_POINTS_PER_CYCLE = 16  # frequency refinement per period of the weight's oscillation
_MAX_QUAD_POINTS = 5_000_000

Metric = Literal["ape", "mpe", "rpe", "stability", "pde"]
_NEEDS = {"ape": (), "mpe": ("window",), "rpe": ("window",), "stability": ("ts",), "pde": ("window", "ts")}


class Stat(NamedTuple):
    """One error index over a record: RMS over all window positions and peak (max |value|), rad."""

    rms: float
    peak: float


# --------------------------------------------------------------------------- frequency-domain weights


@dataclass(frozen=True)
class Weight:
    """Exact frequency-domain weight W(ω) of an error index (sinc x = sin x / x, ω in rad/s).

    ape: 1;  mpe (Δt-window mean): sinc²(ωΔt/2);  rpe (error minus its window mean, mean square over
    the window): 1 − sinc²(ωΔt/2);  stability (e(t+Ts) − e(t)): 4 sin²(ωTs/2);
    pde (difference of two Δt-means Ts apart): 4 sin²(ωTs/2) sinc²(ωΔt/2).
    """

    metric: Metric
    window: float | None = None  # Δt, s
    ts: float | None = None  # Ts, s

    def __post_init__(self) -> None:
        if self.metric not in _NEEDS:
            raise ValueError(f"unknown metric {self.metric!r}; expected one of {sorted(_NEEDS)}")
        for name in ("window", "ts"):
            value = getattr(self, name)
            if name in _NEEDS[self.metric]:
                if value is None:
                    what = "the averaging window" if name == "window" else "the stability time Ts"
                    raise ValueError(f"{self.metric} needs {name} ({what}, s; --{name} of the commands)")
                if not (math.isfinite(value) and value > 0):
                    raise ValueError(f"{self.metric} needs {name} > 0 s, got {value!r}")
            elif value is not None:
                raise ValueError(f"{self.metric} takes no {name}")

    def __call__(self, omega: np.ndarray) -> np.ndarray:
        w = np.asarray(omega, dtype=float)
        if self.metric == "ape":
            return np.ones_like(w)
        if self.metric == "stability":
            return 4 * np.sin(w * self.ts / 2) ** 2
        mean = np.sinc(w * self.window / (2 * np.pi)) ** 2  # np.sinc(x) = sin(πx)/(πx)
        if self.metric == "mpe":
            return mean
        if self.metric == "rpe":
            return 1 - mean
        return 4 * np.sin(w * self.ts / 2) ** 2 * mean

    @property
    def timescale(self) -> float:
        """Longest lag in W (as a sum of cos(ωτ)/ωᵏ terms), s; sets the frequency refinement."""
        return (self.window or 0.0) + (self.ts or 0.0)


def _weighted_integral(omega: np.ndarray, f: np.ndarray, weight: Weight) -> float:
    """∫ f(ω) W(ω) dω over [omega[0], omega[-1]].

    f is interpolated by a cubic spline in (ln ω, ln f) (linearly in f from ω = 0 to the first positive
    node, and everywhere if some f = 0 at ω > 0); W is exact on a refinement with >= 16 points per period
    2π/timescale; composite Simpson on each original interval (even subdivisions, no panel straddles a
    node)."""
    k = np.ceil(np.diff(omega) * weight.timescale * _POINTS_PER_CYCLE / (2 * np.pi)).astype(np.int64)
    k = np.maximum(2, k + k % 2)
    if k.sum() > _MAX_QUAD_POINTS:
        raise ValueError(
            f"the weight needs {k.sum()} quadrature points up to omega[-1] = {omega[-1]} rad/s; "
            "end the grid where the integrand is negligible"
        )
    start = np.concatenate(([0], np.cumsum(k)[:-1]))
    i = np.repeat(np.arange(k.size), k)
    frac = np.append((np.arange(k.sum()) - start[i]) / k[i], 1.0)
    i = np.append(i, k.size - 1)
    x = omega[i] + frac * (omega[i + 1] - omega[i])
    fx = f[i] + frac * (f[i + 1] - f[i])
    pos = omega > 0
    if pos.sum() >= 2 and np.all(f[pos] > 0):
        spline = interpolate.CubicSpline(np.log(omega[pos]), np.log(f[pos]))
        on = x >= omega[pos][0]
        fx[on] = np.exp(spline(np.log(x[on])))
    return float(integrate.simpson(fx * weight(x), x=x))


def rms_from_psd(omega, psd, weight: Weight, *, sides: Literal["one", "two"]) -> float:
    """RMS of an error index from a PSD given at omega >= 0 rad/s (ascending), rad.

    sides="two": psd is the two-sided S(ω), rad²/(rad/s), σ² = (1/2π)∫_{-∞}^{∞} S W dω = (1/π)∫_0^∞ S W dω.
    sides="one": psd is G(ω) = 2 S(ω) for ω >= 0, σ² = (1/2π)∫_0^∞ G W dω; numerically G(ω) equals a
    one-sided density in rad²/Hz at f = ω/2π (as `scipy.signal.welch` returns).
    Integrated over [omega[0], omega[-1]] only, no extrapolation: end the grid where psd·W is negligible.
    Quadrature: cubic spline of ln psd in ln ω, the weight exact on >= 16 points per period of its
    oscillation, Simpson. The weight then costs < 1e-4 relative; for a lightly damped mode (damping ζ)
    with 3 / 6 log-spaced nodes per half-power bandwidth 2ζω_n the RMS is within ~2e-4 / 1e-5
    (linear interpolation would give 9e-3 / 2e-3).
    """
    omega, psd = _finite_pair(omega, psd, "omega", "psd")
    if omega[0] < 0 or np.any(np.diff(omega) <= 0):
        raise ValueError("omega must be strictly increasing and >= 0 rad/s (weights and real-signal PSDs are even)")
    if np.any(psd < 0):
        raise ValueError("psd must be >= 0")
    factor = {"two": 1 / np.pi, "one": 1 / (2 * np.pi)}
    if sides not in factor:
        raise ValueError(f"sides must be 'one' or 'two', got {sides!r}")
    return math.sqrt(factor[sides] * _weighted_integral(omega, psd, weight))


def rms_from_frequency_response(omega, h, q: float, weight: Weight) -> float:
    """RMS of an error index of y = H w with w white noise of two-sided intensity q (E[w(t)w(s)] = q δ(t−s),
    S_w = q), from H(jω) given at omega >= 0 rad/s: σ² = (1/2π)∫_{-∞}^{∞} q |H|² W dω. Same quadrature,
    range and accuracy as `rms_from_psd`."""
    h = np.asarray(h)
    if not (math.isfinite(q) and q >= 0):
        raise ValueError(f"noise intensity q must be finite and >= 0, got {q!r}")
    return rms_from_psd(omega, q * np.abs(h) ** 2, weight, sides="two")


def rms_from_welch(t, y, weight: Weight, **welch_kwargs) -> float:
    """RMS of an error index from a Welch PSD of the record (`scipy.signal.welch`, one-sided density).

    σ² = Σ P(f_k) W(2π f_k) Δf (the rectangle sum is Parseval-exact for Welch's bins). Defaults:
    detrend=False (a bias is part of APE and MPE) and nperseg the power of two >= 32·timescale/h (at
    least 256, at most the record), so the bin width is fine against the weight's structure; leakage
    of the Hann window then smears W by about a bin. Other keyword arguments pass to welch.
    """
    if {"scaling", "return_onesided", "fs", "average"} & welch_kwargs.keys():
        raise ValueError("scaling, return_onesided, fs and average are fixed by rms_from_welch")
    grid = _uniform(t, y)
    nperseg = 2 ** math.ceil(math.log2(max(256.0, 32 * weight.timescale / grid.h)))
    kwargs = {"detrend": False, "nperseg": min(nperseg, grid.y.size)} | welch_kwargs
    f, p = signal.welch(grid.y, fs=1 / grid.h, **kwargs)
    return math.sqrt(float(np.sum(p * weight(2 * np.pi * f))) * (f[1] - f[0]))


def rms_of_sinusoids(amplitudes, omegas, weight: Weight) -> float:
    """Exact RMS of an error index for Σ A_k sin(ω_k t + φ_k), distinct ω_k > 0 rad/s: σ² = Σ A_k²/2 W(ω_k).

    (A constant bias c would add c² W(0): c² for APE and MPE, 0 otherwise.)"""
    a = np.atleast_1d(np.asarray(amplitudes, dtype=float))
    w = np.atleast_1d(np.asarray(omegas, dtype=float))
    if a.shape != w.shape or a.ndim != 1:
        raise ValueError("amplitudes and omegas must be 1-D arrays of equal length")
    if np.any(w <= 0) or np.unique(w).size != w.size:
        raise ValueError("omegas must be distinct and > 0 rad/s")
    return math.sqrt(float(np.sum(a**2 / 2 * weight(w))))


# --------------------------------------------------------------------------- sampling


class _Grid(NamedTuple):
    t0: float
    h: float
    y: np.ndarray

    def steps(self, duration: float) -> int:
        return round(duration / self.h)

    def need(self, samples: int, what: str) -> None:
        if samples > self.y.size:
            raise ValueError(f"{what} is longer than the record ({(self.y.size - 1) * self.h:.6g} s)")


def _is_multiple(duration: float, h: float) -> bool:
    return abs(duration / h - round(duration / h)) <= _REL_TOL


def _finite_pair(a, b, name_a: str, name_b: str) -> tuple[np.ndarray, np.ndarray]:
    """Two finite 1-D float arrays of equal length >= 2 (an abscissa and its values)."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim != 1 or b.shape != a.shape or a.size < 2:
        raise ValueError(f"{name_a} and {name_b} must be 1-D arrays of equal length >= 2")
    if not (np.all(np.isfinite(a)) and np.all(np.isfinite(b))):
        raise ValueError(f"{name_a} and {name_b} must be finite")
    return a, b


def _uniform(t, y, durations: tuple[float, ...] = ()) -> _Grid:
    """Validate (t, y) and return uniform samples on which every duration is a whole number of steps."""
    t, y = _finite_pair(t, y, "t", "y")
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = bad[0]
        raise ValueError(f"time t must be strictly increasing: t[{i + 1}] = {t[i + 1]!r} s follows t[{i}] = {t[i]!r} s")
    for d in durations:
        if not (math.isfinite(d) and d > 0):
            raise ValueError(f"window durations must be finite and > 0 s, got {d!r}")
    span = t[-1] - t[0]
    h = span / (t.size - 1)
    for d in durations:
        if d > span * (1 + _REL_TOL):
            raise ValueError(f"window {d!r} s is longer than the record ({span:.6g} s)")
    uniform = bool(np.all(np.abs(np.diff(t) - h) <= _REL_TOL * h))
    if uniform and all(_is_multiple(d, h) for d in durations):
        return _Grid(float(t[0]), h, y)
    step = h
    if durations:
        k0 = math.ceil(durations[0] / h - _REL_TOL)
        for k in range(k0, 64 * k0 + 1):
            if all(_is_multiple(d, durations[0] / k) for d in durations[1:]):
                step = durations[0] / k
                break
        else:
            raise ValueError(
                f"no sample step near {h:.6g} s divides all of {durations} s; choose commensurate window and ts"
            )
    grid = t[0] + step * np.arange(math.floor(span / step * (1 + _REL_TOL)) + 1)
    return _Grid(float(t[0]), step, np.interp(grid, t, y))


# --------------------------------------------------------------------------- time-domain kernels


def _sliding_extrema(y: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Max and min of every run of `size` consecutive samples (len(y) − size + 1 values), O(N)."""
    lo = size // 2  # ndimage puts the window for output i at [i − size//2, i − size//2 + size)
    hi = y.size - size + lo + 1
    return ndimage.maximum_filter1d(y, size)[lo:hi], ndimage.minimum_filter1d(y, size)[lo:hi]


def _window_moments(y: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and mean-square deviation from the mean of every n-sample window.

    Running sums are taken in blocks of 2n − 1 samples about the block's first sample, so neither a
    bias nor a drift of the record costs precision (plain cumulative sums of y² would cancel)."""
    m = y.size - n + 1
    blocks = -(-m // n)
    padded = np.pad(y, (0, blocks * n + n - 1 - y.size), mode="edge")
    z = sliding_window_view(padded, 2 * n - 1)[::n]
    z = z - z[:, :1]
    c1 = np.pad(np.cumsum(z, axis=1), ((0, 0), (1, 0)))
    c2 = np.pad(np.cumsum(z * z, axis=1), ((0, 0), (1, 0)))
    s1 = (c1[:, n:] - c1[:, :n]) / n
    s2 = (c2[:, n:] - c2[:, :n]) / n
    mean = (s1 + padded[: blocks * n : n, None]).ravel()[:m]
    var = np.maximum(s2 - s1 * s1, 0.0).ravel()[:m]
    return mean, var


def _rms(x: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(x))))


def _stat(x: np.ndarray) -> Stat:
    return Stat(_rms(x), float(np.max(np.abs(x))))


def _pp(g: _Grid, window: float) -> tuple[np.ndarray, np.ndarray]:
    n = g.steps(window)
    g.need(n + 1, f"window {window!r} s")
    hi, lo = _sliding_extrema(g.y, n + 1)
    return g.t0 + g.h * (np.arange(hi.size) + n / 2), hi - lo


def _pp_about_trend(g: _Grid, window: float) -> tuple[np.ndarray, np.ndarray]:
    n = g.steps(window)
    g.need(n + 1, f"window {window!r} s")
    w = sliding_window_view(g.y, n + 1)
    tau = np.arange(n + 1) - n / 2
    slope = (w @ tau) / (tau @ tau)
    residual = w - slope[:, None] * tau  # the mean leaves peak-to-peak unchanged
    return g.t0 + g.h * (np.arange(w.shape[0]) + n / 2), np.ptp(residual, axis=1)


def _means(g: _Grid, window: float) -> tuple[int, np.ndarray, np.ndarray]:
    n = g.steps(window)
    g.need(n, f"window {window!r} s")
    mean, var = _window_moments(g.y, n)
    return n, mean, var


def _rpe(g: _Grid, window: float) -> Stat:
    n, mean, var = _means(g, window)
    hi, lo = _sliding_extrema(g.y, n)
    return Stat(math.sqrt(float(np.mean(var))), float(np.max(np.maximum(hi - mean, mean - lo))))


def _stability(g: _Grid, ts: float) -> Stat:
    k = g.steps(ts)
    g.need(k + 1, f"ts {ts!r} s")
    return _stat(g.y[k:] - g.y[:-k])


def _pde(g: _Grid, window: float, ts: float) -> Stat:
    n, mean, _ = _means(g, window)
    k = g.steps(ts)
    g.need(n + k, f"window + ts ({window + ts!r} s)")
    return _stat(mean[k:] - mean[:-k])


# --------------------------------------------------------------------------- time-domain metrics


def windowed_peak_to_peak(t, y, window: float) -> tuple[np.ndarray, np.ndarray]:
    """The study's jitter history: max − min of y over every closed window [s, s + window].

    Returns (window centre times, s; peak-to-peak, rad), one value per window start sample."""
    return _pp(_uniform(t, y, (window,)), window)


def peak_to_peak(t, y, window: float) -> float:
    """The study's jitter: largest peak-to-peak excursion of y within any window of length `window`, rad."""
    return float(np.max(windowed_peak_to_peak(t, y, window)[1]))


def windowed_peak_to_peak_about_trend(t, y, window: float) -> tuple[np.ndarray, np.ndarray]:
    """Jitter without drift: the peak-to-peak excursion of y about its least-squares straight
    line within every closed window [s, s + window] (a ramp gives 0).

    Returns (window centre times, s; peak-to-peak, rad), one value per window start sample."""
    return _pp_about_trend(_uniform(t, y, (window,)), window)


def peak_to_peak_about_trend(t, y, window: float) -> float:
    """The largest of :func:`windowed_peak_to_peak_about_trend`, rad."""
    return float(np.max(windowed_peak_to_peak_about_trend(t, y, window)[1]))


def window_mean(t, y, window: float) -> tuple[np.ndarray, np.ndarray]:
    """Mean of y over every Δt window (the MPE signal): (window centre times, s; means, rad)."""
    g = _uniform(t, y, (window,))
    n, mean, _ = _means(g, window)
    return g.t0 + g.h * (np.arange(mean.size) + (n - 1) / 2), mean


def ape(t, y) -> Stat:
    """APE: rms = sqrt(mean over time of e²) (weight 1), peak = max |e|."""
    return _stat(_uniform(t, y).y)


def mpe(t, y, window: float) -> Stat:
    """MPE: m = mean of e over a Δt window; rms over all window positions (weight sinc²(ωΔt/2)), peak max |m|."""
    g = _uniform(t, y, (window,))
    return _stat(_means(g, window)[1])


def rpe(t, y, window: float) -> Stat:
    """RPE (ECSS jitter): e − m within each Δt window. rms = sqrt(mean over window positions of the
    within-window mean square (1/Δt)∫(e − m)²) (weight 1 − sinc²(ωΔt/2)); peak = max over windows and
    samples of |e − m|."""
    return _rpe(_uniform(t, y, (window,)), window)


def stability(t, y, ts: float) -> Stat:
    """Stability: d = e(t + Ts) − e(t); rms over all t (weight 4 sin²(ωTs/2)), peak max |d|."""
    return _stability(_uniform(t, y, (ts,)), ts)


def pde(t, y, window: float, ts: float) -> Stat:
    """PDE: d = m(t + Ts) − m(t), m the Δt-window mean; rms over all t (weight
    4 sin²(ωTs/2) sinc²(ωΔt/2)), peak max |d|."""
    return _pde(_uniform(t, y, (window, ts)), window, ts)


def error_index(
    t, y, index: Metric, window: float | None = None, ts: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """The time history of an ECSS error index of the error signal ``y`` (rad) sampled at ``t`` (s),
    for its statistics over time and over runs (`csisynth.batch.interpretation`).

    On the uniform grid e_k (step h; a window Δt is n samples, Ts is s samples):

    * ``ape``: x_k = e_k;
    * ``mpe``: x_k = m_j, the mean of the j-th of the consecutive windows that tile the record
      (j = k // n), so each sample counts once, held over its window;
    * ``rpe``: x_k = e_k − m_j, the error relative to the mean of the window that contains it (the
      same tiling, so ape = mpe + rpe sample by sample; the record's last partial window is dropped
      by both);
    * ``stability``: x_k = e_{k+s} − e_k;
    * ``pde``: x_k = m_{k+s} − m_k, m_k the mean of the n-sample window starting at sample k.

    Returns
    -------
    times, x : ndarray
        The sample times (s: the sample's own time; for stability and PDE the earlier sample's,
        for PDE that of the earlier window's start) and the index values (rad).
    """
    needs = _NEEDS.get(index)
    if needs is None:
        raise ValueError(f"unknown error index {index!r} (known: {', '.join(_NEEDS)})")
    given = {"window": window, "ts": ts}
    missing = [name for name in needs if given[name] is None]
    if missing:
        raise ValueError(f"{index} needs {' and '.join(missing)}")
    g = _uniform(t, y, tuple(given[name] for name in needs))
    times = g.t0 + g.h * np.arange(g.y.size)
    if index == "ape":
        return times, g.y.copy()
    if index == "stability":
        k = g.steps(ts)
        g.need(k + 1, f"ts {ts!r} s")
        return times[:-k], g.y[k:] - g.y[:-k]
    n = g.steps(window)
    g.need(n, f"window {window!r} s")
    if index == "pde":
        _, mean, _ = _means(g, window)
        k = g.steps(ts)
        g.need(n + k, f"window + ts ({window + ts!r} s)")
        return times[: mean.size - k], mean[k:] - mean[:-k]
    whole = g.y[: g.y.size // n * n].reshape(-1, n)
    tiles = np.repeat(whole.mean(axis=1), n)
    return times[: tiles.size], (tiles if index == "mpe" else whole.ravel() - tiles)


# --------------------------------------------------------------------------- report


@dataclass(frozen=True)
class JitterReport:
    """All metrics of one signal for one window, in the signal's SI unit ``unit`` (rad for an angle;
    window and ts in s). See the functions above."""

    window: float
    ts: float | None
    peak_to_peak: float
    ape_max: float
    ape_rms: float
    mpe_rms: float
    rpe_rms: float
    rpe_peak: float
    stability_rms: float | None
    pde_rms: float | None
    unit: str = "rad"


def report(t, y, window: float, ts: float | None = None, unit: str = "rad") -> JitterReport:
    """Compute every metric on one common uniform grid; stability and PDE need `ts`. ``unit``: the SI
    unit of ``y``, which the metrics keep (for `format_table`)."""
    g = _uniform(t, y, (window,) if ts is None else (window, ts))
    a = _stat(g.y)
    r = _rpe(g, window)
    return JitterReport(
        window=window,
        ts=ts,
        peak_to_peak=float(np.max(_pp(g, window)[1])),
        ape_max=a.peak,
        ape_rms=a.rms,
        mpe_rms=_stat(_means(g, window)[1]).rms,
        rpe_rms=r.rms,
        rpe_peak=r.peak,
        stability_rms=None if ts is None else _stability(g, ts).rms,
        pde_rms=None if ts is None else _pde(g, window, ts).rms,
        unit=unit,
    )


REPORT_METRICS = tuple(f.name for f in fields(JitterReport) if f.name not in ("window", "ts", "unit"))
NEEDS_TS = ("stability_rms", "pde_rms")  # report metrics that need ts

# the error indices a user names (csi --metric, the API's metric=): the RMS indices, which have a
# frequency-domain Weight as well, and the peaks of the report, which are time-domain only
WEIGHTED = tuple(_NEEDS)
PEAKS = tuple(m for m in REPORT_METRICS if not m.endswith("_rms"))
METRIC_CHOICES = WEIGHTED + PEAKS


def report_metric(metric: str) -> str:
    """The `JitterReport` field of a metric choice: ``rpe`` -> ``rpe_rms``, a peak as it is."""
    if metric not in METRIC_CHOICES:
        raise ValueError(f"unknown metric {metric!r} (known: {', '.join(METRIC_CHOICES)})")
    return f"{metric}_rms" if metric in WEIGHTED else metric


def weight_of(metric: str, window: float | None = None, ts: float | None = None) -> Weight:
    """The `Weight` of an RMS metric choice with the window Δt and stability time Ts (s) it needs
    (the others ignored)."""
    if metric not in _NEEDS:
        raise ValueError(f"{metric} is a time-domain peak: it has no frequency-domain weight")
    given = {"window": window, "ts": ts}
    return Weight(metric, **{name: given[name] for name in _NEEDS[metric]})


_ROWS = [
    ("peak_to_peak", "peak-to-peak in window"),
    ("ape_max", "APE max"),
    ("ape_rms", "APE rms"),
    ("mpe_rms", "MPE rms"),
    ("rpe_rms", "RPE rms"),
    ("rpe_peak", "RPE peak"),
    ("stability_rms", "stability rms"),
    ("pde_rms", "PDE rms"),
]


def display_unit(unit: str) -> tuple[float, str]:
    """(factor, unit shown) of a jitter table for a signal in the SI unit ``unit``: an angle (rad) in
    arcsec, a unit over rad's (rad/s) in arcsec over the same (arcsec/s), any other unit as it is."""
    if unit == "rad" or unit.startswith("rad/"):
        return ARCSEC_PER_RAD, "arcsec" + unit[3:]
    return 1.0, unit


def format_table(reports: JitterReport | Mapping[str, JitterReport]) -> str:
    """Text table of one report, or of labelled reports of one unit as columns (e.g. roll/pitch/yaw); each
    row names its unit (`display_unit`: angles in arcsec, rates in arcsec/s, others in their SI unit)."""
    if isinstance(reports, JitterReport):
        reports = {"value": reports}
    units = {r.unit for r in reports.values()}
    if len(units) != 1:
        raise ValueError(f"one table shows one unit; these reports are in {', '.join(sorted(units))}")
    scale, shown = display_unit(units.pop())
    rows = [("window", "window [s]", 1.0), ("ts", "ts [s]", 1.0)]
    rows += [(name, f"{label} [{shown}]", scale) for name, label in _ROWS]
    width = max(len(label) for _, label, _ in rows) + 2

    col = max(12, *(len(label) + 2 for label in reports))  # a column as wide as its label, and a gap

    def cell(x: float | None, scale: float) -> str:
        return f"{'-':>{col}}" if x is None else f"{x * scale:{col}.4g}"

    lines = [" " * width + "".join(f"{label:>{col}}" for label in reports)]
    lines += [
        f"{label:{width}}" + "".join(cell(getattr(r, name), scale) for r in reports.values())
        for name, label, scale in rows
    ]
    return "\n".join(lines)


# --------------------------------------------------------------------------- linear models


def _lag_integral(a: np.ndarray, v: np.ndarray, lags: list[float], f) -> np.ndarray:
    """∫_0^∞ f(τ) e^{aτ} v dτ for f continuous, piecewise linear between the sorted ``lags`` (from 0)
    and zero from the last one on: f = Σ c_k (τ_k − τ)₊ (c_k the slope changes), and
    ∫_0^τk (τ_k − τ) e^{aτ} v dτ is a block of expm([[a, v, 0], [0, 0, 1], [0, 0, 0]] τ_k)."""
    n = a.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n], M[n, n + 1] = a, v, 1.0
    values = np.array([f(tau) for tau in lags])
    slopes = np.append(np.diff(values) / np.diff(lags), 0.0)
    out = np.zeros(n)
    for k in range(1, len(lags)):
        out += (slopes[k] - slopes[k - 1]) * linalg.expm(M * lags[k])[:n, n + 1]
    return out


def rms_from_state_space(a, b, c, weight: Weight, q=1.0) -> float:
    """Exact RMS of an error index of y = c x, dx/dt = a x + b w, w white noise of two-sided intensity q
    (scalar or matrix, E[w(t)w(s)ᵀ] = q δ(t−s)); a Hurwitz, y scalar.

    The stationary covariance P solves a P + P aᵀ + b q bᵀ = 0 (Lyapunov) and R(τ) = c e^{a|τ|} P cᵀ.
    APE: R(0); stability: 2(R(0) − R(Ts)); MPE: (1/Δt²)∫_{−Δt}^{Δt} (Δt − |τ|) R(τ) dτ; RPE: APE − MPE;
    PDE: 2(MPE − C(Ts)), C(Ts) = (1/Δt²)∫_{−Δt}^{Δt} (Δt − |τ|) R(Ts + τ) dτ: the same weights as the
    `Weight`s, exactly (matrix exponentials, no rational approximation)."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.asarray(b, float).reshape(np.shape(a)[0], -1)
    c = np.asarray(c, float).reshape(1, -1)
    if np.max(np.linalg.eigvals(a).real) >= 0:
        raise ValueError("rms_from_state_space needs a stable system (all eigenvalues in the left half plane)")
    P = linalg.solve_continuous_lyapunov(a, -b @ np.atleast_2d(q) @ b.T)
    v = P @ c.ravel()
    r0 = float(c.ravel() @ v)
    dt, ts = weight.window, weight.ts

    def mean_var() -> float:
        return float(c.ravel() @ _lag_integral(a, v, [0.0, dt], lambda tau: 2 * (dt - tau) / dt**2))

    if weight.metric == "ape":
        var = r0
    elif weight.metric == "stability":
        var = 2 * (r0 - float(c.ravel() @ linalg.expm(a * ts) @ v))
    elif weight.metric == "mpe":
        var = mean_var()
    elif weight.metric == "rpe":
        var = r0 - mean_var()
    else:

        def tri(tau):  # (Δt − |τ − Ts|)₊ / Δt², folded onto τ >= 0 (R is even)
            return (max(0.0, dt - abs(tau - ts)) + max(0.0, dt - abs(tau + ts))) / dt**2

        lags = sorted({0.0, *(x for x in (ts - dt, ts, ts + dt, dt - ts) if x > 0)})
        var = 2 * (mean_var() - float(c.ravel() @ _lag_integral(a, v, lags, tri)))
    return math.sqrt(max(var, 0.0))
