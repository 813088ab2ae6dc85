"""Kinematic drivers: joint angle, rate and acceleration as closed-form functions of time.

A stepper pulse is a cycloidal rise of its increment over the step time T:
h(s) = s - sin(2 pi s) / (2 pi) for s = (t - t_pulse) / T in [0, 1], which starts and ends
with zero rate and zero acceleration, so the enforcing torque has no impulse.
"""

from __future__ import annotations

import math

import casadi as ca

from .spec import Driver
from .symbols import SymbolTable


def _cycloid(s):
    inside = ca.logic_and(s > 0, s < 1)
    angle = ca.if_else(s <= 0, 0, ca.if_else(s >= 1, 1, s - ca.sin(2 * math.pi * s) / (2 * math.pi)))
    rate = ca.if_else(inside, 1 - ca.cos(2 * math.pi * s), 0)
    accel = ca.if_else(inside, 2 * math.pi * ca.sin(2 * math.pi * s), 0)
    return angle, rate, accel


def profile(driver: Driver, t, label: str, params: SymbolTable):
    """(angle, rate, acceleration) expressions of ``t``; sine amplitude/frequency are parameters."""
    if driver.kind == "sine":
        amp = params.scalar(f"{label}.amplitude", "rad", driver.amplitude)
        freq = params.scalar(f"{label}.frequency", "Hz", driver.frequency)
        w = 2 * math.pi * freq
        arg = w * t + driver.phase
        return amp * ca.sin(arg), amp * w * ca.cos(arg), -amp * w * w * ca.sin(arg)
    scale = params.scalar(f"{label}.scale", "1", 1.0)  # 0 stops the schedule, 1 as described
    tau = t - driver.t0
    if driver.period > 0:
        cycles = ca.floor(tau / driver.period)
        local = tau - cycles * driver.period
        base = ca.if_else(tau < 0, 0, cycles * sum(driver.increments))
    else:
        local, base = tau, 0
    angle, rate, accel = base, 0, 0
    T = driver.step_time
    for t_i, d_i in zip(driver.times, driver.increments):
        a, r, c = _cycloid((local - t_i) / T)
        angle += d_i * a
        rate += d_i / T * r
        accel += d_i / T**2 * c
    return scale * angle, scale * rate, scale * accel
