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


CASES = {"mls-scan": mls_scan}
NOT_MODELLED = {
    "haloe-sunrise": "HALOE pitch spectrum peak about 1 Hz, ZEPS 0.8/0.9 Hz modes excited",
    "sad-start": "roll-rate rise about 110 arcsec/s with 0.25 Hz content",
    "sad-steady": "roll-rate peak about 10 arcsec/s with 0.25 Hz content",
}


def format_checks(case: str, checks: list[Check], result_path: Path) -> str:
    lines = [f"{case} ({result_path})", f"  {'quantity':40s} {'unit':>9s} {'flight':>9s} {'simulated':>10s} {'ratio':>7s}"]
    for c in checks:
        lines.append(f"  {c.quantity:40s} {c.unit:>9s} {c.flight:9.3g} {c.simulated:10.3g} {c.ratio:7.2f}")
    return "\n".join(lines)
