"""Orbit, sun and gravity gradient against closed forms and published UARS figures."""

import math

import numpy as np
import pytest

from csisynth.modelgen.description.spec import RigidBody, Spacecraft
from csisynth.modelgen.equations.orbit import (
    DEG,
    MU_EARTH,
    R_EARTH,
    Orbit,
    gravity_gradient_torque,
    shadow_depth,
    sun_direction,
)
from csisynth.runtime.run import IntegratorSettings, Stepper


def test_uars_orbit_period():
    # Kepler at 585 km circular: 96.4 min (uars-public-data.md; flight elements gave 96.2)
    assert Orbit().period / 60 == pytest.approx(96.4, abs=0.05)


def test_position_velocity_is_a_circular_orbit_at_the_inclination():
    orb = Orbit(raan=0.7, latitude_argument=0.3)
    for t in (0.0, 1234.5, 5000.0):
        r, v = (np.array(a).ravel() for a in orb.position_velocity(t))
        assert np.linalg.norm(r) == pytest.approx(orb.radius, rel=1e-12)
        assert np.dot(r, v) == pytest.approx(0.0, abs=1e-6 * orb.radius)
        h = np.cross(r, v)
        assert math.acos(h[2] / np.linalg.norm(h)) == pytest.approx(57 * DEG, rel=1e-12)
    r0, _ = orb.position_velocity(0.0)
    r1, _ = orb.position_velocity(orb.period)
    np.testing.assert_allclose(np.array(r1), np.array(r0), atol=1e-6 * orb.radius)


def test_lvlh_axes():
    orb = Orbit()
    C = np.array(orb.lvlh_to_inertial(321.0))
    r, v = (np.array(a).ravel() for a in orb.position_velocity(321.0))
    np.testing.assert_allclose(C.T @ C, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(C[:, 2], -r / np.linalg.norm(r), atol=1e-12)  # +z nadir
    np.testing.assert_allclose(C[:, 0], v / np.linalg.norm(v), atol=1e-12)  # +x flight direction


def test_sun_declination_at_the_1992_solstice():
    # 1992-06-21 0h UT: declination about +23.44 deg, right ascension about 90 deg
    s = np.array(sun_direction(2448794.5)).ravel()
    assert math.asin(s[2]) / DEG == pytest.approx(23.44, abs=0.02)
    assert math.atan2(s[1], s[0]) / DEG == pytest.approx(89.6, abs=1.0)


def test_eclipse_fraction_with_the_sun_in_the_orbit_plane():
    # beta = 0, cylindrical shadow: 2 asin(R_E / a) of the orbit in shadow (35.6 min at 585 km,
    # 'about 60 min of sunlight per orbit' published)
    orb = Orbit(inclination=0.0)
    sun = np.array([1.0, 0.0, 0.0])
    t = np.linspace(0, orb.period, 4001)[:-1]
    dark = np.array([float(shadow_depth(orb.position_velocity(ti)[0], sun)) > 0 for ti in t])
    expected = 2 * math.asin(R_EARTH / orb.radius) / (2 * math.pi)
    assert dark.mean() == pytest.approx(expected, abs=5e-4)  # two crossings at a grid of 2.5e-4
    assert dark.mean() * orb.period / 60 == pytest.approx(35.6, abs=0.2)


def test_gravity_gradient_torque_closed_form():
    J = np.diag([40000.0, 75000.0, 93000.0])
    r = 6963e3
    theta = 0.3
    tau = np.array(gravity_gradient_torque(r * np.array([math.cos(theta), 0.0, math.sin(theta)]), J)).ravel()
    expected = 3 * MU_EARTH / r**3 * (J[0, 0] - J[2, 2]) * math.sin(theta) * math.cos(theta)
    np.testing.assert_allclose(tau, [0.0, expected, 0.0], rtol=1e-12, atol=1e-15)


def _rigid_orbiter(inertia, gravity_gradient=True):

    bus = RigidBody("bus", 1000.0, (0.0, 0.0, 0.0), inertia)
    return Spacecraft("orbiter", bus, orbit=Orbit(gravity_gradient=gravity_gradient, raan=0.4, latitude_argument=1.0))


def test_earth_pointing_is_kept_with_principal_axes_on_the_orbit_axes(compile_plant):

    plant = compile_plant(_rigid_orbiter(((900.0, 0, 0), (0, 1000.0, 0), (0, 0, 500.0))))
    traj = Stepper(plant, IntegratorSettings(reltol=1e-11, abstol=1e-13)).run(1000.0)
    # the nominal state is Earth-pointing with the orbit rate; gravity gradient then has no
    # moment, so the attitude stays at zero to the integration accuracy
    assert np.max(np.abs(traj.signal("bus.attitude"))) < 1e-8
    assert np.max(np.abs(traj.signal("bus.rate_error"))) < 1e-11


@pytest.mark.parametrize("gravity_gradient", [True, False])
def test_gravity_gradient_pitch_libration(compile_plant, gravity_gradient):
    """Small pitch libration of a rigid body on a circular orbit: w = n sqrt(3 (Jx - Jz) / Jy)."""

    J = (900.0, 1000.0, 500.0)
    plant = compile_plant(_rigid_orbiter(((J[0], 0, 0), (0, J[1], 0), (0, 0, J[2])), gravity_gradient))
    n = Orbit().mean_motion
    x0 = plant.states.nominal()
    x0[plant.states.index("bus.rate[1]")] += 1e-5  # a pitch-rate kick of 1e-5 rad/s
    # the default integrator (etd): its libration period is CVODES's at reltol 1e-10 to 1e-10, and its
    # drift without gravity gradient 1e-5 t to 7e-14 (CVODES's 4e-9), measured, in a twentieth of the time
    traj = Stepper(plant).run(8000.0, x0=x0)
    pitch = traj.signal("bus.attitude[1]")
    if not gravity_gradient:
        # no restoring moment: the pitch error grows linearly with the kick
        assert pitch[-1] == pytest.approx(1e-5 * traj.time[-1], rel=1e-3)
        return
    up = np.flatnonzero((pitch[:-1] < 0) & (pitch[1:] >= 0))
    crossings = [np.interp(0, pitch[i : i + 2], traj.time[i : i + 2]) for i in up]
    period = np.diff(crossings).mean()
    expected = 2 * math.pi / (n * math.sqrt(3 * (J[0] - J[2]) / J[1]))
    # amplitude ~1e-5/w ~ 1e-2 rad: the nonlinear period shift (theta^2/16) is ~1e-5
    assert period == pytest.approx(expected, rel=1e-3)
