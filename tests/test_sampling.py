"""Sample-and-hold: discrete blocks at their instants, zero-order hold, exact delays."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from csisynth.modelgen.description.spec import Block, Drive, Driver, Joint, RigidBody, Spacecraft
from csisynth.runtime.run import MAX_CHUNK_SAMPLES, IntegratorSettings, Stepper

J_ROLL = 400.0  # kg m^2
KP, KD, PERIOD = 20.0, 150.0, 0.256  # N m/rad, N m s/rad, s


def _rigid_bus(blocks, joints=(), bodies=()) -> Spacecraft:
    bus = RigidBody(
        "bus", 1000.0, (0.0, 0.0, 0.0), ((J_ROLL, 0, 0), (0, 500.0, 0), (0, 0, 600.0)), {"top": (0, 0, 1.0)}
    )
    return Spacecraft("sampled", bus, rigid_bodies=tuple(bodies), joints=tuple(joints), blocks=tuple(blocks))


def test_discrete_pd_matches_exact_zoh_solution(compile_plant):
    pd = Block(
        "roll_pd", "gain", PERIOD, ("bus.attitude[0]", "bus.rate[0]"), ("bus.torque[0]",), {"gain": [[-KP, -KD]]}
    )
    plant = compile_plant(_rigid_bus([pd]))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    settings = IntegratorSettings(reltol=1e-12, abstol=1e-14)
    traj = Stepper(plant, settings).run(60.0, x0=x0)
    # exact: x = [roll, rate], xdot = A x + B torque, torque held over each period
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0 / J_ROLL]])
    big = scipy.linalg.expm(np.block([[A, B], [np.zeros((1, 3))]]) * PERIOD)
    Phi, Gam = big[:2, :2], big[:2, 2:]
    K = np.array([[KP, KD]])
    x = np.array([0.0, 0.01])
    ticks = round(PERIOD / plant.base_tick)
    roll, rate = traj.signal("bus.attitude[0]"), traj.signal("bus.rate[0]")
    for k in range(0, len(traj.time), ticks):
        # CVODES at reltol 1e-12: the sampled states agree to about 1e-12 of their size
        assert roll[k] == pytest.approx(x[0], abs=1e-9 * 0.01)
        assert rate[k] == pytest.approx(x[1], abs=1e-9 * 0.01)
        x = (Phi - Gam @ K) @ x
    assert abs(roll).max() > 1e-3  # the loop really moved the bus
    # switched off, the controller commands nothing: the bus keeps its initial rate
    p_off = plant.parameters.vector({"roll_pd.enabled": 0.0})
    off = Stepper(plant, settings).run(10.0, x0=x0, p=p_off)
    np.testing.assert_allclose(off.signal("bus.rate[0]"), 0.01, rtol=1e-12)


def test_multirate_blocks_fire_exactly_on_their_instants_without_drift(compile_plant):
    # counters: state [count, 1] -> [count + 1, 1] at each own instant; output = count before it
    count = {"a": [[1.0, 1.0], [0.0, 1.0]], "b": [[0.0], [0.0]], "c": [[1.0, 0.0]]}
    fast = Block("fast", "state_space", 0.128, ("bus.rate[0]",), (), count)
    slow = Block("slow", "state_space", 0.384, ("bus.rate[0]",), (), count)
    plant = compile_plant(_rigid_bus([fast, slow]))
    zd0 = plant.discrete.vector({"fast.state": [1.0, 1.0], "slow.state": [1.0, 1.0]})
    n = 10**5  # summing the tick instead would be 1.5e-8 s off at the end (12 800 s), and the counts off with it
    # the bus is at rest, so one RK4 step per tick is exact and the run stays cheap
    stepper = Stepper(plant, IntegratorSettings(method="rk4", rk_steps_per_tick=1, chunk_ticks=25_000))
    traj = stepper.run(n * plant.base_tick, zd0=zd0)
    assert len(traj.time) == n + 1  # every tick, then the final state
    assert traj.time[-2] == (n - 1) * plant.base_tick  # time from integer ticks, no accumulation
    fast_out, slow_out = traj.signal("fast.output"), traj.signal("slow.output")
    k = np.arange(n + 1)  # the last row too: with the update due at tick n, as a longer run's row
    np.testing.assert_array_equal(fast_out, k + 1)
    np.testing.assert_array_equal(slow_out, k // 3 + 1)
    z = traj.zd_final
    assert z[plant.discrete.index("fast.state[0]")] == n + 1
    assert z[plant.discrete.index("slow.state[0]")] == -(-n // 3) + 1


def test_fine_sampling_takes_shorter_chunks_with_every_sample(compile_plant):
    """log_substeps = 1024: a chunk of the default 500 ticks would be 512 000 samples, more than
    MAX_CHUNK_SAMPLES, so the loop takes 256 ticks a call; the samples run on across its calls."""
    count = {"a": [[1.0, 1.0], [0.0, 1.0]], "b": [[0.0], [0.0]], "c": [[1.0, 0.0]]}
    plant = compile_plant(_rigid_bus([Block("fast", "state_space", 0.128, ("bus.rate[0]",), (), count)]))
    settings = IntegratorSettings(method="rk4", log_substeps=1024)
    assert settings.chunk_ticks * 1024 > MAX_CHUNK_SAMPLES and settings.ticks_per_chunk == 256
    n = 600  # three calls: 256, 256, 88 ticks
    zd0 = plant.discrete.vector({"fast.state": [1.0, 1.0]})
    traj = Stepper(plant, settings).run(n * plant.base_tick, zd0=zd0)
    assert len(traj.time) == n * 1024 + 1
    np.testing.assert_array_equal(traj.time[::1024], np.arange(n + 1) * plant.base_tick)  # ticks, across the calls
    np.testing.assert_array_equal(traj.signal("fast.output")[::1024], np.arange(n + 1) + 1)


def test_digital_delay_is_an_exact_shift(compile_plant):
    arm = RigidBody("arm", 5.0, (0.2, 0, 0), ((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1)))
    swing = Joint(
        "swing",
        "bus",
        "top",
        "arm",
        "revolute",
        axes=((0.0, 0.0, 1.0),),
        drives=(Drive("kinematic", Driver("sine", amplitude=0.3, frequency=0.3)),),
    )
    delay = Block("late", "digital_delay", 0.256, ("swing.angle",), (), {"samples": 3})
    plant = compile_plant(_rigid_bus([delay], joints=[swing], bodies=[arm]))
    traj = Stepper(plant, IntegratorSettings()).run(30.0)
    angle, late = traj.signal("swing.angle")[:-1], traj.signal("late.output")[:-1]  # ticks only
    ticks = 2
    samples = angle[::ticks]  # the values the block read at its instants
    held = late[::ticks]
    np.testing.assert_array_equal(held[3:], samples[:-3])
    np.testing.assert_array_equal(held[:3], 0.0)
    # zero-order hold between instants
    np.testing.assert_array_equal(late[1::ticks], held[: len(late[1::ticks])])
