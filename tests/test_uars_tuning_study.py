"""The README's UARS tuning study (`csisynth.study.tuning`): its environment against the closed-form
Fourier series of the MLS scan's reaction torque, its disk requirement against 6 dB / 35 deg, and
HALOE's fine-track loop at its operating point, closed through the linear surrogates: its margins against
the closed form of the loop, the jitter's gradient in its gain against central differences."""

from __future__ import annotations

import cmath
import math

import numpy as np
import pytest

from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import jitter, linear, margins
from csisynth.api import linear as linear_api
from csisynth.study import tuning


def _cycloid_line(k: int) -> float:
    """Zero-to-peak amplitude of harmonic k of τ(t) = τ0 sin(Ωt) on [0, T], repeated every P, Ω = 2π/T,
    τ0 = I Δ Ω / T: (2/P) |τ0 Ω (1 - e^{-jωT}) / (Ω² - ω²)|, ω = 2πk/P (closed form of the integral)."""
    T, P = tuning.MLS_STEP_TIME, tuning.MLS_STEP_PERIOD
    big = 2 * math.pi / T
    tau0 = tuning.MLS_INERTIA * tuning.MLS_STEP * big / T
    w = 2 * math.pi * k / P
    return 2 / P * abs(tau0 * big * (1 - cmath.exp(-1j * w * T)) / (big * big - w * w))


def test_the_uars_environment_is_the_mls_scan_torques_fourier_series():
    nyquist = 1 / (2 * 0.128)
    lines = tuning.mls_scan_lines(nyquist)
    # the 8th harmonic falls on the Nyquist frequency (3.906 Hz), where a sampled loop has no line
    assert len(lines) == 7 and lines[-1].frequency < nyquist <= lines[-1].frequency + 1 / tuning.MLS_STEP_PERIOD
    for k, line in enumerate(lines, start=1):
        # trapezoidal rule on 20 000 intervals of a smooth integrand: ~1e-9 relative
        assert line.amplitude == pytest.approx(_cycloid_line(k), rel=1e-7)
    described = linear_api.description_environment()
    assert described.psds == () and described.inputs == ["mls_disturbance.torque[0]"]
    for line, k in zip(described.lines, range(1, 8)):
        # the description holds 6 significant digits
        assert line.frequency == pytest.approx(k / tuning.MLS_STEP_PERIOD, rel=1e-7)
        assert line.amplitude == pytest.approx(_cycloid_line(k), rel=1e-5)


def test_the_disk_requirement_is_6_db_and_35_degrees():
    assert margins.disk_gain_db(tuning.DISK_6DB) >= 6.0
    assert margins.disk_phase_deg(tuning.DISK_6DB) >= 35.0
    assert margins.disk_gain_db(tuning.DISK_6DB * (1 - 1e-3)) < 6.0  # the smallest such disk
    assert len(tuning.GAINS) >= 8 and len(tuning.operating_points()) == 4


def _track_point(plant):
    """The study's operating point: HALOE tracking the sun at sunrise (`tuning.track_state`)."""
    op = linear_api.operating_point(plant, tuning.VERIFY_OVERRIDES, tuning.track_state(plant), tuning.TRACK_TIME)
    control = next(b for b in plant.blocks if b.name == "haloe_control")
    assert control.modes[round(op.zd[plant.discrete.scalar_index("haloe_control.state[0]")])] == "rise_track"
    return op


def test_haloes_fine_track_loop_is_closed_through_the_surrogates(uars_plant):
    """At HALOE's sunrise tracking the elevation loop (fine sun sensor, 16-arcsec quantiser, mode logic,
    stepper, drive) is in the linear model: broken at the command or at the sensor it has one set of
    margins, those of an integrator loop K h/(z - 1), K = 25464.8 pulses/s per rad x 0.01571 rad per
    pulse / 200 = 2.0 /s; and the RPE under the MLS lines has a non-zero gradient in that gain, which
    central differences confirm."""
    plant = uars_plant
    assert plant.parameters.nominal()[plant.parameters.scalar_index(tuning.FINE_TRACK_GAIN)] == -25464.8
    op = _track_point(plant)
    band = (2 * math.pi * 1e-3, math.inf)
    got = margins.margins(plant, op, [tuning.FINE_TRACK_LOOP, "haloe.sun[2]"], band=band, together=False)
    command, sensor = got.loops
    k = 25464.8 * 0.0157079633 / 200.0
    # the drive (37 rad/s) and the attitude loops move the crossover by well under 1 %
    assert command.phase_margin_frequency == pytest.approx(k, rel=0.01)
    hold = math.degrees(command.phase_margin_frequency * 0.128 / 2)  # the ZOH's half tick at the crossover
    assert command.phase_margin == pytest.approx(90 - hold, abs=0.5)
    for name in ("phase_margin", "phase_margin_frequency", "disk_margin"):
        assert getattr(sensor, name) == pytest.approx(getattr(command, name), rel=1e-6)  # SISO: one loop
    environment = linear_api.description_environment()
    weight = jitter.Weight("rpe", window=2.0)
    value = ft.sampled_jitter(plant, op, tuning.SIGNAL, environment, weight, [tuning.FINE_TRACK_GAIN])
    frozen = np.linalg.eigvals(linear.tick_maps(plant, op).transition(0))
    i = plant.parameters.scalar_index(tuning.FINE_TRACK_GAIN)
    step = 1e-4 * abs(op.p[i])

    def moved(delta: float) -> linear.OperatingPoint:
        p = op.p.copy()
        p[i] += delta
        return linear.OperatingPoint(op.t, op.x, op.zd, op.u, p, op.tick)

    def at(delta: float) -> float:
        return ft.sampled_jitter(plant, moved(delta), tuning.SIGNAL, environment, weight, grid_modes=frozen).value

    fd = (at(step) - at(-step)) / (2 * step)
    assert value.derivative[0] != 0
    # central differences: truncation ~ step² σ''' / 6 ~ 1e-8 relative, round-off ~ 1e-16 σ / step
    assert value.derivative[0] == pytest.approx(fd, rel=1e-6)
    # and the disk margin of the fine-track loop, the study's requirement there, in the same gain
    disk = ft.margin_sensitivities(plant, op, tuning.FINE_TRACK_LOOP, "disk_margin", [tuning.FINE_TRACK_GAIN], band)

    def disk_at(delta: float) -> float:
        loops = margins.margins(plant, moved(delta), [tuning.FINE_TRACK_LOOP], band=band, together=False).loops
        return loops[0].disk_margin

    assert disk.value == pytest.approx(command.disk_margin, rel=1e-9)
    # the envelope theorem at the refined maximiser; central differences with the maximum re-sought
    assert disk.derivative[0] == pytest.approx((disk_at(step) - disk_at(-step)) / (2 * step), rel=1e-6)


def test_a_tuned_mode_gain_is_printed_as_its_modes_matrix(uars_plant):
    """The TOML of a tuned ``mode_gain`` entry: the matrix of its mode (outputs x inputs), as the
    description's ``[block.mode_gain]`` table holds it, not the stacked parameter."""
    labels = ("acs.gain[4]", tuning.FINE_TRACK_GAIN)
    tuned = ft.FrequencyTuneResult(
        labels, np.array([186.6, -25464.8]), np.array([200.0, -27272.5]), 1.0, 0.5, (), (), (), "ok", 3, True
    )
    text = linear_api.FrequencyTuning(tuning.SIGNAL, "rpe", tuned, None, None).toml(uars_plant).splitlines()
    assert text[0].startswith("gain = [[98.4, 0, 0, 2756, 0, 0], [0, 200, 0, 0, 5224, 0], [0, 0, 232.9,")
    assert text[1] == (
        "rise_track = [[0, 12732.4, 0, 0, 0, 0], [0, 0, 0, -27272.5, 0, 0]]   # in [block.mode_gain] of the "
        "table named 'haloe_control'"
    )
