"""The reference study's flight values against simulation (``csi validate``).

Each case runs one named scenario and reduces its result to the quantities the study
reported from flight telemetry. Values are compared in the study's display units.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import jitter
from .results import Result

ARCSEC = 180 / np.pi * 3600
DEG = 180 / np.pi


@dataclass(frozen=True)
class Check:
    quantity: str
    unit: str
    flight: float
    simulated: float

    @property
    def ratio(self) -> float:
        return self.simulated / self.flight


def displacements(t: np.ndarray, angle: np.ndarray, period: float, threshold: float = 1e-6) -> tuple[int, int]:
    """Forward and return displacements of a stepped angle in its first full cycle: the
    number of separate motions with positive and negative rate (rate above ``threshold``
    rad/s)."""
    cycle = (t >= t[0]) & (t < t[0] + period)
    rate = np.gradient(angle[cycle], t[cycle])
    sign = np.where(rate > threshold, 1, np.where(rate < -threshold, -1, 0))
    starts = np.flatnonzero((sign[1:] != 0) & (sign[1:] != sign[:-1])) + 1
    moves = sign[starts]
    if sign[0] != 0:
        moves = np.r_[sign[0], moves]
    return int(np.sum(moves > 0)), int(np.sum(moves < 0))


def mls_scan(result: Result, scan_period: float = 65.536) -> list[Check]:
    """MLS limb scan with the attitude control off (study: Figs. 4-6)."""
    t = result.time
    roll = result.signal("bus.attitude.roll")
    rate = result.signal("bus.rate.roll")
    antenna = result.signal("mls.antenna.angle")
    forward, back = displacements(t, antenna, scan_period)
    return [
        Check(f"roll drift over {t[-1] - t[0]:.0f} s", "deg", 0.29, abs(roll[-1] - roll[0]) * DEG),
        Check("roll-rate spike peak (flight 5-8)", "arcsec/s", 6.5, np.max(np.abs(rate)) * ARCSEC),
        Check("peak 2-s roll jitter", "arcsec", 2.5, jitter.peak_to_peak(t, roll, 2.0) * ARCSEC),
        Check("antenna excursion per scan", "deg", 1.32, np.ptp(antenna[t < t[0] + scan_period]) * DEG),
        Check("forward displacements per scan", "", 28, forward),
        Check("return displacements per scan", "", 2, back),
    ]


def dominant_frequency(t: np.ndarray, y: np.ndarray, band: tuple[float, float]) -> float:
    """Frequency (Hz) of the largest Welch PSD value of ``y`` inside ``band``."""
    from scipy.signal import welch

    h = float(np.median(np.diff(t)))
    f, psd = welch(y - np.mean(y), fs=1 / h, nperseg=min(len(y), int(round(40.0 / h))))
    inside = (f >= band[0]) & (f <= band[1])
    return float(f[inside][np.argmax(psd[inside])])


def sad_start(result: Result, start: float = 10.0) -> list[Check]:
    """The solar-array drive starting (study: Fig. 10)."""
    t, rate = result.time, result.signal("bus.rate.roll")
    after = t > start
    rise = np.max(np.abs(rate[after] - rate[after][0])) * ARCSEC
    return [Check("roll-rate rise after the drive starts", "arcsec/s", 110.0, rise),
            Check("dominant roll-rate frequency", "Hz", 0.25, dominant_frequency(t[after], rate[after], (0.1, 2.0)))]


def sad_steady(result: Result) -> list[Check]:
    """The solar-array drive as the only disturbance (study: Fig. 11)."""
    t, rate = result.time, result.signal("bus.rate.roll")
    return [Check("roll-rate peak", "arcsec/s", 10.0, np.max(np.abs(rate - np.mean(rate))) * ARCSEC),
            Check("dominant roll-rate frequency", "Hz", 0.25, dominant_frequency(t, rate, (0.1, 2.0)))]


def haloe_sunrise(result: Result) -> list[Check]:
    """HALOE solar scan and track (study: Figs. 7-8): the pitch response's spectral peak."""
    t, rate = result.time, result.signal("bus.rate.pitch")
    return [Check("pitch spectrum peak (ZEPS boom 0.8/0.9 Hz)", "Hz", 1.0, dominant_frequency(t, rate, (0.3, 3.0)))]


CASES = {"mls-scan": mls_scan, "sad-start": sad_start, "sad-steady": sad_steady, "haloe-sunrise": haloe_sunrise}
NOT_MODELLED = {
    "haloe-sunrise": "the sun sensors and HALOE's closed-loop tracking: the sequence is scripted by timers",
}


def format_checks(case: str, checks: list[Check], result_path: Path) -> str:
    lines = [f"{case} ({result_path})", f"  {'quantity':40s} {'unit':>9s} {'flight':>9s} {'simulated':>10s} {'ratio':>7s}"]
    for c in checks:
        lines.append(f"  {c.quantity:40s} {c.unit:>9s} {c.flight:9.3g} {c.simulated:10.3g} {c.ratio:7.2f}")
    return "\n".join(lines)
