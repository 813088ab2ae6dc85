"""Exponential time differencing for the tick loop (ETD2RK, Cox and Matthews 2002).

At the start of a run the plant x' = f(t, x) is split into its Jacobian A there and the
rest, N(t, x) = f(t, x) - A x. With the step h and P_k = h phi_k(h A), where
phi_1(z) = (e^z - 1) / z and phi_2(z) = (e^z - 1 - z) / z^2, ETD2RK's

    a = e^(hA) x + P1 N(t, x),    x_next = a + P2 (N(t + h, a) - N(t, x))

reads, in f alone (e^(hA) = I + P1 A),

    a = x + P1 f(t, x),           x_next = x + (P1 - P2 - P2 A P1) f(t, x) + P2 f(t + h, a).

The linear dynamics in A (the structural modes up to 16 Hz and the stiff drive modes, up
to some 80 Hz on UARS) are integrated exactly whatever h; the error is second order in how
N varies over a step: the kinematic drivers' forcing, the rigid body's nonlinear terms and
the drift of A along the run. There is no error control: `make bench` measures the error
against CVODES. The matrices depend on the run's parameters and initial state (a Monte
Carlo dispersion of a modal frequency changes A), so they are computed per run.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import scipy.linalg


def step_matrices(A: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P1, P1 - P2 - P2 A P1, P2) for the Jacobian A and the step h (s).

    phi_1 and phi_2 come from one matrix exponential: exp([[hA, I, 0], [0, 0, I], [0, 0, 0]])
    has the blocks e^(hA), phi_1(hA), phi_2(hA) in its first block row."""
    n = A.shape[0]
    W = np.zeros((3 * n, 3 * n))
    W[:n, :n] = h * A
    W[:n, n:2 * n] = np.eye(n)
    W[n:2 * n, 2 * n:] = np.eye(n)
    E = scipy.linalg.expm(W)
    P1, P2 = h * E[:n, n:2 * n], h * E[:n, 2 * n:]
    return P1, P1 - P2 - P2 @ A @ P1, P2


def step(f, t, x: ca.MX, h: float, matrices) -> ca.MX:
    """One ETD2RK step of x' = f(t, x) from t to t + h (CasADi expressions); ``matrices``:
    step_matrices(A, h) as CasADi constants, made once for the loop."""
    P1, R, P2 = matrices
    f0 = f(t, x)
    return x + ca.mtimes(R, f0) + ca.mtimes(P2, f(t + h, x + ca.mtimes(P1, f0)))
