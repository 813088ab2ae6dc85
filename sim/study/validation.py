"""The reference study's flight values against simulation (``csi validate``).

Each case runs one named scenario and reduces its result to the quantities the study
reported from flight telemetry. Values are compared in the study's display units.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import uniform_filter1d
from scipy.signal import welch

from csisynth.analysis import jitter
from csisynth.modelgen.contract.descriptors import BlockDescriptor
from csisynth.runtime.results import Result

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


def mls_scan(result: Result, scan_period: float = 65.536, baseline: float = 20.0) -> list[Check]:
    """MLS limb scan with the attitude control off (study: Figs. 4-6). The drift is reported
    on its own; the spikes and the jitter are read about it, as on the study's plots: the
    roll-rate spikes above the rate's ``baseline``-s running mean, the 2-s jitter about each
    window's straight-line trend (the flight's 0.29 deg drift alone, quadratic under a
    constant torque, ends at about 3 arcsec/s, 6 arcsec in a 2-s window: more than the whole
    2.5 arcsec jitter reported with it)."""

    t = result.time
    roll = result.signal("bus.attitude.roll")
    rate = result.signal("bus.rate.roll")
    antenna = result.signal("mls.antenna.angle")
    forward, back = displacements(t, antenna, scan_period)
    h = float(np.median(np.diff(t)))
    spikes = rate - uniform_filter1d(rate, max(1, int(round(baseline / h))), mode="nearest")
    return [
        Check(f"roll drift over {t[-1] - t[0]:.0f} s", "deg", 0.29, abs(roll[-1] - roll[0]) * DEG),
        Check(f"roll-rate spikes over {baseline:.0f}-s mean (5-8)", "arcsec/s", 6.5, np.max(np.abs(spikes)) * ARCSEC),
        Check(
            "peak 2-s roll jitter about trend", "arcsec", 2.5, jitter.peak_to_peak_about_trend(t, roll, 2.0) * ARCSEC
        ),
        Check("antenna excursion per scan", "deg", 1.32, np.ptp(antenna[t < t[0] + scan_period]) * DEG),
        Check("forward displacements per scan", "", 28, forward),
        Check("return displacements per scan", "", 2, back),
    ]


def rate_psd(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of ``y`` less its mean, 40-s segments (0.025 Hz) or the whole record: (Hz, PSD)."""

    h = float(np.median(np.diff(t)))
    return welch(y - np.mean(y), fs=1 / h, nperseg=min(len(y), int(round(40.0 / h))))


def dominant_frequency(t: np.ndarray, y: np.ndarray, band: tuple[float, float]) -> float:
    """Frequency (Hz) of the largest Welch PSD value of ``y`` inside ``band``; NaN when the
    record is too short to resolve any frequency there."""
    f, psd = rate_psd(t, y)
    inside = (f >= band[0]) & (f <= band[1])
    return float(f[inside][np.argmax(psd[inside])]) if inside.any() else float("nan")


def sad_start(result: Result, start: float = 10.0) -> list[Check]:
    """The solar-array drive starting (study: Fig. 10)."""
    t, rate = result.time, result.signal("bus.rate.roll")
    after = t > start
    quantity = "roll-rate rise after the drive starts"
    if not after.any():  # a run cut short before the drive starts
        return [Check(f"{quantity}: the run ends before {start:g} s", "arcsec/s", 110.0, float("nan"))]
    rise = np.max(np.abs(rate[after] - rate[after][0])) * ARCSEC
    return [
        Check(quantity, "arcsec/s", 110.0, rise),
        Check("dominant roll-rate frequency", "Hz", 0.25, dominant_frequency(t[after], rate[after], (0.1, 2.0))),
    ]


def sad_steady(result: Result) -> list[Check]:
    """The solar-array drive as the only disturbance (study: Fig. 11)."""
    t, rate = result.time, result.signal("bus.rate.roll")
    return [
        Check("roll-rate peak", "arcsec/s", 10.0, np.max(np.abs(rate - np.mean(rate))) * ARCSEC),
        Check("dominant roll-rate frequency", "Hz", 0.25, dominant_frequency(t, rate, (0.1, 2.0))),
    ]


def mode_names(blocks: Sequence[BlockDescriptor], block: str) -> list[str]:
    """The modes of the mode_logic block ``block``, in the order of its ``.mode`` index
    (``blocks``: the plant's block table)."""
    return list(next(b.modes for b in blocks if b.name == block))


def tracking_samples(result: Result, blocks: Sequence[BlockDescriptor]) -> np.ndarray:
    """The longest stretch of samples in which HALOE tracks the sun on its fine sensor (the
    modes of ``haloe_control`` named *_track; ``blocks``: the plant's block table, which
    lists them), as a mask: one continuous record for a spectrum."""
    track = [i for i, m in enumerate(mode_names(blocks, "haloe_control")) if m.endswith("_track")]
    on = np.isin(np.round(result.signal("haloe_control.mode")), track)
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    starts, ends = edges[::2], edges[1::2]
    mask = np.zeros_like(on)
    if starts.size:
        k = int(np.argmax(ends - starts))
        mask[starts[k] : ends[k]] = True
    return mask


def haloe_sunrise(result: Result, blocks: Sequence[BlockDescriptor]) -> list[Check]:
    """HALOE sun tracking (study: Figs. 7-8): the spectral peak of the pitch response while
    HALOE tracks the sun on its fine sensor (the modes of ``haloe_control`` named *_track*)."""
    t, rate = result.time, result.signal("bus.rate.pitch")
    tracking = tracking_samples(result, blocks)
    quantity = "pitch peak while tracking (0.3-3 Hz)"
    if np.count_nonzero(tracking) < 2:  # a run cut short before the fine tracking (from 95.5 s)
        return [Check(quantity + ": HALOE never tracked", "Hz", 1.0, float("nan"))]
    return [Check(quantity, "Hz", 1.0, dominant_frequency(t[tracking], rate[tracking], (0.3, 3.0)))]  # NaN if too short


CASES = {"mls-scan": mls_scan, "sad-start": sad_start, "sad-steady": sad_steady, "haloe-sunrise": haloe_sunrise}
NEEDS_BLOCKS = {"haloe-sunrise"}  # cases that read the model's block table (plant.blocks)


def case_arguments(case: str, result: Result, blocks: Sequence[BlockDescriptor]) -> tuple:
    """The arguments of a case's reduction (and of its figures): the result, and the block
    table for the cases that read it."""
    return (result, blocks) if case in NEEDS_BLOCKS else (result,)


def format_checks(case: str, checks: list[Check], result_path: Path) -> str:
    lines = [
        f"{case} ({result_path})",
        f"  {'quantity':40s} {'unit':>9s} {'flight':>9s} {'simulated':>10s} {'ratio':>7s}",
    ]
    for c in checks:
        lines.append(f"  {c.quantity:40s} {c.unit:>9s} {c.flight:9.3g} {c.simulated:10.3g} {c.ratio:7.2f}")
    return "\n".join(lines)
