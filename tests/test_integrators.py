"""The fixed-step RK4 fast path against CVODES, and solver failures reported, not hidden."""

from __future__ import annotations

import numpy as np
import pytest

from models import observatory
from sim.run import IntegratorSettings, SimulationError, Stepper


def _run(plant, settings, duration=20.0):
    x0 = plant.states.vector({"bus.rate": [0.002, -0.001, 0.003], "boom.eta_dot": [0.01, -0.02, 0.01]})
    return Stepper(plant, settings).run(duration, x0=x0)


def test_rk4_fast_path_agrees_with_cvodes(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    reference = _run(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14))
    fast = _run(plant, IntegratorSettings(method="rk4"))
    steps = IntegratorSettings(method="rk4").rk_steps(plant)
    for label in ("bus.attitude", "bus.rate", "boom.eta", "gimbal.torque"):
        ref, got = reference.signal(label), fast.signal(label)
        err = np.max(np.abs(got - ref)) / np.max(np.abs(ref))
        # RK4 at eight steps per period of the highest mode (2.9 Hz here) loses phase at
        # (w h)^4 / 120 ~ 4e-4 rad per radian of that mode; the modes actually excited are
        # slower, and the measured error over 20 s is at most 1.6e-4 (the modal coordinates)
        assert err < 1e-3, (label, err, steps)
    coarse = _run(plant, IntegratorSettings(method="rk4", rk_steps_per_tick=4))
    # and the comparison can fail: at four steps per tick (still stable) the error is visible
    assert np.max(np.abs(coarse.signal("boom.eta") - reference.signal("boom.eta"))) > 1e-4 * np.max(
        np.abs(reference.signal("boom.eta")))


def test_a_diverging_run_fails_with_the_time_and_keeps_the_good_part(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    kept = []
    stepper = Stepper(plant, IntegratorSettings(method="rk4", rk_steps_per_tick=1))  # unstable: h w >> 2.8
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    with pytest.raises(SimulationError, match=r"integration failed between t = [0-9.]+ s") as info:
        stepper.run(200.0, x0=x0, sink=lambda t, *_: kept.append(t))
    assert "fastest states" in str(info.value)
    assert kept and np.all(np.isfinite(np.concatenate(kept)))
