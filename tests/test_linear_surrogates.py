"""The linear surrogates of the quantiser and the rate-commanded stepper (`BlockKind.linear_update`,
`linear_output`): a fine-track loop (quantiser -> gain -> stepper -> dynamic drive) closed in the linear
analyses, its break against the same sampled loop built by hand from the drive's equations, the time
domain left exact (UARS's fine-track loop: `test_uars_tuning_study`)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np
import pytest

from csisynth.analysis import linear, margins
from csisynth.modelgen.description.spec import Block, Drive, Joint, RigidBody, Spacecraft

EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
H = 0.128  # s, the base tick and the blocks' period
J, GEAR, STIFFNESS, DAMPING = 20.0, 50.0, 3.0e5, 2.0e3  # the mirror about its axis (kg m²), its drive
# (122 rad/s, damping ratio 0.41: far above the loop's crossover, its peak below unit loop gain)
STEP_ANGLE, STEP_TIME, QUANTUM = 0.02, 0.01, 1e-4  # rad per pulse, s, rad
LOOP_RATE = 2.0  # 1/s: the fine-track loop's gain, step_angle x gain / gear
GAIN = -LOOP_RATE * GEAR / STEP_ANGLE  # pulses/s per rad of the sensed angle


def _fine_track_craft() -> Spacecraft:
    """A mirror on a one-axis dynamic drive of a bus 5e6 times its inertia (the base nearly fixed), its
    angle read by a quantiser, a gain and a rate-commanded stepper driving the motor; the angle named
    ``mirror.elevation`` too ([[output]])."""
    bus = RigidBody("bus", 1.0e6, (0.0, 0.0, 0.0), ((1e8, 0, 0), (0, 1e8, 0), (0, 0, 1e8)), {"mount": (0.0, 1.0, 0.0)})
    mirror = RigidBody("mirror", 10.0, (0.0, 0.0, 0.0), ((J, 0, 0), (0, 5.0, 0), (0, 0, J)))
    drive = Drive("dynamic", gear_ratio=GEAR, stiffness=STIFFNESS, damping=DAMPING)
    joint = Joint("elev", "bus", "mount", "mirror", "revolute", EYE, ((1.0, 0.0, 0.0),), (drive,))
    blocks = (
        Block("fine", "quantiser", H, ("elev.angle[0]",), (), {"step": QUANTUM}),
        Block("track", "gain", H, ("fine.output",), (), {"gain": GAIN}),
        Block(
            "motor",
            "stepper",
            H,
            ("track.output",),
            ("elev.axis0.motor_rate",),
            {"step_angle": STEP_ANGLE, "step_time": STEP_TIME},
        ),
    )
    aliases = (("mirror.elevation", "elev.angle[0]"),)
    return Spacecraft("fine_track", bus, rigid_bodies=(mirror,), joints=(joint,), blocks=blocks, aliases=aliases)


@pytest.fixture(scope="module")
def fine_track(compile_plant):
    return compile_plant(_fine_track_craft())


def _hand_break(z: np.ndarray) -> np.ndarray:
    """H(z) of the loop broken at the gain's output, built here from the drive's equations on a fixed base:
    s = [θ, ω, φ] (joint angle and rate, motor angle), J ω' = k (φ/N - θ) + c (r/N - ω), φ' = r, the motor
    rate r = step_angle (command + d) held over the tick (ZOH), the command G θ read at the tick (the
    quantiser as unit gain); H maps d to the command without d."""
    A = np.array([[0.0, 1.0, 0.0], [-STIFFNESS / J, -DAMPING / J, STIFFNESS / (J * GEAR)], [0.0, 0.0, 0.0]])
    b = np.array([[0.0], [DAMPING / (J * GEAR)], [1.0]])
    Ad, Bd = linear.zoh(A, b * STEP_ANGLE, H)
    c = GAIN * np.array([[1.0, 0.0, 0.0]])
    closed = Ad + Bd @ c
    return np.array([(c @ np.linalg.solve(zk * np.eye(3) - closed, Bd))[0, 0] for zk in z])


def test_the_fine_track_loop_through_the_surrogates_is_the_hand_built_sampled_loop(fine_track):
    plant = fine_track
    assert set(plant.surrogates) == {"fine", "motor"}
    op = linear.OperatingPoint.nominal(plant)
    maps = linear.tick_maps(plant, op)
    # the break at the gain's output: an actuator of the linear model (it drives the plant through the
    # stepper's mean rate, and reads it through the quantiser's unit gain)
    assert [b.label for b in margins.actuators(plant, maps)] == ["track.output"]
    brk = margins.lifted_break(maps, margins.breaks(plant, ["track.output"]))
    theta = np.linspace(0.01, math.pi - 0.01, 40)
    z = np.exp(1j * theta)
    got = np.array([(brk.C @ np.linalg.solve(zk * np.eye(brk.A.shape[0]) - brk.A, brk.B) + brk.D)[0, 0] for zk in z])
    # the bus is 5e6 times the mirror's inertia: its reaction moves the joint angle by ~2e-7 of it
    np.testing.assert_allclose(got, _hand_break(z), rtol=1e-5)
    # the closed form of the margins: an integrator loop K h/(z - 1) crossing over near K, phase margin
    # 90 deg less the hold's half tick (the drive lags by ~2 ζ K/ω_n = 0.8 deg there)
    loop = margins.margins(plant, op, ["track.output"]).loops[0]
    assert loop.phase_margin_frequency == pytest.approx(LOOP_RATE, rel=0.05)
    assert loop.phase_margin == pytest.approx(90 - math.degrees(loop.phase_margin_frequency * H / 2), abs=2.0)


def test_an_output_alias_is_the_row_it_names(fine_track):
    """The linear outputs graph has the outputs graph's rows, the aliases last (they were missing): the
    default linearisation has every output, and an alias's rows are those of the output it names."""
    plant = fine_track
    assert plant.linear_output_graph.size1_out(0) == plant.outputs.size
    op = linear.OperatingPoint.nominal(plant)
    assert linear.linearize(plant, op).noutputs == plant.outputs.size
    alias, named = (linear.linearize(plant, op, None, [label]) for label in ("mirror.elevation", "elev.angle[0]"))
    np.testing.assert_array_equal(alias.C, named.C)
    np.testing.assert_array_equal(alias.D, named.D)


def test_the_time_domain_keeps_the_exact_laws(fine_track):
    """Only the linear graphs carry the surrogates: the update the simulation runs quantises (zero
    derivative) and places pulses, the linear update reads the quantiser as unit gain."""
    plant = fine_track
    op = linear.OperatingPoint.nominal(plant, states={"elev.axis0.angle": 3.3e-4})
    fine = plant.discrete.scalar_index("fine.output")
    angle = plant.states.scalar_index("elev.axis0.angle")
    zd = plant.update(op.t, 0, op.x, op.zd, op.u, op.p)
    assert zd[fine] == pytest.approx(3 * QUANTUM)  # 3.3 quanta rounds to 3
    t, tick, x, z, u, p = linear.sx_args(plant, "t", "tick")
    exact = ca.Function("dx", [t, tick, x, z, u, p], [ca.jacobian(plant.graph("update")(t, tick, x, z, u, p), x)])
    assert np.all(np.array(exact(op.t, 0, op.x, op.zd, op.u, op.p))[fine] == 0)  # the rounding's derivative
    _, disc = linear._jacobian_fns(plant)
    Fx = np.array(disc(op.t, 0, op.x, op.zd, op.u, op.p)[0])
    assert Fx[fine, angle] == 1.0
