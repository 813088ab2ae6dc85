"""The fixed-step RK4 fast path against CVODES, and solver failures reported, not hidden."""

from __future__ import annotations

import dataclasses
import logging
import time

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from models import observatory
from scipy.integrate import solve_ivp

from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.description.spec import Block
from csisynth.runtime import exponential
from csisynth.runtime.exponential import KINK_RESOLUTION, MOST_SPLITS, kink_plan, split_pieces
from csisynth.runtime.plant import PlantError
from csisynth.runtime.run import IntegratorSettings, SimulationError, Stepper, _held_by_ode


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
        np.abs(reference.signal("boom.eta"))
    )


def test_a_diverging_run_fails_with_the_time_and_keeps_the_good_part(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    kept = []
    stepper = Stepper(plant, IntegratorSettings(method="rk4", rk_steps_per_tick=1))  # unstable: h w >> 2.8
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    with pytest.raises(SimulationError, match=r"integration failed between t = [0-9.]+ s") as info:
        stepper.run(200.0, x0=x0, sink=lambda t, *_: kept.append(t))
    assert "fastest states" in str(info.value)
    assert kept and np.all(np.isfinite(np.concatenate(kept)))


def _etd_library(A, g, folder, update=None):
    """A library of the ode x' = A x + g(t, x, zd) with the compiled tick loop of every
    generated library (modelgen/compiler/tickloop.c): no inputs or parameters; the discrete state zd
    (one entry) follows ``update(tick, zd)`` if given, else there is none; outputs x (and, as
    every library's outputs, xdot)."""
    folder.mkdir(exist_ok=True)
    t, tick, x, none = ca.SX.sym("t"), ca.SX.sym("tick"), ca.SX.sym("x", A.shape[0]), ca.SX(0, 1)
    zd = ca.SX.sym("zd", 1 if update else 0)
    xdot = ca.mtimes(ca.DM(A), x) + g(t, x, zd)
    zd_next = update(tick, zd) if update else none
    fns = [
        ca.Function("ode", [t, x, none, zd, none], [xdot, none, none, none]),
        ca.Function("update", [t, tick, x, zd, none, none], [zd_next]),
        ca.Function("outputs", [t, x, zd, none, none], [x, xdot]),
    ]
    lib, _ = codegen.compile_library(
        codegen.find_compiler(), codegen.write_sources(fns, folder, "etd"), folder / "etd.so"
    )
    return lib


def _etd_solve(A, g, x0, h, n, folder, kinks=(), held=(), update=None, zd0=()):
    """n steps of h (one per tick) of x' = A x + g(t, x, zd) in the compiled tick loop."""
    loop = exponential.TickLoop(_etd_library(A, g, folder, update), (A.shape[0], len(held), 0, 0, A.shape[0]), h)
    loop.set_step(A, np.asarray(held, dtype=bool), 1, 1)
    x_end, _, x_log, _ = loop.run(x0, zd0, 0, n, [], [], loop.new_history(), kinks)
    return np.vstack([x_log, x_end])


def _modes(*frequencies_hz, zeta=0.005):
    """x' = A x for decoupled damped modes (position, rate pairs)."""
    A = np.zeros((2 * len(frequencies_hz),) * 2)
    for k, f in enumerate(frequencies_hz):
        w = 2 * np.pi * f
        A[2 * k, 2 * k + 1], A[2 * k + 1, 2 * k], A[2 * k + 1, 2 * k + 1] = 1.0, -(w**2), -2 * zeta * w
    return A


def _forced(A, x0, t, constant=0.0, slope=0.0):
    """x(t) of x' = A x + constant + slope t from x(0) = x0 (closed form: one matrix exponential)."""
    n = A.shape[0]
    aug = np.zeros((n + 2, n + 2))
    aug[:n, :n], aug[:n, n], aug[:n, n + 1], aug[n, n + 1] = A, slope, constant, 1.0
    return (scipy.linalg.expm(aug * t) @ np.r_[x0, 0.0, 1.0])[:n]


def test_etd_is_exact_on_stiff_linear_dynamics_with_constant_forcing(tmp_path):
    """A 80 Hz mode (the UARS array-drive mode's speed) and a slow one, h w = 16: beyond any
    explicit method's stability, and exact for every step of the loop (ETD2RK, ETD2, ETD3),
    whose error is only in how the nonlinear rest varies (here constant)."""
    A = _modes(80.0, 0.8)
    c = np.array([0.0, 3.0, 0.0, -1.0])
    x0, h, n = np.array([1e-3, 0.0, 0.02, 0.1]), 0.032, 200
    xs = _etd_solve(A, lambda t, x, zd: c, x0, h, n, tmp_path)
    exact = [_forced(A, x0, k * h, constant=c) for k in range(n + 1)]
    # round-off of the O(1) matrix products over 200 steps
    np.testing.assert_allclose(xs, exact, rtol=0, atol=1e-10 * np.max(np.abs(exact)))


def test_etd_is_third_order_in_a_smooth_forcing(tmp_path):
    """x' = A x + N(t) with a smooth time-varying N: halving h divides the error at t = 2 s by
    about eight (ETD3 steps after an ETD2RK and an ETD2 start: global order 3; measured 8.3 to
    9.3). With a nonlinear N the error's components change sign with h and the ratios scatter
    (measured 4.8 to 34 for -30 x^2 here), so the order is read off a forcing in t."""
    A = np.array([[0.0, 1.0], [-400.0, -0.4]])

    def rest(t, x, zd=None):
        return ca.vertcat(0, 50 * ca.sin(3 * t)) if isinstance(x, ca.SX) else np.array([0.0, 50 * np.sin(3 * t)])

    x0 = np.array([0.05, 0.0])
    ref = solve_ivp(lambda t, x: A @ x + rest(t, x), (0, 2.0), x0, method="DOP853", rtol=2.5e-14, atol=1e-16).y[:, -1]
    errors = [np.linalg.norm(_etd_solve(A, rest, x0, 2.0 / n, n, tmp_path / str(n))[-1] - ref) for n in (80, 160, 320)]
    ratios = np.array(errors[:-1]) / np.array(errors[1:])
    assert np.all((ratios > 7.0) & (ratios < 10.5)), ratios


def test_etd_splits_a_step_at_a_kink_of_the_forcing(tmp_path):
    """A forcing linear in t with a break of slope inside a step (at 3/8 of it) is integrated
    exactly when the kink is known (each piece linear in t: every step of the loop is exact
    there); the same run told nothing smooths the kink and misses it."""
    A = _modes(12.0, 0.3)
    c = np.array([0.0, 40.0, 0.0, 5.0])
    h, n, tau = 0.032, 60, (20 + 3 / 8) * 0.032
    x0 = np.array([1e-3, 0.0, 0.0, 0.02])
    g = lambda t, x, zd: ca.DM(c) * ca.fmax(t - tau, 0)  # noqa: E731
    told = _etd_solve(A, g, x0, h, n, tmp_path / "told", kinks=[tau])
    blind = _etd_solve(A, g, x0, h, n, tmp_path / "blind")
    x_tau = _forced(A, x0, tau)
    exact = np.array(
        [_forced(A, x0, k * h) if k * h <= tau else _forced(A, x_tau, k * h - tau, slope=c) for k in range(n + 1)]
    )
    scale = np.max(np.abs(exact))
    np.testing.assert_allclose(told, exact, rtol=0, atol=1e-10 * scale)  # round-off, as above
    assert np.max(np.abs(blind - exact)) > 1e-4 * scale  # the chord through the kink


def test_etd_restarts_where_an_update_changes_a_held_input(tmp_path):
    """A held input that flips at every other tick (a square wave into the modes): exact with
    the entry flagged as read by the ode (each tick's forcing constant, the history restarted at
    each flip); with the flag off, the multistep history straddles the jumps and misses them."""
    A = _modes(5.0, 0.4)
    b = np.array([0.0, 2.0, 0.0, -1.0])
    h, n, x0 = 0.032, 40, np.zeros(4)
    g = lambda t, x, zd: ca.DM(b) * zd[0]  # noqa: E731
    flip = lambda tick, zd: ca.if_else(ca.fmod(tick, 2) == 0, 1 - zd[0], zd[0])  # noqa: E731
    held = _etd_solve(A, g, x0, h, n, tmp_path / "held", held=[True], update=flip, zd0=[0.0])
    ignored = _etd_solve(A, g, x0, h, n, tmp_path / "ignored", held=[False], update=flip, zd0=[0.0])
    exact, level = [x0], 0.0
    for k in range(n):
        level = 1 - level if k % 2 == 0 else level
        exact.append(_forced(A, exact[-1], h, constant=b * level))
    exact = np.array(exact)
    scale = np.max(np.abs(exact))
    np.testing.assert_allclose(held, exact, rtol=0, atol=1e-10 * scale)  # round-off, as above
    assert np.max(np.abs(ignored - exact)) > 1e-3 * scale


def test_etd_stepper_agrees_with_cvodes_and_stays_stable_where_rk4_diverges(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    reference = _run(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14, log_substeps=4))

    def errors(q):
        run = _run(plant, IntegratorSettings(method="etd", log_substeps=4, etd_steps_per_substep=q))
        return {
            label: np.max(np.abs(run.signal(label) - reference.signal(label))) / np.max(np.abs(reference.signal(label)))
            for label in ("bus.attitude", "bus.rate", "boom.eta", "gimbal.torque")
        }

    one, two = errors(1), errors(2)
    # etd at h = 0.032 s: the modes are exact; what is left is third order in the variation of the
    # kinematic driver's (sine) forcing and the rigid body's nonlinear terms over a step: measured
    # at most 3.1e-3 (boom.eta) over 20 s, and eight times smaller at half the step
    assert max(one.values()) < 1e-2, one
    assert 6.0 < one["boom.eta"] / two["boom.eta"] < 10.0, (one, two)
    # one step per tick, where RK4 diverges (test above): stable, the error not growing over 200 s and
    # within 35 % of the modal motion (measured 33 %: the multistep steps extrapolate the rest over
    # 0.128 s, where the boom's 2.9 Hz turns by 2.3 rad; ETD2RK alone was within 12 %)
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    coarse = Stepper(plant, IntegratorSettings(method="etd", etd_steps_per_substep=1)).run(200.0, x0=x0)
    fine = Stepper(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14)).run(200.0, x0=x0)
    eta_ref = fine.signal("boom.eta")
    error = np.max(np.abs(coarse.signal("boom.eta") - eta_ref), axis=1)
    assert np.max(error) < 0.35 * np.max(np.abs(eta_ref))
    assert np.max(error[coarse.time > 150.0]) < np.max(error[coarse.time < 50.0])


def test_etd_remakes_its_matrices_for_another_run_start(compile_plant):
    """One Stepper, two runs with other parameters: each equals a fresh Stepper's run."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    settings = IntegratorSettings(method="etd", log_substeps=2)
    shared = Stepper(plant, settings)
    p = plant.parameters.nominal()
    stiffer = p.copy()
    stiffer[plant.parameters.scalar_index("boom.frequency[0]")] *= 1.5
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    for params in (p, stiffer, p):
        np.testing.assert_array_equal(
            shared.run(5.0, x0=x0, p=params).y, Stepper(plant, settings).run(5.0, x0=x0, p=params).y
        )
    assert not np.allclose(shared.run(5.0, x0=x0, p=stiffer).y, shared.run(5.0, x0=x0, p=p).y)


def test_etd_steps_do_not_depend_on_the_chunks(compile_plant):
    """The multistep history passes from chunk to chunk: a run in chunks of 7 ticks makes the
    same steps, bit for bit, as one in chunks of 500 (the stepper's failure location reruns a
    chunk tick by tick and relies on it)."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    x0 = plant.states.vector({"boom.eta_dot": [0.01, -0.02, 0.01]})
    runs = [
        Stepper(plant, IntegratorSettings(method="etd", log_substeps=2, chunk_ticks=c)).run(10.0, x0=x0)
        for c in (500, 7)
    ]
    np.testing.assert_array_equal(runs[0].y, runs[1].y)
    np.testing.assert_array_equal(runs[0].x_final, runs[1].x_final)


def test_etd_refuses_derivatives_of_its_error_control_and_auto_says_why_it_falls_back(compile_plant, caplog):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    with pytest.raises(PlantError, match="'etd' has derivatives of its fixed steps only"):
        Stepper(plant, IntegratorSettings(method="etd", etd_error_control=True), differentiable=True)
    assert Stepper(plant).settings.method == "etd" and Stepper(plant).note is None  # the default: auto
    # derivatives of the default: etd's fixed steps (csisynth.runtime.exponential_sensitivity)
    assert Stepper(plant, differentiable=True).settings.method == "etd"
    for settings, differentiable, why in (
        (IntegratorSettings(etd_error_control=True), True, "derivatives are requested"),
        (IntegratorSettings(reltol=1e-12), False, "reltol 1e-12 / abstol 1e-10 are asked for"),
    ):
        caplog.clear()
        stepper = Stepper(plant, settings, differentiable=differentiable)
        assert stepper.settings.method == "adams" and why in stepper.note
        assert not caplog.records  # said when the loop first runs, after the caller's own checks
        stepper.loop(2)
        stepper.loop(3)
        assert [r.getMessage() for r in caplog.records] == [stepper.note]  # said once, in one line
        assert "\n" not in stepper.note
    for method in ("adams", "bdf", "rk4", "etd"):  # the others stay selectable as they were
        assert Stepper(plant, IntegratorSettings(method=method)).settings.method == method


def test_held_by_ode_counts_a_stepper_block_only_while_it_drives(compile_plant):
    craft = observatory(kinematic=False, damping=0.01)
    drive = next(j for j in craft.joints if j.drives and j.drives[0].kind == "dynamic")
    pulses = Block(
        "pan_drive",
        "stepper",
        0.128,
        (),
        (f"{drive.name}.axis0.motor_rate",),
        {"step_angle": 0.01, "step_time": 0.02, "pulse_rate": 5.0},
    )
    stepped = compile_plant(dataclasses.replace(craft, blocks=(pulses,)))
    p = stepped.parameters.nominal()
    p[stepped.parameters.scalar_index("pan_drive.enabled")] = 0.0
    assert np.isfinite(Stepper(stepped, IntegratorSettings(method="etd")).run(1.0, p=p).y).all()
    # the held pulse slots restart the multistep history only while the block drives the motor
    slots = np.array(["pan_drive.slots" in label for label in stepped.discrete.scalar_labels()])
    u = stepped.inputs.nominal()
    assert _held_by_ode(stepped, u, stepped.parameters.nominal())[slots].all()
    assert not _held_by_ode(stepped, u, p)[slots].any()


def test_etd_tick_loop_substeps_and_steps_are_the_same_steps(tmp_path):
    """Two output substeps of two steps each per tick make the same steps as one step per tick
    of a quarter of the period, kinks included: equal states at the common instants (round-off)."""
    A = np.array([[0.0, 1.0], [-400.0, -0.4]])
    lib = _etd_library(A, lambda t, x, zd: ca.vertcat(0, 50 * ca.sin(3 * t) - 30 * x[0] ** 2), tmp_path)

    x0, h, n, kinks = np.array([0.05, 0.0]), 0.01, 50, [0.3, 0.5 + 0.25 * 0.01]  # at a step start, inside one
    fine, grouped = exponential.TickLoop(lib, (2, 0, 0, 0, 2), h), exponential.TickLoop(lib, (2, 0, 0, 0, 2), 4 * h)
    fine.set_step(A, [], 1, 1)
    grouped.set_step(A, [], 2, 2)
    x_fine, _, log_fine, y_fine = fine.run(x0, [], 0, 4 * n, [], [], fine.new_history(), kinks)
    x_grouped, _, log_grouped, y_grouped = grouped.run(x0, [], 0, n, [], [], grouped.new_history(), kinks)
    scale = np.max(np.abs(log_fine))
    np.testing.assert_allclose(x_grouped, x_fine, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(log_grouped, log_fine[::2], rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(y_grouped, log_grouped, rtol=0, atol=0)  # outputs: x at the substeps
    # right-hand sides: the outputs at each substep, the ode at each later step of a substep, and
    # the ode for ETD2RK's second stage at the first step, at the kink on a step start and the step
    # after the split one, plus three in the split step (its two stages and the f at the kink)
    assert fine.calls.tolist() == [4 * n, 6] and grouped.calls.tolist() == [2 * n, 2 * n + 6]


def test_etd_tick_loop_refuses_a_library_of_other_sizes(tmp_path):
    lib = _etd_library(np.eye(2), lambda t, x, zd: 0 * x, tmp_path)
    with pytest.raises(PlantError, match=r"vector sizes \(2, 0, 0, 0, 2\) \(outputs: 2\) differ from the manifest's"):
        exponential.TickLoop(lib, (3, 0, 0, 0, 3), 0.1)


def test_kink_plan_marks_the_steps_with_a_kink():
    Q, h = KINK_RESOLUTION, 0.032
    # at a step start (to round-off), inside step 3 at 3/8, two in step 5 (packed in order, split at both),
    # one just before the chunk and one after it
    plan = kink_plan([2 * h * (1 + 1e-12), (3 + 3 / 8) * h, (5 + 0.5) * h, (5 + 0.25) * h, -0.01, 8 * h], 0.0, h, 8)
    assert plan.tolist() == [-1, -1, 0, 3 * Q // 8, -1, Q // 4 + Q // 2 * Q, -1, -1]
    assert exponential.split_pieces(plan[5]).tolist() == [Q // 4, Q // 4, Q // 2]
    assert kink_plan([(4 - 1e-12) * h], 0.0, h, 8)[4] == 0  # rounds up to the next step's start


def test_kink_plan_says_when_it_drops_kinks_past_the_most_splits(caplog):
    """Seven kinks inside one step: the plan splits it at the first MOST_SPLITS (5), in order, and warns
    of the two it leaves out (that step's result is second order); five say nothing."""
    h = 0.032
    kinks = [(3 + j / 8) * h for j in range(1, 8)]
    caplog.set_level(logging.WARNING)
    plan = kink_plan(kinks[:MOST_SPLITS], 0.0, h, 8)
    assert not caplog.records
    assert kink_plan(kinks, 0.0, h, 8).tolist() == plan.tolist()
    assert split_pieces(plan[3]).tolist() == [8] * MOST_SPLITS + [KINK_RESOLUTION - 8 * MOST_SPLITS]
    assert len(caplog.records) == 1 and "2 kinks beyond the first 5" in caplog.records[0].getMessage()


def test_a_streamed_run_keeps_two_chunk_buffers_and_gives_the_sink_every_sample(compile_plant):
    """Stepper.run(keep=False), as `csi simulate` runs: the same samples reach the sink as in a
    run that keeps them, chunk by chunk (a run of 25 chunks of 20 ticks; the sink slower than a
    chunk, so a chunk integrated into the buffer the sink still reads would show), and the returned
    Trajectory holds the final sample only."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    settings = IntegratorSettings(method="etd", log_substeps=2, chunk_ticks=20)
    kept = Stepper(plant, settings).run(64.0)
    seen = []

    def slow_sink(t, y, x, zd):
        time.sleep(0.005)  # the next chunk integrates meanwhile: into the other buffer, not this one
        seen.append((t.copy(), y.copy()))

    streamed = Stepper(plant, settings).run(64.0, sink=slow_sink, keep=False)
    np.testing.assert_array_equal(np.concatenate([t for t, _ in seen]), kept.time)
    np.testing.assert_array_equal(np.vstack([y for _, y in seen]), kept.y)
    assert streamed.time.shape == (1,) and streamed.y.shape == (1, plant.outputs.size)
    np.testing.assert_array_equal(streamed.x_final, kept.x_final)
    np.testing.assert_array_equal(streamed.y[0], kept.y[-1])
    assert max(len(t) for t, _ in seen) == 20 * 2  # the sink's chunks: one chunk of samples at a time
    with pytest.raises(ValueError, match="needs a sink"):
        Stepper(plant, settings).run(1.0, keep=False)


def test_a_sinks_failure_ends_the_run_with_its_exception(compile_plant):
    """The sink takes the chunks on a worker thread (Stepper.run's ChunkDelivery): the exception it
    raises at the third chunk ends the run with that exception, after the chunks before reached it in
    order, and no chunk after it does."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    settings = IntegratorSettings(method="etd", log_substeps=2, chunk_ticks=20)
    seen = []

    def sink(t, y, x, zd):
        seen.append(t.copy())
        if len(seen) == 3:
            raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        Stepper(plant, settings).run(64.0, sink=sink, keep=False)
    assert len(seen) == 3 and seen[1][0] > seen[0][-1] and seen[2][0] > seen[1][-1]
