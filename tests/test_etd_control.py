"""etd's error control: tolerances honoured against tight references, the step adapting on the
tick grid, the Jacobian made again where the state moved far from the start's."""

from __future__ import annotations

import logging

import casadi as ca
import numpy as np
import scipy.linalg
from models import observatory
from scipy.integrate import solve_ivp
from test_blocks import _craft
from test_integrators import _etd_library

from csisynth.modelgen.description.spec import Block
from csisynth.modelgen.embedded import default_model
from csisynth.runtime import exponential, run
from csisynth.runtime.run import (
    ODE_STRUCTURE_DIR,
    IntegratorSettings,
    Stepper,
    _held_by_ode,
    ode_structure,
    state_switches,
)
from csisynth.runtime.scenario import named_scenario

W = 2 * np.pi * 0.5  # rad/s: the pendulum's small-swing frequency


def _pendulum(amplitude: float):
    """theta'' = -W^2 sin(theta), released from rest at ``amplitude`` rad: its Jacobian at the
    start (A) is far from the one at the bottom of the swing, where sin(theta) / theta is 1."""

    def rest(t, x, zd):  # f - A0 x with A0 = [[0, 1], [0, 0]]: the whole pull is "nonlinear rest"
        return ca.vertcat(0, -(W**2) * ca.sin(x[0]))

    def jacobian(t, x, zd):
        return np.array([[0.0, 1.0], [-(W**2) * np.cos(x[0]), 0.0]])

    x0 = np.array([amplitude, 0.0])
    return rest, jacobian, x0


def _controlled(folder, reltol, abstol, amplitude=2.0, duration=20.0, h=0.05, start=1):
    rest, jacobian, x0 = _pendulum(amplitude)
    A0 = np.array([[0.0, 1.0], [0.0, 0.0]])
    loop = exponential.TickLoop(_etd_library(A0, rest, folder), (2, 0, 0, 0, 2), h)
    control = exponential.ErrorControl(reltol, abstol, jacobian, fewest=1, most=256)
    loop.set_step(jacobian(0.0, x0, None), np.zeros(0, dtype=bool), 1, start, control=control)
    n = round(duration / h)
    x_end, *_ = loop.run(x0, np.zeros(0), 0, n, [], [], loop.new_history())
    ref = solve_ivp(
        lambda t, x: [x[1], -(W**2) * np.sin(x[0])], (0, n * h), x0, method="DOP853", rtol=1e-13, atol=1e-15
    ).y[:, -1]
    return x_end, ref, loop.stats


def test_etd_error_scales_with_the_tolerance(tmp_path):
    """A 2-rad pendulum swing over 10 periods from 16 steps per tick: a thousand times tighter
    tolerances give a smaller error by more than ten (measured 4.7e-3 at 1e-6, 8.3e-5 at 1e-9:
    56 times; less than proportional, as the swing's period depends on its amplitude and the
    local errors of some 10^4 steps add up into a growing phase error), the control taking
    shorter steps for the tighter tolerance."""
    errors, steps = {}, {}
    for tol in (1e-6, 1e-9):
        x_end, ref, stats = _controlled(tmp_path / f"t{tol:g}", tol, tol, start=16)
        errors[tol], steps[tol] = np.max(np.abs(x_end - ref)), stats["steps"]
    assert errors[1e-6] > 10 * errors[1e-9], errors
    assert steps[1e-9] > 2 * steps[1e-6], steps


def test_etd_relinearises_a_large_swing_and_beats_the_start_jacobian(tmp_path):
    """The swing from one step per tick at tolerance 1e-6: the control re-linearises on the way
    (the Jacobian turns from -W^2 cos(2) to -W^2) and shortens the step; the same swing with the
    start's Jacobian and the control's average step fixed is many times further off the
    reference (measured 3.3e-4 against 5.3e-3: 16 times; the comparison can fail)."""
    tol = 1e-6
    x_ctl, ref, stats = _controlled(tmp_path / "ctl", tol, tol)
    assert stats["relinearised"] > 0 and stats["shorter"] > 0, stats
    rest, jacobian, x0 = _pendulum(2.0)
    h, n = 0.05, 400
    steps = max(1, round(stats["steps"] / n))
    loop = exponential.TickLoop(_etd_library(np.zeros((2, 2)), rest, tmp_path / "fixed"), (2, 0, 0, 0, 2), h)
    loop.set_step(jacobian(0.0, x0, None), np.zeros(0, dtype=bool), 1, steps)
    x_fixed, *_ = loop.run(x0, np.zeros(0), 0, n, [], [], loop.new_history())
    assert np.max(np.abs(x_fixed - ref)) > 5 * np.max(np.abs(x_ctl - ref)), (x_fixed - ref, x_ctl - ref, steps)


def test_phi_table_agrees_with_the_augmented_matrix_exponential():
    """P1 .. P4 of the table (balanced, Taylor series, doublings, products for any j unit) against
    the first block row of expm(a W) for a badly scaled, non-normal A like UARS's (stiff modes
    up to 80 Hz, couplings across nine decades): within 1e-11 of the largest entry (measured
    4e-14 on UARS's Jacobian; expm itself is no better than some 1e-14 here)."""
    rng = np.random.default_rng(3)
    n = 12
    A = np.zeros((n, n))
    for k, f in enumerate((0.3, 2.0, 16.0, 80.0, 0.0, 0.0)):
        w = 2 * np.pi * f
        A[2 * k, 2 * k + 1], A[2 * k + 1, 2 * k], A[2 * k + 1, 2 * k + 1] = 1.0, -(w**2), -0.01 * w
    A[10, 11] = 1.0  # a rigid pair: a defective zero eigenvalue
    A += np.diag(np.logspace(-4, 5, n - 1) * rng.normal(size=n - 1) * 1e-3, 1)  # bad scaling, non-normal
    W = np.zeros((5 * n, 5 * n))
    W[:n, :n] = A
    W[: 4 * n, n:] += np.eye(4 * n)
    unit = 0.032 / 64
    table = exponential.PhiTable(A, unit, 0.128)
    for j in (1, 37, 64, 256):
        a = j * unit
        E = scipy.linalg.expm(W * a)
        for k, got in enumerate(table.phi(j), start=1):
            ref = E[:n, k * n : (k + 1) * n] / a ** (k - 1)
            assert np.max(np.abs(got - ref)) <= 1e-11 * np.max(np.abs(ref)), (j, k)


def test_etd_splits_its_steps_where_the_state_crosses_a_saturation(compile_plant, monkeypatch, caplog):
    """A continuous saturation of the roll angle driving the roll torque: the angle (from a roll
    rate of 0.01 rad/s) passes the limit 0.005 rad after about half a second, where the torque's
    slope breaks. etd locates the crossing between two output samples (at the zero of the
    switch's linear interpolation, here the angle's, which the small torque bends by some 1e-9 s
    over a tick: measured 6.5e-10 s from CVODES's at 1e-12) and splits its step there, which
    leaves the roll rate far closer to CVODES's than the multistep chord through the break
    (measured 1.3e-11 against 1.8e-9 rad/s); nothing is said."""
    sat = Block("sat", "saturation", 0.0, ("bus.attitude[0]",), ("bus.torque[0]",), {"lower": -0.005, "upper": 0.005})
    plant = compile_plant(_craft("saturating", [sat], with_arm=False))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    ref = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-12, abstol=1e-14)).run(2.0, x0=x0)
    angle = ref.signal("bus.attitude[0]")
    r = int(np.flatnonzero(angle > 0.005)[0])
    t_cross = ref.time[r - 1] + (ref.time[r] - ref.time[r - 1]) * (0.005 - angle[r - 1]) / (angle[r] - angle[r - 1])
    stepper = Stepper(plant)
    assert stepper.settings.method == "etd"
    found = spy_on_located_switches(monkeypatch)
    caplog.set_level(logging.WARNING)
    rate = ref.signal("bus.rate")[:, 0]
    split = np.max(np.abs(stepper.run(2.0, x0=x0).signal("bus.rate")[:, 0] - rate))
    assert not caplog.records
    located = [t for t in found if t is not None]
    assert len(located) == 1 and abs(located[0] - t_cross) < 1e-7, (located, t_cross)
    monkeypatch.setattr(Stepper, "_locate_switches", lambda *args: None)
    chord = np.max(np.abs(Stepper(plant).run(2.0, x0=x0).signal("bus.rate")[:, 0] - rate))
    assert chord > 20 * split, (split, chord)


def spy_on_located_switches(monkeypatch) -> list:
    """Record what each Stepper's search for a switch crossing returns (a time in s or None, one per
    chunk searched), in the list returned, for the rest of the test."""
    found = []
    locate = Stepper._locate_switches

    def spy(self, *args):
        t = locate(self, *args)
        found.append(t)
        return t

    monkeypatch.setattr(Stepper, "_locate_switches", spy)
    return found


def test_switch_crossings_read_the_switches_rows_alone(uars_plant):
    """SwitchCrossings evaluates the ode's switches on the entries of x and zd they read (haloe-sunrise:
    the three wheels' speed limits, on the speeds and the held torque commands): on a chunk whose
    samples carry noise in every other entry, the crossing it finds is the one found from the whole
    state, sample by sample, at the zero of the switch's linear interpolation."""
    sc = named_scenario(default_model(), "haloe-sunrise", duration=1.0)
    plant = uars_plant
    x0, u, p = sc.vectors(plant)
    _, switches = ode_structure(plant, u, p)
    assert switches is not None
    rng = np.random.default_rng(7)
    m, k0, n = 4, 10, 6
    speed = plant.states.index("rw_pitch.speed").start
    x_log = x0 + 1e-3 * rng.normal(size=(n * m, plant.states.size))
    x_log[:, speed] = np.linspace(240.0, 260.0, n * m)  # past the 250-rad/s limit once
    x_end = x_log[-1] + 1e-3
    zd_log = plant.discrete.nominal() + 1e-3 * rng.normal(size=(n, plant.discrete.size))
    zd_log[:, plant.discrete.index("acs.output")] = 0.1  # the held torque commands drive the wheels on: the limit is on
    t = np.append(run.sample_times(k0, n, m, plant.base_tick), (k0 + n) * plant.base_tick)
    X = np.vstack([x_log, x_end])
    Z = np.vstack([np.repeat(zd_log, m, axis=0), zd_log[-1:]])
    s = np.array([np.array(switches(t[i], X[i], Z[i])).ravel() for i in range(t.size)])
    r = int(np.flatnonzero(np.any(s[1:] * s[:-1] < 0, axis=1))[0])
    a, b = s[r], s[r + 1]
    cross = a * b < 0
    want = float(np.min(t[r] + (t[r + 1] - t[r]) * a[cross] / (a[cross] - b[cross])))
    found = run.SwitchCrossings(switches).first(plant, m, k0, n, x_end, zd_log, x_log, [])
    assert found == want, (found, want)
    assert run.SwitchCrossings(switches).first(plant, m, k0, n, x_end, zd_log, x_log, [want]) is None


def test_the_odes_structure_read_back_is_the_one_made(compile_plant, monkeypatch):
    """ode_structure keeps the held flags and the switches of a run start's (u, p) in the system's
    folder: read back, the same flags and switches that evaluate to the same bits as those made
    from the ode's graph; another p has its own file."""
    sat = Block("sat", "saturation", 0.0, ("bus.attitude[0]",), ("bus.torque[0]",), {"lower": -0.005, "upper": 0.005})
    plant = compile_plant(_craft("saturating", [sat], with_arm=False))
    u, p = plant.inputs.nominal(), plant.parameters.nominal()
    folder = plant.directory / ODE_STRUCTURE_DIR
    before = set(folder.glob("*.json")) if folder.is_dir() else set()
    made_held, made = _held_by_ode(plant, u, p), state_switches(plant, u, p)
    first = ode_structure(plant, u, p)
    written = set(folder.glob("*.json")) - before
    read_held, read = ode_structure(plant, u, p)
    assert made is not None and read is not None and len(written) <= 1
    np.testing.assert_array_equal(read_held, made_held)
    np.testing.assert_array_equal(first[0], made_held)
    rng = np.random.default_rng(3)
    for _ in range(5):
        t, x, zd = rng.normal(), rng.normal(size=plant.states.size) * 0.01, rng.normal(size=plant.discrete.size)
        want = np.array(made(t, x, zd))
        assert np.array(read(t, x, zd)).tobytes() == want.tobytes()
    other = p.copy()
    other[0] += 1.0
    ode_structure(plant, u, other)
    assert len(set(folder.glob("*.json")) - before) == len(written) + 1
    # a run per p (a Monte Carlo, a tuning) keeps the folder at ODE_STRUCTURE_KEEP files, the start
    # used last among them
    monkeypatch.setattr(run, "ODE_STRUCTURE_KEEP", 3)
    for k in range(5):
        ode_structure(plant, u, p + 1e-3 * (k + 1))
    ode_structure(plant, u, p)
    kept = set(folder.glob("*.json"))
    assert len(kept) == 3 and written <= kept


def test_etd_control_does_not_depend_on_the_chunks(compile_plant):
    """The control decides at absolute ticks (rejections at the failing tick, longer steps at
    multiples of GROW_TICKS): a run in chunks of 7 ticks makes the same steps, bit for bit, as
    one in chunks of 500, while the control moves the step and the Jacobian."""
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    x0 = plant.states.vector({"bus.rate": [0.002, -0.001, 0.003], "boom.eta_dot": [0.01, -0.02, 0.01]})
    runs, stats = [], []
    for chunk in (500, 7):
        settings = IntegratorSettings(method="etd", etd_error_control=True, reltol=1e-7, abstol=1e-9, chunk_ticks=chunk)
        stepper = Stepper(plant, settings)
        runs.append(stepper.run(20.0, x0=x0))
        stats.append(stepper.etd_stats)
    np.testing.assert_array_equal(runs[0].y, runs[1].y)
    assert stats[0] == stats[1] and stats[0]["rejected"] + stats[0]["longer"] > 0, stats


def test_etd_control_keeps_its_history_across_a_controller_update(compile_plant):
    """A discrete PI loop on the roll angle (0.128-s ticks, its torque held over each tick, read by the
    ode): each update changes the held torque, which the error control carries into its multistep
    history as the jump of the rest instead of restarting it. At reltol 1e-9 the roll rate stays
    within 1e-9 rad/s of CVODES at 1e-12 (measured 9e-11) with about one right-hand side a step and
    two a tick (measured 978 for 632 steps over 156 ticks); restarting at every update, the
    restart's two ETD2RK steps would take two more a tick at the least."""
    pid = Block("pi", "pid", 0.128, ("bus.attitude[0]",), ("bus.torque[0]",), {"kp": -4.0, "ki": -0.2})
    plant = compile_plant(_craft("pi_roll", [pid], with_arm=False))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    ref = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-12, abstol=1e-14, log_substeps=4)).run(
        20.0, x0=x0
    )
    settings = IntegratorSettings(method="etd", etd_error_control=True, reltol=1e-9, abstol=1e-11, log_substeps=4)
    stepper = Stepper(plant, settings)
    got = stepper.run(20.0, x0=x0)
    err = np.max(np.abs(got.signal("bus.rate")[:, 0] - ref.signal("bus.rate")[:, 0]))
    assert err < 1e-9, err
    assert stepper.rhs_calls < 2 * stepper.etd_stats["steps"], (stepper.rhs_calls, stepper.etd_stats)


def test_etd_control_keeps_its_history_across_a_longer_step(tmp_path):
    """A damped 3-Hz oscillator forced by 1 + t + t^2 / 2: ETD3 integrates a forcing quadratic in time
    exactly (the linear part is the Jacobian), so once the run start's ETD2RK restart has decayed
    (damping 0.7: by e^-13 a second) the steps are exact to round-off. The control's longer steps
    (each doubling takes every other step of the six-step history) keep that: measured 4e-17 off
    the reference after three doublings, where restarting the history at each leaves the ETD2RK
    restarts' 1e-6 (relative: 1e-4)."""
    w, damping = 2 * np.pi * 3.0, 0.7
    A = np.array([[0.0, 1.0], [-(w**2), -2 * damping * w]])
    h, x0 = 0.1, np.array([0.01, 0.0])
    library = _etd_library(A, lambda t, x, zd: ca.vertcat(0, 1 + t + t**2 / 2), tmp_path)
    plan = ((8, 10), (4, 2), (2, 2), (1, 2))  # (steps per tick, ticks): three doublings of the step
    duration = h * sum(ticks for _, ticks in plan)
    ref = solve_ivp(
        lambda t, x: A @ x + [0.0, 1 + t + t**2 / 2], (0, duration), x0, method="DOP853", rtol=1e-13, atol=1e-15
    ).y[:, -1]
    errors = {}
    for restart in (False, True):
        loop = exponential.TickLoop(library, (2, 0, 0, 0, 2), h)
        control = exponential.ErrorControl(1e3, 1e3, lambda t, x, zd: A, fewest=1, most=64)  # the steps as planned
        loop.set_step(A, np.zeros(0, dtype=bool), 1, 8, control=control)
        history, x, k = loop.new_history(), x0, 0
        for steps, ticks in plan:
            loop._use(steps)
            if restart:
                history[0] = 0
            x, *_ = loop.run(x, np.zeros(0), k, ticks, [], [], history)
            k += ticks
        errors[restart] = np.max(np.abs(x - ref))
    scale = np.max(np.abs(ref))
    assert errors[False] < 1e-13 * scale, errors  # round-off of some 100 steps
    assert errors[True] > 1e-6 * scale, errors


def test_etd_control_takes_a_tick_with_two_restarts_again_once(tmp_path):
    """Two restarts of the history in one tick: at its start (no forcing yet: the restart's estimate is zero,
    which lets the restarts take fewer substeps) and at a kink where the forcing 10 (t - t2)^2 starts (its
    ETD2RK error over 1e-6 with one substep, below with two). The tick is taken again once, with two substeps;
    the fewer substeps the first restart allows come from the next tick on, so that the first restart cannot
    halve them again inside the tick (it did: the tick was then taken again for ever). ETD3 integrates the
    quadratic exactly, so the error left is the restart's: within the tolerance (measured 5.7e-7)."""
    w, damping, c = 2 * np.pi, 0.7, 10.0
    A = np.array([[0.0, 1.0], [-(w**2), -2 * damping * w]])
    h, t2 = 0.01, 0.03  # eight steps a tick; the kink on the fourth step's start
    library = _etd_library(A, lambda t, x, zd: ca.vertcat(0, c * ca.fmax(t - t2, 0) ** 2), tmp_path)
    loop = exponential.TickLoop(library, (2, 0, 0, 0, 2), 8 * h)
    loop.set_step(A, np.zeros(0, dtype=bool), 1, 8, control=exponential.ErrorControl(1e-6, 1e-6, lambda *_: A, 8, 8))
    history = loop.new_history()
    x, *_ = loop.run(np.zeros(2), np.zeros(0), 0, 1, [], [], history, kinks=[t2])
    assert loop.stats["rejected"] == 1, loop.stats  # taken again once, by the loop itself
    assert history[2] == 1, history[:3]  # the restarts of the next tick take one substep again
    ref = solve_ivp(
        lambda t, y: A @ y + [0.0, c * max(t - t2, 0.0) ** 2],
        (0, 8 * h),
        [0.0, 0.0],
        "DOP853",
        rtol=1e-13,
        atol=1e-16,
        max_step=1e-3,
    ).y[:, -1]
    assert np.max(np.abs(x - ref)) < 1e-6, (x, ref)


def test_etd_control_does_not_depend_on_how_the_run_is_cut_into_calls(tmp_path):
    """Kinks at 3/8 of every tick and late in it (the second's restart waits for its estimate until the
    next tick), quadratic forcings after each, which ETD3 integrates exactly: only the restarts err, and
    their substeps grow from 1 to 8 and 16 and fall again. Twelve ticks in one call of the loop and in
    twelve calls of one tick take the same steps, the same ticks again and end in the same state (round-off
    alike: the same operations). Before the history kept the last restart's substeps (tick loop version 7),
    a restart pending at a call's end was estimated with the next call's count: 2 against 1 retaken ticks
    at 1e-6, 4 against 3 at 3e-7."""
    w, damping, c, T, n = 2 * np.pi, 0.7, 10.0, 0.08, 12
    A = np.array([[0.0, 1.0], [-(w**2), -2 * damping * w]])
    kinks = sorted(k * T + f for k in range(n) for f in (0.03, 0.06 + 0.002 * (k % 3)))

    def forcing(t, x, zd):
        return ca.vertcat(0, sum(c * (1 + 0.3 * (i % 4)) * ca.fmax(t - tk, 0) ** 2 for i, tk in enumerate(kinks)))

    library = _etd_library(A, forcing, tmp_path)
    for tol in (1e-6, 3e-7):
        runs = []
        for calls in ([n], [1] * n):
            loop = exponential.TickLoop(library, (2, 0, 0, 0, 2), T)
            control = exponential.ErrorControl(tol, tol, lambda *_: A, 8, 8)  # eight steps a tick: no halving
            loop.set_step(A, np.zeros(0, dtype=bool), 1, 8, control=control)
            history, x, k, logs = loop.new_history(), np.zeros(2), 0, []
            for ticks in calls:
                x, _, x_log, _ = loop.run(x, np.zeros(0), k, ticks, [], [], history, kinks=kinks)
                logs.append(x_log.copy())
                k += ticks
            runs.append((np.vstack(logs), dict(loop.stats), history[:4].copy()))
        (one, one_stats, one_head), (cut, cut_stats, cut_head) = runs
        assert one_stats["rejected"] > 0 and one_head[3] > 1, (one_stats, one_head)  # the restarts took substeps
        assert cut_stats == one_stats, (tol, cut_stats, one_stats)
        np.testing.assert_array_equal(cut, one)
        np.testing.assert_array_equal(cut_head, one_head)
