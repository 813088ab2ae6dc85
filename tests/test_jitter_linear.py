"""rms_from_state_space: exact ECSS metrics of a linear model under white noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csisynth.analysis import jitter

A_RATE, Q = 0.7, 2.0  # 1/s, two-sided intensity


def _first_order(weight):
    """dx/dt = -a x + w: R(τ) = q/(2a) e^{-a|τ|}, closed forms for APE, stability and MPE."""
    r0 = Q / (2 * A_RATE)
    if weight.metric == "ape":
        return math.sqrt(r0)
    if weight.metric == "stability":
        return math.sqrt(2 * r0 * (1 - math.exp(-A_RATE * weight.ts)))
    dt = weight.window
    mpe = 2 * r0 / dt**2 * (dt / A_RATE - (1 - math.exp(-A_RATE * dt)) / A_RATE**2)
    return math.sqrt(mpe if weight.metric == "mpe" else r0 - mpe)


@pytest.mark.parametrize(
    "weight",
    [
        jitter.Weight("ape"),
        jitter.Weight("stability", ts=1.5),
        jitter.Weight("mpe", window=2.0),
        jitter.Weight("rpe", window=2.0),
    ],
    ids=lambda w: w.metric,
)
def test_first_order_closed_forms(weight):
    got = jitter.rms_from_state_space([[-A_RATE]], [[1.0]], [[1.0]], weight, Q)
    # matrix exponentials and a 1x1 Lyapunov equation: round-off only
    assert got == pytest.approx(_first_order(weight), rel=1e-12)


@pytest.mark.parametrize("ts", [0.5, 2.0, 5.0])  # Ts < Δt (overlapping windows), = Δt, > Δt
def test_pde_of_a_lightly_damped_mode_equals_frequency_integration(ts):
    wn, zeta = 3.0, 0.02
    a = np.array([[0.0, 1.0], [-(wn**2), -2 * zeta * wn]])
    b, c = np.array([[0.0], [1.0]]), np.array([[1.0, 0.0]])
    weight = jitter.Weight("pde", window=2.0, ts=ts)
    exact = jitter.rms_from_state_space(a, b, c, weight)
    omega = np.concatenate([[0.0], np.logspace(-3, 3, 20000)])
    h = 1 / (-(omega**2) + 2j * zeta * wn * omega + wn**2)
    # 20000 log nodes (~25 per half-power bandwidth): quadrature error ~1e-6; tail beyond 1e3 rad/s ~1e-12
    assert exact == pytest.approx(jitter.rms_from_frequency_response(omega, h, 1.0, weight), rel=1e-5)


def test_unstable_system_is_refused():
    with pytest.raises(ValueError, match="stable"):
        jitter.rms_from_state_space([[0.0]], [[1.0]], [[1.0]], jitter.Weight("ape"))
