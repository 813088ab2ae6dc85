"""Adding a block kind is one class: a first-order low-pass, defined here as a subclass of
BlockKind and registered for one test, is read from a description, checked, compiled and
simulated like a built-in kind, and its output follows the closed forms."""

from __future__ import annotations

import textwrap
import tomllib

import casadi as ca
import numpy as np
import pytest

from csisynth.modelgen.blocks import KINDS, Block, BlockKind, Clock, Scope, Setting, check_block_settings
from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.description import spec
from csisynth.runtime.run import IntegratorSettings, Stepper

AMP, FREQ = 0.3, 0.3  # rad, Hz: the swing joint angle, the filters' input
W = 2 * np.pi * FREQ
TAU = 0.7  # s, the filters' time constant
PERIOD = 0.256  # s, the sampled filter's period (two base ticks)
H = 0.128  # s, base tick
SUBSTEPS = 4  # log rows per tick
DURATION = 6.4  # s


class LowPass(BlockKind):
    """``low_pass``: a first-order low-pass of time constant tau; period 0 allowed.

    Continuous: tau y' = u - y (states ``<block>.state``). Sampled: y_k = a y_(k-1) +
    (1 - a) u_k with a = exp(-T / tau), T the block period (held output ``<block>.output``).

    Settings
    --------
    time_constant : float
        tau > 0 (s). The parameter ``<block>.time_constant``.
    """

    kind = "low_pass"
    settings = {"time_constant": Setting(required=True, unit="s", positive=True)}
    may_be_continuous = True

    def declare(self, scope: Scope) -> None:
        self.tau = self.parameter(scope, "time_constant", self.block.settings["time_constant"], "s")
        if self.block.period:
            self.declare_discrete(scope, [("output", self.n_out)])
        else:
            self.xc = scope.x.add(f"{self.block.name}.state", self.n_in, "")

    def update(self, u: ca.SX, clock: Clock) -> ca.SX:
        a = ca.exp(-self.block.period / self.tau)
        return a * self.held() + (1 - a) * u

    def derivative(self, u: ca.SX) -> ca.SX:
        return (u - self.xc) / self.tau

    def output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        return self.held() if self.block.period else self.xc


DESCRIPTION = textwrap.dedent(f"""
    [spacecraft]
    name = "low_pass"
    base_tick = {H}

    [bus]
    mass = 1000.0
    center_of_mass = [0.0, 0.0, 0.0]
    inertia = [[400.0, 0.0, 0.0], [0.0, 500.0, 0.0], [0.0, 0.0, 600.0]]
    nodes = {{ top = [0.0, 0.0, 1.0] }}

    [[rigid_body]]
    name = "arm"
    mass = 5.0
    inertia = [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]]

    [[joint]]
    name = "swing"
    parent = "bus.top"
    child = "arm"
    kind = "revolute"
    axes = [[0.0, 0.0, 1.0]]
    [[joint.drive]]
    kind = "kinematic"
    driver = {{ kind = "sine", amplitude = {AMP}, frequency = {FREQ} }}

    [[block]]
    name = "smooth"
    kind = "low_pass"
    period = 0.0
    inputs = ["swing.angle"]
    time_constant = {TAU}

    [[block]]
    name = "smooth_z"
    kind = "low_pass"
    period = {PERIOD}
    inputs = ["swing.angle"]
    time_constant = {TAU}
""")


@pytest.fixture
def low_pass(monkeypatch):
    """The kind registered for one test only (monkeypatch removes it afterwards)."""
    assert "low_pass" not in KINDS
    monkeypatch.setitem(KINDS, LowPass.kind, LowPass)


def continuous_response(t, tau):
    """tau y' = u - y, y(0) = 0, for u = AMP sin(W t)."""
    wt = W * tau
    return AMP / (1 + wt**2) * (np.sin(W * t) - wt * np.cos(W * t) + wt * np.exp(-t / tau))


def sampled_response(k, tau):
    """y_k = a y_(k-1) + (1 - a) u_k, y_(-1) = 0, u_k = AMP sin(theta k), theta = W T, summed:
    y_k = (1 - a) AMP Im[(e^(i theta (k + 1)) - a^(k + 1)) / (e^(i theta) - a)]."""
    a, theta = np.exp(-PERIOD / tau), W * PERIOD
    return (1 - a) * AMP * np.imag((np.exp(1j * theta * (k + 1)) - a ** (k + 1)) / (np.exp(1j * theta) - a))


def test_a_new_kind_is_described_compiled_and_follows_its_closed_forms(low_pass, compile_plant, tmp_path):
    craft = spec.parse(tomllib.loads(DESCRIPTION), source="low_pass.toml", base=tmp_path)
    plant = compile_plant(craft)
    assert "smooth.state" in plant.states and "smooth_z.output" in plant.discrete
    stepper = Stepper(plant, IntegratorSettings(reltol=1e-11, abstol=1e-13, log_substeps=SUBSTEPS))
    for tau in (TAU, 2.0):  # the time constant is a parameter: retuned without regeneration
        p = plant.parameters.vector({"smooth.time_constant": tau, "smooth_z.time_constant": tau})
        traj = stepper.run(DURATION, p=p)
        # CVODES at reltol 1e-11 on values of 0.3 rad: 1e-8 leaves room for the error accumulated over 50 ticks
        np.testing.assert_allclose(traj.signal("smooth.output"), continuous_response(traj.time, tau), rtol=0, atol=1e-8)
        step = SUBSTEPS * round(PERIOD / H)
        held, t = traj.signal("smooth_z.output")[:-1][::step], traj.time[:-1][::step]
        k = np.round(t / PERIOD)
        # the recursion against its sum, the same arithmetic in another order: round-off of the O(0.3) values
        np.testing.assert_allclose(held, sampled_response(k, tau), rtol=0, atol=1e-12)
        assert np.ptp(held) > 0.1  # the filter did pass the swing


def test_a_new_kind_is_checked_like_the_built_in_ones(low_pass):
    ok = Block("lp", "low_pass", 0.0, ("swing.angle",), (), {"time_constant": TAU})
    check_block_settings("m.toml", "block[0]", ok)
    cases = [
        ({"time_constant": -1.0}, 0.0, "block[0].time_constant", "positive"),
        ({}, 0.0, "block[0].time_constant", "missing required setting"),
        ({"time_constant": TAU, "order": 2}, 0.0, "block[0].order", "unknown setting"),
    ]
    for settings, period, key, message in cases:
        with pytest.raises(ModelError) as info:
            check_block_settings("m.toml", "block[0]", Block("lp", "low_pass", period, ("swing.angle",), (), settings))
        assert info.value.key == key and message in info.value.problem
    # the registry's error lists the new kind beside the built-in ones
    with pytest.raises(ModelError, match="expected one of gain, .*stepper, low_pass, got 'high_pass'"):
        check_block_settings("m.toml", "block[0]", Block("hp", "high_pass", 0.0, (), (), {}))
