"""The controller block library against closed forms and difference equations."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from csisynth.modelgen.blocks import check_block_settings
from csisynth.modelgen.compiler.synthesis import synthesise
from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.description.spec import Block, Drive, Driver, Joint, RigidBody, Spacecraft
from csisynth.runtime.run import IntegratorSettings, Stepper

H = 0.128  # s, base tick
AMP, FREQ = 0.3, 0.3  # rad, Hz: the swing joint angle, the test input of most blocks
W = 2 * np.pi * FREQ
J_ROLL = 400.0  # kg m^2
SUBSTEPS = 8  # output samples per tick, so that signals are also seen between ticks
DURATION = 12.8  # s


def swing(t):
    return AMP * np.sin(W * np.asarray(t))


def _craft(name, blocks, with_arm=True) -> Spacecraft:
    bus = RigidBody(
        "bus", 1000.0, (0.0, 0.0, 0.0), ((J_ROLL, 0, 0), (0, 500.0, 0), (0, 0, 600.0)), {"top": (0, 0, 1.0)}
    )
    arm = RigidBody("arm", 5.0, (0.2, 0, 0), ((0.1, 0, 0), (0, 0.1, 0), (0, 0, 0.1)))
    joint = Joint(
        "swing",
        "bus",
        "top",
        "arm",
        "revolute",
        axes=((0.0, 0.0, 1.0),),
        drives=(Drive("kinematic", Driver("sine", amplitude=AMP, frequency=FREQ)),),
    )
    return Spacecraft(
        name, bus, rigid_bodies=(arm,) if with_arm else (), joints=(joint,) if with_arm else (), blocks=tuple(blocks)
    )


ANGLE = ("swing.angle",)
MODES = {
    "modes": ["idle", "high", "hold", "low"],
    "transitions": [
        {"from": "idle", "to": "high", "when": "input[0] > 0.2"},
        {"from": "high", "to": "hold", "after": 1.5},
        {"from": "hold", "to": "low", "when": "input[0] < -0.1 and input[0] > -0.25"},
        {"from": "low", "to": "idle", "after": 2.0},
    ],
    "mode_output": {"idle": 0.0, "high": 1.0, "hold": 2.0, "low": 3.0},
}
LIBRARY = [
    Block("tf_z", "transfer_function", 0.256, ANGLE, (), {"num": [0.2, 0.1], "den": [1.0, -0.6, 0.1]}),
    Block("tf_zoh", "transfer_function", 0.384, ANGLE, (), {"num": [2.0], "den": [1.0, 0.8, 4.0], "discretize": "zoh"}),
    Block("ll_tustin", "lead_lag", 0.256, ANGLE, (), {"gain": 2.0, "lead": 0.5, "lag": 0.1}),
    Block("ll_cont", "lead_lag", 0.0, ANGLE, (), {"gain": 1.5, "lead": 0.8, "lag": 0.2}),
    Block("slew", "rate_limit", 0.128, ANGLE, (), {"max_change": 0.01}),
    Block("adc", "quantiser", 0.128, ANGLE, (), {"step": 0.05}),
    Block("pid_aw", "pid", 0.128, ANGLE, (), {"kp": 1.0, "ki": 2.0, "limit": 0.25}),
    Block("mode", "mode_logic", 0.256, ANGLE, (), MODES),
    # the same machine, gain-scheduled: y = mode index + mode_gain[mode] u (a list and a 1 x 1 matrix)
    Block("sched", "mode_logic", 0.256, ANGLE, (), {**MODES, "mode_gain": {"high": [2.0], "low": [[-1.5]]}}),
    Block("late", "analog_delay", 0.0, ("swing.angle", "swing.rate"), (), {"delay": 1.3}),
    Block("late_tick", "analog_delay", 0.0, ANGLE, (), {"delay": 0.256}),  # a whole number of ticks
    # a loop with sampled blocks in it: roll rate -> analog delay -> sampled gain -> roll torque
    Block("rate_late", "analog_delay", 0.0, ("bus.rate[0]",), (), {"delay": 0.5}),
    Block("damp", "gain", 0.256, ("rate_late.output",), ("bus.torque[0]",), {"gain": -50.0}),
]


@pytest.fixture(scope="module")
def library(compile_plant):
    plant = compile_plant(_craft("library", LIBRARY))
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    stepper = Stepper(plant, IntegratorSettings(reltol=1e-11, abstol=1e-13, log_substeps=SUBSTEPS))
    return plant, stepper, stepper.run(DURATION, x0=x0)


def _at_instants(traj, label, period):
    """A block output at its own sampling instants (log rows at whole multiples of period)."""
    step = SUBSTEPS * round(period / H)
    return traj.signal(label)[:-1][::step], traj.time[:-1][::step]


@pytest.mark.parametrize("name", ["tf_z", "tf_zoh", "ll_tustin"])
def test_sampled_transfer_functions_match_dlsim(library, name):
    _, _, traj = library
    blk = next(b for b in LIBRARY if b.name == name)
    s = blk.settings
    if blk.kind == "lead_lag":
        num, den, method = [s["gain"] * s["lead"], s["gain"]], [s["lag"], 1.0], "bilinear"
    else:
        num, den, method = s["num"], s["den"], {"zoh": "zoh", None: None}[s.get("discretize")]
    if method:
        num, den, _ = scipy.signal.cont2discrete((num, den), blk.period, method=method)
        num = np.ravel(num)
        num = num[np.argmax(np.abs(num) > 1e-12 * np.max(np.abs(num))) :]  # drop zoh's round-off leading term
    y, t = _at_instants(traj, f"{name}.output", blk.period)
    _, expected = scipy.signal.dlsim((num, np.ravel(den), blk.period), swing(t))
    # the same arithmetic in another order: agreement to round-off of the O(1) values
    np.testing.assert_allclose(y, expected.ravel(), rtol=0, atol=1e-12)
    assert np.ptp(y) > 0.1


def test_continuous_lead_lag_matches_the_matrix_exponential(library):
    _, _, traj = library
    A, B, C, D = scipy.signal.tf2ss([1.5 * 0.8, 1.5], [0.2, 1.0])
    # the sine input as two more states: exact solution of the augmented linear system
    n = A.shape[0]
    big = np.zeros((n + 2, n + 2))
    big[:n, :n], big[:n, n : n + 1] = A, B * AMP
    big[n, n + 1], big[n + 1, n] = W, -W  # [sin, cos]' = W [cos, -sin]
    z0 = np.r_[np.zeros(n), 0.0, 1.0]
    t = traj.time
    states = np.array([scipy.linalg.expm(big * tk) @ z0 for tk in t])
    expected = states[:, :n] @ C.T[:, 0] + D[0, 0] * AMP * states[:, n]
    # CVODES at reltol 1e-11 on O(1) values: 1e-8 leaves room for the error accumulated over 100 ticks
    np.testing.assert_allclose(traj.signal("ll_cont.output"), expected, rtol=0, atol=1e-8)


def test_rate_limit_and_quantiser_difference_equations(library):
    _, _, traj = library
    y, t = _at_instants(traj, "slew.output", H)
    held, expected = 0.0, []
    for u in swing(t):
        held += np.clip(u - held, -0.01, 0.01)
        expected.append(held)
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-12)  # exact arithmetic, summed over 100 samples
    assert np.max(np.abs(np.diff(y))) == pytest.approx(0.01, abs=1e-12)  # the limit is reached
    q, t = _at_instants(traj, "adc.output", H)
    np.testing.assert_array_equal(q, 0.05 * np.floor(swing(t) / 0.05 + 0.5))
    assert len(np.unique(q)) == 13  # -0.30 ... 0.30 in steps of 0.05


def test_pid_anti_windup_difference_equation(library):
    plant, _, traj = library
    y, t = _at_instants(traj, "pid_aw.output", H)
    kp, ki, limit = 1.0, 2.0, 0.25
    integ, expected, held_back = 0.0, [], 0
    for u in swing(t):
        e = -u
        raw = kp * e + ki * integ
        expected.append(np.clip(raw, -limit, limit))
        if abs(raw) >= limit and ki * e * raw > 0:
            held_back += 1  # clamped: the integral would drive the output further into the limit
        else:
            integ += e * H
    np.testing.assert_allclose(y, expected, rtol=0, atol=1e-12)
    assert held_back > 5 and np.max(np.abs(y)) == limit


def test_mode_logic_transitions_at_the_right_instants(library):
    _, _, traj = library
    modes, t = _at_instants(traj, "mode.mode", 0.256)
    out, _ = _at_instants(traj, "mode.output", 0.256)
    mode, entered, expected, visits = 0, 0, [], []
    for k, u in zip(np.round(t / H).astype(int), swing(t)):
        elapsed = (k - entered) * H
        nxt = {
            0: 1 if u > 0.2 else 0,
            1: 2 if elapsed >= 1.5 - 1e-9 else 1,
            2: 3 if -0.25 < u < -0.1 else 2,
            3: 0 if elapsed >= 2.0 - 1e-9 else 3,
        }[mode]
        if nxt != mode:
            mode, entered = nxt, k
            visits.append((k * H, nxt))
        expected.append(mode)
    np.testing.assert_array_equal(modes, expected)
    np.testing.assert_array_equal(out, expected)  # mode_output = the mode index here
    sched, _ = _at_instants(traj, "sched.output", 0.256)
    gain = np.select([np.array(expected) == 1, np.array(expected) == 3], [2.0, -1.5], 0.0)
    # the input sampled at the instant, one multiply-add: exact to round-off of the O(1) values
    np.testing.assert_allclose(sched, np.array(expected) + gain * swing(t), rtol=0, atol=1e-12)
    assert np.any(gain * swing(t) != 0)
    # idle -> high when the swing first exceeds 0.2 rad (t = 0.3875 s), at the next 0.256 s instant
    assert visits[0] == (pytest.approx(0.512), 1)
    assert visits[1][0] == pytest.approx(0.512 + 1.536)  # 1.5 s timer: six 0.256 s samples
    assert {m for _, m in visits} == {0, 1, 2, 3}
    # held between instants
    row = traj.signal("mode.mode")[:-1]
    np.testing.assert_array_equal(row, np.repeat(expected, 2 * SUBSTEPS)[: len(row)])


def _interpolated(traj, signal, delay):
    """Linear interpolation at t - delay between the tick samples of ``signal``."""
    ticks = traj.time[:-1][::SUBSTEPS]
    samples = traj.signal(signal)[:-1][::SUBSTEPS]
    return np.interp(traj.time - delay, ticks, samples)


@pytest.mark.parametrize("name,delay", [("late", 1.3), ("late_tick", 0.256)])
def test_analog_delay_of_a_sinusoid(library, name, delay):
    _, _, traj = library
    t = traj.time
    late = traj.signal(f"{name}.output").reshape(len(t), -1)
    ok = t >= delay
    # the mechanism: interpolation between the recorded tick samples, to round-off
    np.testing.assert_allclose(late[ok, 0], _interpolated(traj, "swing.angle", delay)[ok], rtol=0, atol=1e-13)
    if late.shape[1] == 2:
        np.testing.assert_allclose(late[ok, 1], _interpolated(traj, "swing.rate", delay)[ok], rtol=0, atol=1e-13)
    # the accuracy: linear interpolation at spacing h errs by at most A (w h)^2 / 8
    bound = AMP * (W * H) ** 2 / 8
    err = np.abs(late[ok, 0] - swing(t[ok] - delay))
    assert err.max() <= bound
    assert err.max() > 0.5 * bound  # between the samples the error is really of that size
    assert np.all(late[t < delay - H, 0] == 0.0)  # zero history before t = 0


def test_analog_delay_inside_a_loop_with_sampled_blocks(library):
    _, _, traj = library
    t = traj.time
    late = traj.signal("rate_late.output")
    ok = t >= 0.5
    # inside the loop the delayed rate is still exactly the interpolated recorded rate
    np.testing.assert_allclose(late[ok], _interpolated(traj, "bus.rate[0]", 0.5)[ok], rtol=0, atol=1e-15)
    torque, _ = _at_instants(traj, "damp.output", 0.256)
    np.testing.assert_array_equal(torque, -50.0 * _at_instants(traj, "rate_late.output", 0.256)[0])
    rate = traj.signal("bus.rate[0]")
    assert rate[-1] < 0.5 * rate[0]  # the delayed damping did act on the bus


def test_continuous_state_space_closes_the_loop_through_x(compile_plant):
    a, b, c, d = [[-2.0]], [[1.0, 0.0]], [[-3.0]], [[-20.0, -150.0]]
    ctrl = Block(
        "pd_cont",
        "state_space",
        0.0,
        ("bus.attitude[0]", "bus.rate[0]"),
        ("bus.torque[0]",),
        {"a": a, "b": b, "c": c, "d": d},
    )
    plant = compile_plant(_craft("continuous_pd", [ctrl], with_arm=False))
    assert "pd_cont.state" in plant.states and plant.discrete.size == 0
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0], "pd_cont.state": [0.002]})
    traj = Stepper(plant, IntegratorSettings(reltol=1e-12, abstol=1e-14)).run(30.0, x0=x0)
    # roll about a principal axis alone is linear: [roll, rate, s]' = F [roll, rate, s]
    F = np.array([[0.0, 1.0, 0.0], [d[0][0] / J_ROLL, d[0][1] / J_ROLL, c[0][0] / J_ROLL], [b[0][0], b[0][1], a[0][0]]])
    expected = np.array([scipy.linalg.expm(F * tk) @ [0.0, 0.01, 0.002] for tk in traj.time])
    # CVODES at reltol 1e-12: states of size 1e-2 agree to about 1e-12
    np.testing.assert_allclose(traj.signal("bus.attitude[0]"), expected[:, 0], rtol=0, atol=1e-11)
    np.testing.assert_allclose(traj.signal("bus.rate[0]"), expected[:, 1], rtol=0, atol=1e-11)
    torque = c[0][0] * expected[:, 2] + d[0][0] * expected[:, 0] + d[0][1] * expected[:, 1]
    np.testing.assert_allclose(traj.signal("pd_cont.output"), torque, rtol=0, atol=1e-8)


def test_algebraic_loop_through_a_plant_input_is_refused():
    # the output hinge.torque of a free joint is its torque input: a continuous gain from
    # one to the other is an algebraic loop; sampled, the held output breaks it
    craft = _craft("loop", [])
    hinge = Joint("hinge", "bus", "top", "arm", "revolute", axes=((0.0, 0.0, 1.0),), drives=(Drive(),))

    def with_gain(period):
        gain = Block("g", "gain", period, ("hinge.torque",), ("hinge.axis0.torque",), {"gain": 0.5})
        return Spacecraft("loop", craft.bus, rigid_bodies=craft.rigid_bodies, joints=(hinge,), blocks=(gain,))

    synthesise(with_gain(0.128))
    with pytest.raises(ModelError, match="algebraic loop: plant inputs hinge.axis0.torque"):
        synthesise(with_gain(0.0))


BAD_BLOCKS = [
    (Block("b", "pid", 0.0, ANGLE, (), {"kp": 1.0}), "block[0].period", "needs a sample period"),
    (Block("b", "analog_delay", 0.128, ANGLE, (), {"delay": 1.0}), "block[0].period", "give period = 0"),
    (
        Block("b", "transfer_function", 0.0, ANGLE, (), {"num": [1.0], "den": [1.0, 2.0], "discretize": "zoh"}),
        "block[0].discretize",
        "only a sampled block",
    ),
    (
        Block("b", "transfer_function", 0.128, ANGLE, (), {"num": [1.0], "den": [1.0], "discretize": "euler"}),
        "block[0].discretize",
        "expected 'tustin' or 'zoh'",
    ),
    (
        Block("b", "transfer_function", 0.0, ANGLE, (), {"num": [1.0, 0.0, 0.0], "den": [1.0, 2.0]}),
        "block[0].num",
        "improper",
    ),
    (Block("b", "quantiser", 0.128, ANGLE, (), {"step": 0.0}), "block[0].step", "positive"),
    (
        Block("b", "mode_logic", 0.128, ANGLE, (), {**MODES, "modes": ["idle", "high", "hold", "low", "idle"]}),
        "block[0].modes",
        "duplicate",
    ),
    (
        Block(
            "b",
            "mode_logic",
            0.128,
            ANGLE,
            (),
            {
                **MODES,
                "modes": ["idle", "high", "hold", "lo w"],
                "mode_output": {"idle": 0, "high": 1, "hold": 2, "lo w": 3},
            },
        ),
        "block[0].modes[3]",
        "expected a name",
    ),
    (
        Block(
            "b",
            "mode_logic",
            0.128,
            ANGLE,
            (),
            {**MODES, "transitions": [{"from": "idle", "to": "high", "when": "__import__('os').system('true')"}]},
        ),
        "block[0].transitions[0].when",
        "cannot read",
    ),
    (
        Block(
            "b",
            "mode_logic",
            0.128,
            ANGLE,
            (),
            {**MODES, "transitions": [{"from": "idle", "to": "high", "when": "input[0] > 0.2 or input[0] < 1"}]},
        ),
        "block[0].transitions[0].when",
        "cannot read 'or",
    ),
    (
        Block(
            "b",
            "mode_logic",
            0.128,
            ANGLE,
            (),
            {**MODES, "transitions": [{"from": "idle", "to": "nowhere", "after": 1.0}]},
        ),
        "block[0].transitions[0].to",
        "unknown mode",
    ),
    (
        Block("b", "mode_logic", 0.128, ANGLE, (), {**MODES, "mode_output": {"idle": 0.0}}),
        "block[0].mode_output",
        "one output per mode",
    ),
    (
        Block("b", "mode_logic", 0.128, ANGLE, (), {**MODES, "mode_gain": {"busy": [1.0]}}),
        "block[0].mode_gain",
        "unknown mode 'busy'",
    ),
    (
        Block("b", "mode_logic", 0.128, ANGLE, (), {**MODES, "mode_gain": {"high": ["x"]}}),
        "block[0].mode_gain.high",
        "matrix",
    ),
    (Block("b", "stepper", 0.128, (), (), {"step_angle": 0.01, "step_time": 1.0}), "block[0].pulse_rate", "either"),
    (
        Block("b", "stepper", 0.128, (), (), {"step_angle": 0.01, "step_time": 1.0, "pulse_times": [0.0, 0.5]}),
        "block[0].pulse_times",
        "at least step_time",
    ),
]


@pytest.mark.parametrize("block,key,message", BAD_BLOCKS, ids=[f"{b.kind}-{k}" for b, k, _ in BAD_BLOCKS])
def test_block_settings_errors_name_the_key(block, key, message):
    with pytest.raises(ModelError) as info:
        check_block_settings("m.toml", "block[0]", block)
    assert info.value.key == key
    assert message in info.value.problem


def test_mode_gain_of_the_wrong_shape_is_refused():
    craft = _craft("shape", [Block("m", "mode_logic", 0.128, ANGLE, (), {**MODES, "mode_gain": {"high": [1.0, 2.0]}})])
    with pytest.raises(ModelError, match=r"block\[0\].mode_gain.high: expected a 1 x 1 matrix"):
        synthesise(craft)


def test_delay_outside_the_history_is_refused():
    craft = _craft("short", [Block("d", "analog_delay", 0.0, ANGLE, (), {"delay": 0.1})])
    with pytest.raises(ModelError, match=r"block\[0\].delay: expected a delay between one base tick"):
        synthesise(craft)
    craft = _craft("long", [Block("d", "analog_delay", 0.0, ANGLE, (), {"delay": 1.0, "history": 5})])
    with pytest.raises(ModelError, match=r"block\[0\].delay"):
        synthesise(craft)
