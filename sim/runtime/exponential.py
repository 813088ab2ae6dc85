"""Exponential time differencing for the tick loop (Cox and Matthews 2002; Hochbruck and
Ostermann 2010).

At the start of a run the plant x' = f(t, x) is split into its Jacobian A there and the
rest, N(t, x) = f(t, x) - A x. With the step h and P_k = h phi_k(h A), where
phi_1(z) = (e^z - 1) / z, phi_2(z) = (e^z - 1 - z) / z^2, phi_3(z) = (e^z - 1 - z - z^2/2) / z^3,
the steps are those of the exponential Adams method that takes N quadratic in time through
its values at the last three steps (ETD3),

    x_next = e^(hA) x + P1 N_n + P2 (N_n - N_n-1) + (P3 + P2 / 2) (N_n - 2 N_n-1 + N_n-2),

with one right-hand side a step (the outputs' xdot at each output sample). Where the
history is shorter, ETD2 (the same through N_n and N_n-1) and ETD2RK (two right-hand sides,
no history: a = e^(hA) x + P1 N(t, x), x_next = a + P2 (N(t + h, a) - N(t, x))) take the
step. In f alone (e^(hA) = I + P1 A, P2 A = P1 / h - I, P3 A = P2 / h - I / 2), with
d = x - x1, D = d - (x1 - x2) and the f of the last steps f1, f2:

    ETD3:    x + d + D + P1 (f - (d + D / 2) / h) + P2 (f - f1 + (f - 2 f1 + f2) / 2 - D / h)
             + P3 (f - 2 f1 + f2)
    ETD2:    x + d + P1 (f - d / h) + P2 (f - f1)
    ETD2RK:  a = x + P1 f,  x_next = x + R f + P2 f(t + h, a),  R = P1 - P2 - P2 A P1

The linear dynamics in A (the structural modes up to 16 Hz and the stiff drive modes, up
to some 80 Hz on UARS) are integrated exactly whatever h; the error is third order in how
N varies over the steps (the rigid body's nonlinear terms, the drift of A along the run,
the kinematic drivers' forcing), as long as N is smooth over the step and its history. So
the history restarts (ETD2RK, then ETD2) at the first step of a run, after an update that
changed a held input the ode reads, and at the *kinks* of the forcing. A step with kinks
inside is split at each (to 1/KINK_RESOLUTION of the step, up to MOST_SPLITS of them: two
analog delays' kinks, a pulse's end and a switch's crossing may share a step) into ETD2RK steps
from kink to kink, and the step after is ETD2RK again. Without that, the chord through a kink
leaves every pulse a small error in the momentum it exchanges, which adds up into the rigid
body's drift (measured on mls-scan with ETD2RK alone: 3.8 % of the roll drift at 32-ms steps,
none left with the kinks on step boundaries).

The kinematic drivers' cycloid pulses (the MLS scan) are taken in closed form: a pulse's
acceleration is a_j sin(omega (t - start_j)), omega = 2 pi / step_time, and the ode is affine in
it (the inverse dynamics), f = f_smooth + a_j sin(omega (t - start_j)) v, with v the response at
the run's start (:func:`csisynth.runtime.run.driver_responses`). The steps take f less that
forcing and add its integral over the step, a_j (cos phi S + sin phi C), phi the phase at the
step's start, S and C the integrals of e^((h - s) A) v sin / cos (omega s) (:func:`cycloid_integrals`).
Their starts and ends split the steps they fall inside, but on a step's start (UARS's forward
steps, every 2.048 s) the history goes on: what stays in the rest is the response's drift with
the angle the pulses move (1e-5 of it on UARS), whose slope jump is far below the third-order
error. Extrapolated through the steps instead, the 1-s cycloids put the 32-ms steps' local error
estimate 300 times over reltol 1e-8 (the control then took 8-ms steps while a pulse ran) and the
final quaternion of 700 s of mls-scan 3.8e-6 off CVODES at 1e-10; in closed form 2e-8.

The stepper blocks' rate pulses are rectangular: the rate jumps at each pulse's start and
end, anywhere inside a step, and the update holds their start times for the tick. The ode
is affine in a stepper's rate r(t), f = f_smooth + B r(t), so the steps take f - B0 r(t)
(B0: the response at the run's start, :func:`csisynth.runtime.run.stepper_pulses`) and add
the integral of B0 r(t) over the step in closed form, sum of (+-) g(t + h - edge) with
g(sigma) = sigma phi_1(sigma A) B0 (:class:`PulseTable`). The motor angles, which integrate
the rate alone, are then the commanded ones to round-off; a step with an edge inside is an
ETD2RK step and the history restarts after it, since the small rest (B(x) - B0) r(t) still
jumps there. Edges that touch to round-off (back-to-back pulses at the highest rate) are
read on the step's side, never in their ulp-wide gap or overlap.

An analog delay block's output is the linear interpolation at t - tau of its input recorded at
every tick: its slope breaks where t - tau is a tick, at the same fraction of every tick, known
before the steps like the pulse edges (:func:`csisynth.runtime.run.delay_kinks`). They are kinks
of the plan (the step split there, the history restarted); an update's new samples restart
nothing (:func:`csisynth.runtime.run.delay_samples`: the output and its slope go on through the
tick). Told nothing, the chords through them leave the error second order (measured on a
delayed roll-rate damper, tests/test_etd_breaks.py: the error divided by 0.6 to 13 where the step
halves, by 7.6 to 8.3 with the splits, from the default four steps a tick to 128). A kink goes to
the nearest 1/64 of its step: exact where tau is a whole multiple of h / 64 (on 0.128-s ticks
with four steps each, of half a millisecond), else moved by h / 128 at most, a second-order rest
below the third-order error on that damper down to 2-ms steps (tau = 0.3003141 s: ratios 7.8 to
8.9, then 5.7 to 1-ms steps); where the steps are otherwise exact (a lag driven by the delay
alone) it is what remains, 1/20 to 1/400 of the chords' error. Each split restarts the history,
which costs where the rest is large and the delayed forcing small (a flexible observatory with a
weak delayed rate damper: twice the error of the same run without the splits).

The crossings of the ode's switches on the state (saturations of wheels and thrusters, limits)
are located after each chunk and the chunk taken again with the step split there
(:meth:`csisynth.runtime.run.Stepper._locate_switches`). The multistep steps extrapolate N
from the last steps, so h must stay a small fraction of the periods N varies with: at one
step per 0.128-s tick a 2.9-Hz boom's motion came out 33 % off (ETD2RK alone: 12 %), at
32 ms UARS's within 0.2 %. With fixed steps there is no error control and no
re-linearisation: `make bench` measures the error against CVODES; where the geometry moves
far from the start's (HALOE's gimbal by 0.6 rad in haloe-sunrise) the frozen A leaves the
error growing. The matrices depend on the run's parameters and initial state (a Monte Carlo
dispersion of a modal frequency changes A), so they are computed per run.

Error control (:class:`ErrorControl`, ``integrator.etd_error_control``): each ETD3 step's local
error is estimated by the next term of the exponential Adams method, ETD4 - ETD3 =
G3 (N_n - 3 N_n-1 + 3 N_n-2 - N_n-3), G3 = P4 + P3 + P2 / 3 (it matches the local error of a
step from the exact history to two digits on a pendulum's swing), in CVODES's weighted RMS norm
at reltol / abstol. A restart of a smooth piece takes two ETD2RK steps, each as n_r substeps
(1 to 16), and their error is estimated after them, at the first ETD3 step, by what ETD3 adds to
ETD2 there, G2 (N_n - 2 N_n-1 + N_n-2), G2 = P3 + P2 / 2, times 0.4 / n_r^2 (two ETD2RK steps of
n_r substeps err by h^3 N'' / (6 n_r^2) where the ETD2 step that G2 estimates errs by
5 h^3 N'' / 12): where that exceeds 1 the tick is taken again with twice the substeps (a restart
that began in the tick before is kept, its estimate doubling the substeps of the next), and where
a quarter of it stays below 0.1 the restarts from the next tick on take half as many (never within
a tick, which two restarts would otherwise trade back and forth for ever). A step across a stepper
pulse's edge is one ETD2RK step, as with fixed steps (with the restarts' substeps: sad-steady at
reltol 1e-8 took 250 081 right-hand sides, with one step 145 795). So a hard restart (a
thruster's onset) takes fine substeps without shortening every step of
the next ticks, and an easy one costs what the fixed steps' restart costs. Where an update changes
a held input, the history is not restarted but takes the jump of the smooth rest there,
f(t_k, x, zd_new) - f(t_k, x, zd_old), added to its f (exact where the ode is affine in the held
input with a coefficient that does not vary over the history's steps; the estimate sees the
rest). The history holds six steps, so that a longer step keeps it: a doubled step takes its
every other step (a halved step restarts it: the step is halved where N is not resolved at the
longer one, so that no interpolation of its N there can be trusted; on orbit-adjust at reltol
1e-8 the cubic through the history's N at the midpoints took 135 508 steps, the restart 128 468). A tick
that fails is taken again from its start: with the Jacobian there if its drift from the one in
use alone would fail the test (G3 (A_new - A) D3x, the steps in f alone hold for any A, so the
history stays valid; A_new D3x by one forward derivative, the whole Jacobian made only if it is
taken; the history's D3x taken to the step in use as h^3 where its steps are of another
length), or, for a failed restart (too short a history to tell), if the
Jacobian is 64 ticks old, or where a halved step would add more steps until the next try of a
longer one (32 ticks) than a new Jacobian costs (its step matrices, on UARS some 1000 steps'
worth); else with half the step (on orbit-adjust at reltol 1e-8, 128 468 steps halving where the
Jacobian was due, 45 108 with these two rules). At every 32nd
tick the step doubles when every estimate since stayed below 0.3, once more for each factor 16
below. The steps split at a kink or taken across a stepper pulse's edge carry no estimate. The
step matrices of one Jacobian come from one :class:`PhiTable` for all the step lengths of the
tick grid, so the control's changes of step cost products, not a matrix exponential.

Measured on 700 s of mls-scan against CVODES at 1e-10 (`make bench`, row E): reltol 1e-6 takes
the fixed steps' 21 876 (32 ms) with one re-linearisation, 3e-8 off in the quaternion; 1e-8
some 31 000 steps, 10 re-linearisations, 2.6e-9 off, some three times the fixed steps' CPU. Where
the history restarts often (the stepper blocks' pulse edges in haloe-sunrise and all-payloads,
a thruster's onset in orbit-adjust) and where the rest varies fast (the burn's onset and end
in orbit-adjust) the control costs more than the fixed steps (see the README), so it is not
the default. The stepper blocks' edges are restarts, not carried into the history like an
update's jump: the rest there, (B(x) - B0) r(t), is not small on UARS (HALOE's gimbal moves
0.6 rad: the response of the instrument module's modes changes by up to five times B0's entry
there) and varies with the state over the history's steps, so a carried jump leaves the
history's stiff components off by more than the tolerance whatever the step (measured: the
control then shortened haloe-sunrise's steps a hundredfold at reltol 1e-6).

The steps run in compiled code: the tick loop of modelgen/compiler/tickloop.c, linked into every
generated library, called here once per chunk of ticks (:class:`TickLoop`).
"""

from __future__ import annotations

import ctypes
import logging
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.linalg

from csisynth.runtime.plant import PlantError

log = logging.getLogger(__name__)


def _product(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a b of two matrices, or of two stacks (1 + r, n, n) of dual matrices (a value, then its
    derivatives along r directions): (X + e Y)(X' + e Y') = X X' + e (X Y' + Y X')."""
    if a.ndim == 2:
        return a @ b
    out = np.empty((len(a), a.shape[1], b.shape[2]))
    out[0] = a[0] @ b[0]
    out[1:] = a[0] @ b[1:] + a[1:] @ b[0]
    return out


class PhiTable:
    """The step matrices of the Jacobian A for the steps j ``unit``, j = 1, 2, .. up to ``top``.

    U(a) = (e^(aA), a phi_1(aA), .., a^4 phi_4(aA)) is the first block row of exp(a W),
    W = [[A, I, 0, 0, 0], [0, 0, I, 0, 0], .., [0, 0, 0, 0, 0]], so U(a + b) follows from U(a)
    and U(b) by five products (:meth:`_compose`). U(b) for b = unit / 2^s, with b ||A_b||_1 <= 1/2,
    comes from the Taylor series of each block (TAYLOR_TERMS products of n x n matrices, 1/2^14 / 14!
    = 7e-16 left), then its doublings up to ``top``; any j unit is a product of those. A_b = D^-1 A D is A
    balanced (LAPACK's gebal, scaling only: UARS's ||A||_1 of 1e6 becomes 1.5e3, against a spectral
    radius of 500 rad/s), phi_k(A) = D phi_k(A_b) D^-1. Every step length
    of the tick grid (unit times a power of two) reads the same table, so the error control's
    changes of step cost no matrix exponential.

    ``A`` may also be a stack (1 + r, n, n) of A and r directions dA_i: then every matrix of the
    table is a stack of its value and its Frechet derivatives along them (the same operations on
    dual numbers, :func:`_product`; the value as from A alone), at 1 + 2 r products of n x n per
    product where the block-triangular [[A, dA_i], [0, A]] would take 8 per direction."""

    TAYLOR_TERMS = 13

    def __init__(self, A: np.ndarray, unit: float, top: float, order: int = 4):
        self.A, self.unit, self.order = A, unit, order
        value = A[0] if A.ndim == 3 else A
        balanced, (d, _) = (
            scipy.linalg.matrix_balance(value, permute=False, separate=True) if value.size else (value, (1, 0))
        )
        self._scale = np.outer(d, 1 / d) if value.size else np.ones((0, 0))  # D . D^-1, elementwise
        norm = float(np.linalg.norm(balanced, 1)) if value.size else 0.0
        if A.ndim == 3:  # the directions balanced alike (D holds powers of 2: exact)
            balanced = np.concatenate([balanced[None], A[1:] / self._scale])
        self._shift = max(0, math.ceil(math.log2(2 * unit * norm))) if norm > 0 else 0
        b = unit / 2**self._shift
        self._doublings = [(b, self._taylor(balanced, b, order))]  # U(2^k b) of A_b
        while 2 ** len(self._doublings) * b <= top * (1 + 1e-12):
            a, u = self._doublings[-1]
            self._doublings.append((2 * a, self._compose(u, u, a)))

    @classmethod
    def _taylor(cls, A: np.ndarray, b: float, order: int):
        """U(b) by its Taylor series: F_k(b) = b^k sum_j (bA)^j / (j + k)!, E = F_0, k <= order."""
        term = np.zeros_like(A)
        if A.ndim == 3:
            term[0] = np.eye(A.shape[-1])
        else:
            term = np.eye(A.shape[-1])
        sums = [np.zeros_like(A) for _ in range(order + 1)]
        for j in range(cls.TAYLOR_TERMS + 1):
            for k in range(order + 1):
                sums[k] += term / float(math.factorial(j + k))
            if j < cls.TAYLOR_TERMS:
                term = _product(term, b * A)
        return tuple(b**k * sums[k] for k in range(order + 1))

    @staticmethod
    def _compose(u, v, b: float):
        """U(a + b) from U(a) = u and U(b) = v: F_k(a + b) = E(a) F_k(b) + sum_j b^(k-j) / (k-j)! F_j(a)
        (the lower block rows of exp(b W) are [I, b I, b^2 I / 2, ..] shifted)."""
        E = u[0]
        out = [_product(E, v[0])]
        for k in range(1, len(u)):
            out.append(_product(E, v[k]) + sum(b ** (k - j) / math.factorial(k - j) * u[j] for j in range(1, k + 1)))
        return tuple(out)

    def phi(self, j: int) -> list[np.ndarray]:
        """[P1, .., P_order] of the step a = j unit: P_k = a phi_k(a A)."""
        total, units = None, j << self._shift
        if units >= 2 ** len(self._doublings):
            raise ValueError(f"step {j} x {self.unit:g} s beyond the table's {self._doublings[-1][0]:g} s")
        for k, (b, v) in enumerate(self._doublings):
            if units >> k & 1:
                total = v if total is None else self._compose(total, v, b)
        a = self.unit * j
        return [self._scale * total[k] / a ** (k - 1) for k in range(1, self.order + 1)]

    def matrices(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P1, R, P2, P3) of the step a = j unit: P_k = a phi_k(a A) and R = P1 - P2 - P2 A P1."""
        P1, P2, P3, *_ = self.phi(j)
        return P1, P1 - P2 - _product(_product(P2, self.A), P1), P2, P3


class PulseTable:
    """g(sigma) = sigma phi_1(sigma A) B for 0 <= sigma <= h, for the columns of B (the responses
    of the ode to the stepper blocks' unit rate pulses), as the tick loop evaluates it: at
    sigma = i hq + delta (hq = h / q, 0 <= delta < hq)

        g(sigma) = F1(i hq) B + sum_k delta^(k+1) / (k+1)! E(i hq) A^k B,  k = 0 .. m - 1,

    (F1(a + b) = E(a) F1(b) + F1(a), and the Taylor series of F1(delta)). The vectors come from
    one matrix exponential of hq [[A, B / beta], [0, 0]] (E and F1(hq) B / beta in its first block row,
    beta scaling the block to A's norm) and q products with it. q puts the spectral radius of hq A
    at 1 at most and m = TAYLOR_TERMS leaves 1/25! of it; since a non-normal A can make the
    terms grow beyond that (UARS: ||A||_1 is 2000 times the spectral radius), the series over
    one whole hq is checked against the next table entry, and q doubled until they agree to
    1e-12.

    Parameters
    ----------
    A : (n, n) the Jacobian (1/s), or a stack (1 + r, n, n) of it and r directions (:class:`PhiTable`).
    B : (n, S) the responses (state units / s per unit pulse), or a stack (1 + r, n, S) of them and their
        derivatives along the directions; then the table is a stack of the values' and their derivatives'.
    h : the step (s).
    fewest : the fewest table entries q (tables that must share one grid).
    """

    TAYLOR_TERMS = 24

    def __init__(self, A: np.ndarray, B: np.ndarray, h: float, fewest: int = 8):
        value = A[0] if A.ndim == 3 else A
        rho = float(np.max(np.abs(np.linalg.eigvals(value)))) if value.size else 0.0
        self.m, q = self.TAYLOR_TERMS, max(fewest, int(np.ceil(rho * h)))
        while True:
            self.q, self.hq = q, h / q
            self.table = self._build(A, B)
            w = np.r_[1.0, np.cumprod(self.hq / np.arange(1, self.m + 1))]  # the series over the last hq
            series = np.einsum("k,...skn->...sn", w, self.table[..., -2, :, :])
            mismatch = np.max(np.abs(series - self.table[..., -1, 0, :]))
            scale = max(np.max(np.abs(self.table[..., -1, 0, :])), 1e-300)
            if mismatch <= 1e-12 * scale or q >= 1 << 16:
                break
            q *= 2
        self.accuracy = mismatch / scale

    def _build(self, A, B):
        """The table (S, q + 1, m + 1, n); of stacks A (1 + r, n, n), B (1 + r, n, S) of values and
        directions (:class:`PhiTable`), (1 + r, S, q + 1, m + 1, n): the values' and their derivatives
        (the exponential's by scipy's expm_frechet)."""
        single = A.ndim == 2
        A, B = (A[None], B[None]) if single else (A, B)
        r, n, S, m = A.shape[0], B.shape[1], B.shape[2], self.m
        norm = np.linalg.norm(B[0], 1)
        beta = norm / np.linalg.norm(A[0], 1) if norm > 0 and np.any(A[0]) else 1.0
        aug = np.zeros((r, n + S, n + S))
        aug[:, :n, :n], aug[:, :n, n:] = A, B / beta
        step = np.empty_like(aug)
        step[0] = scipy.linalg.expm(aug[0] * self.hq)
        for i in range(1, r):
            step[i] = scipy.linalg.expm_frechet(aug[0] * self.hq, aug[i] * self.hq, compute_expm=False)
        E, F1B = step[:, :n, :n], step[:, :n, n:] * beta
        M = np.zeros((r, n, S, m + 1))  # per stepper: F1(i hq) B, then E(i hq) A^k B
        M[..., 1] = B
        for k in range(2, m + 1):
            M[..., k] = _product(A, M[..., k - 1])
        rows = [M.reshape(r, n, -1)]
        for _ in range(self.q):
            nxt = _product(E, rows[-1])
            nxt[..., :: m + 1] += F1B
            rows.append(nxt)
        table = np.stack(rows, axis=1).reshape(r, self.q + 1, n, S, m + 1).transpose(0, 3, 1, 4, 2)
        return np.ascontiguousarray(table[0] if single else table)

    def g(self, s: int, sigma: float) -> np.ndarray:
        """g of stepper s at sigma (s), as the loop evaluates it."""
        i = min(int(sigma / self.hq), self.q)
        delta = sigma - i * self.hq
        w = np.r_[1.0, np.cumprod(delta / np.arange(1, self.m + 1))]
        return w @ self.table[s, i]


KINK_RESOLUTION = 64  # a step with kinks inside is split at the nearest 64th of it to each
# under error control a restart's steps take up to 2^RESTART_HALVINGS substeps (MOST_RESTART_SUBSTEPS of tickloop.c)
RESTART_HALVINGS = 4


MOST_SPLITS = 5  # kinks a step is split at, at most (the earliest, if more): a plan entry packs them, 64^5 = 2^30


def kink_plan(kinks, t0: float, h: float, n_steps: int, edges=()) -> np.ndarray:
    """One entry per step of h from t0 (s): -1 for a smooth step, 0 for a kink at its start, > 0
    for kinks inside it at j_1 < j_2 < .. (up to MOST_SPLITS, the later ones dropped with a
    warning) KINK_RESOLUTION-ths of it (each at the nearest), packed as j_1 + j_2 Q + j_3 Q^2 + ..
    (Q = KINK_RESOLUTION; one kink: j_1; the loop steps from kink to kink, :func:`split_pieces`).
    ``edges``: breaks of a forcing the loop integrates in closed form (the kinematic drivers'
    pulses), which need a split where they fall inside a step but no restart where they fall on a
    step's start."""
    q = KINK_RESOLUTION
    times = np.concatenate([np.asarray(kinks, dtype=float), np.asarray(edges, dtype=float)])
    r = (times - t0) / h
    closed = np.arange(times.size) >= len(kinks)
    i = np.floor(r).astype(np.int64)
    j = np.rint((r - i) * q).astype(np.int64)
    i[j == q] += 1
    j[j == q] = 0
    keep = (i >= 0) & (i < n_steps) & ~(closed & (j == 0))
    plan = np.full(n_steps, -1, dtype=np.intc)
    plan[i[keep & (j == 0)]] = 0
    inside = np.unique(i[keep & (j > 0)] * q + j[keep & (j > 0)])  # step q + position, sorted, once each
    if inside.size:
        steps, first = np.unique(inside // q, return_index=True)
        rank = np.arange(inside.size) - np.repeat(first, np.diff(np.r_[first, inside.size]))  # its order in the step
        digits = np.where(rank < MOST_SPLITS, inside % q * q ** np.minimum(rank, MOST_SPLITS), 0)
        if (dropped := int(np.sum(rank >= MOST_SPLITS))) > 0:
            log.warning(
                f"etd: {dropped} kinks beyond the first {MOST_SPLITS} of a step (in the steps of {h:g} s from "
                f"t = {t0:g} s) are not split at: the result is second order there"
            )
        plan[steps] = np.add.reduceat(digits, first)
    return plan


def split_pieces(entry: int) -> np.ndarray:
    """The lengths (KINK_RESOLUTION-ths of the step) of the ETD2RK steps a plan entry > 0 of
    :func:`kink_plan` splits its step into, in order."""
    q, cuts = KINK_RESOLUTION, [0]
    while entry:
        cuts.append(entry % q)
        entry //= q
    return np.diff([*cuts, q])


def split_lengths(plan: np.ndarray) -> np.ndarray:
    """Every length (KINK_RESOLUTION-ths of the step) of the pieces of a plan's split steps, sorted."""
    pieces = [split_pieces(int(e)) for e in np.unique(plan[plan > 0])]
    return np.unique(np.concatenate(pieces)) if pieces else np.zeros(0, dtype=np.int64)


TICK_LOOP_VERSION = 7  # csisynth_etd_version() of modelgen/compiler/tickloop.c that this module calls
HISTORY_STEPS = 6  # HISTORY of tickloop.c: the steps of x and f the multistep history holds
HISTORY_HEADER = 4  # HISTORY_HEADER of tickloop.c: the history's values before its steps


def history_size(nx: int) -> int:
    """The length of the loop's history array (its steps, their length, the restarts' substeps, the last
    restart's, then x and f of HISTORY_STEPS steps)."""
    return HISTORY_HEADER + 2 * HISTORY_STEPS * nx


def has_tick_loop(library: Path) -> bool:
    """Whether a generated library has the etd tick loop this module calls."""
    try:
        return ctypes.CDLL(str(library)).csisynth_etd_version() == TICK_LOOP_VERSION
    except (AttributeError, OSError):
        return False


@dataclass(frozen=True)
class ErrorControl:
    """etd's error control (:meth:`TickLoop.run`).

    Parameters
    ----------
    reltol, abstol : the local error tolerances, as CVODES reads them (weighted RMS norm of the
        estimate with weights 1 / (reltol |x_i| + abstol), abstol in each state's unit).
    jacobian : (t, x, zd) -> A, the Jacobian of the ode at time t (s) and state (x, zd), for the
        re-linearisation.
    fewest, most : the range of steps per output substep the control moves in (powers of two
        times ``fewest``).
    jacobian_times : (t, x, zd, v) -> A v, the Jacobian's product with a vector v (one forward
        derivative), for the test whether to re-linearise without the whole Jacobian (None: from
        ``jacobian``).
    """

    reltol: float
    abstol: float
    jacobian: Callable[[float, np.ndarray, np.ndarray], np.ndarray]
    fewest: int = 1
    most: int = 1024
    jacobian_times: Callable[[float, np.ndarray, np.ndarray, np.ndarray], np.ndarray] | None = None


HALVINGS = 3  # the table of a Jacobian under error control serves steps down to 1/2^3 of the first
DRIFT_SHARE = 1.0  # a failed tick re-linearises if the Jacobian's drift alone would fail the test, else the step
# halves (a new Jacobian costs its step matrices, some 1000 steps on UARS; a halved step for GROW_TICKS ticks some
# 100). Measured on mls-scan at reltol 1e-8: a quarter took 20 re-linearisations and 30 560 steps, 1.0-1.25 s of CPU,
# the whole tolerance 10 and 30 988 steps, 0.85-0.90 s, the final quaternion 2.6e-9 off CVODES at 1e-10 either way.

# RELINEARISATION_STEPS: the steps a new Jacobian's step matrices cost, as measured on UARS (110 states: 25-30 ms
# against 14-28 us a step) and taken for every model: on a smaller one a new Jacobian costs fewer steps, so a failed
# tick halves its step where re-linearising would be cheaper (more steps, the same error)
RELINEARISATION_STEPS = 1000
JACOBIAN_AGE = 64  # ticks: a failed restart re-linearises if the Jacobian is this old
GROW_TICKS = 32  # the control tries a longer step at each multiple of these ticks, if it may
GROW_BELOW = 0.3  # ... when every estimate since the last try stayed below this. ETD3's local error goes as h^4 where
# the rest N is smooth on the step's scale, but on UARS the estimates fall by 3 to 4 only per halving (modes near
# 1 / h keep them up), so a stricter bound (1/16) never gives the step back; a longer step that fails costs one tick
# taken again (a try every GROW_TICKS: some 3 % at worst)


CYCLOID_RCOND = 1e-10  # A - i omega_k with a reciprocal condition below this: the augmented exponential instead


def cycloid_factors(A: np.ndarray, omega: np.ndarray) -> list[tuple | None]:
    """For each driver k the LU factors of A - i omega_k (:func:`cycloid_integrals`' solves), None where
    it is near singular (reciprocal condition at most CYCLOID_RCOND). They depend on A and omega only:
    made once per Jacobian, they serve every step length (each factorisation some 0.1 s on UARS's 110
    states under load, threaded OpenBLAS).

    Parameters
    ----------
    A : (n, n) the Jacobian (1/s).
    omega : (D,) the cycloids' angular frequencies (rad/s)."""
    n, out = A.shape[0], []
    for w in omega:
        shifted = A - 1j * w * np.eye(n)
        with warnings.catch_warnings():  # an exactly singular A - i omega_k: rcond 0 below, the exponential then
            warnings.simplefilter("ignore", scipy.linalg.LinAlgWarning)
            lu, piv = scipy.linalg.lu_factor(shifted, check_finite=False)
        rcond, _ = scipy.linalg.lapack.zgecon(lu, np.linalg.norm(shifted, 1))
        out.append((lu, piv) if rcond > CYCLOID_RCOND else None)
    return out


def cycloid_integrals(
    A: np.ndarray, V: np.ndarray, omega: np.ndarray, a: float, P1: np.ndarray, factors: list | None = None
) -> np.ndarray:
    """(D, 2, n): for each driver k the integrals over a step of a (s) of the response to its
    cycloid's acceleration, S_k = int_0^a e^((a - s) A) v_k sin(omega_k s) ds and C_k the same with
    the cosine: C_k + i S_k = (A - i omega_k)^-1 (e^(aA) - e^(i omega_k a)) v_k, with e^(aA) v = v + P1 A v
    (P1 = a phi_1(aA)). Where A - i omega_k is near singular (a mode undamped at the cycloid's
    frequency; reciprocal condition below CYCLOID_RCOND), from the matrix exponential of the augmented
    system y' = A y + v_k z_1, z' = [[0, omega_k], [-omega_k, 0]] z instead.

    Parameters
    ----------
    A : (n, n) the Jacobian (1/s), or a stack (1 + r, n, n) of it and r directions (:class:`PhiTable`).
    V : (D, n) the responses v_k (state units / s), or a stack (1 + r, D, n) of them and their derivatives.
    omega : (D,) the cycloids' angular frequencies (rad/s).
    a : the step (s).
    P1 : (n, n) a phi_1(aA), or its stack (1 + r, n, n) with its derivatives.
    factors : :func:`cycloid_factors` of (A, omega) (of the value A) if made already.

    Returns
    -------
    (D, 2, n), or with stacks (1 + r, D, 2, n): the integrals and their derivatives along the directions
    (the solves' by the value's factors, the exponentials' by scipy's expm_frechet)."""
    if A.ndim == 3:
        return _cycloid_directions(A, V, omega, a, P1, factors)
    n, D = A.shape[0], len(omega)
    factors = cycloid_factors(A, omega) if factors is None else factors
    out = np.empty((D, 2, n))
    for k in range(D):
        if factors[k] is not None:
            K = scipy.linalg.lu_solve(factors[k], V[k] + P1 @ (A @ V[k]) - np.exp(1j * omega[k] * a) * V[k])
            out[k, 0], out[k, 1] = K.imag, K.real
            continue
        E = scipy.linalg.expm(
            a * _cycloid_system(A, V[k], omega[k])
        )  # z from (0, 1): (sin, cos); from (1, 0): (cos, -sin)
        out[k, 0], out[k, 1] = E[:n, n + 1], E[:n, n]
    return out


def _cycloid_system(A: np.ndarray, v: np.ndarray, omega: float) -> np.ndarray:
    """The augmented system of :func:`cycloid_integrals`: y' = A y + v z_1, z' = [[0, omega], [-omega, 0]] z."""
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n] = A, v
    M[n, n + 1], M[n + 1, n] = omega, -omega
    return M


def _cycloid_directions(A, V, omega, a, P1, factors) -> np.ndarray:
    """:func:`cycloid_integrals` of stacks: K = (A - i omega)^-1 y, y = v + P1 A v - e^(i omega a) v, moves by
    (A - i omega)^-1 (dy - dA K) along a direction (dA, dv, dP1)."""
    n, D = A.shape[-1], len(omega)
    factors = cycloid_factors(A[0], omega) if factors is None else factors
    out = np.empty((len(A), D, 2, n))
    for k in range(D):  # the values as cycloid_integrals gives them, each with its directions
        v, turn = V[0, k], np.exp(1j * omega[k] * a)
        if factors[k] is not None:
            Av = A[0] @ v
            K = scipy.linalg.lu_solve(factors[k], v + P1[0] @ Av - turn * v)
            out[0, k, 0], out[0, k, 1] = K.imag, K.real
            for i in range(1, len(A)):
                dv = V[i, k]
                dy = dv + P1[i] @ Av + P1[0] @ (A[i] @ v + A[0] @ dv) - turn * dv
                dK = scipy.linalg.lu_solve(factors[k], dy - A[i] @ K)
                out[i, k, 0], out[i, k, 1] = dK.imag, dK.real
            continue
        M = a * _cycloid_system(A[0], v, omega[k])
        E = scipy.linalg.expm(M)
        out[0, k, 0], out[0, k, 1] = E[:n, n + 1], E[:n, n]
        for i in range(1, len(A)):
            dM = np.zeros_like(M)
            dM[:n, :n], dM[:n, n] = a * A[i], a * V[i, k]
            dE = scipy.linalg.expm_frechet(M, dM, compute_expm=False)
            out[i, k, 0], out[i, k, 1] = dE[:n, n + 1], dE[:n, n]
    return out


class StepMatrices:
    """The step matrices of one step h = ``scale`` KINK_RESOLUTION table.unit, as the tick loop
    reads them: ``full`` (P1, R, P2, P3, and from a table of order 4 G3, G3 A, G2, G2 A; G3 = P4 + P3 +
    P2 / 3 and G2 = P3 + P2 / 2, the estimates'), column-major; the split steps' (P1, R, P2 of
    j h / KINK_RESOLUTION), made when a plan needs them; the pulse table for the responses B ((S, n_x)
    or None); the kinematic drivers' cycloid
    integrals (:func:`cycloid_integrals`) for the responses V ((D, n_x)) and frequencies omega of the
    step lengths j h / KINK_RESOLUTION, j = 1 .. KINK_RESOLUTION, made when a plan needs them."""

    def __init__(self, table: PhiTable, scale: int, B: np.ndarray | None, drivers=None):
        A = table.A
        self.table, self.scale, self.h = table, scale, scale * KINK_RESOLUTION * table.unit
        P1, P2, P3, *P4 = table.phi(scale * KINK_RESOLUTION)
        R = P1 - P2 - P2 @ A @ P1
        if P4:  # the error estimate's (a table of order 4)
            G3, G2 = P4[0] + P3 + P2 / 3, P3 + P2 / 2
            self.full = np.ascontiguousarray(np.stack([P1, R, P2, P3, G3, G3 @ A, G2, G2 @ A]).transpose(0, 2, 1))
        else:
            self.full = np.ascontiguousarray(np.stack([P1, R, P2, P3]).transpose(0, 2, 1))
        n = A.shape[0]
        self.fractions = np.zeros((KINK_RESOLUTION, 3, n, n))
        self._have = np.zeros(KINK_RESOLUTION, dtype=bool)
        self.pulses = PulseTable(A, B.T, self.h) if B is not None else None
        self._drivers = drivers
        self._factors = None if drivers is None else cycloid_factors(A, drivers[1])  # one set for every length
        D = 0 if drivers is None else len(drivers[1])
        self.forcing = np.zeros((KINK_RESOLUTION + 1, max(D, 1), 2, n))
        self._have_forcing = np.zeros(KINK_RESOLUTION + 1, dtype=bool)
        self._ensure_forcing(KINK_RESOLUTION)

    def _ensure_forcing(self, j: int) -> None:
        if self._drivers is not None and not self._have_forcing[j]:
            V, omega = self._drivers
            P1 = (self.full[0] if j == KINK_RESOLUTION else self.fractions[j, 0]).T  # stored column-major
            a = self.h * j / KINK_RESOLUTION
            self.forcing[j, : len(omega)] = cycloid_integrals(self.table.A, V, omega, a, P1, self._factors)
            self._have_forcing[j] = True

    def ensure_fractions(self, plan: np.ndarray) -> None:
        """The matrices of the split steps of a plan (every piece of each: :func:`split_lengths`)."""
        self.ensure_substeps(split_lengths(plan))

    def ensure_substeps(self, fractions) -> None:
        """The matrices of the steps j h / KINK_RESOLUTION for j in ``fractions``."""
        for j in fractions:
            if not self._have[j]:
                self.fractions[j] = np.stack(self.table.matrices(int(j) * self.scale)[:3]).transpose(0, 2, 1)
                self._have[j] = True
            self._ensure_forcing(int(j))


class TickLoop:
    """The compiled etd tick loop of one generated library (``csisynth_etd_controlled``).

    ``sizes``: (n_x, n_zd, n_u, n_p, n_y) of the manifest, checked against the library's
    functions. :meth:`run` integrates whole ticks with step matrices set by :meth:`set_step`,
    with error control if :meth:`set_step` was given one."""

    def __init__(self, library: Path, sizes: tuple[int, int, int, int, int], base_tick: float):
        lib = ctypes.CDLL(str(library))
        built = (ctypes.c_long * 6)()
        try:
            lib.csisynth_sizes(built)
            self._chunk = lib.csisynth_etd_controlled
            if lib.csisynth_etd_version() != TICK_LOOP_VERSION:
                raise AttributeError
        except AttributeError:
            raise PlantError(
                f"{library}: no etd tick loop in this library (made by an older csisynth); regenerate"
            ) from None
        if tuple(built) != (*sizes, 2):  # outputs gives (y, xdot)
            raise PlantError(
                f"{library}: vector sizes {tuple(built)[:5]} (outputs: {built[5]}) differ from the "
                f"manifest's {tuple(sizes)} (outputs: 2); regenerate"
            )
        vec = np.ctypeslib.ndpointer(np.float64, flags="C_CONTIGUOUS")
        ints = np.ctypeslib.ndpointer(np.intc, flags="C_CONTIGUOUS")
        longs = np.ctypeslib.ndpointer(ctypes.c_long, flags="C_CONTIGUOUS")
        self._chunk.argtypes = [
            *(vec, vec, ctypes.c_int, ints, ints, ctypes.c_double, ctypes.c_int, ctypes.c_int, ctypes.c_long),
            *(ctypes.c_int, vec, vec, vec, vec, vec, vec, vec, vec, longs, ints, vec, vec, vec, ctypes.c_double),
            *(vec, vec, longs, ints, vec, vec, vec, vec),
        ]
        self._chunk.restype = ctypes.c_int
        self.sizes, self.base_tick = sizes, base_tick
        self._start: tuple | None = None
        self.calls = np.zeros(2, dtype=ctypes.c_long)  # outputs (with xdot) and ode evaluated so far

    def set_step(
        self,
        A: np.ndarray,
        held,
        substeps: int,
        steps: int,
        pulses=(),
        control: ErrorControl | None = None,
        drivers=(),
    ):
        """Step matrices for the Jacobian A: ``steps`` steps per output substep, ``substeps``
        output samples per tick; ``held``: which entries of zd the ode reads, whose change at
        an update restarts the multistep history; ``pulses``: for each stepper block whose
        rectangular rate pulses the loop integrates in closed form, (offset of its slots in zd,
        number of slots, pulse length in s, the ode's response to a unit pulse: (n_x,));
        ``control``: error control, ``steps`` then where it starts (None: fixed steps); ``drivers``: for
        each kinematic driver whose cycloid pulses the loop integrates in closed form, (omega (rad/s),
        the ode's response to its acceleration: (n_x,)), the pulses given to :meth:`run`."""
        if A.shape != (self.sizes[0],) * 2:
            raise ValueError(f"Jacobian of shape {A.shape}, expected {(self.sizes[0],) * 2}")
        self._held = np.ascontiguousarray(held, dtype=np.intc)
        if self._held.shape != (self.sizes[1],):
            raise ValueError(f"held flags of shape {self._held.shape}, expected {(self.sizes[1],)}")
        self._substeps, self.control = substeps, control
        n, S = A.shape[0], len(pulses)
        # the responses to the pulses stay those at the run's start: the history's smooth parts took them
        self._B = np.array([b for *_, b in pulses], dtype=float).reshape(S, n) if S else None
        self._pulse_d = np.array([d for _, _, d, _ in pulses] or [0.0])
        self._pulse_B = np.ascontiguousarray(self._B if S else np.zeros(1))
        self._pulse_slots = [v for off, k, *_ in pulses for v in (off, k)]
        D = len(drivers)  # the drivers' responses too stay those at the run's start
        self._drivers = (
            (np.array([v for _, v in drivers]).reshape(D, n), np.array([w for w, _ in drivers])) if D else None
        )
        self._driver_omega = np.ascontiguousarray(self._drivers[1] if D else np.zeros(1))
        self._driver_v = np.ascontiguousarray(self._drivers[0] if D else np.zeros(1))
        self._A, self._phi, self._sets = A, None, {}
        self._use(steps)
        self._start = (A, steps, self._phi, self._sets)
        self.new_history()

    def _use(self, steps: int) -> None:
        """Take ``steps`` steps per output substep from now on, their matrices from the Jacobian's
        table (made again, HALVINGS times finer than needed, when the step is finer than its unit)."""
        h = self.base_tick / (self._substeps * steps)
        if steps not in self._sets:
            if self._phi is None or h / (KINK_RESOLUTION * self._phi.unit) < 1 - 1e-9:
                c = self.control
                finest = h / 2 ** (HALVINGS if c else 0)
                top = self.base_tick / (self._substeps * (min(c.fewest, steps) if c else steps))
                self._phi = PhiTable(self._A, finest / KINK_RESOLUTION, top, 4 if c else 3)
            scale = round(h / (KINK_RESOLUTION * self._phi.unit))
            self._sets[steps] = StepMatrices(self._phi, scale, self._B, self._drivers)
        self.steps = steps

    @property
    def pulses(self) -> PulseTable | None:
        """The pulse table of the current step (None without stepper pulses)."""
        return self._sets[self.steps].pulses

    def new_history(self) -> np.ndarray:
        """The multistep history at a run's start (none): the state :meth:`run` carries from
        chunk to chunk. Resets the error control to the run's start (its Jacobian and step)."""
        if self._start is None:
            raise RuntimeError("TickLoop.new_history before set_step")
        self._A, self.steps, self._phi, sets = self._start
        self._sets = dict(sets)
        self._linearised_at = 0  # the tick whose start the Jacobian is of
        self._worst = 0.0  # the largest estimate since the last try of a longer step
        self.stats = {"steps": 0, "rejected": 0, "relinearised": 0, "shorter": 0, "longer": 0}
        return np.zeros(history_size(self.sizes[0]))

    def control_state(self) -> tuple:
        """The error control's state (its Jacobian, step, statistics), for :meth:`restore_control`:
        a chunk taken again (with a break found in it) starts from the same decisions."""
        return (
            *(self._A, self.steps, self._phi, dict(self._sets)),
            *(self._linearised_at, self._worst, dict(self.stats)),
        )

    def restore_control(self, state: tuple) -> None:
        """Back to a :meth:`control_state`."""
        self._A, self.steps, self._phi, sets, self._linearised_at, self._worst, stats = state
        self._sets, self.stats = dict(sets), dict(stats)

    def run(self, x, zd, k0: int, n: int, u, p, history, kinks=(), y_log=None, runs=None):
        """Ticks k0 .. k0 + n - 1 from (x, zd) and the multistep ``history`` (updated in place;
        undefined after a failure): (x at the end, zd held in each tick (n, n_zd), states
        (n m, n_x) and outputs (n m, n_y) at the start of each output substep, written into
        ``y_log`` if given). ``kinks``: the times (s) where the forcing's rate breaks; ``runs``: the
        kinematic drivers' pulses in the ticks, (driver index in set_step's ``drivers``, start (s),
        end (s), amplitude) per row, amplitude sin(omega (t - start)) times the driver's response,
        whose starts and ends split the steps they fall in (:func:`kink_plan`'s edges).

        With error control, a tick whose estimate exceeds the tolerance is taken again from its
        start: with the Jacobian there if it was made at an earlier tick, else with steps half
        as long; and at each multiple of GROW_TICKS ticks the steps double in length if every
        estimate since stayed below GROW_BELOW (within the control's range). The decisions
        fall on absolute ticks, so the steps do not depend on how the run is cut into chunks.
        Raises RuntimeError if a generated function fails or the tolerance cannot be met with
        the control's shortest step."""
        if self._start is None:
            raise RuntimeError("TickLoop.run before set_step")
        nx, nz, nu, n_p, ny = self.sizes
        m = self._substeps
        x, zd = np.array(x, dtype=float).reshape(-1), np.array(zd, dtype=float).reshape(-1)
        u, p = np.ascontiguousarray(u, dtype=float), np.ascontiguousarray(p, dtype=float)
        if (x.size, zd.size, u.size, p.size) != (nx, nz, nu, n_p):
            raise ValueError(f"sizes of x, zd, u, p {(x.size, zd.size, u.size, p.size)}, expected {(nx, nz, nu, n_p)}")
        if history.shape != (history_size(nx),) or history.dtype != np.float64:
            raise ValueError(f"history must be a float64 array of {history_size(nx)} (TickLoop.new_history)")
        x_log, zd_log = np.empty((n * m, nx)), np.empty((n, nz))
        if y_log is None:
            y_log = np.empty((n * m, ny))
        elif y_log.shape != (n * m, ny) or y_log.dtype != np.float64 or not y_log.flags.c_contiguous:
            raise ValueError(f"y_log must be a C-contiguous float64 array of shape {(n * m, ny)}")
        c = self.control
        tol = np.array([c.reltol, c.abstol] if c else [0.0, 0.0])
        err, stop = np.zeros(n), np.zeros(2, dtype=ctypes.c_long)
        kinks = np.asarray(kinks, dtype=float)
        runs = np.zeros((0, 4)) if runs is None else np.asarray(runs, dtype=float).reshape(-1, 4)
        D = 0 if self._drivers is None else len(self._drivers[1])
        if runs.size and (D == 0 or runs[:, 0].min() < 0 or runs[:, 0].max() >= D):
            raise ValueError(f"driver pulses of drivers {np.unique(runs[:, 0])}, but {D} drivers in set_step")
        driver_ints = np.ascontiguousarray(np.r_[D, len(runs), runs[:, 0]].astype(np.intc))
        run_times = np.ascontiguousarray(np.r_[runs[:, 1], runs[:, 2], runs[:, 3], 0.0])
        self._edges = np.r_[runs[:, 1], runs[:, 2]]
        i = 0
        while i < n:
            k = k0 + i
            length = n - i
            if c and self.steps > c.fewest and self.steps % 2 == 0:  # up to the next try of a longer step
                length = min(length, GROW_TICKS - k % GROW_TICKS)
            done = self._segment(
                x, zd, k, length, u, p, history, kinks, tol, x_log, y_log, zd_log, err, stop, i, driver_ints, run_times
            )
            i += done
            self.stats["steps"] += done * m * self.steps
            if done < length:  # the estimate exceeded the tolerance in tick k0 + i
                if stop[1]:  # a restart's error: the loop takes the tick again with more substeps (their number
                    self.stats["rejected"] += 1  # never falls within a tick, so at most RESTART_HALVINGS times)
                else:
                    self._reject(k0 + i, x, zd, history)  # a new step: the loop makes the history's steps its own
                continue
            if c:
                self._worst = max(self._worst, float(np.max(err[i - done : i], initial=0.0)))
                if (k0 + i) % GROW_TICKS == 0:
                    if self._worst < GROW_BELOW and self.steps > c.fewest and self.steps % 2 == 0:
                        self._use(self._longer(self._worst))
                        self.stats["longer"] += 1
                    self._worst = 0.0
        return x, zd_log, x_log, y_log

    def _longer(self, worst: float) -> int:
        """The steps per output substep after a try of a longer step whose ticks since the last try
        had no estimate above ``worst`` (< GROW_BELOW): half as many, and half again for each factor
        16 that ``worst`` lies below GROW_BELOW (ETD3's h^4), down to the control's ``fewest``, so
        that the step comes back in a few tries after an event that shortened it by much."""
        c, steps = self.control, self.steps // 2
        ratio = GROW_BELOW / max(worst, 1e-300)
        while ratio >= 16 and steps > c.fewest and steps % 2 == 0:
            steps, ratio = steps // 2, ratio / 16
        return steps

    def _segment(
        self, x, zd, k, length, u, p, history, kinks, tol, x_log, y_log, zd_log, err, stop, i, driver_ints, run_times
    ) -> int:
        """Ticks k .. k + length - 1 in one call of the loop, their logs from row i of the
        chunk's: the ticks done (fewer than ``length`` where an estimate exceeded 1)."""
        m, steps = self._substeps, self.steps
        mats = self._sets[steps]
        h = mats.h
        plan = kink_plan(kinks, k * self.base_tick, h, length * m * steps, self._edges)
        mats.ensure_fractions(plan)
        if self.control:  # the restarts' substeps
            mats.ensure_substeps(KINK_RESOLUTION // 2 ** np.arange(1, RESTART_HALVINGS + 1))
        S = 0 if self._B is None else len(self._B)
        q, mm = (mats.pulses.q, mats.pulses.m) if S else (0, 0)
        pulse_ints = np.array([S, q, mm, *self._pulse_slots], dtype=np.intc)
        rows = slice(i * m, (i + length) * m)
        status = self._chunk(
            *(mats.full, mats.fractions, KINK_RESOLUTION, plan, self._held, self.base_tick, m, steps, k, length),
            *(x, zd, history, u, p, x_log[rows], y_log[rows], zd_log[i : i + length], self.calls, pulse_ints),
            *(self._pulse_d, self._pulse_B, mats.pulses.table.ravel() if S else np.zeros(1)),
            mats.pulses.hq if S else 0.0,
            *(tol, err[i : i + length], stop),
            *(driver_ints, self._driver_omega, self._driver_v, mats.forcing, run_times),
        )
        if status < 0:
            raise MemoryError("etd tick loop: out of memory for its work arrays")
        if status:
            raise RuntimeError(f"a generated function failed in tick {k + status - 1}")
        return length if stop[0] < 0 else int(stop[0])

    def _reject(self, k: int, x, zd, history) -> bool:
        """Tick k failed the error test (x, zd, history: its start): re-linearise there if the
        Jacobian's drift since the one in use explains the estimate (:meth:`_drift`), or, where the
        history is too short to tell, if the Jacobian is JACOBIAN_AGE ticks old or older, or where
        halving the step would cost more than a new Jacobian (the steps it adds until the next try of
        a longer step, GROW_TICKS ticks, against RELINEARISATION_STEPS); else halve the step. Whether
        the step changed."""
        c = self.control
        self.stats["rejected"] += 1
        young = k - self._linearised_at < JACOBIAN_AGE
        level = abs(history[0])  # negative: a restart whose error is not estimated yet
        costly = GROW_TICKS * self._substeps * self.steps >= RELINEARISATION_STEPS  # a halving's added steps
        if self._linearised_at != k and (
            self.steps >= c.most
            or costly
            or (not young if level < 3 else self._drift(k, x, zd, history) >= DRIFT_SHARE)
        ):
            self._A = np.asarray(c.jacobian(k * self.base_tick, x, zd), dtype=float)
            self._phi, self._sets = None, {}
            self._use(self.steps)
            self._linearised_at = k
            self.stats["relinearised"] += 1
            self._worst = 0.0
            return False
        if self.steps < c.most:
            self._use(self.steps * 2)
            self.stats["shorter"] += 1
            self._worst = 0.0
            return True
        raise RuntimeError(
            f"etd cannot meet reltol {c.reltol:g} / abstol {c.abstol:g} in tick {k} with "
            f"{self.steps} steps per output sample (the most it takes)"
        )

    def _drift(self, k: int, x, zd, history) -> float:
        """The part of a step's error estimate that the Jacobian's drift from the one in use to A,
        the Jacobian at the start (x, zd) of tick k, makes with the multistep history: G3 (A - A_used) D3x in the
        control's norm (D3x = x - 3 x1 + 3 x2 - x3; the steps in f alone take A x + N = f for
        any A, so the drift enters the estimate G3 (D3f - A D3x) as the change of A times D3x),
        D3x taken to the step in use as (h / h_history)^3 where the history's steps are of another
        length (a failed tick right after a change of step: the loop converts the history at its
        first step, and the tick's start is before it). The history must hold three steps
        (:meth:`_reject` halves the step of a failed restart, whose ETD2RK error is that of its
        second order: a shorter step lowers it by 8 at a fraction of a new Jacobian's cost)."""
        nx, c = x.size, self.control
        x1, x2, x3 = (history[HISTORY_HEADER + i * nx : HISTORY_HEADER + (i + 1) * nx] for i in range(3))
        mats = self._sets[self.steps]
        G3 = mats.full[4].T  # stored column-major
        d3x, t = x - 3 * (x1 - x2) - x3, k * self.base_tick
        moved = c.jacobian_times(t, x, zd, d3x) if c.jacobian_times else c.jacobian(t, x, zd) @ d3x
        est = G3 @ (np.asarray(moved, dtype=float).ravel() - self._A @ d3x) * (mats.h / history[1]) ** 3
        return float(np.sqrt(np.mean((est / (c.reltol * np.abs(x) + c.abstol)) ** 2)))
