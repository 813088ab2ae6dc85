"""Sensitivities of RMS jitter to named parameters, by AD through the whole chain.

For one input (white noise, two-sided intensity q) and one output, the chain

    p -> A(p), b(p), c(p)               Jacobians of the ode/outputs graphs at the operating point
      -> b_f = (I - Π_r(p)) b           Π_r: spectral projector onto the rigid-body and undamped modes
                                        (not `sim.linear.is_flexible`), (1/2πi)∮ (zI - A)^-1 dz on a circle
                                        between them and the damped (flexible) eigenvalues, trapezoidal
                                        rule (exponentially accurate); they must lie well inside it
      -> |H(jω_i)|² = |c (jω_i I - A)^-1 b_f|²   on a fixed grid (`sim.linear.frequency_grid` at p0,
                                        from 1e-3 x the lowest mode: the band below is dropped)
      -> σ² = (q/π) Σ_i w_i |H(jω_i)|²   w_i = ∫ φ_i W dω, φ_i the hat functions of the grid (W exact on a
                                        refinement with >= 16 points per period of its oscillation, Simpson)

is one CasADi expression of p (complex solves in real 2n x 2n form), so dσ/dp is exact for this
discretisation (reverse mode, all parameters at once). The value is the flexible-mode response, as
`sim.linear.interaction_table`; linear interpolation of |H|² with 16 points per half-power bandwidth
keeps it within ~1e-4 of the exact (Lyapunov) RMS. Block gains act only in the sampled loop, which
this continuous chain (held block outputs) does not contain: their sensitivity here is zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from . import jitter, linear
from .plant import Plant, PlantError

_POINTS_PER_CYCLE = 16


def hat_weights(omega: np.ndarray, weight: jitter.Weight) -> np.ndarray:
    """w_i = ∫ φ_i(ω) W(ω) dω over [omega[0], omega[-1]], φ_i the piecewise-linear hat functions."""
    k = np.ceil(np.diff(omega) * max(weight.timescale, 0.0) * _POINTS_PER_CYCLE / (2 * np.pi)).astype(np.int64)
    k = np.maximum(2, k + k % 2)
    i = np.repeat(np.arange(k.size), k + 1)
    j = np.concatenate([np.arange(n + 1) for n in k])
    frac = j / k[i]
    x = omega[i] + frac * (omega[i + 1] - omega[i])
    simpson = np.where((j == 0) | (j == k[i]), 1.0, np.where(j % 2, 4.0, 2.0)) * (omega[i + 1] - omega[i]) / (3 * k[i])
    wx = simpson * weight(x)
    out = np.zeros(omega.size)
    np.add.at(out, i, (1 - frac) * wx)
    np.add.at(out, i + 1, frac * wx)
    return out


@dataclass(frozen=True)
class Chain:
    """σ(p) as a CasADi Function, with the grid it integrates on."""

    function: ca.Function  # p -> σ (output units)
    omega: np.ndarray  # rad/s
    p0: np.ndarray


def jitter_chain(plant: Plant, op: linear.OperatingPoint, input: str, output: str, weight: jitter.Weight,
                 q: float = 1.0, rigid_tol: float = linear.RIGID_TOL) -> Chain:
    """Build σ(p) for ``input`` (an external input or a held discrete state) and one scalar ``output``
    (an output component or ``<inst>.los_angle[i]``) at ``op`` (module doc)."""
    (in_name,), ((kind, col),) = _one(linear.input_columns(plant, [input]), input)
    base, _, idx = output.partition("[")
    names, S = linear.output_rows(plant, op, [base])
    if output not in names:
        raise PlantError(f"{output!r}: give one scalar output (one of {', '.join(names)})")
    s_row = S[names.index(output)]
    # SX: an MX Jacobian of the loaded graph, differentiated again, costs ~30x more to build
    ode, out = plant.graph("ode"), plant.graph("outputs")
    x, p = ca.SX.sym("x", plant.states.size), ca.SX.sym("p", plant.parameters.size)
    zd, u = ca.SX.sym("zd", plant.discrete.size), ca.SX.sym("u", plant.inputs.size)
    f = ode(op.t, x, ca.SX(0, 1), ca.vertcat(p, zd, u), ca.SX(0, 1))[0]
    y = ca.dot(ca.DM(s_row), out(op.t, x, zd, u, p))
    w_in = u if kind == "u" else zd
    jac = ca.Function("linear_siso", [x, zd, u, p], [ca.jacobian(f, x), ca.jacobian(f, w_in)[:, col], ca.jacobian(y, x),
                                              ca.jacobian(y, w_in)[:, col]])
    mats = ca.Function("mats", [p], jac(op.x, op.zd, op.u, p)[:3])
    A0, b0, c0, d0 = (np.array(m) for m in jac(op.x, op.zd, op.u, op.p))
    if d0[0, 0] != 0:
        raise PlantError(f"{input} -> {output} has feedthrough: white noise gives an infinite variance")
    lam = np.linalg.eigvals(A0)
    flex = linear.is_flexible(lam, rigid_tol)
    rho_in, rho_out = np.abs(lam[~flex]).max(initial=0.0), np.abs(lam[flex]).min(initial=math.inf)
    if not math.isfinite(rho_out):
        raise PlantError(f"no damped mode above {rigid_tol} rad/s: nothing flexible to analyse")
    if rho_in >= 0.1 * rho_out:
        raise PlantError(f"an undamped mode at {rho_in:.3g} rad/s is not well below the lowest damped one "
                         f"({rho_out:.3g} rad/s): no circle separates them")
    radius = math.sqrt(max(rho_in, 1e-6 * rho_out) * rho_out)
    n_circle = 2 * math.ceil(8 / math.log10(rho_out / radius))  # (radius / rho_out)^N <= 1e-16
    sys0 = linear.flexible_part(linear.linearize(plant, op, [input], [base]), rigid_tol)
    omega = linear.frequency_grid(sys0)[1:]  # not ω = 0: jωI - A is singular there (rigid modes)
    wq = hat_weights(omega, weight) * q / math.pi

    pm = ca.MX.sym("p", plant.parameters.size)
    A, b, c = mats(pm)
    n = plant.states.size
    I = ca.DM.eye(n)
    proj = ca.MX.zeros(n, 1)
    for k in range(n_circle // 2):  # conjugate points pair up: twice the real part of the upper half
        z = radius * np.exp(2j * math.pi * (k + 0.5) / n_circle)
        v = ca.solve(ca.blockcat([[z.real * I - A, -z.imag * I], [z.imag * I, z.real * I - A]]),
                     ca.vertcat(b, ca.MX.zeros(n, 1)), "lapacklu", {})
        proj += (2 / n_circle) * (z.real * v[:n] - z.imag * v[n:])
    bf = b - proj
    w, Am, bm, cm = ca.MX.sym("w"), ca.MX.sym("A", n, n), ca.MX.sym("b", n), ca.MX.sym("c", 1, n)
    h = ca.solve(ca.blockcat([[-Am, -w * I], [w * I, -Am]]), ca.vertcat(bm, ca.MX.zeros(n, 1)), "lapacklu", {})
    gain2 = ca.Function("gain2", [w, Am, bm, cm], [(cm @ h[:n]) ** 2 + (cm @ h[n:]) ** 2])
    g = gain2.map(omega.size)(ca.DM(omega).T, A, bf, c)
    sigma = ca.sqrt(ca.mtimes(g, ca.DM(wq)))
    return Chain(ca.Function("jitter_rms", [pm], [sigma], ["p"], ["rms"]), omega, op.p.copy())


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


def sensitivities(plant: Plant, op: linear.OperatingPoint, input: str, output: str, weight: jitter.Weight,
                  parameters=None, q: float = 1.0, rigid_tol: float = linear.RIGID_TOL) -> Sensitivity:
    """dσ/dp for ``parameters`` (labels; default every scalar parameter), ranked by elasticity."""
    chain = jitter_chain(plant, op, input, output, weight, q, rigid_tol)
    labels = plant.parameters.scalar_labels() if parameters is None else list(parameters)
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    p = ca.MX.sym("p", plant.parameters.size)
    sigma = chain.function(p)
    grad = ca.Function("grad", [p], [sigma, ca.gradient(sigma, p)])
    s, dp = grad(op.p)
    return Sensitivity.of(float(s), labels, np.array(dp).ravel()[cols], op.p[cols], chain)
