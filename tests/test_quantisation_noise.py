"""Quantisation noise in the frequency-domain environment (`csisynth.analysis.environment`): a quantiser's
rounding as white noise of variance q²/12 at its output, against the closed form of a known transfer
function and against the time-domain simulation of the compiled plant."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import integrate

from csisynth.analysis import environment as env
from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import jitter, linear
from csisynth.api import models
from csisynth.modelgen.description.spec import Block, Drive, Driver, Joint, RigidBody, Spacecraft
from csisynth.runtime.scenario import Scenario

H = 0.128  # s, the base tick and every block's period
J_BUS, J_DISC = 100.0, 10.0  # kg m², both isotropic (the disc's angle leaves the inertia unchanged)
SCAN = Driver("sine", amplitude=0.5, frequency=0.0837)  # rad, Hz: incommensurate with the tick
KP, KD = 100.0, 140.0  # N m/rad, N m s/rad: the roll loop crosses over near 1 rad/s, damping ratio 0.7
Q_LOOP = 1e-5  # rad: the roll sensor's step; the scan moves the roll angle by ~1e-2 rad, 1000 steps
Q_ADC, POLE = 2e-3, 0.8  # the open-loop converter's step (rad) and its filter's pole
WEIGHTS = (jitter.Weight("ape"), jitter.Weight("rpe", window=2.0))


def _craft() -> Spacecraft:
    """A bus rolled by a disc scanning about x (a kinematic sine), its roll held by a PD loop on a quantised
    roll angle; apart from the loop a converter quantises the pitch angle into a first-order filter
    s+ = POLE s + (1 - POLE) u, whose output is its state s."""
    eye = lambda j: ((j, 0.0, 0.0), (0.0, j, 0.0), (0.0, 0.0, j))  # noqa: E731
    bus = RigidBody("bus", 100.0, (0.0, 0.0, 0.0), eye(J_BUS), {"hub": (0.0, 0.0, 0.0)})
    disc = RigidBody("disc", 5.0, (0.0, 0.0, 0.0), eye(J_DISC))
    joint = Joint("spin", "bus", "hub", "disc", "revolute", axes=((1.0, 0.0, 0.0),), drives=(Drive("kinematic", SCAN),))
    blocks = (
        Block("roll_sensor", "quantiser", H, ("bus.attitude[0]",), (), {"step": Q_LOOP}),
        Block("pd", "gain", H, ("roll_sensor.output", "bus.rate[0]"), ("bus.torque[0]",), {"gain": [[-KP, -KD]]}),
        Block("adc", "quantiser", H, ("bus.attitude[1]",), (), {"step": Q_ADC}),
        Block("filter", "state_space", H, ("adc.output",), (), {"a": [[POLE]], "b": [[1 - POLE]], "c": [[1.0]]}),
    )
    return Spacecraft("quantised_roll", bus, rigid_bodies=(disc,), joints=(joint,), blocks=blocks)


@pytest.fixture(scope="module")
def plant(compile_plant):
    return compile_plant(_craft())


def _source(plant, block: str) -> env.QuantisationNoise:
    op = linear.OperatingPoint.nominal(plant)
    return next(s for s in env.quantisation_noise(plant, op) if s.input == f"{block}.quantisation[0]")


def test_the_noise_through_a_known_transfer_function_is_its_closed_form(plant):
    """The converter's noise n (variance q²/12, white at the tick) at its own output (H = 1) and through the
    filter y_k = s_k, s_(k+1) = a s_k + (1 - a) n_k (H(z) = (1 - a)/(z - a)): the RMS q/√12 and
    q/√12 (1 - a)/√(1 - a²) (the discrete H2 norm). The quadrature's hat weights (linear interpolation of
    |H|²) on the log grid of 50 points a decade (4.7 % steps) are off by ~(0.047)²/12 = 2e-4 relative of a
    smooth |H|² (here 1.5e-4); 5e-4 allowed. H = 1 to 1e-6: the density at ω = 0 carries no weight, its
    hat (to 1e-3 of the slowest mode, the grid's first point) is left out."""
    op = linear.OperatingPoint.nominal(plant)
    noise = env.Environment(quantisation=(_source(plant, "adc"),))
    ape = jitter.Weight("ape")
    sigma = Q_ADC / math.sqrt(12)
    assert ft.sampled_jitter(plant, op, "adc.output", noise, ape).value == pytest.approx(sigma, rel=1e-6)
    want = sigma * (1 - POLE) / math.sqrt(1 - POLE**2)
    assert ft.sampled_jitter(plant, op, "filter.output", noise, ape).value == pytest.approx(want, rel=5e-4)
    # none of it reaches the roll loop, nor the roll sensor's noise the filter
    assert ft.sampled_jitter(plant, op, "bus.attitude[0]", noise, ape).value == pytest.approx(0.0, abs=1e-12)
    roll = env.Environment(quantisation=(_source(plant, "roll_sensor"),))
    assert ft.sampled_jitter(plant, op, "filter.output", roll, ape).value == pytest.approx(0.0, abs=1e-12)


def test_the_gradient_of_the_noise_is_central_differences(plant):
    """d σ / dp of the noise RMS along the filter's pole (through the update's response, dF), the
    converter's step (its variance, 2/q of it) and the roll loop's gains (through the loop), against
    central differences of σ on the grid frozen at the point (the gradient is exact for it): 1e-6."""
    op = linear.OperatingPoint.nominal(plant)
    noise = env.Environment(quantisation=(_source(plant, "adc"), _source(plant, "roll_sensor")))
    weight = jitter.Weight("rpe", window=2.0)
    labels = [lab for lab in plant.parameters.scalar_labels() if lab.startswith(("filter.a", "adc.step", "pd.gain"))]
    assert len(labels) == 4
    for output in ("filter.output", "bus.attitude[0]"):
        got = ft.sampled_jitter(plant, op, output, noise, weight, labels)
        frozen = np.linalg.eigvals(linear.tick_maps(plant, op).transition(0))
        for lab, d in zip(labels, got.derivative):
            k = plant.parameters.scalar_index(lab)
            step = 1e-5 * abs(op.p[k])
            values = []
            for sign in (1, -1):
                p = op.p.copy()
                p[k] += sign * step
                moved = replace(op, p=p)
                values.append(ft.sampled_jitter(plant, moved, output, noise, weight, grid_modes=frozen).value)
            assert d == pytest.approx(
                (values[0] - values[1]) / (2 * step), rel=1e-6, abs=1e-9 * got.value / abs(op.p[k])
            )


def test_the_loop_s_quantisation_noise_is_the_time_domain_s(plant):
    """The roll loop's response to its sensor's quantisation: the frequency domain (white noise q²/12 at
    the sensor's output) against the time domain, the difference of the roll angle simulated with the
    sensor's step q and with a step 1e6 times finer (the plant is linear in roll, the disc isotropic: the
    difference is the loop's response to the rounding error alone), over 2000 s (15 600 ticks) after the
    scan's start-up. The rounding error itself is checked to be q²/12 (the scan sweeps ~1000 steps).

    Statistical tolerance: the record's mean square estimates the variance with a relative standard
    error sqrt(2 Σ_k ρ_k² / N) (ρ_k the record's autocorrelation, N its samples; ~2 % here for the
    RMS); allowed 4 of them plus 2 % for the white-noise model (the error is a deterministic function
    of the swept angle, white and uniform only to that accuracy)."""
    op = linear.OperatingPoint.nominal(plant)
    noise = env.Environment(quantisation=(_source(plant, "roll_sensor"),))
    ape, rpe = (ft.sampled_jitter(plant, op, "bus.attitude[0]", noise, w).value for w in WEIGHTS)
    runs = {}
    for step in (Q_LOOP, Q_LOOP * 1e-6):
        scenario = Scenario("scan", duration=2100.0).with_overrides([f"roll_sensor.step={step!r}"])
        run = models.simulate(plant, scenario)
        labels = plant.outputs.scalar_labels()
        keep = run.time >= 100.0
        t = run.time[keep]
        runs[step] = (run.y[keep, labels.index("bus.attitude[0]")], run.y[keep, labels.index("roll_sensor.output")])
    roll, sensed = runs[Q_LOOP]
    assert np.std(sensed - roll) == pytest.approx(Q_LOOP / math.sqrt(12), rel=0.03)
    error = roll - runs[Q_LOOP * 1e-6][0]
    n = error.size
    centred = error - error.mean()
    rho = np.correlate(centred[:4000], centred, "valid")[:400] / np.dot(centred, centred)
    stderr = math.sqrt(2 * (1 + 2 * np.sum(rho[1:] ** 2)) / n) / 2  # of the RMS (half that of the variance)
    # 6.25e-7 against 6.32e-7 rad, the RPE (2 s) 2.72e-7 against 2.75e-7, the standard error 0.7 %
    assert math.sqrt(np.mean(error**2)) == pytest.approx(ape, rel=4 * stderr + 0.02)
    assert jitter.report(t, error, 2.0).rpe_rms == pytest.approx(rpe, rel=4 * stderr + 0.02)


def test_uars_fine_sun_sensor_is_the_one_quantisation_source(uars_plant):
    """UARS has one sampled quantiser, HALOE's fine sun sensor (16 arcsec, 7.757e-5 rad, at 0.128 s): its
    source has the variance q²/12 = 5.014e-10 rad² and the one-sided density 2T q²/12 up to 3.906 Hz, whose
    integral is q²/12; a step set on the operating point is the one its variance takes."""
    op = linear.OperatingPoint.nominal(uars_plant)
    (source,) = env.quantisation_noise(uars_plant, op)
    assert (source.input, source.step, source.period) == (
        "haloe_fine_sensor.quantisation[0]",
        "haloe_fine_sensor.step",
        H,
    )
    assert source.variance == pytest.approx(7.757e-5**2 / 12, rel=1e-12)
    f = np.linspace(0.0, 1 / (2 * H), 101)
    assert integrate.trapezoid(source(f), f) == pytest.approx(source.variance, rel=1e-12)
    assert source(np.array([1 / (2 * H) * 1.01]))[0] == 0.0
    p = op.p.copy()
    p[uars_plant.parameters.scalar_index("haloe_fine_sensor.step")] = 1e-4
    channels = env.noise_channels(uars_plant, replace(op, p=p), (source,))
    assert channels.sources[0].variance == pytest.approx(1e-8 / 12, rel=1e-12)
    # a state-space model has no blocks for it to enter at: refused, not left out
    sys = linear.sampled_closed_loop(uars_plant, op, ["bus.torque[0]"], ["bus.attitude[0]"])
    with pytest.raises(env.SpectrumError, match="sampled loop"):
        env.environment_jitter(sys, "bus.attitude[0]", env.Environment(quantisation=(source,)), jitter.Weight("ape"))
