"""Forward sensitivities of etd runs (csisynth.runtime.exponential_sensitivity): the derivatives of
the very run a user gets (the default, auto -> etd), against central differences of that run, and
against CVODES's forward sensitivities as an independent check."""

from __future__ import annotations

import dataclasses

import models
import numpy as np
import pytest
from test_blocks import _craft
from test_linear import BLOCKS

from csisynth.analysis import trajectory_sensitivity as sens
from csisynth.modelgen.description.spec import Block
from csisynth.modelgen.embedded import default_model
from csisynth.runtime import run as runtime
from csisynth.runtime.exponential_sensitivity import EtdSensitivity
from csisynth.runtime.plant import PlantError
from csisynth.runtime.run import IntegratorSettings, Stepper
from csisynth.runtime.scenario import named_scenario

SIGNAL = "im.eta[0]"  # the first mode of the instrument module: elasticities of 0.1 to 7 to these parameters
PARAMS = ["im.frequency[0]", "im.damping[0]", "array.frequency[0]"]
DURATION = 8.0  # s of all-payloads: MLS scan steps (kinks), stepper pulses of the array drive and HALOE
# central differences of the default run with steps of 3e-5 of the parameter: measured, their truncation
# error is 6e-7 of the largest derivative at 1e-4 and 5e-8 at 3e-5 (as h^2), their round-off 1e-7 at 1e-5
FD_STEP = 3e-5
DRIVER_PARAMS = ["mls_antenna.inertia_xx", "mls_scan.axis0.scale"]  # they move the MLS scan's forcing
DRIVER_FD_STEP = 1e-4  # their derivatives are small: differences of 1e-4 stay above the run's round-off (measured)


@pytest.fixture(scope="module")
def all_payloads(uars_plant):
    """all-payloads for DURATION s with the default settings: its vectors, the default's stepper, the
    signal's output weights and the etd sensitivities of the signal to PARAMS."""
    plant = uars_plant
    sc = named_scenario(default_model(), "all-payloads", duration=DURATION)
    x0, u, p = sc.vectors(plant)
    zd0 = plant.discrete.nominal()
    stepper = Stepper(plant, sc.integrator)
    assert stepper.settings.method == "etd"  # the default
    row = sens.signal_row(plant, SIGNAL, x0, zd0, u, p)
    cols = [plant.parameters.scalar_index(label) for label in PARAMS]
    loop = sens.differentiable_loop(plant, sc.integrator)
    assert isinstance(loop, EtdSensitivity)
    time, y, dy = loop.run(DURATION, row[None, :], cols, x0, zd0, u, p)
    return plant, (x0, u, p), stepper, row, cols, loop, (time, y[:, 0], dy[:, 0, :])


def _central_differences(stepper, row, x0, u, p, col):
    """Central differences of the default run's signal along parameter ``col``."""
    h = FD_STEP * abs(p[col])
    hi, lo = p.copy(), p.copy()
    hi[col] += h
    lo[col] -= h
    return (stepper.run(DURATION, x0=x0, u=u, p=hi).y @ row - stepper.run(DURATION, x0=x0, u=u, p=lo).y @ row) / (2 * h)


def test_the_value_column_is_the_default_run(all_payloads):
    """The sensitivity loop takes the C loop's steps: the same samples and signal to round-off (the
    same operations in another order), so its derivatives are those of the default run."""
    _, (x0, u, p), stepper, row, _, _, (time, y, _) = all_payloads
    traj = stepper.run(DURATION, x0=x0, u=u, p=p)
    np.testing.assert_array_equal(time, traj.time)
    np.testing.assert_allclose(y, traj.y @ row, rtol=0, atol=1e-11 * np.max(np.abs(y)))  # measured 1.3e-13


def test_derivatives_equal_central_differences_of_the_default_run(all_payloads):
    _, (x0, u, p), stepper, row, cols, _, (_, _, dy) = all_payloads
    for j, (label, col) in enumerate(zip(PARAMS, cols)):
        fd = _central_differences(stepper, row, x0, u, p, col)
        assert np.max(np.abs(fd)) > 0, label
        # relative to the largest derivative of the record; measured 5.5e-8 .. 3.1e-7 (FD_STEP): the central
        # differences' own noise (the gap changes sign between steps 3e-5 and 1e-5), well inside the target 1e-6
        np.testing.assert_allclose(dy[:, j], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)), err_msg=label)


def test_the_step_matrices_dependence_on_the_parameters_counts(all_payloads, monkeypatch):
    """With A and B0 held at the nominal parameters (their derivatives dropped) the derivatives miss
    the discretisation error's: measured 2e-3 to 1e-2 of them here, far beyond the target of 1e-6, so
    the step matrices are differentiated (the Frechet derivatives of the phi functions)."""
    plant, (x0, u, p), stepper, row, cols, loop, (_, _, dy) = all_payloads
    jacobian, pulses = plant.state_jacobian, runtime.stepper_pulses
    monkeypatch.setattr(plant, "state_jacobian", lambda t, x, zd, u_, _p: jacobian(t, x, zd, u_, p))
    monkeypatch.setattr(runtime, "stepper_pulses", lambda plant_, x, zd, u_, _p: pulses(plant_, x, zd, u_, p))
    _, _, frozen = loop.run(DURATION, row[None, :], cols, x0, plant.discrete.nominal(), u, p)
    monkeypatch.undo()
    for j, label in enumerate(PARAMS):
        off = np.max(np.abs(frozen[:, 0, j] - dy[:, j])) / np.max(np.abs(dy[:, j]))
        assert off > 1e-4, label


def test_scenario_metric_and_its_gradient_on_etd(all_payloads):
    """scenario_sensitivity takes etd by default: its metric is the default run's and its gradient
    that of the metric of the default runs (central differences, FD_STEP)."""
    plant, (x0, u, p), stepper, row, cols, _, _ = all_payloads
    sc = named_scenario(default_model(), "all-payloads", duration=DURATION)
    got = sens.scenario_sensitivity(plant, sc, SIGNAL, PARAMS[:2], "rpe")

    def metric(pv):
        traj = stepper.run(DURATION, x0=x0, u=u, p=pv)
        return sens.metric_gradient(traj.time, traj.y @ row, np.zeros((traj.time.size, 0)), "rpe_rms", 2.0)[0]

    assert got.value == pytest.approx(metric(p), rel=1e-12)
    for j, col in enumerate(cols[:2]):
        h = FD_STEP * abs(p[col])
        hi, lo = p.copy(), p.copy()
        hi[col] += h
        lo[col] -= h
        assert got.derivative[j] == pytest.approx((metric(hi) - metric(lo)) / (2 * h), rel=1e-6), PARAMS[j]


@pytest.fixture(scope="module")
def observatory(compile_plant):
    """The spinning observatory of test_trajectory_sensitivity under its two sampled loops, with a
    stepper block's rate pulses driving a geared joint."""
    craft = models.observatory(kinematic=False, damping=0.01, blocks=BLOCKS)
    drive = next(j for j in craft.joints if j.drives and j.drives[0].kind == "dynamic")
    pulses = Block(
        "pan_drive",
        "stepper",
        0.128,
        (),
        (f"{drive.name}.axis0.motor_rate",),
        {"step_angle": 0.01, "step_time": 0.02, "pulse_rate": 5.0},
    )
    return compile_plant(dataclasses.replace(craft, blocks=(*BLOCKS, pulses)))


def test_derivatives_converge_to_cvodes_sensitivities(observatory):
    """An independent check: CVODES's forward sensitivities (another integrator, error controlled at
    reltol 1e-12) of the same signal. etd's derivatives differ from them by the derivative of etd's own
    discretisation error, which falls as etd's steps shorten. Measured at 4 and 32 steps per substep:
    the signal 3.4e-5 and 1.9e-7 off CVODES's (of its largest value), the derivatives 3e-4 .. 7e-4 and
    6e-7 .. 4.8e-6 (of theirs); held here to 2e-5 at 32 steps and a fall by 30 at least (a dropped term,
    such as the step matrices' own derivatives, leaves 2e-3 or more)."""
    plant = observatory
    x0 = plant.states.vector({"bus.rate": [0.01, -0.02, 0.015], "boom.eta": [0.01, 0.0, 0.0]})
    signal, params, duration = "antenna_los.los_angle[0]", ["boom.damping[0]", "boom.frequency[1]", "acs.gain[0]"], 6.0
    cvodes = sens.signal_sensitivity(
        plant, signal, params, duration, x0=x0, settings=IntegratorSettings(method="adams", reltol=1e-12, abstol=1e-14)
    )
    scale = np.max(np.abs(cvodes.dy), axis=0)
    off = {}
    for steps in (4, 32):
        etd = sens.signal_sensitivity(
            plant,
            signal,
            params,
            duration,
            x0=x0,
            settings=IntegratorSettings(method="etd", etd_steps_per_substep=steps),
        )
        np.testing.assert_array_equal(etd.time, cvodes.time)
        off[steps] = np.max(np.abs(etd.dy - cvodes.dy), axis=0) / scale
    assert np.all(off[32] <= 2e-5), dict(zip(params, off[32]))
    assert np.all(off[32] <= off[4] / 30), (off[4], off[32])


def test_auto_takes_etd_for_derivatives_unless_error_control_is_on(observatory, caplog):
    plant = observatory
    assert isinstance(sens.differentiable_loop(plant, IntegratorSettings()), EtdSensitivity)
    assert isinstance(sens.differentiable_loop(plant, IntegratorSettings(method="etd")), EtdSensitivity)
    controlled = IntegratorSettings(etd_error_control=True)
    stepper = sens.differentiable_loop(plant, controlled)
    assert isinstance(stepper, Stepper) and stepper.settings.method == "adams"
    assert "derivatives are requested" in stepper.note and "\n" not in stepper.note
    with pytest.raises(PlantError, match="'etd' has derivatives of its fixed steps only"):
        Stepper(plant, dataclasses.replace(controlled, method="etd"), differentiable=True)
    assert isinstance(sens.differentiable_loop(plant, IntegratorSettings(method="rk4")), Stepper)


def test_derivatives_through_the_drivers_closed_form(all_payloads, monkeypatch):
    """The MLS scan's cycloid pulses enter the default run in closed form with the ode's response v to
    them measured at the run's start (csisynth.runtime.run.driver_responses), which moves with the MLS
    antenna's inertia and the scan's scale: the derivatives along them are those of the default run, and
    with v held at the nominal parameters they are not (measured 1.7e-2 and 2.2e-2 off)."""
    plant, (x0, u, p), stepper, _, _, loop, _ = all_payloads
    zd0 = plant.discrete.nominal()
    row = sens.signal_row(plant, "bus.rate[0]", x0, zd0, u, p)
    cols = [plant.parameters.scalar_index(label) for label in DRIVER_PARAMS]
    _, _, dy = loop.run(DURATION, row[None, :], cols, x0, zd0, u, p)
    for j, (label, col) in enumerate(zip(DRIVER_PARAMS, cols)):
        h = DRIVER_FD_STEP * abs(p[col])
        hi, lo = p.copy(), p.copy()
        hi[col] += h
        lo[col] -= h
        fd = (stepper.run(DURATION, x0=x0, u=u, p=hi).y @ row - stepper.run(DURATION, x0=x0, u=u, p=lo).y @ row) / (
            2 * h
        )
        assert np.max(np.abs(fd)) > 0, label
        # relative to the largest derivative; measured 4e-8 and 1.8e-7 (the differences' own spread, against
        # their Richardson extrapolation from 4e-4, 2e-4, 1e-4: 5e-8 and 2.6e-7)
        np.testing.assert_allclose(dy[:, 0, j], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)), err_msg=label)
    responses = runtime.driver_responses
    monkeypatch.setattr(runtime, "driver_responses", lambda plant_, x, zd, u_, _p: responses(plant_, x, zd, u_, p))
    _, _, frozen = loop.run(DURATION, row[None, :], cols, x0, zd0, u, p)
    monkeypatch.undo()
    for j, label in enumerate(DRIVER_PARAMS):
        assert np.max(np.abs(frozen[:, 0, j] - dy[:, 0, j])) / np.max(np.abs(dy[:, 0, j])) > 1e-3, label


def test_the_sensitivity_loop_splits_where_the_default_run_locates_a_switch(compile_plant, monkeypatch):
    """A saturation of the roll angle driving the roll torque, crossed after about half a second
    (test_etd_control): the default run locates the crossing and takes the chunk again with the step
    split there, and so does the sensitivity loop. Measured: the signal 2.6e-15 off the default run,
    the derivatives 3e-9 and 1.6e-8 off its central differences (of their largest; 1e-4 of the
    parameters). Without the split the signal is 1.8e-7 off and the derivatives 8e-5 and 1.4e-2."""
    sat = Block("sat", "saturation", 0.0, ("bus.attitude[0]",), ("bus.torque[0]",), {"lower": -0.005, "upper": 0.005})
    plant = compile_plant(_craft("saturating", [sat], with_arm=False))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    y_run, unsplit = loop_against_the_default_run(plant, x0, 2.0, ["bus.inertia_xx", "sat.upper"])
    monkeypatch.setattr(runtime.SwitchCrossings, "first", lambda *args: None)  # the sensitivity loop's alone
    assert np.max(np.abs(unsplit() - y_run)) > 1e-9 * np.max(np.abs(y_run))


def loop_against_the_default_run(plant, x0, duration, params, signal="bus.rate[0]"):
    """The sensitivity loop (auto: etd's fixed steps differentiated) of ``signal`` along the parameters
    ``params`` from ``x0`` over ``duration`` s, checked against the default run: its value column that
    run to round-off (1e-13 of the largest), its derivatives that run's central differences (steps of
    1e-4 of each parameter: 1e-6 of the largest, the differences' truncation and the loop's round-off
    far below it). Returns the run's signal and a function that runs the loop again (its value column),
    for a test that changes what the loop locates."""
    zd0, u, p = plant.discrete.nominal(), plant.inputs.nominal(), plant.parameters.nominal()
    stepper = Stepper(plant)
    row = sens.signal_row(plant, signal, x0, zd0, u, p)
    cols = [plant.parameters.scalar_index(label) for label in params]
    loop = sens.differentiable_loop(plant, IntegratorSettings())
    _, y, dy = loop.run(duration, row[None, :], cols, x0, zd0, u, p)
    y_run = stepper.run(duration, x0=x0, u=u, p=p).y @ row
    np.testing.assert_allclose(y[:, 0], y_run, rtol=0, atol=1e-13 * np.max(np.abs(y_run)))
    for j, (label, col) in enumerate(zip(params, cols)):
        h = 1e-4 * abs(p[col])
        hi, lo = p.copy(), p.copy()
        hi[col] += h
        lo[col] -= h
        fd = (stepper.run(duration, x0=x0, u=u, p=hi).y @ row - stepper.run(duration, x0=x0, u=u, p=lo).y @ row) / (
            2 * h
        )
        assert np.max(np.abs(fd)) > 0, label
        np.testing.assert_allclose(dy[:, 0, j], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)), err_msg=label)
    return y_run, lambda: loop.run(duration, row[None, :], cols, x0, zd0, u, p)[1][:, 0]
