"""The fixed-step RK4 fast path against CVODES, and solver failures reported, not hidden."""

from __future__ import annotations

import dataclasses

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


def _etd_library(A, g, folder):
    """A library of the ode x' = A x + g(t, x) with the compiled tick loop of every generated
    library (modelgen/tickloop.c): no discrete states, inputs or parameters; outputs x (and,
    as every library's outputs, xdot)."""
    import casadi as ca

    from modelgen import codegen

    folder.mkdir(exist_ok=True)
    t, tick, x, none = ca.SX.sym("t"), ca.SX.sym("tick"), ca.SX.sym("x", A.shape[0]), ca.SX(0, 1)
    xdot = ca.mtimes(ca.DM(A), x) + g(t, x)
    fns = [ca.Function("ode", [t, x, none, none, none], [xdot, none, none, none]),
           ca.Function("update", [t, tick, x, none, none, none], [none]),
           ca.Function("outputs", [t, x, none, none, none], [x, xdot])]
    return codegen.compile_library(codegen.find_compiler(), codegen.write_sources(fns, folder, "etd"), folder / "etd.so")


def _etd_solve(A, g, x0, h, n, folder):
    """n ETD2RK steps of h (one per tick) of x' = A x + g(t, x) in the compiled tick loop."""
    from sim import exponential

    loop = exponential.TickLoop(_etd_library(A, g, folder), (len(x0), 0, 0, 0, len(x0)), h)
    loop.set_step(A, 1, 1)
    x_end, _, x_log, _ = loop.run(x0, [], 0, n, [], [])
    return np.vstack([x_log, x_end])


def test_etd2_is_exact_on_stiff_linear_dynamics_with_constant_forcing(tmp_path):
    """A 80 Hz mode (the UARS array-drive mode's speed) and a slow one, h w = 16: beyond any
    explicit method's stability, and exact for ETD2RK, whose error is only in how the
    nonlinear rest varies (here constant)."""
    import scipy.linalg

    w1, w2, zeta = 2 * np.pi * 80, 2 * np.pi * 0.8, 0.005
    A = np.zeros((4, 4))
    A[0, 1] = A[2, 3] = 1.0
    A[1, 0], A[1, 1], A[3, 2], A[3, 3] = -w1**2, -2 * zeta * w1, -w2**2, -2 * zeta * w2
    c = np.array([0.0, 3.0, 0.0, -1.0])
    x0, h, n = np.array([1e-3, 0.0, 0.02, 0.1]), 0.032, 200
    xs = _etd_solve(A, lambda t, x: c, x0, h, n, tmp_path)
    aug = np.zeros((5, 5))
    aug[:4, :4], aug[:4, 4] = A, c
    exact = [(scipy.linalg.expm(aug * k * h) @ np.r_[x0, 1.0])[:4] for k in range(n + 1)]
    # round-off of the O(1) matrix products over 200 steps
    np.testing.assert_allclose(xs, exact, rtol=0, atol=1e-10 * np.max(np.abs(exact)))


def test_etd2_is_second_order_in_the_nonlinear_rest(tmp_path):
    """x' = A x + N(t, x) with a time-varying, nonlinear N: halving h divides the error at
    t = 2 s by about four (global order 2)."""
    import casadi as ca
    from scipy.integrate import solve_ivp

    A = np.array([[0.0, 1.0], [-400.0, -0.4]])
    def rest(t, x):
        return ca.vertcat(0, 50 * ca.sin(3 * t) - 30 * x[0] ** 2) if isinstance(x, ca.SX) else \
            np.array([0.0, 50 * np.sin(3 * t) - 30 * x[0] ** 2])

    x0 = np.array([0.05, 0.0])
    ref = solve_ivp(lambda t, x: A @ x + rest(t, x), (0, 2.0), x0, rtol=1e-12, atol=1e-14).y[:, -1]
    errors = [np.linalg.norm(_etd_solve(A, rest, x0, 2.0 / n, n, tmp_path / str(n))[-1] - ref) for n in (80, 160, 320)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 3.5) & (ratios < 4.6)), ratios


def test_etd2_stepper_agrees_with_cvodes_and_stays_stable_where_rk4_diverges(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    reference = _run(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14, log_substeps=4))

    def errors(q):
        run = _run(plant, IntegratorSettings(method="etd2", log_substeps=4, etd_steps_per_substep=q))
        return {label: np.max(np.abs(run.signal(label) - reference.signal(label))) / np.max(np.abs(
            reference.signal(label))) for label in ("bus.attitude", "bus.rate", "boom.eta", "gimbal.torque")}

    one, two = errors(1), errors(2)
    # ETD2 at h = 0.032 s: the modes are exact; what is left is second order in the variation of the
    # kinematic driver's forcing and the rigid body's nonlinear terms over a step: measured at most
    # 4e-3 (boom.eta) over 20 s, and four times smaller at half the step
    assert max(one.values()) < 1e-2, one
    assert 3.0 < one["boom.eta"] / two["boom.eta"] < 5.0, (one, two)
    # one step per tick, where RK4 diverges (test above): stable, and still within 12 % (measured)
    # of the modal motion after 200 s, the second-order error of a 0.128 s step on the driver's forcing
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    coarse = Stepper(plant, IntegratorSettings(method="etd2")).run(200.0, x0=x0)
    fine = Stepper(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14)).run(200.0, x0=x0)
    eta_ref = fine.signal("boom.eta")
    assert np.max(np.abs(coarse.signal("boom.eta") - eta_ref)) < 0.15 * np.max(np.abs(eta_ref))


def test_etd2_remakes_its_matrices_for_another_run_start(compile_plant):
    """One Stepper, two runs with other parameters: each equals a fresh Stepper's run."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    settings = IntegratorSettings(method="etd2", log_substeps=2)
    shared = Stepper(plant, settings)
    p = plant.parameters.nominal()
    stiffer = p.copy()
    stiffer[plant.parameters.scalar_index("boom.frequency[0]")] *= 1.5
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    for params in (p, stiffer, p):
        np.testing.assert_array_equal(shared.run(5.0, x0=x0, p=params).y, Stepper(plant, settings).run(5.0, x0=x0, p=params).y)
    assert not np.allclose(shared.run(5.0, x0=x0, p=stiffer).y, shared.run(5.0, x0=x0, p=p).y)


def test_etd2_refuses_derivatives_and_running_steppers(compile_plant):
    from modelgen.spec import Block
    from sim.plant import PlantError

    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    with pytest.raises(PlantError, match="'etd2' has no derivatives"):
        Stepper(plant, IntegratorSettings(method="etd2"), differentiable=True)
    craft = observatory(kinematic=False, damping=0.01)
    drive = next(j for j in craft.joints if j.drives and j.drives[0].kind == "dynamic")
    pulses = Block("pan_drive", "stepper", 0.128, (), (f"{drive.name}.axis0.motor_rate",),
                   {"step_angle": 0.01, "step_time": 0.02, "pulse_rate": 5.0})
    stepped = compile_plant(dataclasses.replace(craft, blocks=(pulses,)))
    with pytest.raises(PlantError, match="cannot follow the pulses of stepper block 'pan_drive'"):
        Stepper(stepped, IntegratorSettings(method="etd2")).run(1.0)
    p = stepped.parameters.nominal()
    p[stepped.parameters.scalar_index("pan_drive.enabled")] = 0.0
    assert np.isfinite(Stepper(stepped, IntegratorSettings(method="etd2")).run(1.0, p=p).y).all()


def test_etd2_tick_loop_substeps_and_steps_are_the_same_steps(tmp_path):
    """Two output substeps of two steps each per tick make the same ETD2RK steps as one step
    per tick of a quarter of the period: equal states at the common instants (round-off)."""
    import casadi as ca

    A = np.array([[0.0, 1.0], [-400.0, -0.4]])
    lib = _etd_library(A, lambda t, x: ca.vertcat(0, 50 * ca.sin(3 * t) - 30 * x[0] ** 2), tmp_path)
    from sim import exponential

    x0, h, n = np.array([0.05, 0.0]), 0.01, 50
    fine, grouped = exponential.TickLoop(lib, (2, 0, 0, 0, 2), h), exponential.TickLoop(lib, (2, 0, 0, 0, 2), 4 * h)
    fine.set_step(A, 1, 1)
    grouped.set_step(A, 2, 2)
    x_fine, _, log_fine, y_fine = fine.run(x0, [], 0, 4 * n, [], [])
    x_grouped, _, log_grouped, y_grouped = grouped.run(x0, [], 0, n, [], [])
    scale = np.max(np.abs(log_fine))
    np.testing.assert_allclose(x_grouped, x_fine, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(log_grouped, log_fine[::2], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(y_grouped, log_grouped, rtol=0, atol=0)  # outputs: x at the substeps


def test_etd2_tick_loop_refuses_a_library_of_other_sizes(tmp_path):
    from sim import exponential
    from sim.plant import PlantError

    lib = _etd_library(np.eye(2), lambda t, x: 0 * x, tmp_path)
    with pytest.raises(PlantError, match=r"vector sizes \(2, 0, 0, 0, 2\) \(outputs: 2\) differ from the manifest's"):
        exponential.TickLoop(lib, (3, 0, 0, 0, 3), 0.1)
