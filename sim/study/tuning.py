"""The README's UARS tuning study (issue 18): the attitude control gains and HALOE's fine-track gain tuned
together, robust over the array drive angle, to minimise HALOE's 2-s RPE under the all-payloads
disturbance environment with a disk margin of at least 6 dB / 35 deg at each wheel and at the fine-track
loop.

The choices, as a spacecraft control engineer makes them (README, "The UARS tuning study"):

- Margins over the attitude loops' band, 1 mHz to the loops' Nyquist frequency (3.9 Hz). Below it lies the
  wheel momentum's precession at the orbit rate (0.17 mHz, damping ratio 6e-5): the closed loop's
  inertial momentum turning in the Earth-pointing body, which no attitude loop controls and which on the
  real observatory magnetic momentum unloading holds, a loop designed apart from the attitude loops and
  not in this model. That mode sets the whole-band roll and yaw margins (19.8 dB / 5.9 deg at the roll
  wheel); `csisynth.analysis.margins` excludes it by name (``Margins.excluded_modes``), it is not hidden.
- 6 dB / 35 deg as one balanced disk: α >= 0.6646 gives ±6.0 dB and ±36.8 deg (35 deg alone needs 0.6306).
- The gains: the three axes' proportional and rate gains and the roll/yaw cross-coupling rate gains
  (the wheel momentum couples roll and yaw): 8 of the 18 entries of ``acs.gain`` (3 x 6, by columns),
  within a factor 4 of nominal, the proportional ones at least nominal: the lines reward a softer pitch
  loop (a first run put pitch's kp on a quarter of nominal), but the steady
  pointing offset under the constant pitch torque at rest (92 µrad at the nominal kp) goes as 1/kp, and
  the lines carry no static pointing requirement.
- HALOE's fine-track gain (``haloe_control.mode_gain``, rise_track's elevation rate from the fine sensor,
  `FINE_TRACK_GAIN`) is tuned with them, through the linear surrogates of the fine sun sensor (a 16-arcsec
  quantiser: unit gain) and the elevation stepper (its mean rate) that every linear analysis uses
  (`csisynth.analysis.linear`). The loop is closed only while HALOE tracks the sun, so the study
  linearises there: at `TRACK_TIME` of the all-payloads run (sunrise tracking), the other payloads but
  the MLS scan off, each array angle set on that state; the same disk margin holds at the loop's command
  (`FINE_TRACK_LOOP`).
- The environment: the payloads' periodic drivers below the loops' Nyquist frequency (3.9 Hz), where the
  block gains act: the MLS scan's forward steps (one 8.23e-4 rad cycloid displacement in 1 s every
  2.048 s, reacting on the Instrument Module through the antenna's scan-axis inertia 21.7 kg m²) as its
  harmonic lines (`mls_scan_lines`), declared in the UARS description's ``[[environment]]``. The array
  drive's step rate (6.9 Hz) and HRDI's stepper pulses lie above it, where the sampled loop does not act
  (their flexible response is `JitterTerm`'s, not tuned here); the HGA and SSPP programs are slow slews,
  not jitter. The fine sensor's quantisation as white noise of variance q²/12 at its rate
  (`csisynth.analysis.environment`) is not in it; ``run(plant, quantisation=True)`` adds it, a variant
  the time domain does not confirm for HALOE's sensor, which the loop holds within two steps (README).
  `verify` shows what the unit gain leaves out.
"""

from __future__ import annotations

import math
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy import integrate

from csisynth.analysis import environment as env
from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import jitter, linear, trajectory_sensitivity
from csisynth.analysis.margins import Margins
from csisynth.api import linear as linear_api
from csisynth.api import models
from csisynth.runtime.plant import Plant
from csisynth.runtime.results import Result, read_result

VERIFY_SCENARIO = "all-payloads"
# the payloads other than the MLS scan and HALOE off (the array drive's and HRDI's stepper pulses lie above
# the loops' Nyquist frequency; the HGA and SSPP programs are slews): the environment the tuning sees
VERIFY_OVERRIDES = [f"{b}.enabled=false" for b in ("sad_drive", "sspp_drive", "hga_track", "hrdi_elevation")]
TRACK_TIME = 115.0  # s: HALOE tracks the sun at sunrise (rise_track from 98 s to 141 s): the operating point
# the time-domain check: HALOE tracking through the MLS scan's second cycle of forward steps (from 65.5 s),
# before its rewind pulses at 123.5 and 126.5 s (not lines here)
VERIFY_WINDOW = (100.0, 120.8)  # s
SIGNAL = "haloe.los_angle[1]"  # rad: HALOE's pitch-axis line of sight (its elevation, the limb-scan axis)
BAND_HZ = (1e-3, math.inf)
DISK_6DB = 0.6646  # balanced disk α: 20 log10((1 + α/2)/(1 - α/2)) = 6.0 dB, 2 atan(α/2) = 36.8 deg
WHEELS = ("acs.output[0]", "acs.output[1]", "acs.output[2]")
ARRAY_ANGLES_DEG = (0.0, 90.0, 180.0, 270.0)
GEAR = 200.0  # sad.axis0.gear_ratio: the motor angle of an unstrained drive is GEAR x the array angle

# acs.gain is 3 x 6 stored by columns: row = wheel (roll, pitch, yaw), columns attitude[0..2], rate[0..2]
GAINS = {
    "acs.gain[0]": (98.4, 400.0),  # roll kp, N m/rad (98.4): at least nominal (static pointing, module doc)
    "acs.gain[4]": (186.6, 750.0),  # pitch kp (186.6)
    "acs.gain[8]": (232.9, 950.0),  # yaw kp (232.9)
    "acs.gain[9]": (700.0, 11000.0),  # roll kd, N m s/rad (2756)
    "acs.gain[13]": (1300.0, 21000.0),  # pitch kd (5224)
    "acs.gain[17]": (1600.0, 26000.0),  # yaw kd (6520)
    "acs.gain[15]": (-2000.0, 2000.0),  # roll wheel from the yaw rate (0)
    "acs.gain[11]": (-2000.0, 2000.0),  # yaw wheel from the roll rate (0)
}
# rise_track's elevation pulse rate from the fine sensor (pulses/s per rad; the mode_gain matrices stacked
# mode by mode, 32 x 6 by columns: row 2 x 6 + 1, column 3): -25464.8, a 2 /s loop (x 0.01571 rad per
# pulse / 200); from 0.5 to 8 /s
FINE_TRACK_GAIN = "haloe_control.mode_gain[109]"
GAINS[FINE_TRACK_GAIN] = (-101859.2, -6366.2)
FINE_TRACK_LOOP = "haloe_control.output[1]"  # its command, pulses/s: the loop's break (an actuator)

MLS_INERTIA = 21.7  # kg m², the antenna about its scan axis (x)
MLS_STEP = 8.2279807594e-04  # rad per forward displacement
MLS_STEP_TIME = 1.0  # s
MLS_STEP_PERIOD = 2.048  # s


def mls_scan_lines(nyquist_hz: float) -> tuple[env.Line, ...]:
    """The harmonic lines (below ``nyquist_hz``) of the MLS scan's reaction torque on its mount, about x:
    τ(t) = I θ''(t), θ the cycloid Δ (t/T - sin(2πt/T)/2π) over each step of T s, repeated every P s
    (the rewind pulses left out). Line k: amplitude |c_k| = (2/P) |∫ τ e^{-jω_k t} dt| (zero-to-peak),
    by the trapezoidal rule on 20 000 points (the integrand is smooth)."""
    t = np.linspace(0.0, MLS_STEP_TIME, 20001)
    torque = MLS_INERTIA * MLS_STEP * 2 * math.pi / MLS_STEP_TIME**2 * np.sin(2 * math.pi * t / MLS_STEP_TIME)
    lines = []
    k = 1
    while k / MLS_STEP_PERIOD < nyquist_hz:
        w = 2 * math.pi * k / MLS_STEP_PERIOD
        amplitude = 2 / MLS_STEP_PERIOD * abs(integrate.trapezoid(torque * np.exp(-1j * w * t), t))
        lines.append(env.Line("mls_disturbance.torque[0]", k / MLS_STEP_PERIOD, float(amplitude)))
        k += 1
    return tuple(lines)


def environment(model=None) -> env.Environment:
    """The all-payloads environment of the study (module doc): the description's ``[[environment]]``
    (on the embedded UARS, the lines of `mls_scan_lines`, checked against them in the tests)."""
    return linear_api.description_environment(model)


def operating_points() -> list[list[str]]:
    """The array drive angles as --set keys: the array and its motor turned together (unstrained drive)."""
    return [
        [f"initial.sad.axis0.angle={math.radians(a)!r}", f"initial.sad.axis0.motor_angle={GEAR * math.radians(a)!r}"]
        for a in ARRAY_ANGLES_DEG
    ]


def track_state(plant: Plant) -> Result:
    """The all-payloads run to `TRACK_TIME` (`VERIFY_OVERRIDES`), whose state there is the operating point."""
    with tempfile.TemporaryDirectory(prefix="csisynth-study-") as folder:
        path = Path(folder) / "track.h5"
        models.simulate(plant, VERIFY_SCENARIO, TRACK_TIME, path, overrides=VERIFY_OVERRIDES)
        return read_result(path)


@dataclass(frozen=True)
class Study:
    """The tuning (`csisynth.api.linear.FrequencyTuning`), the margins over the whole band (no exclusion)
    before and after at the first array angle, and the run whose state at `TRACK_TIME` is linearised."""

    tuning: linear_api.FrequencyTuning
    whole_band_initial: Margins
    whole_band_tuned: Margins
    track: Result

    def point(self, plant: Plant, sets: list[str], tuned: bool) -> linear.OperatingPoint:
        """The operating point at `TRACK_TIME` with ``sets``, the gains nominal or tuned."""
        op = linear_api.operating_point(plant, [*VERIFY_OVERRIDES, *sets], self.track, TRACK_TIME)
        return replace(op, p=self.tuning.tuned_vector(plant)) if tuned else op


def run(plant: Plant, max_iter: int = 40, quantisation: bool = False) -> Study:
    """The study (module doc): the tuning and its margins (`verify` checks it in the time domain);
    ``quantisation`` True adds the fine sensor's quantisation noise to the objective's environment."""
    track = track_state(plant)
    tuning = linear_api.tune_frequency(
        plant,
        SIGNAL,
        dict(GAINS),
        environment(),
        metric="rpe",
        window=2.0,
        requirements=[f"disk_margin@{w}>={DISK_6DB}" for w in (*WHEELS, FINE_TRACK_LOOP)],
        max_iter=max_iter,
        overrides=VERIFY_OVERRIDES,
        operating_points=operating_points(),
        robust="worst",
        band=BAND_HZ,
        result=track,
        time=TRACK_TIME,
        quantisation=quantisation,
    )
    tuned = [f"{lab}={v!r}" for lab, v in zip(tuning.tuning.labels, tuning.tuning.tuned)]
    first = operating_points()[0]
    return Study(
        tuning,
        linear_api.margins(plant, overrides=[*VERIFY_OVERRIDES, *first], result=track, time=TRACK_TIME),
        linear_api.margins(plant, overrides=[*VERIFY_OVERRIDES, *first, *tuned], result=track, time=TRACK_TIME),
        track,
    )


def jitter_figures(plant: Plant, study: Study) -> dict[str, tuple[float, float]]:
    """HALOE's 2-s RPE (rad) of the sampled loop before and after: at each array angle under the whole
    environment (the lines, and the quantisation noise if the study had it), and at 0 deg under each line
    alone ({label: (before, after)})."""
    weight = jitter.Weight("rpe", window=2.0)
    whole = replace(environment(), quantisation=study.tuning.quantisation)
    out = {}
    for angle, sets in zip(ARRAY_ANGLES_DEG, operating_points()):
        out[f"array {angle:g} deg"] = tuple(
            ft.sampled_jitter(plant, study.point(plant, sets, tuned), SIGNAL, whole, weight).value
            for tuned in (False, True)
        )
    points = [study.point(plant, operating_points()[0], tuned) for tuned in (False, True)]
    for line in whole.lines:
        alone = env.Environment(lines=(line,))
        out[f"MLS {line.frequency:.3g} Hz"] = tuple(
            ft.sampled_jitter(plant, o, SIGNAL, alone, weight).value for o in points
        )
    return out


def _los(plant: Plant, sets: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """(t, HALOE's line of sight `SIGNAL`, rad) over `VERIFY_WINDOW` of `VERIFY_SCENARIO` with ``sets``."""
    sc = models.scenario(VERIFY_SCENARIO, None, [*VERIFY_OVERRIDES, *sets], VERIFY_WINDOW[1])
    x0, u, p = trajectory_sensitivity.scenario_start(plant, sc, "rpe_rms", 2.0, None)
    row = trajectory_sensitivity.signal_row(plant, SIGNAL, x0, plant.discrete.nominal(), u, p)
    run = models.simulate(plant, sc)
    keep = run.time >= VERIFY_WINDOW[0]
    return run.time[keep], run.y[keep] @ row


def verify(plant: Plant, study: Study) -> dict[str, tuple[float, float, float, float]]:
    """The tuning checked in the time domain, at the array angles 0 and 90 deg: `VERIFY_SCENARIO` (the MLS
    scan, HALOE and the attitude loops, the other payloads off) simulated with and without the scan (its
    ``mls_scan.axis0.scale`` 0), before and after, over `VERIFY_WINDOW` (HALOE tracking the sun). The scan's
    jitter is the RPE (2 s) of the difference of the two lines of sight (the real kinematic steps, the
    sensor's quantisation and the stepper's pulses: the difference is the scan's response as far as the
    pulse trains of the two runs agree); the whole window's RPE includes HALOE's tracking and its pulses.
    Returns {label: (scan RPE before, after, whole-window RPE before, after)}, rad."""
    weight_window = 2.0
    tuned = [f"{lab}={v!r}" for lab, v in zip(study.tuning.tuning.labels, study.tuning.tuning.tuned)]
    out = {}
    for angle, sets in list(zip(ARRAY_ANGLES_DEG, operating_points()))[:2]:
        row = []
        for gains in ([], tuned):
            t, y = _los(plant, [*sets, *gains])
            _, quiet = _los(plant, [*sets, *gains, "mls_scan.axis0.scale=0"])
            row.append(
                (
                    jitter.report(t, y - quiet, weight_window, None).rpe_rms,
                    jitter.report(t, y, weight_window, None).rpe_rms,
                )
            )
        out[f"array {angle:g} deg"] = (row[0][0], row[1][0], row[0][1], row[1][1])
    return out
