"""The plain NumPy equations of motion (csisynth.bench.numpy_model) against the generated plant.

The two are formed independently (symbolic Lagrange with CasADi derivatives vs numerical
body Jacobians and their hand-derived angle derivatives), so agreement on random states
checks the formulation, not just the code generation.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from models import disturbed, observatory

from csisynth.bench.numpy_model import NumpyModel
from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model


def random_state(plant, rng, speed_scale=0.3):
    """Any attitude, joint angles anywhere in a turn, speeds and deflections of order 0.3."""
    x = rng.normal(scale=speed_scale, size=plant.states.size)
    q = rng.normal(size=4)
    x[plant.states.index("bus.quaternion")] = q / np.linalg.norm(q)
    for label in plant.states.scalar_labels():
        if label.endswith((".angle", ".motor_angle")):
            x[plant.states.index(label)] = rng.uniform(-math.pi, math.pi)
    return x


def assert_same_xdot(plant, model, t, x, u, rtol):
    """Each state entry agrees to ``rtol`` of its largest component (a per-entry scale, since
    bus rates and modal accelerations differ by orders of magnitude)."""
    expected = plant.xdot(t, x, plant.discrete.nominal(), u, plant.parameters.nominal())
    got = model.xdot(t, x, u)
    for e in plant.states.entries:
        scale = np.max(np.abs(expected[e.slice]))
        np.testing.assert_allclose(
            got[e.slice], expected[e.slice], rtol=0, atol=rtol * scale + 1e-300, err_msg=f"{e.label} at t = {t}"
        )


# cond(M) is 3.7e4 for the observatory: a backward-stable solve bounds the round-off
# difference of the two formulations near cond * eps = 1e-11 of the largest acceleration
# (measured 1e-13); 1e-9 keeps a margin of 100 while a missing or wrong velocity term
# (Coriolis, gyroscopic, the joint-angle derivatives of M) changes xdot at 1e-3 or more.
# Both with disturbance forces and torques at a bus node, a boom node (mode shapes and slopes)
# and a node of the gimballed antenna (turned by the joint angles), random like every input.
@pytest.mark.parametrize(
    "craft",
    [disturbed(observatory(kinematic=True, damping=0.01)), disturbed(observatory(kinematic=False))],
    ids=["kinematic-gimbal-damped", "free-gimbal"],
)
def test_numpy_model_matches_generated_plant(compile_plant, craft):
    plant = compile_plant(craft)
    assert {"bus_kick.force", "boom_kick.torque", "feed_kick.force"} <= set(plant.inputs.by_label)
    model = NumpyModel(craft, plant.states, plant.inputs)
    rng = np.random.default_rng(7)
    for _ in range(8):
        t = rng.uniform(0.0, 40.0)  # the sine driver at any phase
        u = rng.normal(size=plant.inputs.size)
        assert_same_xdot(plant, model, t, random_state(plant, rng), u, rtol=1e-9)


def test_numpy_model_matches_generated_uars(compile_plant):
    """The full UARS model: a flexible body behind a drive, two-axis gimbals, a stepper
    driver (times inside and between pulses), wheel torque and speed limits, thrusters,
    disturbance forces and torques at the IM mounts, and the gravity-gradient torque along
    the orbit. Without its controller blocks, which
    the NumPy model does not have, so that the thrusters and drives take external inputs."""
    craft = replace(spec.load(default_model()), blocks=(), aliases=())
    plant = compile_plant(craft)
    model = NumpyModel(craft, plant.states, plant.inputs)
    rng = np.random.default_rng(11)
    for t in (0.1, 2.3, 58.2, 61.05, 70.0, 130.9):  # rise, rest, rewind pulses, next cycle
        x = random_state(plant, rng)
        x[plant.states.index("rw_skew.speed")] = 260.0  # beyond max_speed: the limiter acts
        u = plant.inputs.vector(
            {
                "rw_skew.torque": 0.5,
                "bus.torque": rng.normal(size=3),
                "oa_1.thrust": 30.0,
                "oa_2.thrust": 5.0,
                "oa_3.thrust": -1.0,
                "sad.axis0.motor_rate": 0.2,
                **{
                    f"{d}_disturbance.{kind}": rng.normal(scale=20.0, size=3)
                    for d in ("mls", "haloe", "sad")
                    for kind in ("force", "torque")
                },
            }
        )
        # cond(M) = 8e7 (wheel and drive axes against the 5900 kg bus): round-off may reach
        # cond * eps = 2e-8 in the worst case; measured 1e-11, so 1e-8 still shows any wrong term
        assert_same_xdot(plant, model, t, x, u, rtol=1e-8)
