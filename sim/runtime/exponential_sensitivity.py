"""Forward sensitivities of the etd tick loop: the exact derivative of the discrete scheme that a
fixed-step etd run computes (:mod:`csisynth.runtime.exponential`, modelgen/compiler/tickloop.c).

The etd steps are linear combinations of the states and right-hand sides of the last steps,
written in f alone (the module doc of :mod:`csisynth.runtime.exponential`), with the step
matrices P_k = h phi_k(h A) of the Jacobian A at the run's start, the pulse table
g(sigma) = sigma phi_1(sigma A) B0 of the stepper blocks' responses B0 there, and the kinematic
drivers' cycloid integrals S, C of each step length (:func:`csisynth.runtime.exponential.cycloid_integrals`)
for their responses v there (:func:`csisynth.runtime.run.driver_responses`), the forcing of pulse j
being amp_j sin(omega (t - start_j)) v with the amplitudes amp_j measured there too. Each step is
therefore taken on the columns X = [x | dx/dp_1 | .. | dx/dp_q] at once, with
F = [f | df/dp_j], where df/dp_j = f_x dx/dp_j + f_zd dzd/dp_j + f_p e_j is the generated forward
derivative of the ode (``fwd1_ode``, one call per parameter): the steps of a tick in compiled code,
``csisynth_etd_sensitivity_tick`` of modelgen/compiler/sensloop.c, linked into every generated
library beside the tick loop; the updates and the outputs, once per tick and output sample, here,
differentiated on their saved graphs (SX functions, called through CasADi's buffers).

The step matrices depend on the parameters too (A, B0, v and amp_j are taken at the run's start
with the run's parameters), and that dependence is differentiated, not held: each matrix M adds dM/dp_j
times the step's value vector, dM the Fréchet derivative of its phi function, c L_phi(A, dA/dp_j) =
the upper right block of phi(W), W = [[A, c dA/dp_j], [0, A]] block-triangular, c scaling the block to
A's norm. :class:`PhiTable` and :class:`PulseTable` take A with the directions c dA/dp_j (and B0 with
c dB0/dp_j) as stacks of dual numbers and give every matrix with its derivatives (the same operations,
1 + 2 q products of n x n per product); the cycloid integrals likewise (:func:`cycloid_integrals`
of the stacks, for the responses with c dv/dp_j), and the amplitudes' derivatives multiply S and C.
Holding A and B0 leaves the derivatives off by 2e-3 to 1e-2 on all-payloads (measured,
tests/test_etd_sensitivity.py): the scheme is exact for any A and B0 as h -> 0, so the run depends
on them through its discretisation error only, but that error's derivative is that large. v is
not a matter of discretisation (the forcing taken out of f and its integral added are the same
model of the cycloids only to first order in the scan's angle, the rest goes to the steps): held,
it leaves the derivatives along the MLS antenna's inertia 2e-2 off. dA/dp_j, dB0/dp_j, dv/dp_j and
damp_j/dp_j are central differences of the compiled Jacobian and responses (step 1e-6 of the
parameter; a second derivative of the generated ode would take a
graph of 4.5 million SX operations on UARS, 6 s to build): their relative error of some 1e-10
(measured against that graph) enters the derivatives at below 1e-11 of them.

The cost is that of the values with q more columns: q more forward derivatives of the ode per
right-hand side (each some 3 times the ode's cost) and 1 + 2 q times the products per step and in
the set-up. On UARS (all-payloads, 30 s, two parameters; measured on a loaded machine) some 0.2 s
of CPU go to the compiled steps (over half of it to the ode's forward derivatives), 0.12 s to the
set-up, 0.05 s to the updates, outputs and chunks here.

The logic of the loop (which step, where the history restarts, splits at kinks and pulse
edges, the pulse edges' side; the drivers' pulse ends split the steps they fall in but restart
nothing on a step's start, and their forcing counts over a step where it runs at its middle;
a chunk taken again with the steps split where the state crosses a switch of the ode, as
:meth:`csisynth.runtime.run.Stepper._chunk` locates it on the value column) mirrors ``etd_loop`` of
tickloop.c without error control, so the
value column is the C loop's run to round-off (checked by tests/test_etd_sensitivity.py), and
the derivative is the exact derivative of that run almost everywhere: a pulse schedule, a mode
switch, a held input's change at an update and the kink a located crossing puts on the step
grid (to 1/64 of a step) are discrete decisions, held as the run takes them.
The start times of the stepper pulses enter the pulse integrals continuously (their derivative
along dzd/dp is taken with g'(sigma) = e^(sigma A) B0); the rates are piecewise constant.
"""

from __future__ import annotations

import ctypes
import functools

import casadi as ca
import numpy as np

from csisynth.runtime import run as runtime
from csisynth.runtime.exponential import (
    KINK_RESOLUTION,
    PhiTable,
    PulseTable,
    StepMatrices,
    cycloid_factors,
    cycloid_integrals,
    kink_plan,
    split_lengths,
)
from csisynth.runtime.plant import Plant, PlantError

NO_PULSE = 1e29  # NO_PULSE of tickloop.c: slots at or beyond this hold no pulse
START_STEP = 1e-6  # relative step of the central differences of A and B0 (module doc)


class _Buffered:
    """A CasADi Function called through its buffer interface (``Function.buffer``): fixed dense
    arrays for its arguments and results, written and read in place (a call from Python with
    numpy arguments costs some 300 us in conversions on UARS, through the buffers well under 1 us
    beside the evaluation itself). ``args[i]`` and ``res[i]`` are column-major, as CasADi reads them."""

    def __init__(self, f: ca.Function):
        self.args = [np.zeros(f.size_in(i), order="F") for i in range(f.n_in())]
        self.res = [np.zeros(f.size_out(i), order="F") for i in range(f.n_out())]
        self._buffer, self._trigger = f.buffer()
        for i, a in enumerate(self.args):
            self._buffer.set_arg(i, memoryview(a.T))  # a.T: the same memory, C-contiguous
        for i, r in enumerate(self.res):
            self._buffer.set_res(i, memoryview(r.T))

    def __call__(self) -> None:
        self._trigger()  # a failure shows as a non-finite state, which the run checks at every tick


class _Functions:
    """The updates and the outputs (weighted by ``rows``) with their forward derivatives along q
    parameters (the ode's are the compiled loop's): the updates (t, k, x, zd, u, p, S, Sz, dp) ->
    (zd_next, dzd_next/dp) and the outputs (t, x, zd, u, p, S, Sz, dp) -> (W y, W dy/dp) as SX
    functions of the saved graphs."""

    def __init__(self, plant: Plant, rows: np.ndarray, nf: int):
        nx, nz, nu, n_p = plant.states.size, plant.discrete.size, plant.inputs.size, plant.parameters.size
        t, k = ca.SX.sym("t"), ca.SX.sym("k")
        x, zd, u, p = ca.SX.sym("x", nx), ca.SX.sym("zd", nz), ca.SX.sym("u", nu), ca.SX.sym("p", n_p)
        sx, sz, sp = ca.SX.sym("sx", nx, nf), ca.SX.sym("sz", nz, nf), ca.SX.sym("sp", n_p, nf)
        wrt, seeds = ca.vertcat(x, zd, p), ca.vertcat(sx, sz, sp)

        def forward(e):
            return ca.densify(ca.jtimes(e, wrt, seeds)) if nf else ca.SX(e.shape[0], 0)

        z_new = plant.graph("update")(t, k, x, zd, u, p)
        self.update = _Buffered(ca.Function("update_fwd", [t, k, x, zd, u, p, sx, sz, sp], [z_new, forward(z_new)]))
        y = ca.mtimes(ca.DM(rows), plant.output_graph(t, x, zd, u, p))
        self.outputs = _Buffered(ca.Function("outputs_fwd", [t, x, zd, u, p, sx, sz, sp], [y, forward(y)]))

    def start(self, u: np.ndarray, p: np.ndarray, dp: np.ndarray) -> None:
        """The run's inputs, parameters and parameter seeds."""
        up, out = self.update.args, self.outputs.args
        up[4][:, 0], up[5][:, 0], up[8][:] = u, p, dp
        out[3][:, 0], out[4][:, 0], out[7][:] = u, p, dp


SENSITIVITY_LOOP_VERSION = 2  # csisynth_etd_sensitivity_version() of modelgen/compiler/sensloop.c


def _fields(kind, names: str) -> list[tuple]:
    """ctypes fields of one type, named by the words of ``names``."""
    return [(name, kind) for name in names.split()]


class _Model(ctypes.Structure):
    """sens_model of modelgen/compiler/sensloop.c: what stays fixed over a run (the drivers' pulses over a chunk)."""

    _fields_ = [
        *_fields(ctypes.c_int, "n q np nz nu substeps steps Q"),
        ("h", ctypes.c_double),
        *_fields(ctypes.c_void_p, "full fractions p u dp"),
        *_fields(ctypes.c_int, "S Qp m"),
        ("hq", ctypes.c_double),
        *_fields(ctypes.c_void_p, "d B table"),
        *_fields(ctypes.c_int, "D n_runs"),
        *_fields(ctypes.c_void_p, "omega V forcing run_driver run_start run_end run_amp run_damp"),
    ]


class _Live(ctypes.Structure):
    """live_pulses of modelgen/compiler/sensloop.c: the stepper pulses the held zd of a tick schedules."""

    _fields_ = [("n", ctypes.c_int), *_fields(ctypes.c_void_p, "start dir owner slot")]


def _address(a: np.ndarray) -> int:
    """The data address of a C-contiguous array (kept alive by its owner while the loop runs)."""
    assert a.flags.c_contiguous
    return a.ctypes.data


class EtdSensitivity:
    """Forward sensitivities of fixed-step etd runs of one plant (module doc).

    Parameters
    ----------
    plant : Plant
    settings : IntegratorSettings
        Resolved to ``method = "etd"`` with fixed steps (:func:`applies`).
    """

    def __init__(self, plant: Plant, settings: runtime.IntegratorSettings):
        if not applies(settings):
            raise PlantError("etd sensitivities need integrator.method = 'etd' with fixed steps")
        self.plant, self.settings = plant, settings
        self._functions: dict[tuple, _Functions] = {}
        lib = ctypes.CDLL(str(plant.library))
        try:
            if lib.csisynth_etd_sensitivity_version() != SENSITIVITY_LOOP_VERSION:
                raise AttributeError
            self._tick = lib.csisynth_etd_sensitivity_tick
        except AttributeError:
            raise PlantError(
                f"{plant.library}: no etd sensitivity loop in this library (made by an older csisynth, or without the "
                "ode's forward derivative); regenerate"
            ) from None
        self._tick.argtypes = [ctypes.POINTER(_Model), ctypes.POINTER(_Live), ctypes.c_double, *[ctypes.c_void_p] * 7]
        self._tick.restype = ctypes.c_int

    # ---- the stepper pulses and the drivers' pulses -------------------------------------
    def _hold(self, zd: np.ndarray) -> None:
        """The pulses that the held zd of a tick schedules (a slot with a direction, below NO_PULSE) into
        the loop's live pulses: their start times (s), directions, steppers and slots in zd."""
        live = self._live
        if self._slots is None:
            live.n = 0
            return
        a, dirs = zd[self._slots], zd[self._slots + self._K]
        on = np.flatnonzero((dirs != 0.0) & (a < NO_PULSE))
        self._live_arrays = (a[on], dirs[on], self._owner[on], self._slots_c[on])
        live.n = on.size
        live.start, live.dir, live.owner, live.slot = map(_address, self._live_arrays)

    def _chunk_runs(self, p: np.ndarray, t_a: float, t_b: float) -> None:
        """The kinematic drivers' pulses that overlap the chunk [t_a, t_b) (s), as :meth:`Stepper._chunk`
        gives them to the loop (:func:`csisynth.runtime.run.driver_pulses`), into the loop's model: their
        drivers (index in ``self._driver_index``), start and end times (s), amplitudes and the amplitudes'
        derivatives (n_runs, q)."""
        pulses = runtime.driver_pulses(self.plant, p, t_a, t_b)
        rows = [(k, t, pulses[i][1]) for k, i in enumerate(self._driver_index) for t in [pulses[i][0]]]
        plant, q = self.plant, len(self._cols)
        steps = [plant.drivers[self._driver_index[k]].step_time for k, _, _ in rows]
        self._runs = (
            np.concatenate([np.full(t.size, k, dtype=np.intc) for k, t, _ in rows]) if rows else np.zeros(0, np.intc),
            np.concatenate([t for _, t, _ in rows]) if rows else np.zeros(0),
            np.concatenate([t + d for (_, t, _), d in zip(rows, steps)]) if rows else np.zeros(0),
            np.concatenate([self._amplitudes[k][0][j] for k, _, j in rows]) if rows else np.zeros(0),
            np.ascontiguousarray(np.concatenate([self._amplitudes[k][1][j] for k, _, j in rows]))
            if rows
            else np.zeros((0, q)),
        )
        model = self._model
        model.n_runs = self._runs[1].size
        model.run_driver, model.run_start, model.run_end, model.run_amp, model.run_damp = map(_address, self._runs)

    # ---- the step matrices ----------------------------------------------------------------
    def _ensure_splits(self, plan: np.ndarray) -> None:
        """The matrices and cycloid integrals of the split steps of a plan (every piece of each) in the
        loop's arrays: the values', then the derivatives' (:meth:`_derivatives`)."""
        for j in split_lengths(plan):
            if self._have_split[j]:
                continue
            self._mats.ensure_substeps([j])
            self._fractions[j, :, 0] = self._mats.fractions[j]
            if self._cols:
                self._fractions[j, :, 1:] = self._derivatives(self._matrices(j)[:3])
            self._fill_forcing(j)
            self._have_split[j] = True

    def _derivatives(self, stacks) -> np.ndarray:
        """(k, q, n, n): the derivatives of k matrices along the parameters, column-major, from their stacks
        of the table with the directions c dA (:meth:`_prepare`)."""
        return np.array([[M[1 + c].T / scale for c, scale in enumerate(self._c)] for M in stacks])

    def _fill_forcing(self, jq: int) -> None:
        """Per driver, the integrals (S, C) of its cycloid over the step of jq / Q on the columns
        (:func:`cycloid_integrals`): the value's, then the derivatives'."""
        if not self._driver_index:
            return
        self._forcing[jq, :, :, 0] = self._mats.forcing[jq, : len(self._driver_index)]
        if self._cols:
            a, P1 = self._h * jq / KINK_RESOLUTION, self._matrices(jq)[0]
            dual = cycloid_integrals(self._dual_A, self._dual_V, self._omega, a, P1, self._factors)
            self._forcing[jq, :, :, 1:] = (dual[1:] / self._c[:, None, None, None]).transpose(1, 2, 0, 3)

    def _prepare(self, x, zd, u, p) -> None:
        """The step matrices of the run's start and their derivatives along the parameters ``self._cols``,
        into the loop's model."""
        plant, s = self.plant, self.settings
        n = self._n = plant.states.size
        nf = len(self._cols)
        self._held, switches = runtime.ode_structure(plant, u, p)  # the run's own rule and switches
        self._restarting = self._held & ~runtime.delay_samples(plant)  # held inputs whose change restarts (the run's)
        self._crossings = runtime.SwitchCrossings(switches)
        self._m, self._steps = s.log_substeps, s.etd_steps(plant)
        self._h = plant.base_tick / (self._m * self._steps)

        def start(pv):
            pulses = runtime.stepper_pulses(plant, x, zd, u, pv)
            B = np.array([b for *_, b in pulses]).reshape(len(pulses), n)
            drivers = runtime.driver_responses(plant, x, zd, u, pv)
            return plant.state_jacobian(0.0, x, zd, u, pv), B, pulses, drivers

        A, B, pulses, drivers = start(p)
        V = np.array([v for _, _, v, _ in drivers]).reshape(len(drivers), n)
        omega = np.array([w for _, w, _, _ in drivers])
        self._driver_index = [i for i, *_ in drivers]
        if pulses:  # every slot of every stepper: its start's index in zd, its stepper, the pulse length
            self._slots = np.concatenate([off + np.arange(K) for off, K, _, _ in pulses])
            self._slots_c = self._slots.astype(np.intc)
            self._K = np.concatenate([np.full(K, K) for _, K, _, _ in pulses])
            self._owner = np.concatenate([np.full(K, i, dtype=np.intc) for i, (_, K, _, _) in enumerate(pulses)])
        else:
            self._slots = None
        forced = (V, omega) if drivers else None
        unit = self._h / KINK_RESOLUTION
        self._mats = StepMatrices(PhiTable(A, unit, self._h, 3), 1, B if pulses else None, forced)
        self._c, dB = np.ones(nf), np.zeros((nf, *B.shape))
        dV, dAmp = np.zeros((nf, *V.shape)), [np.zeros((len(a), nf)) for *_, a in drivers]
        directions = []  # per parameter c dA
        for j, col in enumerate(self._cols):
            e = START_STEP * max(abs(p[col]), 1e-3)  # a zero parameter: an absolute step
            hi, lo = p.copy(), p.copy()
            hi[col] += e
            lo[col] -= e
            (A_hi, B_hi, _, d_hi), (A_lo, B_lo, _, d_lo) = start(hi), start(lo)
            dA, dB[j] = (A_hi - A_lo) / (2 * e), (B_hi - B_lo) / (2 * e)
            if [i for i, *_ in d_hi] != self._driver_index or [i for i, *_ in d_lo] != self._driver_index:
                raise PlantError(
                    f"parameter {plant.parameters.scalar_labels()[col]} switches a kinematic driver on or off"
                )
            for k, ((_, _, v_hi, a_hi), (_, _, v_lo, a_lo)) in enumerate(zip(d_hi, d_lo)):
                dV[j, k], dAmp[k][:, j] = (v_hi - v_lo) / (2 * e), (a_hi - a_lo) / (2 * e)
            norm = np.linalg.norm(dA, 1)
            c = self._c[j] = np.linalg.norm(A, 1) / norm if norm > 0 else 1.0  # of A's size in the tables
            directions.append(c * dA)
        # the step matrices with their derivatives along c dA, the Frechet derivatives c L_phi(A, dA), from one
        # table of dual numbers (PhiTable), the cycloid integrals likewise for the responses' c dv
        self._dual_A = np.stack([A, *directions])
        self._dual_V = np.stack([V, *(c * d for c, d in zip(self._c, dV))])
        self._omega = np.array(omega, dtype=float)
        self._factors = cycloid_factors(A, self._omega) if drivers else None
        self._matrices = functools.cache(PhiTable(self._dual_A, unit, self._h, 3).matrices) if nf else None
        # per driver, per pulse of its cycle, the amplitude and its derivatives
        self._amplitudes = [(a, dAmp[k]) for k, (*_, a) in enumerate(drivers)]
        self._arrays(A, directions, B, dB, V, dV, omega, pulses, p, u)

    def _arrays(self, A, directions, B, dB, V, dV, omega, pulses, p, u) -> None:
        """The loop's model (:class:`_Model`) of the step matrices, pulse tables and responses on the columns."""
        n, nf, Q, mats = self._n, len(self._cols), KINK_RESOLUTION, self._mats
        model = self._model = _Model(n=n, q=nf, np=p.size, nz=self.plant.discrete.size, nu=u.size, Q=Q, h=self._h)
        model.substeps, model.steps = self._m, self._steps
        self._full = np.empty((4, 1 + nf, n, n))  # column-major matrices: the values, then the derivatives
        self._full[:, 0] = mats.full[:4]
        if nf:
            self._full[:, 1:] = self._derivatives(self._matrices(Q))
        self._fractions = np.empty((Q, 3, 1 + nf, n, n))  # filled as the plans need them (_ensure_splits)
        self._have_split = np.zeros(Q, dtype=bool)
        D = len(self._driver_index)
        self._forcing = np.zeros((Q + 1, max(D, 1), 2, 1 + nf, n))
        self._fill_forcing(Q)
        dp = np.zeros((nf, p.size))
        dp[range(nf), self._cols] = 1.0
        self._p, self._u, self._dp = np.array(p, dtype=float), np.array(u, dtype=float), dp
        if pulses:
            # the pulse tables of A with the directions c dA for the responses' c dB0 (:class:`PulseTable`), on the
            # value's grid (both made again on the finer if one needs it)
            stacks = np.stack([A, *directions]), np.stack([B.T, *(c * d.T for c, d in zip(self._c, dB))])
            joint = PulseTable(*stacks, mats.h, fewest=mats.pulses.q)
            while joint.q != mats.pulses.q:
                mats.pulses = PulseTable(A, B.T, mats.h, fewest=joint.q)
                joint = PulseTable(*stacks, mats.h, fewest=mats.pulses.q)
            derivatives = [d / c for d, c in zip(joint.table[1:], self._c)]
            self._table = np.ascontiguousarray(np.stack([mats.pulses.table, *derivatives], axis=-2))
            self._B = np.ascontiguousarray(np.concatenate([B[:, None], dB.transpose(1, 0, 2)], axis=1))
            self._d = np.array([d for _, _, d, _ in pulses])
            model.S, model.Qp, model.m, model.hq = len(pulses), joint.q, joint.m, joint.hq
        else:
            self._table, self._B, self._d = np.zeros(1), np.zeros(1), np.zeros(1)
        self._V = (
            np.ascontiguousarray(np.concatenate([V[:, None], dV.transpose(1, 0, 2)], axis=1)) if D else np.zeros(1)
        )
        self._omega = self._omega if D else np.zeros(1)
        model.D = D
        for name in ("full", "fractions", "p", "u", "dp", "d", "B", "table", "omega", "V", "forcing"):
            setattr(model, name, _address(getattr(self, "_" + name)))
        self._live = _Live()

    # ---- the run --------------------------------------------------------------------------
    def run(self, duration: float, rows, cols, x0=None, zd0=None, u=None, p=None, progress=None):
        """A fixed-step etd run of ``duration`` s (whole ticks, as :meth:`Stepper.run`) with the
        forward sensitivities of its outputs weighted by ``rows`` ((r, n_y)) to the parameters
        ``cols`` (indices into p); the start (x0, zd0, u) does not depend on them.
        ``progress(n)`` after every n ticks.

        Returns
        -------
        time : (n,) s, the samples of :meth:`Stepper.run` (every output substep, then the end).
        y : (n, r) the weighted outputs.
        dy : (n, r, q) their derivatives (output units per parameter unit).
        """
        plant = self.plant
        x = plant.states.nominal() if x0 is None else np.asarray(x0, dtype=float)
        zd = plant.discrete.nominal() if zd0 is None else np.array(zd0, dtype=float)
        u = plant.inputs.nominal() if u is None else np.asarray(u, dtype=float)
        p = plant.parameters.nominal() if p is None else np.asarray(p, dtype=float)
        rows = np.atleast_2d(np.asarray(rows, dtype=float))
        self._cols = [int(c) for c in cols]
        nf = len(self._cols)
        key = (rows.tobytes(), nf)
        if key not in self._functions:
            self._functions[key] = _Functions(plant, rows, nf)
        fn = self._fn = self._functions[key]
        self._prepare(x, zd, u, p)
        n, m, steps, h, dt = self._n, self._m, self._steps, self._h, plant.base_tick
        fn.start(u, p, self._dp.T)
        X = np.zeros((1 + nf, n))  # the columns [x | dx/dp_j], each contiguous, as the loop takes them
        X[0] = x
        Szt = np.zeros((nf, zd.size))  # dzd/dp, per parameter
        n_ticks = runtime.tick_count(duration, dt)
        ys, dys = np.empty((n_ticks * m + 1, rows.shape[0])), np.empty((n_ticks * m + 1, rows.shape[0], nf))
        self._ys, self._dys = ys, dys
        # the state: X, zd, dzd/dp, the history's length and its X1, X2, F1, F2
        state = (X, zd, Szt, 0, np.zeros((4, 1 + nf, n)))
        for k0 in range(0, n_ticks, self.settings.ticks_per_chunk):  # the kink plans as the run's chunks take them
            n_chunk = min(self.settings.ticks_per_chunk, n_ticks - k0)
            # the drivers in closed form split the steps at their pulses' ends (edges), restarting nothing
            kinks = runtime.scheduled_kinks(plant, p, self._held, k0 * dt, (k0 + n_chunk) * dt, self._driver_index)
            self._chunk_runs(p, k0 * dt, (k0 + n_chunk) * dt)
            edges, located = np.r_[self._runs[1], self._runs[2]], []
            while True:  # again from the chunk's start with each crossing of a switch found as a kink (Stepper._chunk)
                plan = kink_plan(np.r_[kinks, located], k0 * dt, h, n_chunk * m * steps, edges)
                end, x_log, zd_log = self._chunk(k0, n_chunk, plan, state)
                crossing = self._crossings.first(plant, m, k0, n_chunk, end[0][0], zd_log, x_log, located)
                if crossing is None or len(located) == runtime.SPLITS_PER_CHUNK:
                    break
                located.append(crossing)
            state = end
            if progress is not None:
                progress(n_chunk)
        X, zd, Szt = state[:3]
        self._outputs(n_ticks * dt, X, zd, Szt, n_ticks * m)
        return np.append(runtime.sample_times(0, n_ticks, m, dt), n_ticks * dt), ys, dys

    def _outputs(self, t: float, X: np.ndarray, zd: np.ndarray, Szt: np.ndarray, row: int) -> None:
        """The weighted outputs and their derivatives at (t, X, zd) into row ``row`` of the run's record."""
        fn = self._fn
        out = fn.outputs.args
        out[0][0, 0], out[1][:, 0], out[2][:, 0], out[5][:], out[6][:] = t, X[0], zd, X[1:].T, Szt.T
        fn.outputs()
        self._ys[row], self._dys[row] = fn.outputs.res[0][:, 0], fn.outputs.res[1]

    def _chunk(self, k0: int, n_chunk: int, plan: np.ndarray, state: tuple):
        """Ticks k0 .. k0 + n_chunk - 1 with the kink plan ``plan`` from ``state`` (X, zd, dzd/dp, the
        history's length and its X1, X2, F1, F2; left as it is): per tick the update on the columns here,
        then its steps in the compiled loop (csisynth_etd_sensitivity_tick), their outputs into the run's
        record: (the state at the end, the states at the output samples (n_chunk m, n_x), the held zd per
        tick (n_chunk, n_zd)), the logs of the value column for the switches' crossings."""
        plant, fn = self.plant, self._fn
        n, m, steps, h, dt = self._n, self._m, self._steps, self._h, plant.base_tick
        X, zd, Szt, level, history = state
        X, history, level = X.copy(), history.copy(), ctypes.c_int(level)
        plan = np.ascontiguousarray(plan, dtype=np.intc)
        self._ensure_splits(plan)
        up = fn.update.args
        x_log, zd_log = np.empty((n_chunk * m, n)), np.empty((n_chunk, zd.size))
        samples = np.empty((m, *X.shape))
        model, live = ctypes.byref(self._model), ctypes.byref(self._live)
        X_at, history_at, samples_at, level_at = _address(X), _address(history), _address(samples), ctypes.byref(level)
        for i in range(n_chunk):
            tick = k0 + i
            tk = tick * dt
            up[0][0, 0], up[1][0, 0], up[2][:, 0], up[3][:, 0], up[6][:], up[7][:] = tk, tick, X[0], zd, X[1:].T, Szt.T
            fn.update()
            z_new, Szt = fn.update.res[0][:, 0].copy(), np.ascontiguousarray(fn.update.res[1].T)
            if np.any(self._restarting & (z_new != zd)):
                level.value = 0
            zd = zd_log[i] = z_new
            self._hold(zd)
            plan_at = _address(plan) + i * m * steps * plan.itemsize
            status = self._tick(
                model, live, tk, plan_at, X_at, _address(zd), _address(Szt), history_at, level_at, samples_at
            )
            if status < 0:
                raise MemoryError(f"the etd sensitivity loop's workspace in t = {tk:g} s")
            if status:
                raise runtime.SimulationError(
                    f"the etd sensitivity run failed in t = {tk:g} .. {tk + dt:g} s (the ode failed)"
                )
            for s in range(m):
                x_log[i * m + s] = samples[s, 0]
                self._outputs(tk + s * steps * h, samples[s], zd, Szt, tick * m + s)
            if not np.isfinite(X).all():
                raise runtime.SimulationError(
                    f"the etd sensitivity run failed in t = {tk:g} .. {tk + dt:g} s (non-finite state)"
                )
        return (X, zd, Szt, level.value, history), x_log, zd_log


def applies(settings: runtime.IntegratorSettings) -> bool:
    """Whether resolved ``settings`` take etd with fixed steps (the steps this module differentiates)."""
    return settings.method == "etd" and not (settings.etd_error_control and not settings.etd_steps_per_substep)
