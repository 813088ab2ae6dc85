"""Constrained multi-parameter tuning in the frequency domain: IPOPT on exact gradients.

Minimise Σ c_i σ_i(p), σ_i the RMS of an error index of a line-of-sight (or any) output under white
noise at a disturbance input (`csisynth.analysis.sensitivity`: exact value and gradient of the
flexible-mode response), subject to requirements on the stability margins of the sampled loop at
named actuators (`csisynth.analysis.margins`): disk margin >= α, |S| peak <= s, |T| peak <= t; and
bounds. IPOPT through ``casadi.nlpsol`` (limited-memory Hessian) calls back into NumPy for values and
gradients (`_Problem`).

Gradients of the margins. With the loop at a single rate (hyper-period of one tick), the break at
actuator k is H(z) = c (zI - Φ)⁻¹ b, Φ = [[Ad + Bdz Fx, Bdz Fz], [Fx, Fz]], b = [Bdz e_k; 0],
c = [Fx, Fz]_k (`margins.lifted_break`), and S = 1 + H. Each quantity is the maximum over frequency
of |f(S(e^jθ))| (f = S - 1/2 for the disk margin α = 1/max|S - 1/2|, S or 1 - S for the peaks);
at its maximiser θ* (refined by `margins`) the envelope theorem gives
d max|f| / dp = Re(conj(f)/|f| f'(S) dH(θ*)), dH = c R dΦ R b + dc R b + c R db, R = (zI - Φ)⁻¹.
dΦ, db, dc come from the derivatives of the Jacobians A, Bz (ode) and Fx, Fz (update) along each
parameter (CasADi forward mode on their SX graphs) and, for Ad, Bdz = blocks of expm([[A, Bz], [0, 0]] h),
from the Fréchet derivative of the matrix exponential (`scipy.linalg.expm_frechet`).

The jitter gradient is exact for the frequency grid `sensitivity` freezes at the point where it is
evaluated; each evaluation chooses its grid again (from the modes there), so the objective IPOPT sees
agrees with its gradient to the grid's quadrature error (~1e-4 relative in the gradient here).

Block gains act only in the sampled loop: their jitter gradient in the continuous chain of
`sensitivity` is zero (its module doc), so with block gains tuned the jitter terms are those of the
structure and continuous blocks, and the margins carry the gains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import cache

import casadi as ca
import numpy as np
from scipy import linalg

from csisynth.analysis import jitter, linear, margins, sensitivity
from csisynth.runtime.plant import Plant, PlantError

QUANTITIES = {  # name -> (sense, attribute of margins.LoopMargins, attribute of its frequency)
    "disk_margin": (">=", "disk_margin", "disk_margin_frequency"),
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
    """(t, tick, x, zd, u, p, dp) -> directional derivatives along dp of A, Bz (ode) and Fx, Fz (update)."""
    t, tick, x, zd, u, p = linear.sx_args(plant, "t", "tick")
    dp = ca.SX.sym("dp", p.numel())
    f = plant.graph("ode")(t, x, ca.SX(0, 1), ca.vertcat(p, zd, u), ca.SX(0, 1))[0]
    g = plant.graph("update")(t, tick, x, zd, u, p)
    mats = [ca.jacobian(f, x), ca.jacobian(f, zd), ca.jacobian(g, x), ca.jacobian(g, zd)]
    return ca.Function("d_jacobians", [t, tick, x, zd, u, p, dp], [ca.jtimes(m, p, dp) for m in mats])


def _check_single_rate(plant: Plant) -> None:
    if linear.hyper_period(plant) != 1:
        raise PlantError(
            f"margin gradients need a single-rate loop (hyper-period 1 tick; {plant.name} has "
            f"{linear.hyper_period(plant)})"
        )


def margin_sensitivities(
    plant: Plant, op: linear.OperatingPoint, loop: str, quantity: str, parameters
) -> MarginSensitivity:
    """The margin ``quantity`` (`QUANTITIES`) of the break at ``loop`` (a scalar held block output) and
    its exact derivative with respect to ``parameters`` (labels) (module doc)."""
    if quantity not in QUANTITIES:
        raise PlantError(f"unknown margin quantity {quantity!r} (one of {', '.join(QUANTITIES)})")
    _check_single_rate(plant)
    labels = tuple(parameters)
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    result = margins.margins(plant, op, [loop])
    (m,) = result.loops
    _, attr, freq = QUANTITIES[quantity]
    value, omega = float(getattr(m, attr)), float(getattr(m, freq))
    if not math.isfinite(value) or not math.isfinite(omega):
        return MarginSensitivity(m.loop, quantity, value, labels, np.zeros(len(labels)))
    maps = linear.tick_maps(plant, op)
    (brk,) = margins.breaks(plant, [m.loop])
    k, nx = brk.index, maps.Ad.shape[0]
    Phi = maps.transition(0)
    update = np.hstack([maps.Fx[0], maps.Fz[0]])
    b = np.concatenate([maps.Bdz[:, k], np.zeros(maps.Bdz.shape[1])])
    c = update[k]
    z = np.exp(1j * omega * plant.base_tick)
    Rz = z * np.eye(Phi.shape[0]) - Phi
    rb = np.linalg.solve(Rz, b)
    cr = np.linalg.solve(Rz.T, c)
    s = 1.0 + c @ rb
    f, sign = {"disk_margin": (s - 0.5, 1.0), "peak_sensitivity": (s, 1.0), "peak_complementary": (1.0 - s, -1.0)}[
        quantity
    ]
    # the ZOH of the continuous plant at op and its Fréchet derivative
    A, Bz = maps.A, maps.Bz
    nz = Bz.shape[1]
    M = np.zeros((nx + nz, nx + nz))
    M[:nx, :nx], M[:nx, nx:] = A, Bz
    h = plant.base_tick
    dfun = _jacobian_derivatives(plant)
    out = np.zeros(len(labels))
    for i, col in enumerate(cols):
        dp = np.zeros(plant.parameters.size)
        dp[col] = 1.0
        dA, dBz, dFx, dFz = (np.array(v) for v in dfun(op.t, op.tick, op.x, op.zd, op.u, op.p, dp))
        dM = np.zeros_like(M)
        dM[:nx, :nx], dM[:nx, nx:] = dA, dBz
        dE = linalg.expm_frechet(M * h, dM * h, compute_expm=False)
        dAd, dBdz = dE[:nx, :nx], dE[:nx, nx:]
        Fx, Fz, Bdz = maps.Fx[0], maps.Fz[0], maps.Bdz
        dPhi = np.block([[dAd + dBdz @ Fx + Bdz @ dFx, dBdz @ Fz + Bdz @ dFz], [dFx, dFz]])
        db = np.concatenate([dBdz[:, k], np.zeros(nz)])
        dc = np.hstack([dFx, dFz])[k]
        dH = cr @ dPhi @ rb + dc @ rb + cr @ db
        d_abs = sign * float(np.real(np.conj(f) / abs(f) * dH))
        out[i] = -value * value * d_abs if quantity == "disk_margin" else d_abs
    return MarginSensitivity(m.loop, quantity, value, labels, out)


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

    def slack(self, value: float) -> float:
        """>= 0 when met."""
        return value - self.bound if QUANTITIES[self.quantity][0] == ">=" else self.bound - value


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
        return all(r.slack(v) >= -1e-6 * max(1.0, abs(r.bound)) for r, v in zip(self.requirements, self.values_tuned))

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
            mark = "" if r.slack(b) >= -1e-6 * max(1.0, abs(r.bound)) else "  NOT MET"
            lines.append(
                f"{r.quantity + ' at ' + r.loop + ' ' + sense + ' ' + f'{r.bound:g}':44s} {a:10.4g} {b:10.4g}{mark}"
            )
        return "\n".join(lines)


class _Problem:
    """Values and gradients at scaled parameters x = p / scale, cached per x."""

    def __init__(self, plant, op, labels, terms, requirements, scale):
        self.plant, self.op, self.labels = plant, op, labels
        self.terms, self.requirements, self.scale = terms, requirements, scale
        self.cols = [plant.parameters.scalar_index(lab) for lab in labels]
        self._x, self._values = None, None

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
        f, df = 0.0, np.zeros(x.size)
        for t in self.terms:
            if isinstance(t, MarginTerm):
                s = margin_sensitivities(self.plant, op, t.loop, t.quantity, self.labels)
            else:
                s = sensitivity.sensitivities(self.plant, op, t.input, t.output, t.weight, self.labels, t.q)
            f += t.factor * s.value
            df += t.factor * s.derivative * self.scale
        values, jac = np.zeros(len(self.requirements)), np.zeros((len(self.requirements), x.size))
        for j, r in enumerate(self.requirements):
            m = margin_sensitivities(self.plant, op, r.loop, r.quantity, self.labels)
            values[j] = m.value
            sign = 1.0 if QUANTITIES[r.quantity][0] == ">=" else -1.0
            jac[j] = sign * m.derivative * self.scale
        self._x, self._values = x, (f, df, values, jac)
        return self._values


class _Callback(ca.Callback):
    """x -> one output of `_Problem.evaluate` (``which``: "f" or "g"), with its Jacobian (`_Jacobian`)."""

    def __init__(self, name: str, problem: _Problem, which: str, n: int, m: int):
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
        f, _, values, _ = self.problem.evaluate(arg[0])
        if self.which == "f":
            return [f]
        return [np.array([r.slack(v) for r, v in zip(self.problem.requirements, values)])]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self.jac = _Jacobian(name, self.problem, self.which, self.n, self.m, opts)
        return self.jac


class _Jacobian(ca.Callback):
    """(x, output) -> d output / d x, dense."""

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
        _, df, _, jac = self.problem.evaluate(arg[0])
        return [df[None, :] if self.which == "f" else jac]


def tune(
    plant: Plant,
    op: linear.OperatingPoint,
    bounds,
    terms=(),
    requirements=(),
    max_iter: int = 60,
) -> FrequencyTuneResult:
    """Minimise Σ factor σ (`JitterTerm`, `MarginTerm`) over the parameters of ``bounds``
    ([(label, lower, upper)], parameter units) subject to ``requirements`` (module doc), from the
    values at ``op``; IPOPT, limited-memory Hessian, on the parameters scaled by their starting
    magnitudes. With no ``terms`` the objective is 0 (a feasibility problem). Raises PlantError for
    unknown names, lower > upper, a start outside the bounds, or a start whose loop is unstable (no
    margin is a distance to instability there). A start violating a requirement is allowed (IPOPT
    restores feasibility) and reported (``feasible_start``)."""
    labels = tuple(b[0] for b in bounds)
    if not labels:
        raise PlantError("nothing to tune: give at least one parameter with its bounds")
    lower, upper = (np.array([float(b[k]) for b in bounds]) for k in (1, 2))
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    x0 = op.p[cols]
    for lab, lo, hi, v in zip(labels, lower, upper, x0):
        if not lo <= hi:
            raise PlantError(f"bounds of {lab}: lower {lo:g} > upper {hi:g}")
        if not lo <= v <= hi:
            raise PlantError(f"{lab} = {v:g} starts outside its bounds [{lo:g}, {hi:g}]")
    requirements = tuple(requirements)
    if requirements:
        _check_single_rate(plant)
        start = margins.margins(plant, op, sorted({r.loop for r in requirements}))
        if not start.stable:
            raise PlantError(
                f"the starting point is unstable: spectral radius {start.loop_spectral_radius:.6g} of the modes "
                "in the loops (>= 1); stabilise it before tuning against margins"
            )
    scale = np.where(np.abs(x0) > 0, np.abs(x0), np.maximum(np.abs(lower), np.abs(upper)))
    scale = np.where(scale > 0, scale, 1.0)
    problem = _Problem(plant, op, labels, tuple(terms), requirements, scale)
    n, m = len(labels), len(requirements)
    f_cb = _Callback("objective", problem, "f", n, 1)
    g_cb = _Callback("requirements", problem, "g", n, m)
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
    f0, _, v0, _ = problem.evaluate(x0 / scale)
    sol = solver(x0=x0 / scale, lbx=lower / scale, ubx=upper / scale, lbg=0, ubg=np.inf)
    stats = solver.stats()
    xt = np.array(sol["x"]).ravel()
    f1, _, v1, _ = problem.evaluate(xt)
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
