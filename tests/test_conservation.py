"""Conservation laws of the free spacecraft: angular momentum and energy."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from models import observatory
from scipy.integrate import simpson

from csisynth.modelgen.description.spec import Thruster
from csisynth.runtime.run import IntegratorSettings, Stepper

# CVODES at reltol 1e-12 keeps the global error of 100 s of motion near 1e-10 relative
# (measured 3e-10 on the drift of H at 1e-12, 1e-8 at 1e-10): tight enough to see a
# 1e-9 formulation error, which a wrong coupling term would exceed by orders of magnitude.
TIGHT = IntegratorSettings(reltol=1e-12, abstol=1e-14, log_substeps=2)


def initial_state(plant):
    return plant.states.vector(
        {
            "bus.velocity": [0.02, -0.01, 0.03],
            "bus.rate": [0.01, -0.02, 0.015],
            "boom.eta_dot": [0.02, -0.03, 0.01],
            "array.eta": [0.01, 0.0],
            "rw_x.speed": 50.0,
            "rw_y.speed": -30.0,
        }
    )


def test_angular_momentum_conserved_with_kinematic_gimbal_and_modes(compile_plant):
    plant = compile_plant(observatory(kinematic=True, damping=0.01))
    # internal wheel torques and the array drive's motor act between bodies: no external torque
    u = plant.inputs.vector({"rw_x.torque": 0.05, "rw_y.torque": -0.02, "sad.axis0.motor_rate": 0.5})
    traj = Stepper(plant, TIGHT).run(100.0, x0=initial_state(plant), u=u)
    h = traj.signal("system.angular_momentum")
    gimbal = traj.signal("gimbal.angle")
    assert np.ptp(gimbal[:, 0]) > 0.5  # the driver really swept the payload
    assert np.ptp(traj.signal("boom.eta")) > 1e-3  # and the modes really vibrated
    drift = np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0])
    assert drift < 1e-9
    p = traj.signal("system.linear_momentum")
    assert np.max(np.linalg.norm(p - p[0], axis=1)) / np.linalg.norm(p[0]) < 1e-9


def test_energy_conserved_without_damping_and_free_gimbal(compile_plant):
    plant = compile_plant(observatory(kinematic=False, damping=0.0))
    x0 = initial_state(plant)
    x0[plant.states.index("gimbal.axis0.rate")] = 0.05
    x0[plant.states.index("sad.axis0.angle")] = 0.002  # wind the harmonic drive
    traj = Stepper(plant, TIGHT).run(100.0, x0=x0)
    e = traj.signal("system.energy")
    assert np.ptp(traj.signal("sad.torque")) > 1.0  # the drive spring really works
    assert np.max(np.abs(e - e[0])) / abs(e[0]) < 1e-8
    h = traj.signal("system.angular_momentum")
    assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) < 1e-9


def test_damping_dissipates_energy(compile_plant):
    plant = compile_plant(observatory(kinematic=False, damping=0.05))
    # CVODES, as when this test was written: etd (the default now) gains 1e-11 of the energy at the end
    traj = Stepper(plant, IntegratorSettings(method="adams")).run(60.0, x0=initial_state(plant))
    e = traj.signal("system.energy")
    assert np.all(np.diff(e) <= 1e-12 * abs(e[0]))  # never gains energy
    assert e[-1] < e[0] * (1 - 1e-6)


def test_thruster_force_and_moment_change_the_momenta(compile_plant):
    """dP/dt = F and dH/dt = r x F (inertial frame, about the inertial origin) for a thruster
    at a node of the bus; compared over 10 s of tumbling motion by Simpson quadrature of the
    logged force and moment (8 ms samples: quadrature error far below the tolerance)."""

    craft = observatory(kinematic=True, damping=0.01)
    craft = replace(craft, thrusters=(Thruster("jet", "bus", "tip_of_bus", (0.0, 0.6, 0.8), max_force=20.0),))
    plant = compile_plant(craft)
    u = plant.inputs.vector({"jet.thrust": 5.0})
    traj = Stepper(plant, replace(TIGHT, log_substeps=16)).run(10.0, x0=initial_state(plant), u=u)
    t = traj.time
    q = traj.signal("bus.quaternion")
    w, x, y, z = q.T
    C = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    ).transpose(2, 0, 1)
    force = C @ (5.0 * np.array([0.0, 0.6, 0.8]))
    arm = traj.signal("bus.position") + C @ np.array([1.0, 0.0, 0.0])
    P, H = traj.signal("system.linear_momentum"), traj.signal("system.angular_momentum")
    np.testing.assert_allclose(P[-1] - P[0], simpson(force, x=t, axis=0), rtol=1e-7, atol=1e-8 * 50)
    np.testing.assert_allclose(H[-1] - H[0], simpson(np.cross(arm, force), x=t, axis=0), rtol=1e-7, atol=1e-8 * 50)
