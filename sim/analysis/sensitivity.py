"""Sensitivities of RMS jitter to named parameters: the exact gradient of a frequency-domain RMS.

For one input (white noise, two-sided intensity q) and one output, σ(p) is the chain

    p -> A(p), b(p), c(p)               Jacobians of the ode/outputs at the operating point
      -> h(s) = c Π_f (sI - A)^-1 b     Π_f the spectral projector onto the damped (flexible) modes
                                        (`linear.is_flexible`): rigid-body and undamped modes removed,
                                        the transfer function of `linear.flexible_part`
      -> |h(jω_i)|²                     on a fixed grid (`linear.frequency_grid` at p0, from 1e-3 x the
                                        lowest mode: the band below is dropped)
      -> σ² = (q/π) Σ_i w_i |h(jω_i)|²   w_i = ∫ φ_i W dω, φ_i the hat functions of the grid (`hat_weights`)

with the grid and the w_i frozen at p0, so σ(p) is smooth and dσ/dp is exact for this discretisation.
The value is the flexible-mode response, as `csisynth.analysis.linear.interaction_table`; linear interpolation of |h|²
with 16 points per half-power bandwidth keeps it within ~1e-4 of the exact (Lyapunov) RMS. Block gains
act only in the sampled loop, which this continuous chain (held block outputs) does not contain: their
sensitivity here is zero.

Value (`_Modal`). `csisynth.analysis.linear.SchurSplit`: on the balanced A (D⁻¹ A D, D a diagonal of powers of 2),
an ordered real Schur form U T Uᵀ, flexible block first, decoupled by the Sylvester equation
T11 X - X T22 = T12, gives Q diag(A_f, A_r) Q⁻¹ with Q = D U [[I, -X], [0, I]]. A_f is diagonalisable,
A_f = V Λ V⁻¹; A_r (rigid, defective) is never diagonalised. Then h(s) = Σ_k γ_k β_k / (s - λ_k) with
γ = c_f V, β = V⁻¹ b_f: O(n_ω n_f) for σ. It agrees with direct solves on `linear.flexible_part` to
rounding; σ(p) carries a rounding noise of ~1e-10 relative on UARS (the lowest modes move by ~ε|A|
in the eigensolver, and |A| ~ 1e3 balanced, 1e6 not), which bounds what finite differences can check there.

Gradient, by hand in reverse mode, then AD for the parameters. With α_i = w_i conj(h_i) / σ,
dσ = Re Σ_i α_i dh_i. In the coordinates of Q, dD = Q⁻¹ dA Q, the change of Π_f (sI - A)⁻¹ is
(1/2πi)∮ R(z) dD R(z) / (s - z) dz around the flexible eigenvalues; its residues, with
e_k = Σ_i α_i / (s_i - λ_k) and M_kl = Σ_i α_i / ((s_i - λ_k)(s_i - λ_l)), give

    ∂σ/∂D_ff = V⁻ᵀ (γβᵀ ∘ M) Vᵀ,   ∂σ/∂D_fr = V⁻ᵀ diag(eγ) Zᵀ,   ∂σ/∂D_rf = Y diag(eβ) Vᵀ,   ∂σ/∂D_rr = 0

(z_k = (λ_k - A_r)⁻¹ b_r, y_kᵀ = c_r (λ_k - A_r)⁻¹), ∂σ/∂A = Q⁻ᵀ (∂σ/∂D) Qᵀ, and ∂σ/∂b, ∂σ/∂c alike
(real parts). M involves no eigenvalue differences, but as a sum costs n_ω n_f²: it is the divided
difference (e_k - e_l) / (λ_k - λ_l) for modes >= 5 % apart (the cancellation amplifies the rounding
of the e_k by ~|λ| / |λ_k - λ_l| <= 20) and the direct sum for closer ones (and k = l). Finally

    dσ/dp = ∇_p [Σ ∂σ/∂A ∘ A(p) + ∂σ/∂b · b(p) + ∂σ/∂c · c(p)]    with those weights held fixed,

by CasADi on the SX graphs (`_graphs`, built once per plant): Σ_j ∇_p ∂σ/∂A[:, j]ᵀ A(p) e_j, one
forward-over-reverse evaluation of a graph ~5x the ode's size per column of A (a map over the
columns), which builds in ~0.15 s where the n x n Jacobian graph differentiated again takes ~2 s.
A and b at p come from the compiled ode and its compiled forward derivative.

Cost on UARS (110 states, 84 flexible, 27 000 frequencies, gradient to all 217 parameters): ~0.45 s for
the first call in a process, of which ~0.3 s builds the CasADi functions; ~0.15 s for a call after
that (another input, output or weight).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache

import casadi as ca
import numpy as np
from scipy import linalg, special

from csisynth.analysis import jitter, linear
from csisynth.modelgen.contract.labels import Label
from csisynth.runtime.plant import Plant, PlantError

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(8)
_GAUSS_X, _GAUSS_W = (_GAUSS_X + 1) / 2, _GAUSS_W / 2  # on [0, 1]
_CHUNK = 512  # frequencies per block of the (n_ω, n_f) resolvent sums
_CLOSE = 0.05  # modes closer than this (relative to |λ|) get M_kl by the direct sum


# --------------------------------------------------------------------------- hat weights


def _weight_terms(weight: jitter.Weight) -> tuple[list[tuple[float, float]], list[tuple[float, float]]]:
    """W(ω) = Σ c cos(τω) + Σ d cos(τω)/ω²: ([(τ, c)], [(τ, d)]) (the formulas of `jitter.Weight`, which
    knows no other metric; test_hat_weights_are_the_integrals_of_the_weight holds the two together)."""
    dt, ts = weight.window, weight.ts
    if weight.metric == "ape":
        return [(0.0, 1.0)], []
    if weight.metric == "stability":  # 4 sin²(ωTs/2)
        return [(0.0, 2.0), (ts, -2.0)], []
    k = 2 / dt**2  # sinc²(ωΔt/2) = k (1 - cos ωΔt) / ω²
    if weight.metric == "mpe":
        return [], [(0.0, k), (dt, -k)]
    if weight.metric == "rpe":
        return [(0.0, 1.0)], [(0.0, -k), (dt, k)]
    # pde: (2 - 2 cos ωTs) k (1 - cos ωΔt) / ω²
    return [], [(0.0, 2 * k), (dt, -2 * k), (ts, -2 * k), (abs(ts - dt), k), (ts + dt, k)]


def _moments(a: np.ndarray, b: np.ndarray, tau: float, over_square: bool) -> tuple[np.ndarray, np.ndarray]:
    """∫_a^b g and ∫_a^b (ω - a) g for g = cos(τω) (/ω² if ``over_square``): closed forms, and 8-point
    Gauss-Legendre where τ(b - a) < 1 (the closed forms cancel there; g is smooth for b/a <~ 1.1)."""
    h = b - a
    with np.errstate(divide="ignore", invalid="ignore"):
        if tau == 0:
            i0, i1 = (h / (a * b), np.log1p(h / a) - h / b) if over_square else (h, h * h / 2)
        elif over_square:  # ∫ cos(τω)/ω² = -cos(τω)/ω - τ Si(τω), ∫ cos(τω)/ω = Ci(τω)
            # E1(ix) = -Ci(x) + i (Si(x) - π/2): Si - π/2 to full relative accuracy (sici: π/2 cancels)
            e1_a, e1_b = special.exp1(1j * tau * a), special.exp1(1j * tau * b)
            i0 = (np.cos(tau * a) / a - np.cos(tau * b) / b) - tau * (e1_b.imag - e1_a.imag)
            i1 = (e1_a.real - e1_b.real) - a * i0
        else:
            i0 = (np.sin(tau * b) - np.sin(tau * a)) / tau
            i1 = h * np.sin(tau * b) / tau + (np.cos(tau * b) - np.cos(tau * a)) / tau**2
    slow = (tau > 0) & (tau * h < 1)
    if np.any(slow):
        x = a[slow, None] + h[slow, None] * _GAUSS_X
        g = np.cos(tau * x) / (x * x if over_square else 1.0)
        i0, i1 = np.array(i0, float), np.array(i1, float)
        i0[slow], i1[slow] = h[slow] * (g @ _GAUSS_W), h[slow] ** 2 * (g @ (_GAUSS_W * _GAUSS_X))
    return i0, i1


def _gauss(a: np.ndarray, b: np.ndarray, weight: jitter.Weight, panels=1) -> tuple[np.ndarray, np.ndarray]:
    """(∫ φ_a W, ∫ φ_b W) over each [a, b] (φ_a = (b - ω)/(b - a), φ_b = 1 - φ_a): 8-point
    Gauss-Legendre on ``panels`` (per interval) equal panels."""
    n = np.broadcast_to(np.asarray(panels, np.int64), a.shape)
    i = np.repeat(np.arange(a.size), n)  # interval of each panel
    k = np.arange(i.size) - np.repeat(np.cumsum(n) - n, n)  # panel index within it
    t = (k[:, None] + _GAUSS_X) / n[i, None]  # nodes on [0, 1]
    f = weight(a[i, None] + (b - a)[i, None] * t) * ((b - a)[i, None] * _GAUSS_W / n[i, None])
    return (np.bincount(i, (f * (1 - t)).sum(1), a.size), np.bincount(i, (f * t).sum(1), a.size))


def hat_weights(omega: np.ndarray, weight: jitter.Weight) -> np.ndarray:
    """w_i = ∫ φ_i(ω) W(ω) dω over [omega[0], omega[-1]], φ_i the piecewise-linear hat functions.

    Per interval [a, b]: where the longest lag τ of W (`jitter.Weight.timescale`) turns by less than 3
    rad across it, 8-point Gauss-Legendre on W (W is entire: error ~2e-23 (τ(b - a))^17); on the others
    (at τω > 60 on a grid of 50 per decade) the closed-form integrals of the cos(τω) and cos(τω)/ω²
    terms of W (sine and cosine integrals; a term with τ(b - a) < 1 by Gauss-Legendre, which assumes
    b/a <~ 1.1). Against 30-digit quadrature: <= 4e-11 relative per weight up to 3e5 rad/s (1e-12 above
    ~100 rad/s)."""
    omega = np.asarray(omega, float)
    a, b = omega[:-1], omega[1:]
    turns = (b - a) * weight.timescale
    left, right = np.zeros(a.size), np.zeros(a.size)
    short = turns < 3
    left[short], right[short] = _gauss(a[short], b[short], weight)
    long_ = np.flatnonzero(~short)
    # panels of Gauss-Legendre from ω = 0 (cos(τω)/ω² is singular there)
    panels = long_[a[long_] <= 0]
    left[panels], right[panels] = _gauss(a[panels], b[panels], weight, np.ceil(turns[panels] / 3).astype(np.int64))
    long_ = np.setdiff1d(long_, panels)
    terms = _weight_terms(weight)
    for group, over_square in ((terms[0], False), (terms[1], True)) if long_.size else ():
        for tau, coef in group:
            i0, i1 = _moments(a[long_], b[long_], tau, over_square)
            right[long_] += coef * i1 / (b[long_] - a[long_])
            left[long_] += coef * (i0 - i1 / (b[long_] - a[long_]))
    return np.append(left, 0.0) + np.insert(right, 0, 0.0)


# --------------------------------------------------------------------------- CasADi functions, per plant


@dataclass
class _Graphs:
    """Per plant: A and b from the compiled ode; the mapped column contraction on its graph; the
    output derivatives (per set of output rows: `outputs`)."""

    plant: Plant
    ab: ca.Function  # (t, x, [p; zd; u], e_w) -> (∂f/∂x, (∂f/∂w) e_w), w = [zd; u]
    # (t, x, zd, u, p, λ, v, v_w) -> Σ_j ∇_p λ_jᵀ (∂f/∂x v_j + ∂f/∂w v_w,j) over the n + 1 columns j
    # of `sensitivities`
    columns: ca.Function
    by_rows: dict = field(default_factory=dict)

    def outputs(self, rows: tuple[int, ...]) -> tuple[ca.Function, ca.Function]:
        """For s on the outputs ``rows``: (t, x, zd, u, p, s, e_w) -> (c = sᵀ ∂y/∂x, sᵀ (∂y/∂w) e_w) and
        (t, x, zd, u, p, s, g) -> ∇_p sᵀ (∂y/∂x) g."""
        if rows not in self.by_rows:
            t, x, zd, u, p = linear.sx_args(self.plant, "t")
            s, e_w, g = ca.SX.sym("s", len(rows)), ca.SX.sym("e_w", zd.numel() + u.numel()), ca.SX.sym("g", x.numel())
            sy = ca.dot(s, self.plant.output_graph(t, x, zd, u, p)[list(rows)])
            value = ca.Function(
                "c", [t, x, zd, u, p, s, e_w], [ca.gradient(sy, x), ca.jtimes(sy, ca.vertcat(zd, u), e_w)]
            )
            grad = ca.Function("dc", [t, x, zd, u, p, s, g], [ca.jtimes(ca.gradient(sy, p), x, g)])
            self.by_rows[rows] = value, grad
        return self.by_rows[rows]


@cache
def _graphs(plant: Plant) -> _Graphs:
    n, nz, nu, npar = plant.states.size, plant.discrete.size, plant.inputs.size, plant.parameters.size
    t, x, pa = ca.MX.sym("t"), ca.MX.sym("x", n), ca.MX.sym("pa", npar + nz + nu)
    e_w = ca.MX.sym("e_w", nz + nu)
    f = plant.ode(t, x, ca.MX(0, 1), pa, ca.MX(0, 1))[0]
    ab = ca.Function("ab", [t, x, pa, e_w], [ca.jacobian(f, x), ca.jtimes(f, pa, ca.vertcat(ca.MX(npar, 1), e_w))])
    # the second derivatives on the SX graph, forward over reverse: ∂/∂(x, w) of ∇_p λᵀf along (v, v_w)
    ode = plant.graph("ode")
    t, x, zd, u, p = linear.sx_args(plant, "t")
    lam, v, v_w = ca.SX.sym("lam", n), ca.SX.sym("v", n), ca.SX.sym("v_w", nz + nu)
    f = ode(t, x, ca.SX(0, 1), ca.vertcat(p, zd, u), ca.SX(0, 1))[0]
    column = ca.Function(
        "column",
        [t, x, zd, u, p, lam, v, v_w],
        [ca.jtimes(ca.gradient(ca.dot(lam, f), p), ca.vertcat(x, zd, u), ca.vertcat(v, v_w))],
    )
    # casadi 3.8: the "thread" map on one thread evaluates this in 0.055 s on UARS, the "serial" one in
    # 0.096 s; two threads gain nothing
    columns = column.map("columns", "thread", n + 1, [0, 1, 2, 3, 4], [0], {"max_num_threads": 1})
    return _Graphs(plant, ab, columns)


# --------------------------------------------------------------------------- numerics


@dataclass(frozen=True)
class _Modal:
    """The flexible part of (A, b, c) in modal form (module doc)."""

    d: np.ndarray  # balancing: the Schur form is of D⁻¹ A D, D = diag(d)
    U: np.ndarray  # real Schur vectors, flexible block first
    Af: np.ndarray  # (n_f, n_f) flexible block of the Schur form
    X: np.ndarray  # (n_f, n_r) Sylvester decoupling
    Ar: np.ndarray  # (n_r, n_r) rigid block
    lam: np.ndarray  # (n_f,) flexible eigenvalues
    V: np.ndarray  # (n_f, n_f) their eigenvectors (of A_f)
    Vinv: np.ndarray
    beta: np.ndarray  # V⁻¹ b_f
    gamma: np.ndarray  # c_f V
    br: np.ndarray
    cr: np.ndarray

    @classmethod
    def of(cls, A: np.ndarray, b: np.ndarray, c: np.ndarray, rigid_tol: float) -> _Modal:
        # balanced (`linear.SchurSplit`): the stiff modes make |A| ~ 1e6 on UARS, and a backward error
        # ε|A| would move the lowest modes by ~1e-8 of their bandwidth (σ noise 3e-8; 3e-10 balanced)
        split = linear.SchurSplit.of(A, rigid_tol)
        if split.nf == 0:
            raise PlantError(f"no damped mode above {rigid_tol} rad/s: nothing flexible to analyse")
        (bf, br), (cf, cr) = split.inputs(b), split.outputs(c)
        lam, V = linalg.eig(split.Tf)
        if np.linalg.cond(V) > 1e12:
            raise PlantError(
                "the flexible modes are (nearly) defective (coincident, coupled modes): "
                "their modal form is too ill-conditioned"
            )
        Vinv = linalg.inv(V)
        return cls(split.d, split.U, split.Tf, split.X, split.Tr, lam, V, Vinv, Vinv @ bf, cf @ V, br, cr)

    def sums(self, omega: np.ndarray, wq: np.ndarray, adjoint: bool):
        """σ = sqrt(Σ wq_i |h(jω_i)|²); with ``adjoint`` also e and M (module doc)."""
        lam, r = self.lam, self.gamma * self.beta
        if adjoint:
            near = np.abs(lam[:, None] - lam) < _CLOSE * np.maximum(abs(lam)[:, None], abs(lam))
            ks, ls = np.nonzero(np.triu(near))  # k = l included
            e, m_near = np.zeros(lam.size, complex), np.zeros(ks.size, complex)
        var = 0.0
        for k0 in range(0, omega.size, _CHUNK):
            E = np.reciprocal(1j * omega[k0 : k0 + _CHUNK, None] - lam)
            h = E @ r
            var += float(wq[k0 : k0 + _CHUNK] @ (h.real**2 + h.imag**2))
            if adjoint:
                a = wq[k0 : k0 + _CHUNK] * h.conj()
                e += a @ E
                m_near += np.einsum("i,ij,ij->j", a, E[:, ks], E[:, ls])
        sigma = math.sqrt(var)
        if not adjoint:
            return sigma
        if sigma == 0:
            return sigma, e, np.zeros((lam.size, lam.size), complex)
        with np.errstate(divide="ignore", invalid="ignore"):
            M = (e[:, None] - e) / (lam[:, None] - lam)
        M[ks, ls] = M[ls, ks] = m_near
        return sigma, e / sigma, M / sigma

    def gradient(self, e: np.ndarray, M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(∂σ/∂A, ∂σ/∂b, ∂σ/∂c), real, from the sums (module doc)."""
        lam, V, Vinv, X, U = self.lam, self.V, self.Vinv, self.X, self.U
        nf, nr = lam.size, self.Ar.shape[0]
        eg, eb = e * self.gamma, e * self.beta
        G = np.zeros((nf + nr, nf + nr))
        G[:nf, :nf] = (Vinv.T @ (np.outer(self.gamma, self.beta) * M) @ V.T).real
        if nr:
            shifted = lam[:, None, None] * np.eye(nr) - self.Ar  # (n_f, n_r, n_r)
            Z = np.linalg.solve(shifted, np.broadcast_to(self.br, (nf, nr))[..., None])[..., 0]  # rows z_kᵀ
            Y = np.linalg.solve(np.swapaxes(shifted, 1, 2), np.broadcast_to(self.cr, (nf, nr))[..., None])[..., 0]
            G[:nf, nf:] = (Vinv.T @ (eg[:, None] * Z)).real
            G[nf:, :nf] = (Y.T @ (eb[:, None] * V.T)).real
        # Q = U S, S = [[I, -X], [0, I]]: ∂σ/∂A = U S⁻ᵀ G Sᵀ Uᵀ, S⁻ᵀ = [[I, 0], [Xᵀ, I]], Sᵀ = [[I, 0], [-Xᵀ, I]]
        G[nf:, :] += X.T @ G[:nf, :]
        G[:, :nf] -= G[:, nf:] @ X.T
        g_bf = (Vinv.T @ eg).real  # ∂σ/∂b_f
        d = self.d  # back from the balanced coordinates
        return (
            (U @ G @ U.T) * (1 / d)[:, None] * d,
            U @ np.concatenate([g_bf, X.T @ g_bf]) / d,
            U[:, :nf] @ (V @ eb).real * d,
        )


# --------------------------------------------------------------------------- the chain


@dataclass(frozen=True)
class Chain:
    """σ(p) (output units) of one input, output and weight at an operating point, numerically, with the
    grid and weights frozen at p0: the function `sensitivities` differentiates (module doc)."""

    plant: Plant
    op: linear.OperatingPoint
    e_w: np.ndarray  # the input as a direction in [zd; u]
    rows: tuple[int, ...]  # the outputs the output row reads
    s: np.ndarray  # the output row on them
    omega: np.ndarray  # rad/s
    wq: np.ndarray  # (q/π) w_i
    rigid_tol: float

    def matrices(self, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A, b, c at parameters p (the rest of the operating point fixed)."""
        op, graphs = self.op, _graphs(self.plant)
        A, b = graphs.ab(op.t, op.x, np.concatenate([p, op.zd, op.u]), self.e_w)
        c, d = graphs.outputs(self.rows)[0](op.t, op.x, op.zd, op.u, p, self.s, self.e_w)
        if float(d) != 0:
            raise PlantError("feedthrough: white noise gives an infinite variance")
        return np.array(A), np.array(b).ravel(), np.array(c).ravel()

    def modal(self, p) -> _Modal:
        return _Modal.of(*self.matrices(np.asarray(p, float)), self.rigid_tol)

    def __call__(self, p) -> float:
        return self.modal(p).sums(self.omega, self.wq, adjoint=False)


def _chain(plant, op, input, output, weight, q, rigid_tol) -> tuple[Chain, _Modal]:
    """σ(p) for ``input`` (an external input or a held discrete state) and one scalar ``output``
    (an output component or ``<inst>.los_angle[i]``) at ``op`` (module doc), and its modal form at op.p."""
    (_,), ((kind, col),) = _one(linear.input_columns(plant, [input]), input)
    names, S = linear.output_rows(plant, op, [Label.parse(output, "output").name])
    if output not in names:
        raise PlantError(f"{output!r}: give one scalar output (one of {', '.join(names)})")
    row = S[names.index(output)]
    rows = tuple(int(i) for i in np.flatnonzero(row))
    e_w = np.zeros(plant.discrete.size + plant.inputs.size)
    e_w[col if kind == "zd" else plant.discrete.size + col] = 1.0
    chain = Chain(plant, op, e_w, rows, row[list(rows)], np.zeros(0), np.zeros(0), rigid_tol)  # grid below
    try:
        modal = chain.modal(op.p)
    except PlantError as exc:
        raise PlantError(f"{input} -> {output}: {exc}") from None
    omega = linear.frequency_grid(modal.lam)[1:]
    wq = hat_weights(omega, weight) * q / math.pi
    return replace(chain, omega=omega, wq=wq), modal


def _one(pair, label):
    names, cols = pair
    if len(names) != 1:
        raise PlantError(f"{label!r}: give one scalar input (one of {', '.join(names)})")
    return names, cols


@dataclass(frozen=True)
class Sensitivity:
    """A metric σ and dσ/dp_i (metric units per parameter unit); elasticity = (p_i / σ) dσ/dp_i;
    ``chain``: the frequency-domain σ(p) it came from (None for a time-domain metric)."""

    value: float
    labels: list[str]
    derivative: np.ndarray
    elasticity: np.ndarray
    chain: Chain | None = None

    @classmethod
    def of(cls, value: float, labels, derivative, parameter_values, chain: Chain | None = None) -> Sensitivity:
        derivative = np.asarray(derivative, float)
        elasticity = np.asarray(parameter_values, float) / value * derivative if value else np.zeros_like(derivative)
        return cls(float(value), list(labels), derivative, elasticity, chain)

    def ranked(self) -> list[tuple[str, float, float]]:
        """(label, elasticity, derivative) by decreasing |elasticity|."""
        order = np.argsort(-np.abs(self.elasticity), kind="stable")
        return [(self.labels[i], float(self.elasticity[i]), float(self.derivative[i])) for i in order]

    def format(self, top: int = 10) -> str:
        head = f"value {self.value:.6g}; "
        lines = [f"{head}{'parameter':32s} {'(p/σ) dσ/dp':>14} {'dσ/dp':>14}"]
        lines += [f"{'':>{len(head)}}{lab:32s} {e:14.4g} {d:14.4g}" for lab, e, d in self.ranked()[:top]]
        return "\n".join(lines)


def sensitivities(
    plant: Plant,
    op: linear.OperatingPoint,
    input: str,
    output: str,
    weight: jitter.Weight,
    parameters=None,
    q: float = 1.0,
    rigid_tol: float = linear.RIGID_TOL,
) -> Sensitivity:
    """dσ/dp for ``parameters`` (labels; default every scalar parameter), ranked by elasticity.
    σ = 0 (the input does not reach the output): derivatives 0 (σ is not differentiable there)."""
    labels = plant.parameters.scalar_labels() if parameters is None else list(parameters)
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    chain, modal = _chain(plant, op, input, output, weight, q, rigid_tol)
    sigma, e, M = modal.sums(chain.omega, chain.wq, adjoint=True)
    if sigma == 0:
        return Sensitivity.of(0.0, labels, np.zeros(len(labels)), op.p[cols], chain)
    g_A, g_b, g_c = modal.gradient(e, M)
    graphs = _graphs(plant)
    n, nw = plant.states.size, chain.e_w.size
    # Σ g_A ∘ A = Σ_j g_A[:, j]ᵀ A e_j, and g_b · b = g_bᵀ (∂f/∂w) e_w: n + 1 columns
    lam = np.hstack([g_A, g_b[:, None]])
    v = np.eye(n, n + 1)
    v_w = np.zeros((nw, n + 1))
    v_w[:, n] = chain.e_w
    args = (op.t, op.x, op.zd, op.u, op.p)
    dp = graphs.columns(*args, lam, v, v_w) + graphs.outputs(chain.rows)[1](*args, chain.s, g_c)
    return Sensitivity.of(sigma, labels, np.array(dp).ravel()[cols], op.p[cols], chain)
