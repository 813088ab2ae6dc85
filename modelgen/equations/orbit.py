"""Orbit and environment as closed-form functions of time (CasADi expressions or numbers).

A circular orbit of radius a = R_E + altitude, inclination i, right ascension of the
ascending node raan and argument of latitude u0 at t = 0; the epoch is a Julian date (TT,
days) used by the low-precision sun ephemeris of the Astronomical Almanac (about 0.01 deg
over 1950-2050). Inertial frame: Earth-centred, equator and equinox of date. SI units.

Earth-pointing (local-vertical local-horizontal) reference, UARS axes: +z nadir, +y
opposite the orbit normal, +x completing the triad (the flight direction on a circular
orbit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca

MU_EARTH = 3.986004418e14  # m^3/s^2
R_EARTH = 6378137.0  # m, equatorial
DEG = math.pi / 180


@dataclass(frozen=True)
class Orbit:
    """Circular orbit: altitude (m), inclination, raan, argument of latitude at t = 0 (rad),
    epoch (Julian date, days), gravity-gradient torque on or off."""

    altitude: float = 585e3
    inclination: float = 57.0 * DEG
    raan: float = 0.0
    latitude_argument: float = 0.0
    epoch_jd: float = 2448743.5  # 1992-05-01 0h, the study's first flight experiment
    gravity_gradient: bool = True

    @property
    def radius(self) -> float:
        return R_EARTH + self.altitude

    @property
    def mean_motion(self) -> float:
        """rad/s"""
        return math.sqrt(MU_EARTH / self.radius**3)

    @property
    def period(self) -> float:
        """s"""
        return 2 * math.pi / self.mean_motion

    def position_velocity(self, t):
        """Inertial position (m) and velocity (m/s) at time t (s)."""
        u = self.latitude_argument + self.mean_motion * t
        node = ca.DM([math.cos(self.raan), math.sin(self.raan), 0.0])
        # in-plane unit vector 90 deg ahead of the node
        ahead = ca.DM(
            [
                -math.sin(self.raan) * math.cos(self.inclination),
                math.cos(self.raan) * math.cos(self.inclination),
                math.sin(self.inclination),
            ]
        )
        r_hat = ca.cos(u) * node + ca.sin(u) * ahead
        v_hat = -ca.sin(u) * node + ca.cos(u) * ahead
        return self.radius * r_hat, self.radius * self.mean_motion * v_hat

    def lvlh_to_inertial(self, t):
        """Direction cosine matrix of the Earth-pointing reference frame (columns x, y, z)."""
        r, v = self.position_velocity(t)
        z = -r / ca.norm_2(r)
        y = -ca.cross(r, v)
        y = y / ca.norm_2(y)
        return ca.horzcat(ca.cross(y, z), y, z)


def sun_direction(jd):
    """Unit vector to the sun (inertial, equator and equinox of date) at Julian date ``jd``."""
    n = jd - 2451545.0
    mean_longitude = (280.460 + 0.9856474 * n) * DEG
    anomaly = (357.528 + 0.9856003 * n) * DEG
    ecliptic_longitude = mean_longitude + (1.915 * ca.sin(anomaly) + 0.020 * ca.sin(2 * anomaly)) * DEG
    obliquity = (23.439 - 4e-7 * n) * DEG
    return ca.vertcat(
        ca.cos(ecliptic_longitude),
        ca.cos(obliquity) * ca.sin(ecliptic_longitude),
        ca.sin(obliquity) * ca.sin(ecliptic_longitude),
    )


def shadow_depth(r, sun):
    """Positive in the Earth's (cylindrical) shadow, negative in sunlight, m: sunrise and
    sunset are its zero crossings."""
    along = ca.dot(r, sun)
    across = ca.norm_2(r - along * sun)
    return ca.if_else(along < 0, R_EARTH - across, -across - along)


def gravity_gradient_torque(r_body, inertia):
    """3 mu / |r|^3 (r_hat x J r_hat), r_body the position from the Earth's centre in the
    body frame (m), J the inertia about the centre of mass in body axes (kg m^2)."""
    r = ca.norm_2(r_body)
    r_hat = r_body / r
    return 3 * MU_EARTH / r**3 * ca.cross(r_hat, inertia @ r_hat)
