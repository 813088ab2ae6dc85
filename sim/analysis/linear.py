"""Linear analysis from the same graph: linearisation, sampled closed loop, Bode, modes, RMS jitter.

All Jacobians come from CasADi AD on ``Plant.graph`` (exact, no finite differences). The model is the
perturbation about an operating point; a drift f(op) != 0 (not an equilibrium) is ignored.

Signals. python-control reserves "." (``sys.signal`` in ``interconnect``), so in the returned StateSpace
objects every "." of a label is "/" (``bus/torque[0]``); the functions here take either spelling.
Inputs are external plant inputs (``bus.torque[0]``, ``sad.axis0.motor_rate``) or held
discrete states (``acs.output[1]``: in the continuous plant a held block output is an input, which is
also how a disturbance on a block-driven wheel torque enters). Outputs are output labels, plus
``<instrument>.los_angle``: the two small-angle components (rad) of the line-of-sight change along
e1, e2 = the unit vectors perpendicular to the nominal boresight l0 (e1 in the plane of l0 and the
axis least aligned with it, e2 = l0 x e1), in the Earth-pointing reference frame when the model has
an orbit (output ``<instrument>.los_reference``), else inertial. A force or torque at a structural
node enters as the inputs ``<name>.force`` and ``<name>.torque`` (N, N m, body axes) of a
``[[disturbance]]`` of the description.

Linear surrogates. Every Jacobian is of the system with its quantisers and rate-commanded steppers under
their linear surrogates (the generated graphs ``linear_ode``, ``linear_outputs``, ``linear_update``;
`csisynth.modelgen.blocks`): a quantiser is unit gain (its rounding has derivative zero, which would open
every loop through it; the quantisation itself, white noise of variance q²/12, is a disturbance source of
the frequency-domain environment, `csisynth.analysis.environment`, not of these matrices), a
stepper commanded through its input drives its motor at the mean rate of its pulses, step_angle x the
commanded pulse rate held over its period (its pulses reach the plant through their start times only, which
have no derivative there), its pulse bookkeeping without dynamics. The time domain (simulation, trajectory
sensitivities) runs the exact laws. `surrogate_note` names them in one line.

Multirate. The sampled closed loop at base tick h has state [x; zd] taken just before the updates of
a tick; block i fires when tick mod n_i == 0, so the loop is periodic with L = lcm(n_i) ticks. For
L = 1 it is returned as is (dt = h); otherwise it is lifted over one hyper-period (dt = L h): inputs
``label@j`` are the inputs held over tick j of the hyper-period, outputs ``label@j`` the outputs at its
start (after the update, as the simulation logs them), j = 0..L-1; the A matrix is the monodromy matrix.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import casadi as ca
import numpy as np
from scipy import linalg

from csisynth.analysis import jitter
from csisynth.lazy import lazy_module
from csisynth.modelgen.contract.labels import Label
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.results import Result

control = lazy_module("control")  # python-control: scipy.signal and pyplot, 3 s of imports

LOS_ANGLE = ".los_angle"
LOS_TIE = 1e-9  # direction cosines closer than this to the least one tie in los_basis


def signal_name(label: str) -> str:
    """A csisynth label as a python-control signal name ("." -> "/")."""
    return label.replace(".", "/")


def _names(labels) -> list[str]:
    return [signal_name(s) for s in labels]


@dataclass(frozen=True)
class OperatingPoint:
    """Time (s), tick, continuous state, discrete state, external inputs and parameters."""

    t: float
    x: np.ndarray
    zd: np.ndarray
    u: np.ndarray
    p: np.ndarray
    tick: int = 0

    @classmethod
    def nominal(
        cls, plant: Plant, *, states=None, discrete=None, inputs=None, parameters=None, t: float = 0.0
    ) -> OperatingPoint:
        """Nominal vectors with values set by label (dicts label -> value)."""
        return cls(
            t,
            plant.states.vector(states),
            plant.discrete.vector(discrete),
            plant.inputs.vector(inputs),
            plant.parameters.vector(parameters),
            round(t / plant.base_tick),
        )

    @classmethod
    def from_result(cls, plant: Plant, result: Result, t: float) -> OperatingPoint:
        """The state of a simulation result at its last sample at or before ``t`` (s; a sample within
        1e-9 s counts as at ``t``), with the run's inputs and parameters; the held discrete state is the
        one held after that sample (after its tick's update; at the final sample, the last tick's)."""
        if result.metadata.get("model_hash") != plant.manifest.model_hash:
            raise PlantError(
                f"the result is of model {result.metadata.get('model_hash')!r}, "
                f"not of {plant.name} ({plant.manifest.model_hash})"
            )
        if "x" not in result.states or "p" not in result.vectors:
            raise PlantError("the result holds no states (written before csisynth kept them): run it again")
        tol = 1e-9 * max(1.0, abs(t))  # sample times are k h in floating point: 0.288 is 0.28800000000000003
        if not result.time.size or not result.time[0] - tol <= t <= result.time[-1] + tol:
            raise PlantError(
                f"t = {t:g} s is outside the result ({result.time[0]:g} .. {result.time[-1]:g} s)"
                if result.time.size
                else "empty result"
            )
        i = int(np.searchsorted(result.time, t + tol, side="right")) - 1  # >= 0: t >= time[0] - tol
        ti = float(result.time[i])
        zd = result.states["zd"][i] if "zd" in result.states else plant.discrete.nominal()
        return cls(
            ti,
            result.states["x"][i].copy(),
            zd.copy(),
            result.vectors["u"].copy(),
            result.vectors["p"].copy(),
            math.floor(ti / plant.base_tick + 1e-9),
        )


# --------------------------------------------------------------------------- signals


def _scalars(table, label: str) -> list[tuple[str, int]]:
    idx = table.index(label)
    if isinstance(idx, int):
        return [(label, idx)]
    names = table.scalar_labels()
    return [(names[i], i) for i in range(idx.start, idx.stop)]


def input_columns(plant: Plant, labels) -> tuple[list[str], list[tuple[str, int]]]:
    """Scalar input labels and their (vector, index): vector "u" (external) or "zd" (held)."""
    names, cols = [], []
    for label in labels:
        if label in plant.inputs:
            pairs, kind = _scalars(plant.inputs, label), "u"
        elif label in plant.discrete:
            pairs, kind = _scalars(plant.discrete, label), "zd"
        else:
            raise PlantError(plant.inputs.unknown(label) + " (nor a discrete state)")
        names += [n for n, _ in pairs]
        cols += [(kind, i) for _, i in pairs]
    return names, cols


def los_basis(los0: np.ndarray) -> np.ndarray:
    """(2, 3): e1, e2 perpendicular to the unit boresight ``los0``."""
    l0 = np.asarray(los0, float) / np.linalg.norm(los0)
    # the axis least aligned with l0; components within LOS_TIE of the least are a tie, taken by the
    # lowest index: a boresight along an axis has its other two components at round-off (1e-17), whose
    # order a compiler flag changes, and which would otherwise swap the angles' components
    m = np.abs(l0)
    a = np.eye(3)[int(np.flatnonzero(m <= m.min() + LOS_TIE)[0])]
    e1 = a - (a @ l0) * l0
    e1 /= np.linalg.norm(e1)
    return np.vstack([e1, np.cross(l0, e1)])


def output_rows(plant: Plant, op: OperatingPoint, labels) -> tuple[list[str], np.ndarray]:
    """Scalar output labels and the (n_out, n_y) selection matrix applied to the output vector."""
    ny = plant.outputs.size
    names, rows = [], []
    for label in labels:
        ref = Label.parse(label, "output")
        if ref.name.endswith(LOS_ANGLE):
            los = ref.name[: -len(LOS_ANGLE)] + ".los"
            sl = plant.outputs.index(los + "_reference" if los + "_reference" in plant.outputs else los)
            S = np.zeros((2, ny))
            S[:, sl] = los_basis(plant.y(op.t, op.x, op.zd, op.u, op.p)[sl])
            if ref.index not in (None, 0, 1):
                raise PlantError(f"{label!r}: a line-of-sight angle has components [0] and [1]")
            keep = [0, 1] if ref.index is None else [ref.index]
            names += [str(Label(ref.name, k)) for k in keep]
            rows.append(S[keep])
            continue
        for name, i in _scalars(plant.outputs, label):
            names.append(name)
            rows.append(np.eye(ny)[i][None, :])
    return names, np.vstack(rows) if rows else np.zeros((0, ny))


def surrogate_note(plant: Plant, instead: dict[str, str] | None = None) -> str:
    """One line naming the blocks the linear model takes under their linear surrogates (module doc),
    grouped by surrogate; ``""`` for a plant without any. ``instead``: block -> what its surrogate is in this
    analysis, where it differs from the manifest's words (a quantiser whose quantisation noise is in the
    environment, `csisynth.analysis.environment`)."""
    groups: dict[str, list[str]] = {}
    for block, what in (plant.surrogates | (instead or {})).items():
        groups.setdefault(what, []).append(block)
    if not groups:
        return ""
    parts = "; ".join(f"{', '.join(blocks)}: {what}" for what, blocks in groups.items())
    return f"linear surrogates (the simulation runs the exact laws): {parts}"


def default_inputs(plant: Plant) -> list[str]:
    return [e.label for e in plant.inputs.entries] + [e.label for e in plant.discrete.entries]


# --------------------------------------------------------------------------- Jacobians


@cache
def _jacobian_fns(plant: Plant) -> tuple[ca.Function, ca.Function]:
    """(t, x, zd, u, p) -> the ode's (A, Bz, Bu), from its generated forward derivative (fwd1_ode, C);
    (t, tick, x, zd, u, p) -> the update's (Fx, Fz, Fu), from its graph expanded as SX. Both of the system
    under its blocks' linear surrogates (module doc): with surrogates, Bz is the linear ode's graph's."""
    t = ca.MX.sym("t")
    x, zd = ca.MX.sym("x", plant.states.size), ca.MX.sym("zd", plant.discrete.size)
    u, p = ca.MX.sym("u", plant.inputs.size), ca.MX.sym("p", plant.parameters.size)
    f = plant.ode(t, x, ca.MX(0, 1), ca.vertcat(p, zd, u), ca.MX(0, 1))[0]
    ts, ticks, xs, zs, us, ps = sx_args(plant, "t", "tick")
    if plant.surrogates:  # the surrogates act through the held discrete states only: A and Bu are the ode's
        f_linear = plant.linear_graph("ode")(ts, xs, ca.SX(0, 1), ca.vertcat(ps, zs, us), ca.SX(0, 1))[0]
        bz = ca.Function("linear_bz", [ts, xs, zs, us, ps], [ca.jacobian(f_linear, zs)])(t, x, zd, u, p)
    else:
        bz = ca.jacobian(f, zd)
    cont = ca.Function("linear_ode", [t, x, zd, u, p], [ca.jacobian(f, x), bz, ca.jacobian(f, u)])
    g = plant.linear_graph("update")(ts, ticks, xs, zs, us, ps)
    disc = ca.Function("linear_update", [ts, ticks, xs, zs, us, ps], [ca.jacobian(g, v) for v in (xs, zs, us)])
    return cont, disc


def sx_args(plant: Plant, *scalars: str) -> list[ca.SX]:
    """SX symbols: the named scalars, then x, zd, u, p of ``plant``."""
    return [
        *(ca.SX.sym(n) for n in scalars),
        ca.SX.sym("x", plant.states.size),
        ca.SX.sym("zd", plant.discrete.size),
        ca.SX.sym("u", plant.inputs.size),
        ca.SX.sym("p", plant.parameters.size),
    ]


@cache
def _output_jacobian(plant: Plant, rows: tuple[int, ...]) -> ca.Function:
    """(t, x, zd, u, p) -> (Cx, Dz, Du) of the output components ``rows``, from the outputs graph as SX
    (for the rows asked only: for UARS's 21 line-of-sight rows 7 ms to build, for all 170 0.7 s)."""
    ts, xs, zs, us, ps = sx_args(plant, "t")
    y = plant.linear_output_graph(ts, xs, zs, us, ps)[list(rows)]
    return ca.Function("linear_outputs", [ts, xs, zs, us, ps], [ca.jacobian(y, v) for v in (xs, zs, us)])


def _plant_matrices(plant: Plant, op: OperatingPoint, S: np.ndarray) -> list[np.ndarray]:
    """A, Bz, Bu, and S Cx, S Dz, S Du for the selection S of output components."""
    cont, _ = _jacobian_fns(plant)
    rows = np.flatnonzero(np.any(S != 0, axis=0))
    if rows.size == 0:  # no output asked (the closed loop's tick maps): no outputs graph to expand
        C = [np.zeros((0, t.size)) for t in (plant.states, plant.discrete, plant.inputs)]
    else:
        C = _output_jacobian(plant, tuple(int(i) for i in rows))(op.t, op.x, op.zd, op.u, op.p)
    return [np.array(m) for m in cont(op.t, op.x, op.zd, op.u, op.p)] + [S[:, rows] @ np.array(m) for m in C]


def _input_matrix(cols, Bz: np.ndarray, Bu: np.ndarray) -> np.ndarray:
    return (
        np.column_stack([Bu[:, i] if kind == "u" else Bz[:, i] for kind, i in cols])
        if cols
        else np.zeros((Bu.shape[0], 0))
    )


def linearize(plant: Plant, op: OperatingPoint, inputs=None, outputs=None) -> control.StateSpace:
    """Continuous plant d(dx)/dt = A dx + B du, dy = C dx + D du at ``op`` (held discrete states are
    inputs). ``inputs`` default: every external input and discrete state; ``outputs``: every output."""
    in_names, cols = input_columns(plant, default_inputs(plant) if inputs is None else inputs)
    out_names, S = output_rows(plant, op, [e.label for e in plant.outputs.entries] if outputs is None else outputs)
    A, Bz, Bu, Cx, Dz, Du = _plant_matrices(plant, op, S)
    return control.ss(
        A,
        _input_matrix(cols, Bz, Bu),
        Cx,
        _input_matrix(cols, Dz, Du),
        states=_names(plant.states.scalar_labels()),
        inputs=_names(in_names),
        outputs=_names(out_names),
        name=f"{plant.name}_plant",
    )


def zoh(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    n, m = b.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = a, b
    E = linalg.expm(M * dt)
    return E[:n, :n], E[:n, n:]


def discretize(sys: control.StateSpace, dt: float) -> control.StateSpace:
    """ZOH discretisation of a continuous StateSpace, labels kept."""
    Ad, Bd = zoh(sys.A, sys.B, dt)
    return control.ss(
        Ad, Bd, sys.C, sys.D, dt, states=sys.state_labels, inputs=sys.input_labels, outputs=sys.output_labels
    )


def hyper_period(plant: Plant) -> int:
    """Ticks after which every block's gating repeats: lcm of the block periods (1 without blocks)."""
    return math.lcm(1, *(b.ticks for b in plant.blocks))


def sampled_closed_loop(plant: Plant, op: OperatingPoint, inputs=None, outputs=None) -> control.StateSpace:
    """The plant under its sampled blocks, state [x; zd] before the updates of a tick (module doc:
    multirate lifting). ``inputs``: external inputs held over each base tick (default all)."""
    ext = [e.label for e in plant.inputs.entries] if inputs is None else list(inputs)
    outs = [e.label for e in plant.outputs.entries] if outputs is None else list(outputs)
    maps = tick_maps(plant, op, ext, outs)
    nx, nz = maps.Ad.shape[0], maps.Bz.shape[1]
    L = maps.ticks
    phis, gammas, cs, ds = [], [], [], []
    for j in range(L):
        Fx, Fz, Fu = maps.Fx[j], maps.Fz[j], maps.Fu[j]
        phis.append(maps.transition(j))
        gammas.append(np.vstack([maps.Bdu + maps.Bdz @ Fu, Fu]))
        cs.append(np.hstack([maps.Cx + maps.Dz @ Fx, maps.Dz @ Fz]))
        ds.append(maps.Du + maps.Dz @ Fu)
    states = _names(plant.states.scalar_labels() + plant.discrete.scalar_labels())
    in_names, out_names = _names(maps.input_labels), _names(maps.output_labels)
    if L == 1:
        return control.ss(
            phis[0],
            gammas[0],
            cs[0],
            ds[0],
            plant.base_tick,
            states=states,
            inputs=in_names,
            outputs=out_names,
            name=f"{plant.name}_sampled",
        )
    n, m, r = nx + nz, len(in_names), len(out_names)
    Phi, Gam = np.eye(n), np.zeros((n, L * m))  # state after j ticks = Phi xi + Gam [u_0; ...; u_{L-1}]
    C, D = np.zeros((L * r, n)), np.zeros((L * r, L * m))
    for j in range(L):
        C[j * r : (j + 1) * r] = cs[j] @ Phi
        D[j * r : (j + 1) * r] = cs[j] @ Gam
        D[j * r : (j + 1) * r, j * m : (j + 1) * m] += ds[j]
        Phi, Gam = phis[j] @ Phi, phis[j] @ Gam
        Gam[:, j * m : (j + 1) * m] += gammas[j]
    return control.ss(
        Phi,
        Gam,
        C,
        D,
        L * plant.base_tick,
        states=states,
        inputs=[f"{s}@{j}" for j in range(L) for s in in_names],
        outputs=[f"{s}@{j}" for j in range(L) for s in out_names],
        name=f"{plant.name}_lifted",
    )


# --------------------------------------------------------------------------- frequency response and modes


def siso_channel(sys: control.StateSpace, input: str, output: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """A, b, c, d of the channel ``input`` -> ``output`` (csisynth labels) of ``sys``; an unknown label
    is a PlantError naming it."""
    input, output = signal_name(input), signal_name(output)
    for label, labels, kind in ((input, sys.input_labels, "input"), (output, sys.output_labels, "output")):
        if label not in labels:
            raise PlantError(
                f"{label.replace('/', '.')!r} is not an {kind} of this linear model (its {kind}s: "
                f"{', '.join(s.replace('/', '.') for s in labels[:8])}{', ...' if len(labels) > 8 else ''})"
            )
    i, o = sys.input_labels.index(input), sys.output_labels.index(output)
    return sys.A, sys.B[:, [i]], sys.C[[o], :], float(sys.D[o, i])


def bode(sys: control.StateSpace, input: str, output: str, omega, delay: float = 0.0) -> np.ndarray:
    """H(jω) from ``input`` to ``output`` at omega (rad/s), complex; a discrete ``sys`` is evaluated at
    z = exp(jω dt). ``delay`` (s): an exact transport delay, factor exp(-jω delay)."""
    A, b, c, d = siso_channel(sys, input, output)
    w = np.atleast_1d(np.asarray(omega, float))
    return _response(A, b, c, np.array([[d]]), w, sys.dt if sys.isdtime(strict=True) else 0.0)[:, 0, 0] * np.exp(
        -1j * w * delay
    )


def frequency_response(sys: control.StateSpace, omega, delay: float = 0.0) -> np.ndarray:
    """H(jω) of every channel, (n_omega, n_outputs, n_inputs) complex, as `bode`."""
    w = np.atleast_1d(np.asarray(omega, float))
    H = _response(sys.A, sys.B, sys.C, sys.D, w, sys.dt if sys.isdtime(strict=True) else 0.0)
    return H * np.exp(-1j * w * delay)[:, None, None]


_MAX_CONDITION = 1e8  # of the flexible block's eigenvectors, beyond which modal sums lose digits


def _response(A, B, C, D, w, dt: float) -> np.ndarray:
    """C (sI − A)^-1 B + D at s = jω (dt = 0) or z = exp(jω dt). Continuous: the damped (flexible)
    modes split off by `SchurSplit` are summed as poles (diagonalisable, distinct), the rest
    (rigid, undamped: possibly defective) is solved."""
    s = np.exp(1j * w * dt) if dt else 1j * w
    if dt or A.shape[0] == 0:
        return _solved(A, B, C, s) + D
    split = SchurSplit.of(A)
    (B1, B2), (C1, C2) = split.inputs(B), split.outputs(C)
    lam, V = np.linalg.eig(split.Tf)
    if split.nf and np.linalg.cond(V) > _MAX_CONDITION:
        return _solved(A, B, C, s) + D
    cv, vb = C1 @ V, np.linalg.solve(V, B1) if split.nf else np.zeros((0, B.shape[1]))
    H = np.einsum("ik,wk,kj->wij", cv, 1.0 / (s[:, None] - lam[None, :]), vb, optimize=True)
    return H + _solved(split.Tr, B2, C2, s) + D


def _solved(A, B, C, s) -> np.ndarray:
    """C (sI − A)^-1 B by batched LU solves (exact also for a defective A)."""
    H = np.empty((s.size, C.shape[0], B.shape[1]), complex)
    if A.shape[0] == 0:
        H[:] = 0.0
        return H
    for k in range(0, s.size, 256):
        sk = s[k : k + 256, None, None]
        H[k : k + 256] = C @ np.linalg.solve(sk * np.eye(A.shape[0]) - A, np.broadcast_to(B, (sk.size, *B.shape)))
    return H


@dataclass(frozen=True)
class Mode:
    """A closed-loop (or plant) mode: natural frequency (Hz), damping ratio, continuous eigenvalue
    (rad/s) and the states ranked by |eigenvector| (relative to the largest)."""

    frequency_hz: float
    damping: float
    eigenvalue: complex
    states: tuple[tuple[str, float], ...]


def modes(sys: control.StateSpace, top: int = 3) -> list[Mode]:
    """Modes by ascending frequency, one per conjugate pair; a discrete eigenvalue z maps to
    s = ln(z)/dt. Damping: -Re(s)/|s| (nan at s = 0)."""
    lam, V = np.linalg.eig(sys.A)
    if sys.isdtime(strict=True):
        with np.errstate(divide="ignore", invalid="ignore"):  # z = 0 (deadbeat): s = -inf
            lam = np.log(lam.astype(complex)) / sys.dt
    out = []
    for k in np.flatnonzero(lam.imag >= 0):
        s = complex(lam[k])
        if not np.isfinite(s):
            s = complex(-math.inf, 0.0)
        mag = np.abs(V[:, k]) / np.max(np.abs(V[:, k]))
        rank = np.argsort(-mag)[:top]
        out.append(
            Mode(
                abs(s) / (2 * math.pi),
                -s.real / abs(s) if 0 < abs(s) < math.inf else math.nan,
                s,
                tuple((sys.state_labels[i], float(mag[i])) for i in rank),
            )
        )
    return sorted(out, key=lambda m: m.frequency_hz)


def format_modes(ms: list[Mode]) -> str:
    lines = [f"{'f [Hz]':>14} {'damping':>9}  participating states"]
    for m in ms:
        parts = ", ".join(f"{lab} {w:.2f}" for lab, w in m.states)
        lines.append(f"{m.frequency_hz:14.7g} {m.damping:9.4g}  {parts}")  # 7 digits: comparable with an f06
    return "\n".join(lines)


# --------------------------------------------------------------------------- flexible part and RMS jitter

RIGID_TOL = (
    1e-2  # rad/s: |eigenvalue| below this is rigid-body motion, orbit-rate librations included (period > 10 min)
)
MIN_DAMPING = 1e-6  # damping ratio below which a mode counts as undamped (gyroscopic, free)


def is_flexible(lam, rigid_tol: float = RIGID_TOL) -> np.ndarray:
    """Damped modes away from zero: |λ| >= rigid_tol and damping ratio -Re(λ)/|λ| > MIN_DAMPING."""
    lam = np.asarray(lam, complex)
    return (np.abs(lam) >= rigid_tol) & (-lam.real > MIN_DAMPING * np.abs(lam))


@dataclass(frozen=True)
class SchurSplit:
    """A = Q diag(T_f, T_r) Q⁻¹ with the damped (flexible, `is_flexible`) modes in T_f and the rest
    (rigid-body, undamped: possibly defective) in T_r, from an ordered real Schur form of the balanced
    D⁻¹ A D = U [[T_f, T_fr], [0, T_r]] (D = diag(d), powers of 2: exact; it keeps the backward error
    of stiff models from moving their lowest modes) decoupled by T_f X − X T_r = T_fr:
    Q = D U [[I, −X], [0, I]]."""

    d: np.ndarray
    U: np.ndarray
    X: np.ndarray  # (n_f, n_r)
    Tf: np.ndarray
    Tr: np.ndarray

    @classmethod
    def of(cls, A: np.ndarray, rigid_tol: float = RIGID_TOL) -> SchurSplit:
        _, (d, _) = linalg.matrix_balance(A, permute=False, separate=True)
        T, U, nf = linalg.schur(
            A * (1 / d)[:, None] * d, output="real", sort=lambda re, im: bool(is_flexible(complex(re, im), rigid_tol))
        )
        X = (
            linalg.solve_sylvester(T[:nf, :nf], -T[nf:, nf:], T[:nf, nf:])
            if 0 < nf < T.shape[0]
            else np.zeros((nf, T.shape[0] - nf))
        )
        return cls(d, U, X, T[:nf, :nf], T[nf:, nf:])

    @property
    def nf(self) -> int:
        return self.Tf.shape[0]

    def inputs(self, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(B_f, B_r) = Q⁻¹ B, split (B: (n,) or (n, m))."""
        bt = self.U.T @ (B.T / self.d).T
        return bt[: self.nf] + self.X @ bt[self.nf :], bt[self.nf :]

    def outputs(self, C: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(C_f, C_r) = C Q, split (C: (n,) or (p, n))."""
        ct = (C * self.d) @ self.U
        return ct[..., : self.nf], ct[..., self.nf :] - ct[..., : self.nf] @ self.X


def flexible_part(sys: control.StateSpace, rigid_tol: float = RIGID_TOL) -> control.StateSpace:
    """The continuous model without its rigid-body and undamped modes (free attitude and position, free
    gimbal axes, integrators, undamped gyroscopic nutation: not `is_flexible`), by `SchurSplit`; the
    transfer function is exactly that of the remaining damped (flexible) modes, which is stable.
    States: ``flex[i]``."""
    split = SchurSplit.of(sys.A, rigid_tol)
    if split.nf == 0:
        raise PlantError(f"no damped mode above {rigid_tol} rad/s: nothing flexible to analyse")
    return control.ss(
        split.Tf,
        split.inputs(sys.B)[0],
        split.outputs(sys.C)[0],
        sys.D,
        states=[f"flex[{i}]" for i in range(split.nf)],
        inputs=sys.input_labels,
        outputs=sys.output_labels,
        name=f"{sys.name}_flexible",
    )


def _shaped(sys, input, output, shaping):
    A, b, c, d = siso_channel(sys, input, output)
    if shaping is not None:
        siso = control.series(shaping, control.ss(A, b, c, d))
        A, b, c, d = siso.A, siso.B, siso.C, float(siso.D[0, 0])
    return A, b, c, d


def frequency_grid(
    lam: np.ndarray, per_bandwidth: int = 16, per_decade: int = 50, below: float = 1e-3, above: float = 1e3
) -> np.ndarray:
    """ω grid (rad/s) for |H|² integrals of a system with the eigenvalues ``lam``: 0, then log-spaced from
    ``below`` x the lowest to ``above`` x the highest mode |λ|, refined to ``per_bandwidth`` log-spaced
    points per half-power bandwidth 2ζω_n within ±20 bandwidths of each mode (ζ floored at 1e-4)."""
    lam = np.asarray(lam)
    mag = np.abs(lam[np.abs(lam) > 0])
    lo, hi = np.log10(below * mag.min()), np.log10(above * mag.max())
    parts = [np.logspace(lo, hi, int((hi - lo) * per_decade) + 1)]
    for s in lam[lam.imag > 0]:
        wn, zeta = abs(s), max(-s.real / abs(s), 1e-4)
        parts.append(wn * np.exp(np.arange(-20 * per_bandwidth, 20 * per_bandwidth + 1) * 2 * zeta / per_bandwidth))
    w = np.unique(np.concatenate(parts))
    return np.concatenate([[0.0], w[(w >= 10**lo) & (w <= 10**hi)]])


def jitter_rms(
    sys: control.StateSpace,
    input: str,
    output: str,
    weight: jitter.Weight,
    q: float = 1.0,
    shaping: control.StateSpace | None = None,
    method: str = "lyapunov",
    omega=None,
) -> float:
    """RMS (output units) of an error index of ``output`` when ``input`` is white noise of two-sided
    intensity q (input unit² s), optionally through a ``shaping`` filter (continuous, SISO) first.
    ``sys`` continuous and stable (see `flexible_part`). method "lyapunov": exact covariance
    (`csisynth.analysis.jitter.rms_from_state_space`); "frequency": (1/2π)∫q|H|²W dω on ``omega``
    (default `frequency_grid`) with `csisynth.analysis.jitter.rms_from_frequency_response`."""
    A, b, c, d = _shaped(sys, input, output, shaping)
    if method == "lyapunov":
        if d != 0:
            raise PlantError(f"{input} -> {output} has feedthrough: white noise gives an infinite variance")
        return jitter.rms_from_state_space(A, b, c, weight, q)
    if method != "frequency":
        raise ValueError(f"method must be 'lyapunov' or 'frequency', got {method!r}")
    siso = control.ss(A, b, c, d, inputs=["w"], outputs=["y"])
    w = frequency_grid(np.linalg.eigvals(A)) if omega is None else np.asarray(omega, float)
    return jitter.rms_from_frequency_response(w, bode(siso, "w", "y", w), q, weight)


# --------------------------------------------------------------------------- interaction table


def default_sources(plant: Plant) -> list[str]:
    """Disturbance sources: external inputs other than the bus's and thrusters', and held block outputs."""
    thrust = {e.label for e in plant.inputs.entries if e.label.endswith(".thrust")}
    ext = [e.label for e in plant.inputs.entries if not e.label.startswith("bus.") and e.label not in thrust]
    held = [e.label for e in plant.discrete.entries if e.label.endswith(".output")]
    return ext + held


def instruments(plant: Plant) -> list[str]:
    return [e.label.removesuffix(".los") for e in plant.outputs.entries if e.label.endswith(".los")]


@dataclass(frozen=True)
class InteractionTable:
    """RMS of each instrument's LOS angle components (rows: sources, columns: LOS components), rad,
    for unit white-noise intensity (input unit² s) at each source, flexible modes only."""

    sources: list[str]
    outputs: list[str]
    window: float
    ape_rms: np.ndarray  # (n_sources, n_outputs), rad
    rpe_rms: np.ndarray  # (n_sources, n_outputs), rad
    # Gaussian ±3σ of the error about its window mean: peak-to-peak within a window (99.7 % bound)
    peak_to_peak: np.ndarray

    def format(self) -> str:
        width = max(len(s) for s in self.sources) + 2
        head = " " * width + "".join(f"{o:>26}" for o in self.outputs)
        rows = [
            f"{s:{width}}"
            + "".join(
                f"{a * jitter.ARCSEC_PER_RAD:13.4g}{p * jitter.ARCSEC_PER_RAD:13.4g}"
                for a, p in zip(self.ape_rms[i], self.peak_to_peak[i])
            )
            for i, s in enumerate(self.sources)
        ]
        return "\n".join([f"APE rms / peak-to-peak in {self.window:g} s [arcsec], unit white noise", head, *rows])


def interaction_table(
    plant: Plant,
    op: OperatingPoint,
    sources=None,
    instruments_=None,
    window: float = 2.0,
    q: float = 1.0,
    rigid_tol: float = RIGID_TOL,
) -> InteractionTable:
    """Which source shakes which instrument: exact (Lyapunov) APE and RPE rms of every ``<inst>.los_angle``
    component under white noise q at each source, on the flexible part of the linearised plant;
    peak-to-peak = 6 RPE rms (Gaussian, ±3σ about the window mean)."""
    sources = default_sources(plant) if sources is None else list(sources)
    insts = instruments(plant) if instruments_ is None else list(instruments_)
    if not insts:
        raise PlantError(f"{plant.name} has no instrument (no '<instrument>.los' output)")
    sys = flexible_part(linearize(plant, op, sources, [f"{i}{LOS_ANGLE}" for i in insts]), rigid_tol)
    ins, outs = sys.input_labels, sys.output_labels
    ape, rpe = np.zeros((len(ins), len(outs))), np.zeros((len(ins), len(outs)))
    for i, s in enumerate(ins):
        for j, o in enumerate(outs):
            ape[i, j] = jitter_rms(sys, s, o, jitter.Weight("ape"), q)
            rpe[i, j] = jitter_rms(sys, s, o, jitter.Weight("rpe", window=window), q)
    return InteractionTable(ins, outs, window, ape, rpe, 6 * rpe)


# --------------------------------------------------------------------------- per-tick maps of the sampled loop


@dataclass(frozen=True)
class TickMaps:
    """The sampled closed loop tick by tick over one hyper-period (module doc: multirate), state
    ξ = [x; zd] before the updates of a tick. The update of tick j is zd+ = Fx[j] x + Fz[j] zd + Fu[j] u
    (u: the ``inputs`` asked); over the tick x+ = Ad x + Bdz zd+ + Bdu u (ZOH, base tick h, s); the
    outputs asked read y = Cx x + Dz zd+ + Du u at the start of the tick (after its update). ``A``,
    ``Bz``: the continuous plant's Jacobians at the operating point, of which Ad, Bdz are the ZOH."""

    h: float
    A: np.ndarray
    Bz: np.ndarray
    Ad: np.ndarray
    Bdz: np.ndarray
    Bdu: np.ndarray
    Cx: np.ndarray
    Dz: np.ndarray
    Du: np.ndarray
    Fx: tuple[np.ndarray, ...]
    Fz: tuple[np.ndarray, ...]
    Fu: tuple[np.ndarray, ...]
    input_labels: tuple[str, ...]
    output_labels: tuple[str, ...]

    @property
    def ticks(self) -> int:
        return len(self.Fx)

    def transition(self, j: int) -> np.ndarray:
        """ξ_{j+1} = Φ_j ξ_j (+ the inputs): Φ_j = [[Ad + Bdz Fx, Bdz Fz], [Fx, Fz]]."""
        Bdz, Fx, Fz = self.Bdz, self.Fx[j], self.Fz[j]
        return np.block([[self.Ad + Bdz @ Fx, Bdz @ Fz], [Fx, Fz]])


def tick_maps(plant: Plant, op: OperatingPoint, inputs=(), outputs=()) -> TickMaps:
    """The Jacobians of one hyper-period of the sampled loop at ``op``, tick by tick (`TickMaps`);
    ``inputs``: external inputs (default none), ``outputs``: output labels (default none)."""
    in_names, cols = input_columns(plant, list(inputs))
    if any(kind == "zd" for kind, _ in cols):
        raise PlantError("discrete states are states of the sampled closed loop, not inputs")
    out_names, S = output_rows(plant, op, list(outputs))
    A, Bz, Bu, Cx, Dz, Du = _plant_matrices(plant, op, S)
    nz = Bz.shape[1]
    sel = np.eye(plant.inputs.size)[:, [i for _, i in cols]]
    Ad, Bd = zoh(A, np.hstack([Bz, Bu @ sel]), plant.base_tick)
    _, disc = _jacobian_fns(plant)
    jac = [
        [np.array(m) for m in disc(op.t + j * plant.base_tick, op.tick + j, op.x, op.zd, op.u, op.p)]
        for j in range(hyper_period(plant))
    ]
    return TickMaps(
        plant.base_tick,
        A,
        Bz,
        Ad,
        Bd[:, :nz],
        Bd[:, nz:],
        Cx,
        Dz,
        Du @ sel,
        tuple(m[0] for m in jac),
        tuple(m[1] for m in jac),
        tuple(m[2] @ sel for m in jac),
        tuple(in_names),
        tuple(out_names),
    )
