"""Constrained multi-parameter tuning in the frequency domain: IPOPT on exact gradients.

Minimise Σ c_i σ_i(p), σ_i the RMS of an error index of a line-of-sight (or any) output under white
noise at a disturbance input (`csisynth.analysis.sensitivity`: exact value and gradient of the
flexible-mode response), subject to requirements on the stability margins of the sampled loop at
named actuators or sensors (`csisynth.analysis.margins`): disk margin >= α, gain margin >= g, phase
margin >= φ, |S| peak <= s, |T| peak <= t, the closed-loop spectral radius <= 1 - ε; and bounds. IPOPT through
``casadi.nlpsol`` (limited-memory Hessian) calls back into NumPy for values and gradients (`_Problem`).

Gradients of the margins. With the loop at a single rate (hyper-period of one tick), the break at
actuator k is H(z) = c (zI - Φ)⁻¹ b, Φ = [[Ad + Bdz Fx, Bdz Fz], [Fx, Fz]], b = [Bdz e_k; 0],
c = [Fx, Fz]_k (`margins.lifted_break`), and S = 1 + H. At a sensor (a plant output read at the readings
R, the break returning reading i) H(z) = c (zI - Φ)⁻¹ b + D with f = Fd 1_R the update's response to the
perturbation, b = [Bdz f; f], c = [Rx, Rz]_i, D = Rd_i 1_R (`margins.SensedMaps`, from the graph
``sensed_update``); their derivatives along each parameter come from that graph's Jacobians differentiated
once more (`_sensed_derivatives`), and everything below holds with dH gaining dD. Each quantity is the
maximum over frequency of |f(S(e^jθ))| (f = S - 1/2 for the disk margin α = 1/max|S - 1/2|, S or 1 - S
for the peaks); at its maximiser θ* (refined by `margins`) the envelope theorem gives
d max|f| / dp = Re(conj(f)/|f| f'(S) dH(θ*)), dH = c R dΦ R b + dc R b + c R db, R = (zI - Φ)⁻¹.
dΦ, db, dc come from the derivatives of the Jacobians A, Bz (ode) and Fx, Fz (update) along each
parameter (CasADi forward mode on their SX graphs) and, for Ad, Bdz = blocks of expm([[A, Bz], [0, 0]] h),
from the Fréchet derivative of the matrix exponential (`scipy.linalg.expm_frechet`).

The jitter gradient is exact for the frequency grid `sensitivity` freezes at the point where it is
evaluated; each evaluation chooses its grid again (from the modes there), so the objective IPOPT sees
agrees with its gradient to the grid's quadrature error (~1e-4 relative in the gradient here).

Jitter terms. `JitterTerm` is the flexible-mode response of the continuous plant (`sensitivity`):
block gains act only in the sampled loop, so their gradient there is zero. `EnvironmentTerm` is the
jitter of the sampled closed loop itself (`sampled_jitter`) under a disturbance environment
(`csisynth.analysis.environment`: PSDs and harmonic lines), so it depends on the block gains: the
disturbance is held over each tick (ZOH) and the spectrum counted up to the loop's Nyquist frequency
π/h (3.9 Hz on UARS; the flexible modes above it are `JitterTerm`'s). Its gradient uses the same tick
Jacobians and Fréchet derivatives as the margins', contracted with the frequency sums once
(`sampled_jitter`), so a gradient costs one evaluation plus a CasADi call per parameter.

In the IPOPT problem each operating point's evaluation computes the tick Jacobians' parameter derivatives
once (`_jacobian_directions`, shared by the jitter and the margins; when CasADi proves those derivatives
independent of the tuned parameters, `_affine_in`, as for block gains of linear laws, once per point for
the whole run), the tick maps once (the first jitter term's serve the margins, and the margins reuse the
jitter's Schur split of the transition) and the margins of all the requirements' loops in one
`margins.margins` call (`_PointMargins`: each loop's margins are the loop-at-a-time ones, the other loops
closed; a spectral-radius requirement is of the modes these breaks see together; the requirements share
each parameter's dΦ). A ``band`` restricts every margin quantity to it (`margins.margins`): a maximum on
the band's edge is at a fixed frequency, and the envelope theorem still gives its derivative.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace
from functools import cache, cached_property

import casadi as ca
import numpy as np
from scipy import linalg

from csisynth.analysis import environment as env
from csisynth.analysis import jitter, linear, margins, sensitivity
from csisynth.analysis.tune import check_max_iter
from csisynth.modelgen.contract import physical
from csisynth.runtime.plant import Plant, PlantError

QUANTITIES = {  # name -> (sense, attribute of margins.LoopMargins, attribute of its frequency)
    "disk_margin": (">=", "disk_margin", "disk_margin_frequency"),
    "gain_margin": (">=", "gain_margin", "gain_margin_frequency"),  # the upper one, a factor
    "phase_margin": (">=", "phase_margin", "phase_margin_frequency"),  # degrees
    # of the closed loop's modes in the loops (`margins.Margins.loop_spectral_radius`: every strictly stable
    # one, and those on the circle the break at the loop sees; in tuning, the breaks of all requirements;
    # with a band, but its excluded modes)
    "spectral_radius": ("<=", None, None),
    "peak_sensitivity": ("<=", "peak_sensitivity", "peak_sensitivity_frequency"),
    "peak_complementary": ("<=", "peak_complementary", "peak_complementary_frequency"),
}


@dataclass(frozen=True)
class MarginSensitivity:
    """A margin quantity of one loop and its derivative with respect to the parameters ``labels``."""

    loop: str
    quantity: str
    value: float
    labels: tuple[str, ...]
    derivative: np.ndarray


@cache
def _jacobian_derivatives(plant: Plant) -> ca.Function:
    """(t, tick, x, zd, u, p, dp) -> directional derivatives along dp of A, Bz, Bu (ode) and Fx, Fz, Fu
    (update)."""
    t, tick, x, zd, u, p = linear.sx_args(plant, "t", "tick")
    dp = ca.SX.sym("dp", p.numel())
    f = plant.linear_graph("ode")(t, x, ca.SX(0, 1), ca.vertcat(p, zd, u), ca.SX(0, 1))[0]
    g = plant.linear_graph("update")(t, tick, x, zd, u, p)
    mats = [ca.jacobian(f, x), ca.jacobian(f, zd), ca.jacobian(f, u), ca.jacobian(g, x), ca.jacobian(g, zd)]
    mats.append(ca.jacobian(g, u))
    return ca.Function("d_jacobians", [t, tick, x, zd, u, p, dp], [ca.jtimes(m, p, dp) for m in mats])


@cache
def _affine_in(plant: Plant, cols: tuple[int, ...]) -> bool:
    """Whether the tick Jacobians are affine in the parameters ``cols`` (their derivatives along them,
    `_jacobian_derivatives`, depend structurally on none of those parameters): then the derivatives at
    an operating point are the same whatever the values of those parameters (block gains in linear
    laws), and a tuning evaluates them once per point."""
    t, tick, x, zd, u, p = linear.sx_args(plant, "t", "tick")
    dq = ca.SX.sym("dq", len(cols))
    dp = ca.SX.zeros(p.numel())
    dp[list(cols)] = dq
    mats = _jacobian_derivatives(plant)(t, tick, x, zd, u, p, dp)
    depends = ca.which_depends(ca.veccat(*mats), p, 1, False)  # per parameter: whether it enters
    return not any(depends[c] for c in cols)


@cache
def _output_derivatives(plant: Plant, rows: tuple[int, ...]) -> ca.Function:
    """(t, x, zd, u, p, dp) -> directional derivatives along dp of the output Jacobians (Cx, Dz, Du) of
    the output components ``rows``."""
    t, x, zd, u, p = linear.sx_args(plant, "t")
    dp = ca.SX.sym("dp", p.numel())
    y = plant.linear_output_graph(t, x, zd, u, p)[list(rows)]
    mats = [ca.jacobian(y, v) for v in (x, zd, u)]
    return ca.Function("d_outputs", [t, x, zd, u, p, dp], [ca.jtimes(m, p, dp) for m in mats])


@cache
def _sensed_derivatives(plant: Plant) -> ca.Function:
    """(t, tick, x, zd, u, p, dp) -> directional derivatives along dp of the sensed maps (Fd, Rx, Rz, Rd) of
    `margins.SensedMaps`: the graph ``sensed_update``'s Jacobians (`margins`), differentiated once more."""
    t, tick, x, zd, u, p = linear.sx_args(plant, "t", "tick")
    dp = ca.SX.sym("dp", p.numel())
    mats = margins._sensed_jacobians(plant)(t, tick, x, zd, u, p)
    return ca.Function("d_sensed", [t, tick, x, zd, u, p, dp], [ca.jtimes(m, p, dp) for m in mats])


def _check_single_rate(plant: Plant) -> None:
    if linear.hyper_period(plant) != 1:
        raise PlantError(
            f"margin gradients need a single-rate loop (hyper-period 1 tick; {plant.name} has "
            f"{linear.hyper_period(plant)})"
        )


def margin_sensitivities(
    plant: Plant, op: linear.OperatingPoint, loop: str, quantity: str, parameters, band=None
) -> MarginSensitivity:
    """The margin ``quantity`` (`QUANTITIES`) of the break at ``loop`` (a scalar held block output, an
    actuator, or a scalar plant output a sampled block reads, a sensor: `margins.loop_breaks`) and its
    exact derivative with respect to ``parameters`` (labels) (module doc); ``band`` (lower, upper)
    rad/s as in `margins.margins` (the quantity sought inside it, the excluded modes out of the spectral
    radius)."""
    if quantity not in QUANTITIES:
        raise PlantError(f"unknown margin quantity {quantity!r} (one of {', '.join(QUANTITIES)})")
    return _PointMargins.of(plant, op, [loop], parameters, band).sensitivity(loop, quantity)


@dataclass(frozen=True)
class _PointMargins:
    """What the margin gradients at one operating point share: the margins of the breaks at ``loops``
    together (each loop's the loop-at-a-time ones, the other loops closed; the spectral radius that of
    the modes these breaks see), the tick maps, the sensed maps if a break is at a sensor, and per
    parameter the tick Jacobians' derivatives (dAd, dBdz, dFx, dFz) and the sensed maps' (dFd, dRx, dRz,
    dRd; None without a sensor)."""

    plant: Plant
    result: margins.Margins
    maps: linear.TickMaps
    sensed: margins.SensedMaps | None
    breaks: dict
    labels: tuple[str, ...]
    derivatives: tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], ...]
    sensed_derivatives: tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None, ...]

    @classmethod
    def of(
        cls, plant: Plant, op: linear.OperatingPoint, loops, parameters, band=None, directions=None, maps=None
    ) -> _PointMargins:
        """``directions``: `_jacobian_directions` at ``op`` if known; ``maps``: `linear.tick_maps` at ``op``
        if known (with any inputs and outputs)."""
        _check_single_rate(plant)
        labels = tuple(parameters)
        cols = [plant.parameters.scalar_index(lab) for lab in labels]
        breaks = {loop: _one_break(plant, loop) for loop in loops}
        maps = linear.tick_maps(plant, op) if maps is None else maps
        sensed = margins.sensed_maps(plant, op) if any(b.sensor for b in breaks.values()) else None
        result = margins.margins(plant, op, list(loops), band, maps, together=False, sensed=sensed)
        ticks = tuple(_tick_derivatives(plant, op, maps, cols, directions))
        if sensed is None:
            reads = (None,) * len(cols)
        else:
            dfun = _sensed_derivatives(plant)
            reads = tuple(
                tuple(np.array(m) for m in dfun(op.t, op.tick, op.x, op.zd, op.u, op.p, np.eye(op.p.size)[col]))
                for col in cols
            )
        return cls(plant, result, maps, sensed, breaks, labels, ticks, reads)

    def _channel(self, brk: margins.Break, dticks=None, dreads=None) -> tuple[np.ndarray, np.ndarray, float]:
        """(b, c, D) of the break: H(z) = c (zI - Φ)⁻¹ b + D (`margins.lifted_break` at a single rate); with
        ``dticks`` (dAd, dBdz, dFx, dFz) and ``dreads`` (dFd, dRx, dRz, dRd) of one parameter, their
        derivatives (db, dc, dD) along it instead. An actuator k: b = [Bdz e_k; 0], c = [Fx, Fz]_k, D = 0.
        A sensor read at the readings R, its value the reading i: with f = Fd 1_R (the update's response to
        the perturbation), b = [Bdz f; f], c = [Rx, Rz]_i, D = Rd_i 1_R."""
        maps, nz = self.maps, self.maps.Bdz.shape[1]
        if dticks is None:
            Bdz, Fx, Fz = maps.Bdz, maps.Fx[0], maps.Fz[0]
        else:
            _, Bdz, Fx, Fz = dticks
        if not brk.sensor:
            return np.concatenate([Bdz[:, brk.index], np.zeros(nz)]), np.concatenate([Fx, Fz], axis=1)[brk.index], 0.0
        reads = list(brk.readings)
        S = self.sensed
        Fd, Rx, Rz, Rd = (S.Fd[0], S.Rx[0], S.Rz[0], S.Rd[0]) if dreads is None else dreads
        f = Fd[:, reads].sum(axis=1)
        if dreads is None:
            b = np.concatenate([Bdz @ f, f])
        else:  # d(Bdz f) = dBdz f + Bdz df, at the point's f and Bdz
            b = np.concatenate([Bdz @ S.Fd[0][:, reads].sum(axis=1) + maps.Bdz @ f, f])
        return b, np.concatenate([Rx, Rz], axis=1)[brk.index], float(Rd[brk.index, reads].sum())

    def sensitivity(self, loop: str, quantity: str) -> MarginSensitivity:
        """``quantity`` of the break at ``loop`` (one of the loops) and its derivative."""
        plant, labels = self.plant, self.labels
        if quantity == "spectral_radius":
            return self._radius(loop)
        brk = self.breaks[loop]
        m = self.result.loop(brk.label)
        _, attr, freq = QUANTITIES[quantity]
        value, omega = float(getattr(m, attr)), float(getattr(m, freq))
        if not math.isfinite(value) or not math.isfinite(omega):
            return MarginSensitivity(m.loop, quantity, value, labels, np.zeros(len(labels)))
        Phi = self.transition
        b, c, D = self._channel(brk)
        z = np.exp(1j * omega * plant.base_tick)
        Rz = _Shifted(z * np.eye(Phi.shape[0]) - Phi)
        rb = Rz.solve(b)
        cr = Rz.solve(c, transposed=True)
        s = 1.0 + c @ rb + D
        ell = 1.0 / s - 1.0  # the loop transfer L = S⁻¹ - 1 at the crossing
        # dL/dθ at fixed p: dH/dθ = -j z c R² b, dL = -dH / S²
        ell_theta = 1j * z * (c @ Rz.solve(rb)) / (s * s)
        edge = abs(omega * plant.base_tick - math.pi) < 1e-9
        out = np.zeros(len(labels))
        for i, (ticks, reads, dPhi) in enumerate(zip(self.derivatives, self.sensed_derivatives, self.dtransitions)):
            db, dc, dD = self._channel(brk, ticks, reads)
            dH = cr @ _real_times(dPhi, rb) + dc @ rb + cr @ db + dD
            out[i] = _margin_derivative(quantity, value, s, ell, ell_theta, dH, edge)
        return MarginSensitivity(m.loop, quantity, value, labels, out)

    @cached_property
    def transition(self) -> np.ndarray:
        """Φ of the tick (single rate)."""
        return self.maps.transition(0)

    @cached_property
    def dtransitions(self) -> tuple[np.ndarray, ...]:
        """dΦ along each parameter (`_transition_derivative`), shared by the requirements at this point."""
        return tuple(_transition_derivative(self.maps, ticks) for ticks in self.derivatives)

    def _radius(self, loop: str) -> MarginSensitivity:
        """ρ = |λ| of the dominant mode in the loops (`margins.Margins.loop_spectral_radius`) and dρ/dp =
        Re(conj(λ)/|λ| wᴴ dΦ v / wᴴ v), v and w its right and left eigenvectors (a simple eigenvalue; of a
        complex pair either gives the same)."""
        value, Phi = self.result.loop_spectral_radius, self.transition
        lam = np.linalg.eigvals(Phi)
        z = complex(lam[np.argmin(np.abs(np.abs(lam) - value) + 1e-3 * (lam.imag < 0))])
        v, w = _eigenvector(Phi, z), _eigenvector(Phi.conj().T, np.conj(z))
        out = np.zeros(len(self.labels))
        for i, dPhi in enumerate(self.dtransitions):
            dlam = (w.conj() @ _real_times(dPhi, v)) / (w.conj() @ v)
            out[i] = float(np.real(np.conj(z) / abs(z) * dlam))
        return MarginSensitivity(self.breaks[loop].label, "spectral_radius", float(value), self.labels, out)


class _Shifted:
    """Solves with M = zI - Φ and with Mᵀ from one LU. M is singular at a frequency on an eigenvalue of Φ:
    z = 1 of a free motion no loop acts on (a translation) at the band's edge θ = 0, where |T| can peak
    (|T(1)| = 1 for a loop with an integrator in it). The break neither excites nor sees those modes
    (`margins` leaves them out of H), and the minimum-norm solution leaves them out here too."""

    def __init__(self, M: np.ndarray) -> None:
        self.M = M
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", linalg.LinAlgWarning)  # a singular M: lstsq below
            lu, piv = linalg.lu_factor(M, check_finite=False)
        self.lu = None if np.any(np.diag(lu) == 0) else (lu, piv)

    def solve(self, b: np.ndarray, transposed: bool = False) -> np.ndarray:
        """M⁻¹ b, or M⁻ᵀ b (``transposed``)."""
        if self.lu is None:
            return np.linalg.lstsq(self.M.T if transposed else self.M, b, rcond=None)[0]
        return linalg.lu_solve(self.lu, b, trans=1 if transposed else 0, check_finite=False)


def _one_break(plant: Plant, loop: str) -> margins.Break:
    """The one scalar break at ``loop`` (an actuator or a sensor, `margins.loop_breaks`); PlantError for a
    vector label (a requirement is at one loop)."""
    found = margins.loop_breaks(plant, [loop])
    if len(found) != 1:
        raise PlantError(
            f"{loop!r} has {len(found)} loops ({', '.join(b.label for b in found)}): a requirement is at one of them"
        )
    return found[0]


def _transition_derivative(maps: linear.TickMaps, ticks) -> np.ndarray:
    """dΦ of Φ = [[Ad + Bdz Fx, Bdz Fz], [Fx, Fz]] from (dAd, dBdz, dFx, dFz) of one parameter (the ZOH's
    terms left out when they are zero: a block parameter leaves the plant alone)."""
    dAd, dBdz, dFx, dFz = ticks
    Fx, Fz, Bdz = maps.Fx[0], maps.Fz[0], maps.Bdz
    top, right = Bdz @ dFx, Bdz @ dFz
    if np.any(dAd) or np.any(dBdz):
        top, right = dAd + dBdz @ Fx + top, dBdz @ Fz + right
    return np.block([[top, right], [dFx, dFz]])


def _real_times(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M v for a real M and a complex v, as two real products (M @ v would copy M to complex first)."""
    return M @ v.real + 1j * (M @ v.imag)


def _eigenvector(A: np.ndarray, lam: complex) -> np.ndarray:
    """The eigenvector of ``A`` at its (simple) eigenvalue ``lam``: inverse iteration next to it."""
    lu = linalg.lu_factor(A - (lam + 1e-12 * max(1.0, abs(lam))) * np.eye(A.shape[0]))
    v = np.ones(A.shape[0], complex)
    for _ in range(3):
        v = linalg.lu_solve(lu, v / np.linalg.norm(v))
    return v / np.linalg.norm(v)


def _jacobian_directions(plant: Plant, op: linear.OperatingPoint, cols) -> tuple[tuple[np.ndarray, ...], ...]:
    """Per parameter column: the derivatives of (A, Bz, Bu, Fx, Fz, Fu) at ``op`` (`_jacobian_derivatives`),
    what the margins' and the jitter's gradients share."""
    dfun = _jacobian_derivatives(plant)
    out = []
    for col in cols:
        dp = np.zeros(plant.parameters.size)
        dp[col] = 1.0
        out.append(tuple(np.array(v) for v in dfun(op.t, op.tick, op.x, op.zd, op.u, op.p, dp)))
    return tuple(out)


def _tick_derivatives(plant: Plant, op: linear.OperatingPoint, maps: linear.TickMaps, cols, directions=None):
    """Per parameter column: (dAd, dBdz, dFx, dFz), the ZOH's by the Fréchet derivative of expm (none for
    a block parameter, which leaves the plant alone); ``directions``: `_jacobian_directions` if known."""
    nx, nz = maps.Ad.shape[0], maps.Bdz.shape[1]
    M = np.zeros((nx + nz, nx + nz))
    M[:nx, :nx], M[:nx, nx:] = maps.A, maps.Bz
    h = plant.base_tick
    for dA, dBz, _, dFx, dFz, _ in directions or _jacobian_directions(plant, op, cols):
        dM = np.zeros_like(M)
        dM[:nx, :nx], dM[:nx, nx:] = dA, dBz
        if np.any(dM):
            dE = linalg.expm_frechet(M * h, dM * h, compute_expm=False)
            yield dE[:nx, :nx], dE[:nx, nx:], dFx, dFz
        else:
            yield np.zeros((nx, nx)), np.zeros((nx, nz)), dFx, dFz


def _margin_derivative(
    quantity: str, value: float, s: complex, ell: complex, ell_theta: complex, dH: complex, edge: bool
):
    """d(quantity)/dp from dH = dH/dp at the quantity's frequency θ* (module doc). Peaks and the disk margin:
    the envelope theorem (θ* a maximiser). Gain margin g = -1/Re L at Im L(θ*) = 0: θ* moves with p,
    dθ* = -Im ∂L / Im L_θ, so dg = g² (Re ∂L + Re L_θ dθ*) (θ* = π fixed at the band edge). Phase margin
    arg(-L) in degrees at |L(θ*)| = 1: dθ* = -Re(conj L ∂L) / Re(conj L L_θ), d arg = Im((∂L + L_θ dθ*) / L)."""
    d_ell = -dH / (s * s)
    if quantity == "gain_margin":
        d_re = d_ell.real if edge else d_ell.real - ell_theta.real * d_ell.imag / ell_theta.imag
        return value * value * d_re
    if quantity == "phase_margin":
        d_theta = -np.real(np.conj(ell) * d_ell) / np.real(np.conj(ell) * ell_theta)
        return math.degrees(float(np.imag((d_ell + ell_theta * d_theta) / ell)))
    f, sign = {"disk_margin": (s - 0.5, 1.0), "peak_sensitivity": (s, 1.0), "peak_complementary": (1.0 - s, -1.0)}[
        quantity
    ]
    d_abs = sign * float(np.real(np.conj(f) / abs(f) * dH))
    return -value * value * d_abs if quantity == "disk_margin" else d_abs


# --------------------------------------------------------------------------- jitter of the sampled loop


@dataclass(frozen=True)
class _Resolvent:
    """R(z) = (zI - Φ)⁻¹ of the sampled loop's transition, through the split of `margins` (balanced, ordered
    real Schur form, decoupled by a Sylvester equation): Φ = Q diag(T1, T2) Q⁻¹ with T1 the strictly stable
    modes, diagonalised (T1 = V Λ V⁻¹), and T2 the rest (on the unit circle: free motion, held states;
    possibly defective), solved. Held states make Φ itself far from diagonalisable (cond V ~ 1e20 on UARS)."""

    Q: np.ndarray
    Qinv: np.ndarray
    V: np.ndarray
    Vinv: np.ndarray
    lam: np.ndarray
    T2: np.ndarray

    @classmethod
    def of(cls, Phi: np.ndarray) -> _Resolvent:
        # the split of `margins` (kept for the last two matrices: the margins at this point reuse it)
        modes = margins._stable_modes(margins._ByValue(Phi))
        d, T, U, X = modes.d, modes.T, modes.U, modes.X
        n, ns = T.shape[0], X.shape[0]
        E, Einv = np.eye(n), np.eye(n)
        E[:ns, ns:], Einv[:ns, ns:] = -X, X
        lam, V, condition = modes.eig[0]
        if ns and condition > 1e10:
            raise PlantError("the sampled loop's stable modes are not diagonalisable (defective): no jitter gradient")
        return cls((d[:, None] * U) @ E, (Einv @ U.T) / d[None, :], V, np.linalg.inv(V), lam, T[ns:, ns:])

    def _split(self, z, w: np.ndarray, left: bool) -> np.ndarray:
        """R(z) w (left: w R(z)) for every z, (n_z, n), in the original coordinates."""
        ns = self.lam.size
        r = 1.0 / (z[:, None] - self.lam[None, :])
        if left:
            wq = w @ self.Q
            one = ((wq[:ns] @ self.V) * r) @ self.Vinv
            two = np.zeros((z.size, wq.size - ns), complex)
            if two.shape[1]:
                M = z[:, None, None] * np.eye(two.shape[1]) - self.T2
                two = np.linalg.solve(np.swapaxes(M, 1, 2), np.broadcast_to(wq[ns:], (z.size, two.shape[1])))
            return np.hstack([one, two]) @ self.Qinv
        wq = self.Qinv @ w
        one = ((self.Vinv @ wq[:ns]) * r) @ self.V.T
        two = np.zeros((z.size, wq.size - ns), complex)
        if two.shape[1]:
            M = z[:, None, None] * np.eye(two.shape[1]) - self.T2
            two = np.linalg.solve(M, np.broadcast_to(wq[ns:], (z.size, two.shape[1])))
        return np.hstack([one, two]) @ self.Q.T

    def right(self, z, b) -> np.ndarray:
        """R(z) b, (n_z, n)."""
        return self._split(z, b, False)

    def left(self, z, c) -> np.ndarray:
        """c R(z), (n_z, n)."""
        return self._split(z, c, True)


@dataclass(frozen=True)
class TermSensitivity:
    """A term's value and its derivative with respect to the parameters ``labels``."""

    value: float
    labels: tuple[str, ...]
    derivative: np.ndarray


def _sampled_channels(plant: Plant, op: linear.OperatingPoint, inputs, output: str, maps=None):
    """The sampled closed loop from the disturbance ``inputs`` (held over the tick) to ``output`` (after the
    update of a tick, as the simulation logs it): ξ+ = Φ ξ + Γ w, y = C ξ + D w with Γ = [Bdz Fu + Bdu; Fu],
    C = [Cx + Dz Fx, Dz Fz], D = Dz Fu + Du; with the tick maps (``maps``, if known) and the output rows."""
    maps = linear.tick_maps(plant, op, inputs, [output]) if maps is None else maps
    Fx, Fz, Fu = maps.Fx[0], maps.Fz[0], maps.Fu[0]
    Phi = maps.transition(0)
    Gam = np.vstack([maps.Bdz @ Fu + maps.Bdu, Fu])
    C = np.hstack([maps.Cx + maps.Dz @ Fx, maps.Dz @ Fz])[0]
    D = (maps.Dz @ Fu + maps.Du)[0]
    return maps, Phi, Gam, C, D


def _spectrum_points(
    environment: env.Environment, inputs, lam: np.ndarray, h: float, weight: jitter.Weight, noise_modes=None
):
    """Per input: (ω rad/s, quadrature weight) with σ² = Σ weight |H(e^{jωh})|²: the PSD's points merged
    with `linear.frequency_grid` of the loop's modes inside the band below the Nyquist frequency π/h, hat
    weights times the density / 2π (one-sided, `environment` module doc; the quantisation noise's too, on
    the grid of its channel's resonant modes ``noise_modes[input]``, `_resonant`); each line A²/2 W(ω) at
    its ω."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(lam.astype(complex)) / h
    s = s[np.isfinite(s) & (np.abs(s) > 0)]
    nyquist = math.pi / h
    out = {i: ([], []) for i in inputs}
    for psd in (*environment.psds, *environment.quantisation):
        lo, hi = 2 * math.pi * psd.frequency[0], min(2 * math.pi * psd.frequency[-1], nyquist)
        if hi <= lo:
            continue
        table = 2 * math.pi * psd.frequency
        modes, per_bandwidth = s, 16
        if noise_modes is not None and psd.input in noise_modes:
            # refined at its channel's resonances only, 8 points a half-power bandwidth; log-spaced from 1e-7 of
            # the Nyquist frequency (the modes slower than 1e-4 of it, the free motion and the momentum's
            # precession, set no span): on UARS's fine sensor 1100 points, the RPE 3e-5 off 23284's
            span = np.abs(s)[np.abs(s) >= 1e-4 * nyquist]
            modes = np.concatenate([_continuous(noise_modes[psd.input], h), span if span.size else [nyquist]])
            per_bandwidth = 8
        grid = linear.frequency_grid(modes, per_bandwidth) if modes.size else np.zeros(0)
        omega = np.unique(
            np.concatenate([table[(table >= lo) & (table <= hi)], [lo, hi], grid[(grid > lo) & (grid < hi)]])
        )
        omega = omega[np.concatenate([[True], np.diff(omega) > 1e-12 * omega[1:]])]
        w = sensitivity.hat_weights(omega, weight) * psd(omega / (2 * math.pi)) / (2 * math.pi)
        keep = omega > 0  # z = 1 is a pole of the free motion: the density at ω = 0 carries no weight here
        out[psd.input][0].append(omega[keep])
        out[psd.input][1].append(w[keep])
    for line in environment.lines:
        omega = 2 * math.pi * line.frequency
        if omega < nyquist:
            out[line.input][0].append(np.array([omega]))
            out[line.input][1].append(np.array([line.amplitude**2 / 2 * float(weight(np.array([omega]))[0])]))
    return {
        i: (np.concatenate(o) if o else np.zeros(0), np.concatenate(w) if w else np.zeros(0))
        for i, (o, w) in out.items()
    }


def _continuous(lam: np.ndarray, h: float) -> np.ndarray:
    """The continuous-time modes log(λ)/h of the transition's eigenvalues λ, those at the origin left out."""
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(lam.astype(complex)) / h
    return s[np.isfinite(s) & (np.abs(s) > 0)]


def _resonant(res: _Resolvent, b: np.ndarray, c: np.ndarray, lam: np.ndarray, share: float = 1e-3) -> np.ndarray:
    """The modes of ``lam`` (the transition's eigenvalues, or those a grid is frozen at) nearest to the stable
    modes λ_i of the channel c R(z) b that carry more than ``share`` of its H2 norm: |r_i|²/(1 - |λ_i|²)
    against their sum, r_i its modal residues. A white input's grid refines these; the others (of residues
    that small, and the modes on the unit circle, at ω ~ 0) lie on its log-spaced points (`_spectrum_points`)."""
    ns = res.lam.size
    r = ((c @ res.Q)[:ns] @ res.V) * (res.Vinv @ (res.Qinv @ b)[:ns])
    power = np.abs(r) ** 2 / np.maximum(1 - np.abs(res.lam) ** 2, 1e-300)
    kept = res.lam[power > share * power.sum()]
    return np.unique(lam[[int(np.argmin(np.abs(lam - m))) for m in kept]]) if kept.size else np.zeros(0, complex)


def sampled_jitter(
    plant: Plant,
    op: linear.OperatingPoint,
    output: str,
    environment: env.Environment,
    weight: jitter.Weight,
    parameters=(),
    grid_modes: np.ndarray | None = None,
    directions=None,
    maps: linear.TickMaps | None = None,
) -> TermSensitivity:
    """RMS of an error index (``weight``) of the scalar ``output`` of the sampled closed loop (single rate)
    under ``environment`` (its inputs held over each tick, below the loop's Nyquist frequency; output units),
    and its exact derivative with respect to ``parameters`` (labels) for the frequency grid chosen at
    ``op``: with α = 2 w conj(H) over the points, dσ² = Re Σ α dH, dH = dC X + Y dΓ + Y dΦ X + dD,
    X = R(z) Γ, Y = C R(z), so dσ²/dp = Re(⟨dΦ, Σ α Yᵀ Xᵀ⟩ + dΓ · Σ α Y + dC · Σ α X + dD Σ α).
    ``grid_modes``: the transition's eigenvalues whose `linear.frequency_grid` to use (default: at ``op``;
    each evaluation re-chooses its grid, so σ(p) agrees with the gradient to the grid's quadrature error).
    The basis of a line-of-sight angle (`linear.output_rows`) is held at ``op`` in the derivative.
    ``directions``: the Jacobians' derivatives along the parameters at ``op`` if known, ``maps`` the
    `linear.tick_maps` at ``op`` with ``environment.inputs`` and ``output`` if known (internal). The
    environment's quantisation noise enters as further inputs (`environment.noise_channels`)."""
    _check_single_rate(plant)
    labels = tuple(parameters)
    if not environment.inputs and not environment.quantisation:
        raise PlantError("the environment has no disturbance input")
    maps, Phi, Gam, C, D = _sampled_channels(plant, op, environment.inputs, output, maps)
    noise = env.noise_channels(plant, op, environment.quantisation, labels)
    environment = replace(environment, quantisation=noise.sources)  # a quantiser's variance of its step at op
    Gam, D = np.hstack([Gam, noise.gamma(maps.Bdz)]), np.concatenate([D, noise.feedthrough(maps.Dz)[0]])
    inputs = [*environment.inputs, *noise.inputs]
    res = _Resolvent.of(Phi)
    lam = np.linalg.eigvals(Phi) if grid_modes is None else np.asarray(grid_modes)
    resonant = {i: _resonant(res, Gam[:, k], C, lam) for k, i in enumerate(inputs) if i in noise.inputs}
    points = _spectrum_points(environment, inputs, lam, plant.base_tick, weight, resonant)
    n, nx, nz, nu = Phi.shape[0], maps.Ad.shape[0], maps.Bdz.shape[1], len(inputs)
    parts = np.zeros(nu)
    var = 0.0
    gPhi, gGam, gC, gD = (
        np.zeros((n, n), complex),
        np.zeros((n, nu), complex),
        np.zeros(n, complex),
        np.zeros(nu, complex),
    )
    for i, name in enumerate(inputs):
        omega, w = points[name]
        if omega.size == 0:
            continue
        z = np.exp(1j * omega * plant.base_tick)
        X, Y = res.right(z, Gam[:, i]), res.left(z, C)
        H = X @ C + D[i]
        parts[i] = float(np.sum(w * np.abs(H) ** 2))
        var += parts[i]
        alpha = 2 * w * np.conj(H)
        gPhi += Y.T @ (alpha[:, None] * X)
        gGam[:, i] = alpha @ Y
        gC += alpha @ X
        gD[i] = alpha.sum()
    sigma = math.sqrt(max(var, 0.0))
    out = np.zeros(len(labels))
    if not labels or sigma == 0:
        return TermSensitivity(sigma, labels, out)
    basis = linear.output_rows(plant, op, [output])[1][0]
    rows = tuple(int(r) for r in np.flatnonzero(basis))
    sel = basis[list(rows)]
    in_cols = [plant.inputs.scalar_index(lab) for lab in linear.input_columns(plant, environment.inputs)[0]]
    dout = _output_derivatives(plant, rows)
    directions = directions or _jacobian_directions(plant, op, [plant.parameters.scalar_index(lab) for lab in labels])
    h = plant.base_tick
    nu = len(in_cols)  # the plant inputs (the noise enters through the held outputs)
    M = None  # [[A, Bz, Bu], [0]]: the ZOH's, needed only for a parameter that moves the plant
    Fx, Fz, Fu = maps.Fx[0], maps.Fz[0], maps.Fu[0]
    for k, lab in enumerate(labels):
        dp = np.zeros(plant.parameters.size)
        dp[plant.parameters.scalar_index(lab)] = 1.0
        dA, dBz, dBu, dFx, dFz, dFu = directions[k]
        dBu, dFu = dBu[:, in_cols], dFu[:, in_cols]
        dCx, dDz, dDu = (sel @ np.array(v) for v in dout(op.t, op.x, op.zd, op.u, op.p, dp))
        dDu = dDu[in_cols]
        if np.any(dA) or np.any(dBz) or np.any(dBu):
            if M is None:
                Bu = np.array(linear._jacobian_fns(plant)[0](op.t, op.x, op.zd, op.u, op.p)[2])[:, in_cols]
                M = np.zeros((nx + nz + nu, nx + nz + nu))
                M[:nx, :nx], M[:nx, nx : nx + nz], M[:nx, nx + nz :] = maps.A, maps.Bz, Bu
            dM = np.zeros_like(M)
            dM[:nx, :nx], dM[:nx, nx : nx + nz], dM[:nx, nx + nz :] = dA, dBz, dBu
            dE = linalg.expm_frechet(M * h, dM * h, compute_expm=False)
            dAd, dBdz, dBdu = dE[:nx, :nx], dE[:nx, nx : nx + nz], dE[:nx, nx + nz :]
        else:
            dAd, dBdz, dBdu = np.zeros((nx, nx)), np.zeros((nx, nz)), np.zeros((nx, nu))
        Bdz = maps.Bdz
        dPhi = _transition_derivative(maps, (dAd, dBdz, dFx, dFz))
        dGam = np.hstack([np.vstack([dBdz @ Fu + Bdz @ dFu + dBdu, dFu]), noise.d_gamma(k, Bdz, dBdz)])
        dC = np.concatenate([dCx + dDz @ Fx + maps.Dz[0] @ dFx, dDz @ Fz + maps.Dz[0] @ dFz])
        dD = np.concatenate([dDz @ Fu + maps.Dz[0] @ dFu + dDu, noise.d_feedthrough(k, maps.Dz[0], dDz)])
        dvar = float(np.real(np.sum(dPhi * gPhi) + np.sum(dGam * gGam) + dC @ gC + dD @ gD))
        dvar += float(parts[nu:] @ noise.dlog_variance[k])  # a quantiser's variance along its own step
        out[k] = dvar / (2 * sigma)
    return TermSensitivity(sigma, labels, out)


# --------------------------------------------------------------------------- the problem


@dataclass(frozen=True)
class JitterTerm:
    """c σ: the RMS of an error index (``weight``) of the scalar ``output`` under white noise of two-sided
    intensity ``q`` (input unit² s) at ``input``, times ``factor`` (`sensitivity.sensitivities`)."""

    input: str
    output: str
    weight: jitter.Weight
    q: float = 1.0
    factor: float = 1.0


@dataclass(frozen=True)
class EnvironmentTerm:
    """c σ: the RMS of an error index (``weight``) of the scalar ``output`` of the sampled closed loop under
    ``environment`` (`sampled_jitter`), times ``factor``."""

    output: str
    environment: env.Environment
    weight: jitter.Weight
    factor: float = 1.0


@dataclass(frozen=True)
class MarginTerm:
    """c m: a margin quantity (`QUANTITIES`) of the break at ``loop`` times ``factor`` (negative to
    maximise a disk margin)."""

    loop: str
    quantity: str
    factor: float = 1.0

    def __post_init__(self) -> None:
        if self.quantity not in QUANTITIES:
            raise PlantError(f"unknown margin quantity {self.quantity!r} (one of {', '.join(QUANTITIES)})")


@dataclass(frozen=True)
class Requirement:
    """``quantity`` (`QUANTITIES`) of the break at ``loop``: >= ``bound`` for the disk margin, <= for
    the peaks."""

    loop: str
    quantity: str
    bound: float

    def __post_init__(self) -> None:
        if self.quantity not in QUANTITIES:
            raise PlantError(f"unknown requirement {self.quantity!r} (one of {', '.join(QUANTITIES)})")
        if not math.isfinite(self.bound):
            raise PlantError(f"requirement {self.quantity} at {self.loop}: bound {self.bound!r} is not finite")

    def scale(self, start: float) -> float:
        """The slack's natural size, by which IPOPT sees it divided (and the tolerance of `met`): for a
        spectral radius the start's distance to the unit circle 1 - ρ (1e-8 for a nearly undamped mode),
        else max(1, |bound|)."""
        if self.quantity == "spectral_radius":
            return max(1.0 - start, 1e-15)
        return max(1.0, abs(self.bound))

    def slack(self, value: float) -> float:
        """>= 0 when met."""
        return value - self.bound if QUANTITIES[self.quantity][0] == ">=" else self.bound - value


def parse_requirement(text: str) -> Requirement:
    """``QUANTITY@LOOP>=BOUND`` or ``QUANTITY@LOOP<=BOUND`` (`QUANTITIES`; the sense must be the
    quantity's: >= for the disk margin, <= for the peaks), e.g. ``disk_margin@acs.output[0]>=0.7``."""
    quantity, at, rest = text.partition("@")
    for sense in (">=", "<="):
        loop, found, bound = rest.partition(sense)
        if found:
            break
    try:
        value = float(bound)
    except ValueError:
        value = None
    if not (at and found and loop.strip() and value is not None):
        raise PlantError(f"--require {text!r}: expected QUANTITY@LOOP>=BOUND or QUANTITY@LOOP<=BOUND")
    quantity = quantity.strip()
    if quantity in QUANTITIES and QUANTITIES[quantity][0] != sense:
        raise PlantError(f"--require {text!r}: {quantity} is bounded with {QUANTITIES[quantity][0]}")
    return Requirement(loop.strip(), quantity, value)


@dataclass(frozen=True)
class FrequencyTuneResult:
    labels: tuple[str, ...]
    initial: np.ndarray
    tuned: np.ndarray
    objective_initial: float
    objective_tuned: float
    requirements: tuple[Requirement, ...]
    values_initial: np.ndarray  # of each requirement's quantity
    values_tuned: np.ndarray
    status: str  # IPOPT's return status
    iterations: int
    feasible_start: bool

    @property
    def met(self) -> bool:
        return all(
            r.slack(v) >= -1e-6 * r.scale(v0)
            for r, v, v0 in zip(self.requirements, self.values_tuned, self.values_initial)
        )

    def format(self) -> str:
        lines = [
            f"objective {self.objective_initial:.6g} -> {self.objective_tuned:.6g} "
            f"(IPOPT: {self.status}, {self.iterations} iterations"
            + ("" if self.feasible_start else "; the starting point violated a requirement")
            + ")",
            f"{'parameter':32s} {'initial':>14} {'tuned':>14}",
            *(f"{lab:32s} {a:14.6g} {b:14.6g}" for lab, a, b in zip(self.labels, self.initial, self.tuned)),
            f"{'requirement':44s} {'initial':>10} {'tuned':>10}",
        ]
        for r, a, b in zip(self.requirements, self.values_initial, self.values_tuned):
            sense = QUANTITIES[r.quantity][0]
            mark = "" if r.slack(b) >= -1e-6 * r.scale(a) else "  NOT MET"
            digits = ".10f" if r.quantity == "spectral_radius" else ".4g"
            lines.append(
                f"{r.quantity + ' at ' + r.loop + ' ' + sense + ' ' + format(r.bound, digits):44s} "
                f"{a:{digits}} {b:{digits}}{mark}"
            )
        return "\n".join(lines)


class _Problem:
    """Values and gradients at scaled parameters x = p / scale, cached per x."""

    def __init__(self, plant, op, labels, terms, requirements, scale, band=None):
        self.plant, self.op, self.labels, self.band = plant, op, labels, band
        self.terms, self.requirements, self.scale = terms, requirements, scale
        self.cols = [plant.parameters.scalar_index(lab) for lab in labels]
        self._x, self._values = None, None
        # `_jacobian_directions`: at the last x, or at the first where the Jacobians are affine in the gains
        self._directions = None

    def point(self, x) -> linear.OperatingPoint:
        p = self.op.p.copy()
        p[self.cols] = np.asarray(x, float) * self.scale
        return replace(self.op, p=p)

    def evaluate(self, x):
        """(objective, its gradient in x, requirement values, their slacks' Jacobian in x)."""
        x = np.asarray(x, float).ravel()
        if self._x is not None and np.array_equal(x, self._x):
            return self._values
        op = self.point(x)
        if self._directions is None or not _affine_in(self.plant, tuple(self.cols)):
            # shared by the margins and the jitter; at this point x only moves the tuned parameters, so
            # Jacobians affine in them have the same derivatives at every x
            self._directions = _jacobian_directions(self.plant, op, self.cols)
        directions = self._directions
        f, df = 0.0, np.zeros(x.size)
        # the tick maps of the first environment term serve the margins too (the same loop; the split of its
        # transition, `_Resolvent`, is then the margins' too)
        first = next((t for t in self.terms if isinstance(t, EnvironmentTerm)), None)
        maps = (
            linear.tick_maps(self.plant, op)
            if first is None
            else linear.tick_maps(self.plant, op, first.environment.inputs, [first.output])
        )
        for t in self.terms:
            if isinstance(t, MarginTerm):
                s = margin_sensitivities(self.plant, op, t.loop, t.quantity, self.labels, self.band)
            elif isinstance(t, EnvironmentTerm):
                s = sampled_jitter(
                    self.plant,
                    op,
                    t.output,
                    t.environment,
                    t.weight,
                    self.labels,
                    directions=directions,
                    maps=maps if t is first else None,
                )
            else:
                s = sensitivity.sensitivities(self.plant, op, t.input, t.output, t.weight, self.labels, t.q)
            f += t.factor * s.value
            df += t.factor * s.derivative * self.scale
        values, jac = np.zeros(len(self.requirements)), np.zeros((len(self.requirements), x.size))
        loops = sorted({r.loop for r in self.requirements})
        shared = _PointMargins.of(self.plant, op, loops, self.labels, self.band, directions, maps) if loops else None
        for j, r in enumerate(self.requirements):
            m = shared.sensitivity(r.loop, r.quantity)
            values[j] = m.value
            sign = 1.0 if QUANTITIES[r.quantity][0] == ">=" else -1.0
            jac[j] = sign * m.derivative * self.scale
        self._x, self._values = x, (f, df, values, jac)
        return self._values


class _Robust:
    """The NLP IPOPT sees, over operating points (one `_Problem` each): ``robust`` "mean" minimises the
    mean objective; "worst" the largest, as the epigraph min t subject to t >= f_k (t the last
    variable); every requirement at every point. The objective is divided by ``f_scale`` (its start
    value), so that IPOPT's tolerances are relative. ``evaluate`` -> (f, df, slacks, their Jacobian)."""

    def __init__(self, problems, requirements, robust: str, f_scale: float, g_scale: np.ndarray):
        self.problems, self.requirements, self.robust, self.f_scale = problems, requirements, robust, f_scale
        self.g_scale = g_scale  # per requirement (`Requirement.scale`)

    def per_point(self, x):
        return [p.evaluate(x) for p in self.problems]

    def evaluate(self, xe):
        xe = np.asarray(xe, float).ravel()
        worst = self.robust == "worst"
        x = xe[:-1] if worst else xe
        parts = self.per_point(x)
        sense = np.array([1.0 if QUANTITIES[r.quantity][0] == ">=" else -1.0 for r in self.requirements])
        bound = np.array([r.bound for r in self.requirements])
        slacks = [sense * (v - bound) / self.g_scale for _, _, v, _ in parts]
        jacs = [jac / self.g_scale[:, None] for _, _, _, jac in parts]
        fs = np.array([f for f, _, _, _ in parts]) / self.f_scale
        dfs = np.array([df for _, df, _, _ in parts]) / self.f_scale
        if not worst:
            g = np.concatenate(slacks) if slacks else np.zeros(0)
            dg = np.vstack(jacs) if jacs else np.zeros((0, x.size))
            return float(fs.mean()), dfs.mean(axis=0), g, dg
        t = xe[-1]
        g = np.concatenate([*slacks, t - fs])
        dg = np.vstack(
            [*(np.hstack([j, np.zeros((j.shape[0], 1))]) for j in jacs), np.hstack([-dfs, np.ones((fs.size, 1))])]
        )
        return float(t), np.append(np.zeros(x.size), 1.0), g, dg


class _Callback(ca.Callback):
    """xe -> one output of `_Robust.evaluate` (``which``: "f" or "g"), with its Jacobian (`_Jacobian`)."""

    def __init__(self, name: str, problem: _Robust, which: str, n: int, m: int):
        ca.Callback.__init__(self)
        self.problem, self.which, self.n, self.m = problem, which, n, m
        self.jac = None
        self.construct(name, {})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.m, 1)

    def eval(self, arg):
        f, _, g, _ = self.problem.evaluate(arg[0])
        return [f if self.which == "f" else g]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self.jac = _Jacobian(name, self.problem, self.which, self.n, self.m, opts)
        return self.jac


class _Jacobian(ca.Callback):
    """(xe, output) -> d output / d xe, dense."""

    def __init__(self, name, problem, which, n, m, opts):
        ca.Callback.__init__(self)
        self.problem, self.which, self.n, self.m = problem, which, n, m
        self.construct(name, opts)

    def get_n_in(self):
        return 2

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return ca.Sparsity.dense(self.n, 1) if i == 0 else ca.Sparsity.dense(self.m, 1)

    def get_sparsity_out(self, i):
        return ca.Sparsity.dense(self.m, self.n)

    def eval(self, arg):
        _, df, _, dg = self.problem.evaluate(arg[0])
        return [df[None, :] if self.which == "f" else dg]


def tune(
    plant: Plant,
    op: linear.OperatingPoint,
    bounds,
    terms=(),
    requirements=(),
    max_iter: int = 60,
    points=(),
    robust: str = "worst",
    band=None,
) -> FrequencyTuneResult:
    """Minimise Σ factor σ (`JitterTerm`, `EnvironmentTerm`, `MarginTerm`) over the parameters of ``bounds``
    ([(label, lower, upper)], parameter units) subject to ``requirements`` (module doc), from the
    values at ``op``; IPOPT, limited-memory Hessian, on the parameters scaled by their starting
    magnitudes. ``points``: operating points to be robust over (default ``op`` alone; the tuned
    parameters are set in each): the requirements hold at every one, and the objective is their
    ``robust`` "worst" (largest) or "mean". With no ``terms`` the objective is 0 (a feasibility
    problem). ``band`` (lower, upper) rad/s: every margin quantity inside it (`margins.margins`).
    Requirements are at actuators or sensors (`margin_sensitivities`). Raises PlantError for unknown names,
    lower > upper, a start outside the bounds, a requirement at a loop that is none (a vector label, a
    sensor outside the loops) or on a margin with no crossing at the start (inf), or a start
    whose loop is unstable at a point (no margin is a distance to instability there). A start violating
    a requirement is allowed (IPOPT restores feasibility) and reported (``feasible_start``)."""
    labels = tuple(b[0] for b in bounds)
    if not labels:
        raise PlantError("nothing to tune: give at least one parameter with its bounds")
    check_max_iter(max_iter)
    if robust not in ("worst", "mean"):
        raise PlantError(f"robust must be 'worst' or 'mean', got {robust!r}")
    lower, upper = (np.array([float(b[k]) for b in bounds]) for k in (1, 2))
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    x0 = op.p[cols]
    for lab, lo, hi, v in zip(labels, lower, upper, x0):
        if not lo <= hi:
            raise PlantError(f"bounds of {lab}: lower {lo:g} > upper {hi:g}")
        physical.check_tuned_range(plant.parameters, lab, lo, hi)
        if not lo <= v <= hi:
            raise PlantError(f"{lab} = {v:g} starts outside its bounds [{lo:g}, {hi:g}]")
    points = list(points) or [op]
    requirements = tuple(requirements)
    if requirements:
        _check_single_rate(plant)
        for k, point in enumerate(points):
            loops = sorted({r.loop for r in requirements})
            start = margins.margins(plant, _with(point, cols, x0), loops, band, together=False)  # stable or not
            if not start.stable:
                where = f" (operating point {k})" if len(points) > 1 else ""
                raise PlantError(
                    f"the starting point is unstable{where}: spectral radius {start.loop_spectral_radius:.6g} of "
                    "the modes in the loops (>= 1); stabilise it before tuning against margins"
                )
    scale = np.where(np.abs(x0) > 0, np.abs(x0), np.maximum(np.abs(lower), np.abs(upper)))
    scale = np.where(scale > 0, scale, 1.0)
    problems = [_Problem(plant, point, labels, tuple(terms), requirements, scale, band) for point in points]
    starts = [p.evaluate(x0 / scale) for p in problems]
    for k, (_, _, values, _) in enumerate(starts):
        for r, v in zip(requirements, values):
            if not math.isfinite(v):
                where = f" (operating point {k})" if len(points) > 1 else ""
                raise PlantError(
                    f"{r.quantity} at {r.loop} is {v:g} at the start{where}: no crossing there"
                    + (" inside the band" if band is not None else "")
                    + ", a requirement on it cannot be evaluated"
                )
    fk = np.array([f for f, _, _, _ in starts])
    f_scale = float(np.max(np.abs(fk))) or 1.0
    worst = robust == "worst" and len(points) > 1

    def summary(parts):
        fs = np.array([f for f, _, _, _ in parts])
        values = np.array([v for _, _, v, _ in parts]).reshape(len(parts), len(requirements))
        # each requirement at its worst point
        worst_values = np.array(
            [
                values[:, j].min() if QUANTITIES[r.quantity][0] == ">=" else values[:, j].max()
                for j, r in enumerate(requirements)
            ]
        )
        return float(fs.max() if worst else fs.mean()), worst_values

    f0, v0 = summary(starts)
    g_scale = np.array([r.scale(v) for r, v in zip(requirements, v0)])
    nlp_problem = _Robust(problems, requirements, "worst" if worst else "mean", f_scale, g_scale)
    n = len(labels) + worst
    m = len(requirements) * len(points) + (len(points) if worst else 0)
    f_cb = _Callback("objective", nlp_problem, "f", n, 1)
    g_cb = _Callback("requirements", nlp_problem, "g", n, m)
    X = ca.MX.sym("x", n)
    nlp = {"x": X, "f": f_cb(X), "g": g_cb(X) if m else ca.MX(0, 1)}
    opts = {
        "ipopt.hessian_approximation": "limited-memory",
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter,
        "ipopt.tol": 1e-8,
        "print_time": False,
    }
    solver = ca.nlpsol("tune", "ipopt", nlp, opts)
    xs0, lbx, ubx = x0 / scale, lower / scale, upper / scale
    if worst:
        xs0, lbx, ubx = np.append(xs0, fk.max() / f_scale), np.append(lbx, -np.inf), np.append(ubx, np.inf)
    sol = solver(x0=xs0, lbx=lbx, ubx=ubx, lbg=0, ubg=np.inf)
    stats = solver.stats()
    xt = np.array(sol["x"]).ravel()[: len(labels)]
    ends = [p.evaluate(xt) for p in problems]

    f1, v1 = summary(ends)
    return FrequencyTuneResult(
        labels,
        x0,
        xt * scale,
        f0,
        f1,
        requirements,
        v0,
        v1,
        str(stats.get("return_status")),
        int(stats.get("iter_count", 0)),
        all(r.slack(v) >= 0 for r, v in zip(requirements, v0)),
    )


def _with(op: linear.OperatingPoint, cols, values) -> linear.OperatingPoint:
    p = op.p.copy()
    p[cols] = values
    return replace(op, p=p)
