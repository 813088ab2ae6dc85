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

The steps run in compiled code: the tick loop of modelgen/tickloop.c, linked into every
generated library, called here once per chunk of ticks (:class:`TickLoop`).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import numpy as np
import scipy.linalg

from .plant import PlantError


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


class TickLoop:
    """The compiled etd2 tick loop of one generated library (``csisynth_etd2_chunk``).

    ``sizes``: (n_x, n_zd, n_u, n_p, n_y) of the manifest, checked against the library's
    functions. :meth:`run` integrates whole ticks with step matrices set by :meth:`set_step`."""

    def __init__(self, library: Path, sizes: tuple[int, int, int, int, int], base_tick: float):
        lib = ctypes.CDLL(str(library))
        built = (ctypes.c_long * 6)()
        try:
            lib.csisynth_sizes(built)
            self._chunk = lib.csisynth_etd2_chunk
        except AttributeError:
            raise PlantError(f"{library}: no etd2 tick loop in this library (made by an older csisynth); "
                             f"regenerate") from None
        if tuple(built) != (*sizes, 2):  # outputs gives (y, xdot)
            raise PlantError(f"{library}: vector sizes {tuple(built)[:5]} (outputs: {built[5]}) differ from the "
                             f"manifest's {tuple(sizes)} (outputs: 2); regenerate")
        vec = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        self._chunk.argtypes = [vec, vec, vec, ctypes.c_double, ctypes.c_int, ctypes.c_int, ctypes.c_long,
                                ctypes.c_int, vec, vec, vec, vec, vec, vec, vec]
        self._chunk.restype = ctypes.c_int
        self.sizes, self.base_tick = sizes, base_tick
        self._matrices: tuple[np.ndarray, ...] | None = None
        self._substeps = self._steps = 0

    def set_step(self, A: np.ndarray, substeps: int, steps: int) -> None:
        """Step matrices for the Jacobian A: ``steps`` ETD2RK steps per output substep,
        ``substeps`` output samples per tick."""
        if A.shape != (self.sizes[0],) * 2:
            raise ValueError(f"Jacobian of shape {A.shape}, expected {(self.sizes[0],) * 2}")
        h = self.base_tick / (substeps * steps)
        # column-major, as the loop's matrix-vector products read them
        self._matrices = tuple(np.ascontiguousarray(m.T) for m in step_matrices(A, h))
        self._substeps, self._steps = substeps, steps

    def run(self, x, zd, k0: int, n: int, u, p):
        """Ticks k0 .. k0 + n - 1 from (x, zd): (x at the end, zd held in each tick (n, n_zd),
        states (n m, n_x) and outputs (n m, n_y) at the start of each output substep).
        Raises RuntimeError if a generated function fails."""
        if self._matrices is None:
            raise RuntimeError("TickLoop.run before set_step")
        nx, nz, nu, n_p, ny = self.sizes
        m = self._substeps
        x, zd = np.array(x, dtype=float).reshape(-1), np.array(zd, dtype=float).reshape(-1)
        u, p = np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(p, dtype=float)
        if (x.size, zd.size, u.size, p.size) != (nx, nz, nu, n_p):
            raise ValueError(f"sizes of x, zd, u, p {(x.size, zd.size, u.size, p.size)}, expected {(nx, nz, nu, n_p)}")
        x_log, y_log, zd_log = np.empty((n * m, nx)), np.empty((n * m, ny)), np.empty((n, nz))
        status = self._chunk(*self._matrices, self.base_tick, m, self._steps, k0, n, x, zd, u, p,
                             x_log, y_log, zd_log)
        if status < 0:
            raise MemoryError("etd2 tick loop: out of memory for its work arrays")
        if status:
            raise RuntimeError(f"a generated function failed in tick {k0 + status - 1}")
        return x, zd_log, x_log, y_log
