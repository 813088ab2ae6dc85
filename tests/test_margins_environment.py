"""Jitter under a disturbance environment (PSDs, harmonic lines), against closed forms and the
Lyapunov RMS of `csisynth.analysis.linear`."""

from __future__ import annotations

import math

import control
import models
import numpy as np
import pytest

from csisynth.analysis import environment, jitter, linear

WN, ZETA = 2 * math.pi * 1.5, 0.02  # rad/s, a lightly damped mode

WEIGHTS = [
    jitter.Weight("ape"),
    jitter.Weight("mpe", window=2.0),
    jitter.Weight("rpe", window=2.0),
    jitter.Weight("stability", ts=5.0),
    jitter.Weight("pde", window=2.0, ts=5.0),
]


def _mode() -> control.StateSpace:
    """x'' + 2ζω x' + ω² x = w: force to displacement."""
    return control.ss(
        [[0.0, 1.0], [-(WN**2), -2 * ZETA * WN]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], inputs=["f"], outputs=["x"]
    )


@pytest.mark.parametrize("weight", WEIGHTS, ids=lambda w: w.metric)
def test_white_noise_through_a_mode_is_the_lyapunov_rms(weight):
    """A flat one-sided PSD G (unit²/Hz) is white noise of two-sided intensity q = G/2 (unit² s); the
    exact RMS is `jitter.rms_from_state_space` (Lyapunov, and matrix exponentials for the windows).
    The table ends at 200 ω_n: the tail above holds ∫ q/ω⁴ dω / π ~ 1e-8 of the APE variance."""
    G = 3.0e-4
    psd = environment.PSD("f", [0.0, 200 * WN / (2 * math.pi)], [G, G])
    sys = _mode()
    got = environment.environment_jitter(sys, "x", environment.Environment((psd,)), weight).rms
    want = jitter.rms_from_state_space(sys.A, sys.B, sys.C, weight, q=G / 2)
    # rms_from_psd's quadrature: <= 1e-5 for 16 points per half-power bandwidth (its docstring)
    assert got == pytest.approx(want, rel=2e-5)
    # APE closed form: σ² = q / (4 ζ ω³)
    if weight.metric == "ape":
        assert got == pytest.approx(math.sqrt(G / 2 / (4 * ZETA * WN**3)), rel=2e-5)


def test_harmonic_lines_are_exact():
    """A sin(ωt) through H: amplitude A |H(jω)|, RMS A |H| / √2 (APE), times √W for a window."""
    sys = _mode()
    lines = (environment.Line("f", 0.7, 2.0), environment.Line("f", 1.5, 0.1))
    env = environment.Environment(lines=lines)
    for weight in WEIGHTS:
        got = environment.environment_jitter(sys, "x", env, weight)
        var = 0.0
        for ln in lines:
            w = 2 * math.pi * ln.frequency
            h = 1 / (WN**2 - w**2 + 2j * ZETA * WN * w)
            var += (ln.amplitude * abs(h)) ** 2 / 2 * float(weight(np.array([w]))[0])
        assert got.rms == pytest.approx(math.sqrt(var), rel=1e-12)
        assert [c[2] for c in got.contributions] == [0.7, 1.5]


def test_power_law_interpolation_and_sum_of_inputs():
    """Between table points the PSD is a power law; two inputs add in power."""
    psd = environment.PSD("f", [0.1, 1.0, 10.0], [1e-2, 1e-4, 1e-4])
    f = np.array([0.1, np.sqrt(0.1), 1.0, 3.0, 20.0, 0.05])
    np.testing.assert_allclose(psd(f), [1e-2, 1e-3, 1e-4, 1e-4, 0.0, 0.0], rtol=1e-12)
    sys = control.ss(
        _mode().A, np.array([[0.0, 0.0], [1.0, 0.5]]), [[1.0, 0.0]], [[0.0, 0.0]], inputs=["f", "g"], outputs=["x"]
    )
    other = environment.PSD("g", [0.0, 50.0], [1e-3, 1e-3])
    ape = jitter.Weight("ape")
    both = environment.environment_jitter(sys, "x", environment.Environment((psd, other)), ape).rms
    one = environment.environment_jitter(sys, "x", environment.Environment((psd,)), ape).rms
    two = environment.environment_jitter(sys, "x", environment.Environment((other,)), ape).rms
    assert both == pytest.approx(math.hypot(one, two), rel=1e-14)


@pytest.fixture(scope="module")
def plant(compile_plant):
    return compile_plant(models.observatory(kinematic=False, damping=0.01))


def test_matches_the_linear_jitter_rms_on_a_spacecraft(plant):
    """The observatory's flexible part, white noise at a gimbal torque: the environment's RMS equals
    `linear.jitter_rms` (Lyapunov) for each error index. The band ends at 100 x the highest mode."""
    op = linear.OperatingPoint.nominal(plant)
    sys = linear.flexible_part(linear.linearize(plant, op, ["gimbal.axis1.torque"], ["antenna_los.los_angle"]))
    top = np.max(np.abs(np.linalg.eigvals(sys.A))) * 100 / (2 * math.pi)
    q = 2.5e-3
    env = environment.Environment((environment.PSD("gimbal.axis1.torque", [0.0, top], [2 * q, 2 * q]),))
    for weight in WEIGHTS[:3]:
        want = linear.jitter_rms(sys, "gimbal.axis1.torque", "antenna_los.los_angle[0]", weight, q)
        got = environment.environment_jitter(sys, "antenna_los.los_angle[0]", env, weight).rms
        # several modes, 16 points per bandwidth each: the quadrature's 1e-5, and the tail above the band
        assert got == pytest.approx(want, rel=1e-4)


@pytest.mark.parametrize(
    ("frequency", "value", "match"),
    [
        ([0.0, 2.0, 1.0], [1.0, 1.0, 1.0], "strictly increasing .frequency.2. = 1 Hz"),
        ([-1.0, 2.0], [1.0, 1.0], "must be >= 0 Hz"),
        ([0.0, 1.0], [1.0, -2.0], "value.1. = -2 at 1 Hz is negative"),
        ([0.0], [1.0], "at least two"),
        ([0.0, 1.0], [1.0, float("nan")], "finite"),
    ],
)
def test_bad_spectra_are_one_line_user_errors(frequency, value, match):
    with pytest.raises(environment.SpectrumError, match=match) as info:
        environment.PSD("mls_disturbance.torque[0]", frequency, value)
    assert "\n" not in str(info.value) and "mls_disturbance.torque[0]" in str(info.value)
    assert isinstance(info.value, linear.PlantError)


def test_unknown_input_and_bad_line():
    env = environment.Environment(lines=(environment.Line("nope", 1.0, 1.0),))
    with pytest.raises(linear.PlantError, match="'nope' is not an input"):
        environment.environment_jitter(_mode(), "x", env, jitter.Weight("ape"))
    with pytest.raises(environment.SpectrumError, match="frequency"):
        environment.Line("f", 0.0, 1.0)
    with pytest.raises(environment.SpectrumError, match="amplitude"):
        environment.Line("f", 1.0, -1.0)
