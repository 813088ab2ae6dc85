"""Rotation algebra on CasADi expressions. Quaternions are scalar-first [w, x, y, z] and
rotate body-frame components into the inertial frame."""

from __future__ import annotations

import casadi as ca
import numpy as np


def skew(v) -> ca.SX:
    return ca.vertcat(
        ca.horzcat(0, -v[2], v[1]),
        ca.horzcat(v[2], 0, -v[0]),
        ca.horzcat(-v[1], v[0], 0),
    )


def axis_angle(axis, angle) -> ca.SX:
    """Rotation matrix of ``angle`` (rad) about the unit ``axis`` (Rodrigues)."""
    k = skew(ca.SX(ca.DM(axis)))
    return ca.SX.eye(3) + ca.sin(angle) * k + (1 - ca.cos(angle)) * (k @ k)


def quat_to_dcm(q) -> ca.SX:
    """Direction cosine matrix (body -> inertial) of a quaternion, normalised first."""
    q = q / ca.norm_2(q)
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def quat_rate(q, omega) -> ca.SX:
    """dq/dt for body-frame angular velocity ``omega``: 0.5 q (x) [0, omega]."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    p, r_, s = omega[0], omega[1], omega[2]
    return 0.5 * ca.vertcat(
        -x * p - y * r_ - z * s,
        w * p + y * s - z * r_,
        w * r_ + z * p - x * s,
        w * s + x * r_ - y * p,
    )


def dcm_to_euler321(c) -> ca.SX:
    """Roll, pitch, yaw (rad) of the 3-2-1 sequence from a body -> reference DCM."""
    roll = ca.atan2(c[2, 1], c[2, 2])
    pitch = -ca.asin(ca.fmin(ca.fmax(c[2, 0], -1), 1))
    yaw = ca.atan2(c[1, 0], c[0, 0])
    return ca.vertcat(roll, pitch, yaw)


def dcm_to_quat(c) -> list[float]:
    """Scalar-first unit quaternion of a numeric body -> inertial DCM (Shepperd's method)."""

    c = np.asarray(c, dtype=float)
    tr = np.trace(c)
    k = int(np.argmax([tr, c[0, 0], c[1, 1], c[2, 2]]))
    if k == 0:
        w = 0.5 * np.sqrt(1 + tr)
        q = [w, (c[2, 1] - c[1, 2]) / (4 * w), (c[0, 2] - c[2, 0]) / (4 * w), (c[1, 0] - c[0, 1]) / (4 * w)]
    else:
        i, j, m = {1: (0, 1, 2), 2: (1, 2, 0), 3: (2, 0, 1)}[k]
        s = 2 * np.sqrt(1 + c[i, i] - c[j, j] - c[m, m])
        v = [0.0, 0.0, 0.0]
        v[i], v[j], v[m] = 0.25 * s, (c[j, i] + c[i, j]) / s, (c[m, i] + c[i, m]) / s
        q = [(c[m, j] - c[j, m]) / s, *v]
    q = np.array(q)
    return (q / np.linalg.norm(q)).tolist()
