"""Every break told to etd: the slope breaks of an analog delay's interpolated output (a delay after
every base tick, run.delay_kinks) split the steps as the pulses' edges do, several in one step at
each, and a wheel's and a thruster's saturation onsets are located and split at; against closed
forms, CVODES and the observed order of convergence."""

from __future__ import annotations

import tomllib
from dataclasses import replace
from types import SimpleNamespace

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from test_blocks import AMP, ANGLE, H, W, _craft
from test_etd_control import spy_on_located_switches
from test_etd_sensitivity import loop_against_the_default_run
from test_integrators import _etd_library, _forced, _modes

from csisynth.modelgen.description import spec
from csisynth.modelgen.description.spec import Block, Thruster, Wheel
from csisynth.runtime import exponential, run
from csisynth.runtime.run import IntegratorSettings, Stepper

# (2 + 85/256) base ticks: the kinks at 85/256 of every tick lie inside a step, on its 1/64 grid
# (exactly split), for every 4 .. 128 steps a tick (4: the default, at 21/64 of the second step)
DELAY = (2 + 85 / 256) * H  # 0.2985 s
# its kinks at 27/64 of every tick: with four steps a tick in the same step as DELAY's (at 21/64 and 44/64 of it)
SECOND_DELAY = (2 + 27 / 64) * H  # 0.31 s
LAG = 0.4  # s, the first-order lag's time constant
DURATION = 12.8  # s, 100 ticks
DAMPING = -200.0  # N m s/rad: the delayed roll-rate damper's gain (a sensor's transport lag in the loop)
CHAIN = [
    Block("late", "analog_delay", 0.0, ANGLE, (), {"delay": DELAY}),
    Block("lag", "lead_lag", 0.0, ("late.output",), (), {"gain": 1.0, "lead": 0.0, "lag": LAG}),
    # the same lag driven by the delayed swing plus the swing itself: a smooth forcing besides the kinks
    Block("mix", "gain", 0.0, ("late.output", "swing.angle"), (), {"gain": [[1.0, 1.0]]}),
    Block("lag_mix", "lead_lag", 0.0, ("mix.output",), (), {"gain": 1.0, "lead": 0.0, "lag": LAG}),
    # the lag driven by two delays whose kinks share a step
    Block("later", "analog_delay", 0.0, ANGLE, (), {"delay": SECOND_DELAY}),
    Block("both", "gain", 0.0, ("late.output", "later.output"), (), {"gain": [[1.0, 1.0]]}),
    Block("lag_both", "lead_lag", 0.0, ("both.output",), (), {"gain": 1.0, "lead": 0.0, "lag": LAG}),
]


OFF_GRID = 0.3003141  # s: its kinks at 0.3462 of every tick, moved to the nearest 1/64 of their step


def _damper(delay: float = DELAY, pitch: bool = False):
    """A roll-rate damper reading the rate through an analog delay of ``delay`` on the bus with the
    swinging arm; with ``pitch`` a second one on the pitch axis through SECOND_DELAY, whose kinks
    share a step with the first's."""
    blocks = [
        Block("sensor", "analog_delay", 0.0, ("bus.rate[0]",), (), {"delay": delay}),
        Block("damp", "gain", 0.0, ("sensor.output",), ("bus.torque[0]",), {"gain": DAMPING}),
    ]
    if pitch:
        blocks += [
            Block("pitch_sensor", "analog_delay", 0.0, ("bus.rate[1]",), (), {"delay": SECOND_DELAY}),
            Block("pitch_damp", "gain", 0.0, ("pitch_sensor.output",), ("bus.torque[1]",), {"gain": DAMPING}),
        ]
    return _craft("delayed_damper_pitch" if pitch else "delayed_damper", blocks)


X0 = {"bus.rate": [0.01, 0.0, 0.002]}
# _damper's roll loop on a rigid bus (no arm), as a user describes it
RIGID_DAMPER = f"""
[spacecraft]
name = "delayed_damper_rigid"
base_tick = {H}

[bus]
mass = 1000.0
center_of_mass = [0.0, 0.0, 0.0]
inertia = [[400.0, 0.0, 0.0], [0.0, 500.0, 0.0], [0.0, 0.0, 600.0]]

[[block]]
name = "sensor"
kind = "analog_delay"
period = 0.0
inputs = ["bus.rate[0]"]
delay = {DELAY}

[[block]]
name = "damp"
kind = "gain"
period = 0.0
inputs = ["sensor.output"]
drives = ["bus.torque[0]"]
gain = {DAMPING}
"""


@pytest.fixture(scope="module")
def chain(compile_plant):
    return compile_plant(_craft("delayed_lag", CHAIN))


def _blind(monkeypatch):
    """etd as before the delays' kinks were told: none."""
    monkeypatch.setattr(run, "delay_kinks", lambda *args: np.zeros(0))


def _lag_closed_form(duration: float, delays=(DELAY,), smooth: bool = False) -> float:
    """The lead_lag state s at ``duration`` (s' = -s / LAG + v, its output s / LAG): v the sum over
    ``delays`` of the delayed swing AMP sin(W t) as the block forms it, linear between the samples at
    the ticks (zero before t = 0) read at t - delay, plus, if ``smooth``, AMP sin(W t). On each piece
    between a tick and a kink v is a + b t (+ AMP sin(W t)): s from one matrix exponential of the
    system with [1, t, sin, cos]."""
    n = round(duration / H)
    ticks = np.arange(-3, n + 2) * H
    samples = np.where(ticks >= 0, AMP * np.sin(W * ticks), 0.0)
    delayed = lambda t: sum(np.interp(t - d, ticks, samples) for d in delays)  # noqa: E731
    breaks = np.unique(np.r_[np.arange(n + 1) * H, *(np.arange(-2, n + 2) * H + d for d in delays)])
    breaks = breaks[(breaks >= 0) & (breaks <= duration)]
    s = 0.0
    for t0, t1 in zip(breaks[:-1], breaks[1:]):
        d = t1 - t0
        M = np.zeros((5, 5))
        M[0, :4] = -1 / LAG, delayed(t0), (delayed(t1) - delayed(t0)) / d, AMP if smooth else 0.0
        M[2, 1], M[3, 4], M[4, 3] = 1.0, W, -W
        s = (scipy.linalg.expm(M * d) @ [s, 1.0, 0.0, np.sin(W * t0), np.cos(W * t0)])[0]
    return s


def test_delay_kinks_fall_a_delay_after_every_tick(chain):
    """A delayed output is linear between the instants where t - delay is a tick: there it kinks,
    inside every tick (at 85/256 and 27/64 of it for the two delays); a delay whose output the ode
    does not read puts none. Its held samples are those an update shifts without breaking the output."""
    held = np.ones(chain.discrete.size, dtype=bool)
    ticks = np.arange(0, 20) * H

    def within(t):
        return np.sort(t[(t >= 1.0) & (t < 2.0)])

    both = within(np.r_[ticks + DELAY, ticks + SECOND_DELAY])
    np.testing.assert_allclose(run.delay_kinks(chain, held, 1.0, 2.0), both, rtol=0, atol=1e-15)
    held[chain.discrete.index("late.held")] = False
    np.testing.assert_allclose(run.delay_kinks(chain, held, 1.0, 2.0), within(ticks + SECOND_DELAY), rtol=0, atol=1e-15)
    # the samples an update shifts, whose change restarts no history: the two delays' held samples alone
    samples = np.zeros(chain.discrete.size, dtype=bool)
    samples[chain.discrete.index("late.held")] = samples[chain.discrete.index("later.held")] = True
    np.testing.assert_array_equal(run.delay_samples(chain), samples)


def test_etd_integrates_a_delayed_sine_through_a_lag_as_its_closed_form(chain, monkeypatch):
    """A delayed sine through a first-order lag: the delayed output is linear in t between its kinks,
    so the default (auto: etd, no fallback) integrates the lag exactly once told of them, every piece's
    forcing linear (measured 1.4e-17 and 2.8e-17 off the closed form, of states of 0.08 and 0.15), also where
    two delays' kinks share every fourth step (lag_both; split at the first alone, 1.5e-5 off); with the
    smooth sine added, its error control holds reltol 1e-9 (measured 1.0e-9 off at the end, of 0.17).
    CVODES at 1e-12 agrees with the closed form to its own error (measured 1.9e-12). Told nothing,
    the multistep chords through the kinks leave the lag 1.5e-5 off."""
    plant = chain
    lag, lag_mix, lag_both = (plant.states.index(f"{b}.state").start for b in ("lag", "lag_mix", "lag_both"))
    exact = _lag_closed_form(DURATION)
    exact_mix = _lag_closed_form(DURATION, smooth=True)
    exact_both = _lag_closed_form(DURATION, (DELAY, SECOND_DELAY))
    cvodes = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-12, abstol=1e-14)).run(DURATION).x_final
    np.testing.assert_allclose(cvodes[[lag, lag_mix, lag_both]], [exact, exact_mix, exact_both], rtol=0, atol=1e-10)
    stepper = Stepper(plant)
    assert stepper.settings.method == "etd" and stepper.note is None
    got = stepper.run(DURATION).x_final
    # round-off of 400 steps' products on states of 0.1
    np.testing.assert_allclose(got[[lag, lag_both]], [exact, exact_both], rtol=0, atol=1e-13)
    controlled = IntegratorSettings(method="etd", etd_error_control=True, reltol=1e-9, abstol=1e-11)
    got_mix = Stepper(plant, controlled).run(DURATION).x_final[lag_mix]
    # a local tolerance of 1.7e-10 (reltol of the state) a step: the global error some tens of it at most
    assert abs(got_mix - exact_mix) < 5e-9, got_mix - exact_mix
    monkeypatch.setattr(exponential, "MOST_SPLITS", 1)
    first = Stepper(plant).run(DURATION).x_final[lag_both]
    assert abs(first - exact_both) > 1e-6, first - exact_both
    monkeypatch.undo()
    _blind(monkeypatch)
    blind = Stepper(plant).run(DURATION).x_final[lag]
    assert abs(blind - exact) > 1e-6, blind - exact


def test_etd_splits_a_step_at_each_of_several_kinks_in_it(tmp_path):
    """A forcing linear in t whose slope breaks three times inside one step (at 3/8, 11/16 and 29/32 of
    it): integrated exactly when the kinks are told (every piece linear in t, each an ETD2RK step), and
    the plan entry packs them in order; split at the first alone, as before several kinks in a step
    were packed, the rest of the step's chord misses the others."""
    A = _modes(12.0, 0.3)
    c = [np.array([0.0, 40.0, 0.0, 5.0]), np.array([0.0, -25.0, 0.0, 8.0]), np.array([0.0, 10.0, 0.0, -20.0])]
    h, n = 0.032, 60
    kinks = [(20 + f) * h for f in (3 / 8, 11 / 16, 29 / 32)]
    x0 = np.array([1e-3, 0.0, 0.0, 0.02])

    def g(t, x, zd):
        return sum(ca.DM(ck) * ca.fmax(t - tk, 0) for ck, tk in zip(c, kinks))

    plan = exponential.kink_plan(kinks, 0.0, h, n)
    assert exponential.split_pieces(plan[20]).tolist() == [24, 20, 14, 6]
    library = _etd_library(A, g, tmp_path)  # one for both runs (each compile takes seconds)

    def solve(told):  # n steps of h (one per tick) in the compiled tick loop, told the kinks ``told``
        loop = exponential.TickLoop(library, (4, 0, 0, 0, 4), h)
        loop.set_step(A, np.zeros(0, dtype=bool), 1, 1)
        x_end, _, x_log, _ = loop.run(x0, [], 0, n, [], [], loop.new_history(), told)
        return np.vstack([x_log, x_end])

    told, first = solve(kinks), solve(kinks[:1])

    def exact_at(t):  # piece by piece: the forcing level + slope (t - t_from) from the last kink passed
        x, level, slope, t_from = x0, np.zeros(4), np.zeros(4), 0.0
        for ck, tk in zip(c, kinks):
            if tk >= t:
                break
            x = _forced(A, x, tk - t_from, constant=level, slope=slope)
            level, slope, t_from = level + slope * (tk - t_from), slope + ck, tk
        return _forced(A, x, t - t_from, constant=level, slope=slope)

    exact = [exact_at(k * h) for k in range(n + 1)]
    exact = np.array(exact)
    scale = np.max(np.abs(exact))
    np.testing.assert_allclose(told, exact, rtol=0, atol=1e-10 * scale)  # round-off of the O(1) products
    assert np.max(np.abs(first - exact)) > 1e-6 * scale


def test_etd_matches_cvodes_through_a_delayed_rate_damper(compile_plant, monkeypatch, tmp_path):
    """A roll-rate damper that reads the rate through a transport lag (analog delay in the loop; the
    model described as a user's TOML file): on a rigid bus its torque is linear in t between the
    kinks, so etd's default steps, split there, follow CVODES at reltol 1e-14 to below CVODES's own
    error (measured 1.1e-13 rad/s of a rate of 0.01; CVODES at 1e-12 against 1e-14: 4.6e-12); told
    nothing, 1.1e-6 off."""
    plant = compile_plant(spec.parse(tomllib.loads(RIGID_DAMPER), source="damper.toml", base=tmp_path))
    assert plant.blocks[0].delay == DELAY  # recorded in the manifest, read back
    x0 = plant.states.vector(X0)
    ref = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-14, abstol=1e-16)).run(DURATION, x0=x0)
    rate = ref.signal("bus.rate")[:, 0]
    assert rate[-1] < 1e-3 * rate[0]  # the delayed damping acts
    stepper = Stepper(plant)
    assert stepper.settings.method == "etd"
    err = np.max(np.abs(stepper.run(DURATION, x0=x0).signal("bus.rate")[:, 0] - rate))
    assert err < 5e-11, err  # CVODES at 1e-14 errs by some 1e-12 (its 1e-13 run is 7e-13 from it)
    _blind(monkeypatch)
    blind = np.max(np.abs(Stepper(plant).run(DURATION, x0=x0).signal("bus.rate")[:, 0] - rate))
    assert blind > 1e-8, blind


def _errors(plant, x0, rate, steps):
    """The largest roll-rate error (rad/s) against ``rate`` of fixed-step etd runs of each of ``steps``
    steps a tick."""
    errors = []
    for s in steps:
        run_s = Stepper(plant, IntegratorSettings(method="etd", etd_steps_per_substep=s)).run(DURATION, x0=x0)
        errors.append(np.max(np.abs(run_s.signal("bus.rate")[:, 0] - rate)))
    return np.array(errors)


@pytest.mark.parametrize("delay", [DELAY, OFF_GRID])
def test_etd_is_third_order_with_an_analog_delay(compile_plant, monkeypatch, delay):
    """The delayed damper with the arm swinging (a smooth forcing of the bus besides the damper's
    kinks): with the steps split at the kinks, halving the step divides the error by eight (measured
    7.97 from the default 4 steps a tick to 8, then 7.98, 7.86, 8.28, 7.64 for 8 .. 128, the error
    6.6e-7 .. 2.1e-11 rad/s against CVODES at 1e-14, 7e-13 from CVODES at 1e-13); the chords through
    the kinks are second order, erratically as the kinks move within the steps (measured ratios 4.96,
    2.89, 12.9, 1.01 for 8 .. 128: a fitted order of 2.03, and 77 times the split steps' error at 128).
    Off the 1/64 grid (OFF_GRID) the kinks' placement leaves a second-order rest, below the third-order
    error down to 2-ms steps (measured ratios 8.38, 7.81, 8.85, 7.76 for 4 .. 64, then 5.71 to 128; told
    nothing 0.61, 3.54, 11.0, 2.78, order 1.74, 37 times the split steps' error at 128). An update
    restarts no history for the delay's new samples (run.delay_samples; restarted, the ratio from 4 to
    8 steps a tick was 2.8 and the error at 8 twice as large)."""
    plant = compile_plant(_damper(delay))
    x0 = plant.states.vector(X0)
    rate = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-14, abstol=1e-16)).run(DURATION, x0=x0)
    rate = rate.signal("bus.rate")[:, 0]
    steps = np.array([4, 8, 16, 32, 64, 128])
    split = _errors(plant, x0, rate, steps)
    ratios = split[:-2] / split[1:-1]  # 4 .. 64: at 128 the off-grid placement's rest shows
    assert np.all((ratios > 6.5) & (ratios < 9.5)), (split, ratios)
    _blind(monkeypatch)
    steps, blind = steps[1:], _errors(plant, x0, rate, steps[1:])
    order = -np.polyfit(np.log2(steps), np.log2(blind), 1)[0]
    assert order < 2.5 and blind[-1] > 10 * split[-1], (blind, order)


def test_etd_derivatives_through_a_delayed_damper_take_the_splits(compile_plant):
    """The sensitivity loop (auto: etd's fixed steps differentiated) splits at the delays' kinks as the
    default run does, two in one step included (the roll and pitch dampers): its value column is that
    run to round-off (measured 6.9e-16 of the rate; 4e-6 with the sensitivity loop's steps split at
    the first kink of a step alone), and its derivatives along the damper's gain and the bus inertia
    equal central differences of that run (measured 4.6e-9 and 6.7e-9 of the largest; steps of 1e-4 of
    the parameters)."""
    plant = compile_plant(_damper(pitch=True))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.005, 0.002]})
    loop_against_the_default_run(plant, x0, 4.0, ["damp.gain", "bus.inertia_xx"])


def test_auto_falls_back_where_the_manifest_lacks_a_delay_and_says_why():
    """A manifest of an older csisynth records no delay (its kinks unknown): auto takes CVODES Adams and
    says so in one line naming the block (with the delay recorded, etd: the closed-form test above)."""
    plant = SimpleNamespace(blocks=[SimpleNamespace(name="late", kind="analog_delay", delay=0.0)], library=None)
    settings, why = IntegratorSettings().resolve(plant)
    assert settings.method == "adams"
    assert "analog delay block late" in why and "regenerate" in why and "\n" not in why


def test_etd_splits_at_a_wheels_and_a_thrusters_saturation_onset(compile_plant, monkeypatch):
    """A reaction wheel (roll) and a thruster (pitch, at 1 m from the centre) damping the bus rates
    against constant disturbance torques larger than they can take (1 N m against 0.5 N m; 1.5 N m
    against 1 N): their commands, continuous in the rates, saturate after 2.77 s and 1.37 s (the
    ode's min and max, state_switches). etd locates both onsets between two output samples, where
    CVODES at 1e-13 crosses the limits (measured within 1.1e-5 s), and splits its steps there: the roll
    and pitch rates 5.1e-10 and 1.4e-8 rad/s off CVODES's (of 0.0095 and 0.0065), against 7.6e-8 and
    3.5e-7 with the chords through the onsets."""
    blocks = [
        Block("wheel_damp", "gain", 0.0, ("bus.rate[0]",), ("rw.torque",), {"gain": 100.0}),
        Block("jet_damp", "gain", 0.0, ("bus.rate[1]",), ("jet.thrust",), {"gain": 400.0}),
    ]
    craft = replace(
        _craft("saturating_actuators", blocks, with_arm=False),
        wheels=(Wheel("rw", (1.0, 0.0, 0.0), 0.08, max_torque=0.5),),
        thrusters=(Thruster("jet", "bus", "top", (-1.0, 0.0, 0.0), max_force=1.0),),
    )
    plant = compile_plant(craft)
    u = plant.inputs.vector({"bus.torque": [1.0, 1.5, 0.0]})
    duration, m = 6.4, 4
    ref = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-13, abstol=1e-15, log_substeps=m))
    ref = ref.run(duration, u=u)
    rates = ref.signal("bus.rate")[:, :2]
    onsets = []
    for rate, limit in ((rates[:, 0], 0.5 / 100.0), (rates[:, 1], 1.0 / 400.0)):
        r = int(np.flatnonzero(rate > limit)[0])
        onsets.append(np.interp(limit, rate[r - 1 : r + 1], ref.time[r - 1 : r + 1]))
    found = spy_on_located_switches(monkeypatch)
    stepper = Stepper(plant, IntegratorSettings(log_substeps=m))
    assert stepper.settings.method == "etd"
    split = np.max(np.abs(stepper.run(duration, u=u).signal("bus.rate")[:, :2] - rates), axis=0)
    located = sorted(t for t in found if t is not None)
    # found on the samples of the chunk's first pass, whose rates are some 1e-7 rad/s off, moving at
    # 1e-3 rad/s^2: some 1e-4 s at most from CVODES's crossing
    np.testing.assert_allclose(located, sorted(onsets), rtol=0, atol=1e-4)
    monkeypatch.setattr(Stepper, "_locate_switches", lambda *args: None)
    chords = np.max(
        np.abs(Stepper(plant, IntegratorSettings(log_substeps=m)).run(duration, u=u).signal("bus.rate")[:, :2] - rates),
        axis=0,
    )
    assert np.all(split < 5e-8) and np.all(chords > 10 * split), (split, chords)
