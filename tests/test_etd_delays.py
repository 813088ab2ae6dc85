"""etd with an analog delay block: the slope breaks of its interpolated output (a delay after every
base tick, run.delay_kinks) split the steps as the pulses' edges do, against a closed form, CVODES
and the observed order of convergence."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import scipy.linalg
from test_blocks import AMP, ANGLE, H, W, _craft

from csisynth.analysis import trajectory_sensitivity as sens
from csisynth.modelgen.description.spec import Block
from csisynth.runtime import run
from csisynth.runtime.run import IntegratorSettings, Stepper

# (2 + 85/256) base ticks: the kinks at 85/256 of every tick lie inside a step, on its 1/64 grid
# (exactly split), for every 4 .. 128 steps a tick (4: the default, at 21/64 of the second step)
DELAY = (2 + 85 / 256) * H  # 0.2985 s
LAG = 0.4  # s, the first-order lag's time constant
DURATION = 12.8  # s, 100 ticks
DAMPING = -200.0  # N m s/rad: the delayed roll-rate damper's gain (a sensor's transport lag in the loop)
CHAIN = [
    Block("late", "analog_delay", 0.0, ANGLE, (), {"delay": DELAY}),
    Block("lag", "lead_lag", 0.0, ("late.output",), (), {"gain": 1.0, "lead": 0.0, "lag": LAG}),
    # the same lag driven by the delayed swing plus the swing itself: a smooth forcing besides the kinks
    Block("mix", "gain", 0.0, ("late.output", "swing.angle"), (), {"gain": [[1.0, 1.0]]}),
    Block("lag_mix", "lead_lag", 0.0, ("mix.output",), (), {"gain": 1.0, "lead": 0.0, "lag": LAG}),
]


OFF_GRID = 0.3003141  # s: its kinks at 0.3462 of every tick, moved to the nearest 1/64 of their step


def _damper(with_arm: bool, delay: float = DELAY):
    return _craft(
        "delayed_damper" if with_arm else "delayed_damper_rigid",
        [
            Block("sensor", "analog_delay", 0.0, ("bus.rate[0]",), (), {"delay": delay}),
            Block("damp", "gain", 0.0, ("sensor.output",), ("bus.torque[0]",), {"gain": DAMPING}),
        ],
        with_arm=with_arm,
    )


X0 = {"bus.rate": [0.01, 0.0, 0.002]}


@pytest.fixture(scope="module")
def chain(compile_plant):
    return compile_plant(_craft("delayed_lag", CHAIN))


def _blind(monkeypatch):
    """etd as before the delays' kinks were told: none."""
    monkeypatch.setattr(run, "delay_kinks", lambda *args: np.zeros(0))


def _lag_closed_form(duration: float, smooth: bool) -> float:
    """The lead_lag state s at ``duration`` (s' = -s / LAG + v, its output s / LAG): v the delayed swing
    AMP sin(W t) as the block forms it, linear between the samples at the ticks (zero before t = 0) read
    at t - DELAY, plus, if ``smooth``, AMP sin(W t). On each piece between a tick and a kink v is
    a + b t (+ AMP sin(W t)): s from one matrix exponential of the system with [1, t, sin, cos]."""
    n = round(duration / H)
    ticks = np.arange(-3, n + 2) * H
    samples = np.where(ticks >= 0, AMP * np.sin(W * ticks), 0.0)
    delayed = lambda t: np.interp(t - DELAY, ticks, samples)  # noqa: E731
    breaks = np.unique(np.r_[np.arange(n + 1) * H, np.arange(-2, n + 2) * H + DELAY])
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
    """The delayed output is linear between the instants where t - DELAY is a tick: there it kinks,
    inside every tick at 85/256 of it; a delay whose output the ode does not read puts none."""
    held = np.ones(chain.discrete.size, dtype=bool)
    kinks = run.delay_kinks(chain, held, 1.0, 2.0)
    expected = np.arange(0, 20) * H + DELAY
    np.testing.assert_allclose(kinks, expected[(expected >= 1.0) & (expected < 2.0)], rtol=0, atol=1e-15)
    held[chain.discrete.index("late.held")] = False
    assert run.delay_kinks(chain, held, 1.0, 2.0).size == 0


def test_etd_integrates_a_delayed_sine_through_a_lag_as_its_closed_form(chain, monkeypatch):
    """A delayed sine through a first-order lag: the delayed output is linear in t between its kinks,
    so the default (auto: etd, no fallback) integrates the lag exactly once told of them, every piece's
    forcing linear (measured 1.4e-17 off the closed form, of a state of 0.076), and with the smooth sine
    added its error control holds reltol 1e-9 (measured 7.9e-10 off at the end, of 0.17); CVODES at 1e-12
    agrees with the closed form to its own error (measured 1.2e-12). Told nothing, the multistep chords
    through the kinks leave the lag 1.5e-5 off."""
    plant = chain
    lag, lag_mix = (plant.states.index(f"{b}.state").start for b in ("lag", "lag_mix"))
    exact, exact_mix = _lag_closed_form(DURATION, False), _lag_closed_form(DURATION, True)
    cvodes = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-12, abstol=1e-14)).run(DURATION)
    assert abs(cvodes.x_final[lag] - exact) < 1e-10 and abs(cvodes.x_final[lag_mix] - exact_mix) < 1e-10
    stepper = Stepper(plant)
    assert stepper.settings.method == "etd" and stepper.note is None
    got = stepper.run(DURATION).x_final[lag]
    assert abs(got - exact) < 1e-13, got - exact  # round-off of 400 steps' products on a state of 0.08
    controlled = IntegratorSettings(method="etd", etd_error_control=True, reltol=1e-9, abstol=1e-11)
    got_mix = Stepper(plant, controlled).run(DURATION).x_final[lag_mix]
    # a local tolerance of 1.7e-10 (reltol of the state) a step: the global error some tens of it at most
    assert abs(got_mix - exact_mix) < 5e-9, got_mix - exact_mix
    _blind(monkeypatch)
    blind = Stepper(plant).run(DURATION).x_final[lag]
    assert abs(blind - exact) > 1e-6, blind - exact


def test_etd_matches_cvodes_through_a_delayed_rate_damper(compile_plant, monkeypatch):
    """A roll-rate damper that reads the rate through a transport lag (analog delay in the loop): on a
    rigid bus its torque is linear in t between the kinks, so etd's default steps, split there, follow
    CVODES at reltol 1e-14 to below CVODES's own error (measured 1.1e-13 rad/s of a rate of 0.01; CVODES
    at 1e-12 against 1e-14: 4.6e-12); told nothing, 1.1e-6 off."""
    plant = compile_plant(_damper(with_arm=False))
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
    kinks): with the steps split at the kinks, halving the step divides the error by eight from 8
    steps a tick on (measured 8.02, 7.94, 8.15, 7.81 for 8 .. 128, the error 1.7e-7 .. 4.2e-11 rad/s
    against CVODES at 1e-14, 7e-13 from CVODES at 1e-13); the chords through the kinks are second order,
    erratically as the kinks move within the steps (measured ratios 4.98, 2.91, 12.9, 1.02 for 8 .. 128:
    a fitted order of 2.04, and 38 times the split steps' error at 128). Under 8 steps a tick (4, the
    default, 4.7e-7 off) most steps are the restarts' second-order ETD2RK and ETD2. Off the 1/64 grid
    (OFF_GRID) the kinks' placement leaves a second-order rest below the third-order error here
    (measured ratios 7.87, 8.47, 7.85, 7.93; told nothing 0.83, 3.58, 11.0, 2.76, order 1.83, 24 times the
    split steps' error at 128)."""
    plant = compile_plant(_damper(with_arm=True, delay=delay))
    x0 = plant.states.vector(X0)
    rate = Stepper(plant, IntegratorSettings(method="adams", reltol=1e-14, abstol=1e-16)).run(DURATION, x0=x0)
    rate = rate.signal("bus.rate")[:, 0]
    steps = np.array([8, 16, 32, 64, 128])
    split = _errors(plant, x0, rate, steps)
    ratios = split[:-1] / split[1:]
    assert np.all((ratios > 6.5) & (ratios < 9.5)), (split, ratios)
    _blind(monkeypatch)
    blind = _errors(plant, x0, rate, steps)
    order = -np.polyfit(np.log2(steps), np.log2(blind), 1)[0]
    assert order < 2.5 and blind[-1] > 10 * split[-1], (blind, order)


def test_etd_derivatives_through_a_delayed_damper_take_the_splits(compile_plant):
    """The sensitivity loop (auto: etd's fixed steps differentiated) splits at the delay's kinks as the
    default run does: its value column is that run to round-off (measured 4.8e-16 of the rate), and its
    derivatives along the damper's gain and the bus inertia equal central differences of that run
    (measured 4.6e-9 and 6.7e-9 of the largest; steps of 1e-4 of the parameters)."""
    plant = compile_plant(_damper(with_arm=True))
    x0 = plant.states.vector(X0)
    zd0, u, p = plant.discrete.nominal(), plant.inputs.nominal(), plant.parameters.nominal()
    stepper, duration, params = Stepper(plant), 4.0, ["damp.gain", "bus.inertia_xx"]
    row = sens.signal_row(plant, "bus.rate[0]", x0, zd0, u, p)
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


def test_auto_falls_back_where_the_manifest_lacks_a_delay_and_says_why():
    """A manifest of an older csisynth records no delay (its kinks unknown): auto takes CVODES Adams and
    says so in one line naming the block (with the delay recorded, etd: the closed-form test above)."""
    plant = SimpleNamespace(blocks=[SimpleNamespace(name="late", kind="analog_delay", delay=0.0)], library=None)
    settings, why = IntegratorSettings().resolve(plant)
    assert settings.method == "adams"
    assert "analog delay block late" in why and "regenerate" in why and "\n" not in why
