"""Multirate simulation: an integrator between sampling instants, discrete updates at each instant.

Time is kept as integer ticks of the base period; tick k starts at t_k = k * base_tick.
At each tick the discrete blocks due at k update (in dependency order, inside the
generated ``update``), their outputs are held, and the integrator (CVODES, RK4 or the
exponential etd) integrates to t_{k+1}. The
whole tick loop of a chunk runs outside Python (CVODES and RK4: a ``Function.mapaccum``
over ticks in CasADi's virtual machine, calling the generated C; etd: the C loop of
modelgen/compiler/tickloop.c), so Python runs only between chunks (progress) and beside them (the
results' sink, on a worker thread while the next chunk integrates: :class:`ChunkDelivery`), never
per tick.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import math
import numbers
import os
import re
import tempfile
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, replace
from pathlib import Path

import casadi as ca
import numpy as np

from csisynth.modelgen.contract.descriptors import STEPPER_IDLE_SLOT
from csisynth.modelgen.contract.errors import RunFailure, UserError
from csisynth.runtime import exponential
from csisynth.runtime.plant import Plant, PlantError

log = logging.getLogger(__name__)


def tick_count(duration: float, base_tick: float) -> int:
    """The whole ticks of a run of ``duration`` s: to the first tick boundary at or after it, one at least."""
    return max(1, math.ceil(duration / base_tick - 1e-9))


def sample_times(k0: int, n: int, substeps: int, base_tick: float) -> np.ndarray:
    """The times (s) of the output samples of ticks k0 .. k0 + n - 1, ``substeps`` per tick."""
    return (np.repeat(np.arange(k0, k0 + n), substeps) + np.tile(np.arange(substeps) / substeps, n)) * base_tick


def driver_pulses(plant: Plant, p, t_a: float, t_b: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """Per kinematic stepper driver of ``plant.drivers`` whose schedule is switched on in p (the
    others: None), the pulses that overlap [t_a, t_b) (s): (start times (s), index of each pulse in
    the driver's cycle), sorted by start; each lasts the driver's ``step_time``."""
    out = []
    for d in plant.drivers:
        if d.kind != "steps" or p[plant.parameters.scalar_index(d.scale)] == 0:
            out.append(None)
            continue
        starts = np.asarray(d.times, dtype=float)
        if d.period > 0:  # every cycle that can reach into the window (csisynth.modelgen.equations.drivers)
            first = math.floor((t_a - d.t0 - starts.max() - d.step_time) / d.period)
            cycles = np.arange(first, math.ceil((t_b - d.t0) / d.period) + 1) * d.period
        else:
            cycles = np.zeros(1)
        t = (d.t0 + cycles[:, None] + starts[None, :]).ravel()
        j = np.tile(np.arange(starts.size), cycles.size)
        keep = (t + d.step_time > t_a) & (t < t_b)
        order = np.argsort(t[keep], kind="stable")
        out.append((t[keep][order], j[keep][order]))
    return out


def pulse_kinks(plant: Plant, p, t_a: float, t_b: float, exclude=()) -> np.ndarray:
    """The times in [t_a, t_b) (s) where a kinematic stepper pulse starts or ends (its cycloid's
    acceleration breaks its slope there), for the drivers whose schedule is switched on in p,
    but those whose index in ``plant.drivers`` is in ``exclude``."""
    out = []
    for i, (d, pulses) in enumerate(zip(plant.drivers, driver_pulses(plant, p, t_a, t_b))):
        if pulses is not None and i not in exclude:
            t = np.concatenate([pulses[0], pulses[0] + d.step_time])
            out.append(t[(t >= t_a) & (t < t_b)])
    return np.sort(np.concatenate(out)) if out else np.zeros(0)


def delay_kinks(plant: Plant, held, t_a: float, t_b: float) -> np.ndarray:
    """The times in [t_a, t_b) (s) where the output of an analog delay block that the ode reads
    (``held``: :func:`_held_by_ode`, its ``<block>.held`` samples) breaks its slope: the output is
    the linear interpolation at t - tau of the input recorded at every base tick
    (:class:`csisynth.modelgen.blocks.delay.AnalogDelay`), so its slope jumps where t - tau is a
    tick, t = j base_tick + tau: inside every tick at the fraction tau / base_tick - floor of it
    (on the tick's start for a delay of whole ticks). Known before the step, from the delays the
    manifest records (``BlockDescriptor.delay``)."""
    h, out = plant.base_tick, []
    for b in plant.blocks:
        if b.kind != "analog_delay" or not held[plant.discrete.index(f"{b.name}.held")].any():
            continue
        j = np.arange(math.ceil((t_a - b.delay) / h - 1e-9), math.ceil((t_b - b.delay) / h - 1e-9))
        t = j * h + b.delay
        out.append(t[(t >= t_a) & (t < t_b)])
    return np.sort(np.concatenate(out)) if out else np.zeros(0)


def delay_samples(plant: Plant) -> np.ndarray:
    """Which entries of zd hold the analog delays' interpolation samples (``<block>.held`` of the delays
    the manifest records): an update changes them without breaking the delayed output, whose value and
    slope at the tick stay those of the interpolation through the same samples, so they restart no
    multistep history (the kinks inside the ticks are split at instead: :func:`delay_kinks`)."""
    out = np.zeros(plant.discrete.size, dtype=bool)
    for b in plant.blocks:
        if b.kind == "analog_delay" and b.delay > 0:
            out[plant.discrete.index(f"{b.name}.held")] = True
    return out


def scheduled_kinks(plant: Plant, p, held, t_a: float, t_b: float, exclude=()) -> np.ndarray:
    """The times in [t_a, t_b) (s) where the forcing's rate breaks, known before the steps: the
    kinematic stepper pulses' starts and ends (:func:`pulse_kinks`, but the drivers in ``exclude``)
    and the analog delays' kinks (:func:`delay_kinks`; ``held``: the entries of zd the ode reads)."""
    return np.sort(np.r_[pulse_kinks(plant, p, t_a, t_b, exclude), delay_kinks(plant, held, t_a, t_b)])


def driver_responses(plant: Plant, x, zd, u, p) -> list[tuple[int, float, np.ndarray, np.ndarray]]:
    """The kinematic stepper drivers that drive the plant with p, for the etd loop: (index in
    ``plant.drivers``, omega = 2 pi / step_time (rad/s), the ode's response v (n_x,) to the
    reference pulse's acceleration at its peak, the amplitude of each pulse of the cycle relative
    to it). A cycloid pulse's acceleration is (increment 2 pi / T^2) sin(omega (t - start)) and the
    ode is affine in it (the inverse dynamics), so the forcing of pulse j is amplitude_j
    sin(omega (t - start_j)) v, to first order in the angle the pulses move the joint by. The
    response to pulse j is measured at the state (x, zd, u) as half the difference of xdot at a
    quarter and at three quarters of the pulse (equal rates, opposite accelerations), each less
    xdot with the schedule switched off at the same time (the other drivers, the orbit); the
    reference is the largest, the amplitudes the others' projections on it. The etd loop takes
    this forcing in closed form; what the first order leaves (the response's drift with the angle,
    of some 1e-5 of it on UARS) stays in the rest the steps extrapolate."""
    out = []
    for i, d in enumerate(plant.drivers):
        if d.kind != "steps":
            continue
        scale = plant.parameters.scalar_index(d.scale)
        if p[scale] == 0:
            continue
        p_off = np.array(p, dtype=float)
        p_off[scale] = 0.0
        T = d.step_time

        times = [t for t_j in d.times for t in (d.t0 + t_j + T / 4, d.t0 + t_j + 3 * T / 4)]
        driven = plant.xdot_at(times, x, zd, u, p) - plant.xdot_at(times, x, zd, u, p_off)  # (2 pulses, n_x)
        V = (driven[0::2] - driven[1::2]) / 2
        norms = np.linalg.norm(V, axis=1)
        if not np.any(norms):
            continue
        ref = V[int(np.argmax(norms))]
        out.append((i, 2 * math.pi / T, ref, V @ ref / (ref @ ref)))
    return out


def _folded_ode(plant: Plant, u, p) -> ca.Function:
    """(t, x, zd) -> xdot, the ode's graph with the inputs u and parameters p folded in (a
    switched-off block's terms drop out)."""
    t, x, zd = ca.SX.sym("t"), ca.SX.sym("x", plant.states.size), ca.SX.sym("zd", plant.discrete.size)
    xdot = plant.graph("ode")(t, x, ca.SX(0, 1), ca.vertcat(ca.DM(p), zd, ca.DM(u)), ca.SX(0, 1))[0]
    return ca.Function("ode_folded", [t, x, zd], [xdot])


def _held_by_ode(plant: Plant, u, p, folded: ca.Function | None = None) -> np.ndarray:
    """Which entries of the discrete state the ode reads with the inputs u and parameters p
    (structurally, in the graph with their values folded in: a switched-off block's held
    outputs drop out): those whose change at an update breaks the forcing. ``folded``: that
    graph if made already (:func:`_folded_ode`)."""
    reads = (folded or _folded_ode(plant, u, p)).jac_sparsity(0, 2)
    held = np.zeros(plant.discrete.size, dtype=bool)
    held[np.unique(np.array(reads.get_col(), dtype=int))] = True
    return held


def stepper_pulses(plant: Plant, x, zd, u, p) -> list[tuple[int, int, float, np.ndarray]]:
    """The stepper blocks that drive the plant with p, for the etd loop: (offset of the block's
    pulse slots in zd, number of slots, pulse length (s), the ode's response to one of its
    pulses running at the state (x, zd, u) at t = 0: d xdot / d direction, (n_x,)). The ode is
    affine in a stepper's rate (the motor angle integrates it, the drive's damping is linear in
    it), so the response is the difference of xdot with that pulse and without any."""
    out = []
    for b in plant.blocks:
        if b.kind != "stepper" or f"{b.name}.slots" not in plant.discrete:
            continue
        slots = plant.discrete.entry(f"{b.name}.slots")
        K, d = slots.size // 2, b.step_time
        idle = np.array(zd, dtype=float)
        idle[slots.offset : slots.offset + K], idle[slots.offset + K : slots.offset + 2 * K] = STEPPER_IDLE_SLOT, 0.0
        running = idle.copy()
        running[slots.offset], running[slots.offset + K] = -d / 2, 1.0  # one pulse running at t = 0
        response = plant.xdot(0.0, x, running, u, p) - plant.xdot(0.0, x, idle, u, p)
        if np.any(response):
            out.append((slots.offset, K, d, response))
    return out


def _condition(c):
    """A branch's condition as a continuous function whose sign tells it: a - b for a < b or
    a <= b (also under a negation), else the condition less 1/2."""
    while c.is_op(ca.OP_NOT):
        c = c.dep(0)
    if c.is_op(ca.OP_LT) or c.is_op(ca.OP_LE):
        return c.dep(0) - c.dep(1)
    return c - 0.5


def state_switches(plant: Plant, u, p, folded: ca.Function | None = None) -> ca.Function | None:
    """The switching functions of the ode on the state with the inputs u and parameters p
    folded in: (t, x, zd) -> s, one entry per min or max (the difference of its arguments) and
    per branch (a - b of its comparison a < b, see :func:`_condition`) that depends on x (a
    wheel's speed limit, a saturation of a continuous signal), whose sign changes where the ode
    breaks; None if there is none. etd locates their crossings and splits its steps there
    (:meth:`Stepper._locate_switches`). Not seen: kinks of fabs and sign in a value (friction),
    which change no branch. ``folded``: the graph of :func:`_folded_ode` if made already."""
    f = folded or _folded_ode(plant, u, p)
    t, x, zd = f.sx_in()
    values = f.instructions_sx()
    switches = []
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in (ca.OP_FMIN, ca.OP_FMAX, ca.OP_IF_ELSE_ZERO):
            e = values[k]
            s_k = _condition(e.dep(0)) if op == ca.OP_IF_ELSE_ZERO else e.dep(0) - e.dep(1)
            if ca.depends_on(s_k, x):
                switches.append(s_k)
    return ca.Function("switches", [t, x, zd], [ca.vertcat(*switches)]) if switches else None


ODE_STRUCTURE_RULE = 1  # bump when _held_by_ode or state_switches changes what they return: older cached ones go unused
ODE_STRUCTURE_DIR = "ode_structure"  # in the system's folder: one file per (model, casadi, rule, u, p)
ODE_STRUCTURE_KEEP = 64  # files kept, the most recently used (a Monte Carlo or a tuning makes one per p)


def ode_structure(plant: Plant, u, p) -> tuple[np.ndarray, ca.Function | None]:
    """(:func:`_held_by_ode`, :func:`state_switches`) of the plant with the inputs u and parameters p,
    read from the system's folder if a run with the same model hash, CasADi version, rule and (u, p)
    made them (folding u and p into the ode's 30 000 instructions and walking them takes some 0.2 s of a
    1-s command on UARS), else made and written there (a folder that cannot take it: not kept)."""
    u, p = np.asarray(u, dtype=float), np.asarray(p, dtype=float)
    key = hashlib.sha256(
        b"|".join([plant.manifest.model_hash.encode(), ca.__version__.encode(), b"%d" % ODE_STRUCTURE_RULE])
        + b"|"
        + u.tobytes()
        + b"|"
        + p.tobytes()
    ).hexdigest()[:32]
    path = plant.directory / ODE_STRUCTURE_DIR / f"{key}.json"
    with contextlib.suppress(OSError, ValueError, KeyError, TypeError, RuntimeError):  # absent or unreadable: made
        saved = json.loads(path.read_text())
        held = np.zeros(plant.discrete.size, dtype=bool)
        held[np.asarray(saved["held"], dtype=int)] = True
        switches = ca.Function.deserialize(saved["switches"]) if saved["switches"] else None
        os.utime(path)  # used now: the pruning keeps the most recently used
        return held, switches
    folded = _folded_ode(plant, u, p)
    held, switches = _held_by_ode(plant, u, p, folded), state_switches(plant, u, p, folded)
    text = json.dumps({"held": np.flatnonzero(held).tolist(), "switches": switches.serialize() if switches else ""})
    with contextlib.suppress(OSError):
        path.parent.mkdir(exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)  # whole or not at all, also with runs in parallel
        _prune(path.parent, ODE_STRUCTURE_KEEP)
    return held, switches


def _prune(folder: Path, keep: int) -> None:
    """Remove all but the ``keep`` most recently used ``*.json`` files of ``folder`` (one that
    another run removed first is skipped)."""
    files = []
    for f in folder.glob("*.json"):
        with contextlib.suppress(OSError):
            files.append((f.stat().st_mtime, f))
    for _, f in sorted(files, reverse=True)[keep:]:
        with contextlib.suppress(OSError):
            f.unlink()


SPLITS_PER_CHUNK = 64  # etd splits its steps at this many crossings of the ode's switches in a chunk at most


class SwitchCrossings:
    """Where etd's state crosses the ode's switches (:func:`state_switches`; None: there are none), seen
    at the output samples of a chunk (the chunk is taken again with the steps split there: the
    default run's :meth:`Stepper._chunk`, mirrored by csisynth.runtime.exponential_sensitivity)."""

    def __init__(self, switches: ca.Function | None):
        self.switches, self._maps = switches, {}
        if switches is None:
            return
        # the switches read a few entries of x and zd (UARS: three wheel speeds, three held commands): they
        # are evaluated on those alone, so that a chunk's samples pass to CasADi as a few rows, not all of x
        # and zd (measured on haloe-sunrise: the whole search 0.30 s of a 0.68-s run before, on all rows)
        self._x_read, self._zd_read = (
            np.unique(np.array(switches.jac_sparsity(0, i).get_col(), dtype=int)) for i in (1, 2)
        )
        t = ca.SX.sym("t")
        x_read, zd_read = ca.SX.sym("x", self._x_read.size), ca.SX.sym("zd", self._zd_read.size)
        x, zd = ca.SX.zeros(switches.size1_in(1)), ca.SX.zeros(switches.size1_in(2))
        x[self._x_read.tolist()], zd[self._zd_read.tolist()] = x_read, zd_read
        self._read = ca.Function("switches_read", [t, x_read, zd_read], [switches(t, x, zd)])

    def first(self, plant: Plant, substeps: int, k0: int, n: int, x_end, zd_log, x_log, located) -> float | None:
        """The time (s) where the state first crosses a switch in ticks k0 .. k0 + n - 1 of a chunk
        (its state at the end ``x_end``, held zd per tick ``zd_log`` (n, n_zd) and states at the output
        samples ``x_log`` (n substeps, n_x)), but at the crossings ``located`` already: between two output
        samples (the chunk's end included) where a switch changes its sign, at the zero of its linear
        interpolation; None if there is none. A crossing and its return between two samples go unseen."""
        if self.switches is None:
            return None
        m = substeps
        t = np.append(sample_times(k0, n, m, plant.base_tick), (k0 + n) * plant.base_tick)
        xr, zr = self._x_read, self._zd_read
        X = np.ascontiguousarray(np.vstack([x_log[:, xr], x_end[None, xr]]).T)
        Z = np.ascontiguousarray(np.vstack([np.repeat(zd_log[:, zr], m, axis=0), zd_log[-1:, zr]]).T)
        if len(t) not in self._maps:
            self._maps[len(t)] = self._read.map(len(t))
        s = np.array(self._maps[len(t)](t[None, :], X, Z))
        changed = s[:, 1:] * s[:, :-1] < 0
        for r in np.flatnonzero(np.any(changed, axis=0)):
            span = t[r + 1] - t[r]  # a located crossing moved to the next samples by the split is the same
            if any(t[r] - span <= c <= t[r + 1] + span for c in located):
                continue
            a, b = s[changed[:, r], r], s[changed[:, r], r + 1]
            return float(np.min(t[r] + (t[r + 1] - t[r]) * a / (a - b)))  # the first of them
        return None


class ChunkDelivery:
    """Hands a run's chunks to its ``sink`` on one worker thread, in order, while the next chunk
    integrates: the compiled loops release the GIL (etd's through ctypes), so writing the results (HDF5
    in `csi simulate`) takes the other core instead of the run's wall.

    At most one chunk is with the sink: :meth:`submit` waits for the one before, so a run needs two
    chunks' buffers. An exception of the sink is raised by the next :meth:`submit` or :meth:`wait`;
    leaving the context waits for the sink and ends the thread (where the run itself failed, its
    exception is the one raised: the sink's call in progress is let finish, its own error dropped).

    Parameters
    ----------
    sink : callable or None
        Called with each chunk's arguments as :meth:`submit` gets them; None: nothing to hand.
    """

    def __init__(self, sink):
        self._sink, self._pool, self._pending = sink, None, None

    def submit(self, *chunk) -> None:
        """The sink's call with ``chunk``, once it has the chunk before."""
        if self._sink is None:
            return
        self.wait()
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="csisynth-sink")
        self._pending = self._pool.submit(self._sink, *chunk)

    def wait(self) -> None:
        """Until the sink has every chunk submitted."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def __enter__(self) -> ChunkDelivery:
        return self

    def __exit__(self, *exc) -> None:
        try:
            if exc[0] is None:
                self.wait()
            elif self._pending is not None:  # the run failed: the chunk the sink has is finished, not raised
                self._pending.exception()
        finally:
            if self._pool is not None:
                self._pool.shutdown()
                self._pool = None


class SimulationError(RunFailure):
    """The integrator failed; the message names the simulated time and the worst states."""


METHODS = ("auto", "etd", "adams", "bdf", "rk4")
DEFAULT_RELTOL, DEFAULT_ABSTOL = 1e-8, 1e-10
MAX_LOG_SUBSTEPS = 1024  # output samples per base tick (8 kHz on UARS's 0.128-s tick)
# samples of one compiled loop call at most (fewer ticks than chunk_ticks where log_substeps is large): the
# chunk's buffers hold the outputs (twice where streaming), states and discrete states of every sample, 1.3 GB
# at this bound on UARS (207, 110 and 116 a sample)
MAX_CHUNK_SAMPLES = 1 << 18


class SettingsError(UserError):
    """An integrator setting of the wrong type or out of its range: the message names it."""


def _is_number(value) -> bool:
    """A real number (NumPy's too), not a truth value."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _count(name: str, value, least: int, most: float = math.inf) -> int:
    """``value`` as an int if it is a whole number in [least, most] (a float of a whole value too:
    TOML and JSON may write 4.0), else `SettingsError`."""
    if not _is_number(value) or not math.isfinite(value) or value % 1:
        raise SettingsError(f"integrator.{name}: expected a whole number, got {value!r}")
    if not least <= value <= most:
        top = f" and at most {most:.0f}" if math.isfinite(most) else ""
        raise SettingsError(f"integrator.{name}: expected at least {least}{top}, got {value!r}")
    return int(value)


def _real(name: str, value, what: str, ok) -> float:
    """``value`` as a float if it is a finite number for which ``ok`` holds, else `SettingsError`
    saying it must be ``what``."""
    if not _is_number(value) or not math.isfinite(value) or not ok(value):
        raise SettingsError(f"integrator.{name}: expected {what}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class IntegratorSettings:
    """Integrator settings. ``method``: "auto" (the default: etd wherever it is valid, else
    CVODES Adams, see :meth:`resolve`); CVODES "adams" (non-stiff) or "bdf" (stiff) with
    error control at ``reltol`` / ``abstol``; "rk4": fixed-step Runge-Kutta without error
    control, ``rk_steps_per_tick`` steps per base tick (0: see :meth:`rk_steps`); or "etd":
    the exponential integrator of :mod:`csisynth.runtime.exponential` (the linear dynamics at
    the Jacobian exact, the stepper blocks' rate pulses and the kinematic drivers' cycloid
    pulses integrated in closed form, third order in the rest; for forcing that is smooth
    between known breaks: the pulses' ends and edges, the analog delays' kinks, the updates, and
    the crossings of the ode's switches on the state, located after each chunk and split at):
    ``etd_steps_per_substep`` fixed steps per output substep (0: see :meth:`etd_steps`) with
    the run start's Jacobian, or with ``etd_error_control`` (and ``etd_steps_per_substep`` =
    0) its local error estimated at every ETD3 step and held to ``reltol`` / ``abstol`` as
    CVODES does, the step adapting on the tick grid from :meth:`etd_steps` and the Jacobian
    made again where a tick fails the test (the steps split at a kink or a stepper pulse's
    edge carry no estimate). ``max_step`` in s for CVODES (0: a quarter of the shortest
    stepper pulse). ``log_substeps``: output samples per base tick (1 to `MAX_LOG_SUBSTEPS`). Each
    setting is checked as the settings are made: `SettingsError` names the first out of its range."""

    method: str = "auto"
    reltol: float = DEFAULT_RELTOL
    abstol: float = DEFAULT_ABSTOL
    max_step: float = 0.0
    rk_steps_per_tick: int = 0
    log_substeps: int = 1
    etd_steps_per_substep: int = 0
    etd_error_control: bool = False
    chunk_ticks: int = 500  # ticks per compiled loop call: memory grows with it (about 0.14 MB a tick in a mapaccum)
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        """Every setting checked (`SettingsError` naming it); whole numbers given as floats become ints."""
        if self.method not in METHODS:
            raise SettingsError(f"integrator.method: expected one of {', '.join(METHODS)}, got {self.method!r}")
        _real("reltol", self.reltol, "a number in (0, 1)", lambda v: 0 < v < 1)
        _real("abstol", self.abstol, "a positive number (state units)", lambda v: v > 0)
        _real("max_step", self.max_step, "a number of seconds >= 0 (0: the default)", lambda v: v >= 0)
        counts = {
            "rk_steps_per_tick": _count("rk_steps_per_tick", self.rk_steps_per_tick, 0),
            "log_substeps": _count("log_substeps", self.log_substeps, 1, MAX_LOG_SUBSTEPS),
            "etd_steps_per_substep": _count("etd_steps_per_substep", self.etd_steps_per_substep, 0),
            "chunk_ticks": _count("chunk_ticks", self.chunk_ticks, 1, MAX_CHUNK_SAMPLES),
        }
        for name, value in counts.items():
            object.__setattr__(self, name, value)
        if not isinstance(self.etd_error_control, (bool, np.bool_)):
            raise SettingsError(f"integrator.etd_error_control: expected true or false, got {self.etd_error_control!r}")
        object.__setattr__(self, "etd_error_control", bool(self.etd_error_control))
        if not isinstance(self.extra, dict) or not all(isinstance(k, str) for k in self.extra):
            raise SettingsError(f"integrator.extra: expected a table of CVODES options, got {self.extra!r}")

    @property
    def ticks_per_chunk(self) -> int:
        """The ticks of one compiled loop call: ``chunk_ticks``, fewer where ``log_substeps`` would make
        it more than `MAX_CHUNK_SAMPLES` samples."""
        return min(self.chunk_ticks, MAX_CHUNK_SAMPLES // self.log_substeps)

    def resolve(self, plant: Plant, differentiable: bool = False) -> tuple[IntegratorSettings, str | None]:
        """The settings a run takes, and for "auto" that falls back, the one-line reason.

        "auto" takes etd unless the manifest lacks an analog delay's delay (its kinks, where etd splits
        its steps: :func:`delay_kinks`), tolerances tighter than the
        defaults are asked for without ``etd_error_control`` (etd's fixed steps do not honour
        them: CVODES does), derivatives are requested with ``etd_error_control`` (etd's
        derivatives, :mod:`csisynth.runtime.exponential_sensitivity`, are those of its fixed
        steps), or the library has no etd tick loop; then CVODES Adams."""
        if self.method != "auto":
            return self, None
        unknown = [b.name for b in plant.blocks if b.kind == "analog_delay" and not b.delay > 0]
        if differentiable and self.etd_error_control and not self.etd_steps_per_substep:
            why = "derivatives are requested and etd differentiates its fixed steps only (etd_error_control is on)"
        elif unknown:
            why = (
                f"the manifest does not record the delay of the analog delay block {', '.join(unknown)}, where "
                "etd splits its steps (made by an older csisynth; regenerate)"
            )
        elif not self.etd_error_control and (self.reltol < DEFAULT_RELTOL or self.abstol < DEFAULT_ABSTOL):
            why = (
                f"reltol {self.reltol:g} / abstol {self.abstol:g} are asked for and etd's fixed steps do not "
                "control the error (integrator.etd_error_control = true does)"
            )
        elif not exponential.has_tick_loop(plant.library):
            why = f"{plant.library.name} has no etd tick loop (made by an older csisynth; regenerate)"
        else:
            return replace(self, method="etd"), None
        return replace(self, method="adams"), f"integrator auto: CVODES adams, because {why}"

    def etd_steps(self, plant: Plant) -> int:
        """etd steps per output substep: ``etd_steps_per_substep``, or (0) at least four steps
        per base tick and two per period of the highest kept mode (measured on UARS: 32-ms
        steps keep the study's quantities within 0.2 % of CVODES; one 128-ms step per tick
        put a 2.9-Hz boom 33 % off)."""
        if self.etd_steps_per_substep:
            return self.etd_steps_per_substep
        f_max = max((max(b.frequencies_hz, default=0.0) for b in plant.manifest.flexible_bodies), default=0.0)
        h = min([plant.base_tick / 4, *([1 / (2 * f_max)] if f_max else [])])
        return max(1, math.ceil(plant.base_tick / (h * self.log_substeps) - 1e-9))

    def rk_steps(self, plant: Plant) -> int:
        """RK4 steps per output substep: eight per period of the highest kept mode and per
        stepper pulse, and within the stability limit of the fastest eigenvalue at the
        nominal state (|lambda h| <= 2; RK4 is unstable beyond about 2.8)."""
        if self.rk_steps_per_tick:
            total = self.rk_steps_per_tick
        else:
            f_max = max((max(b.frequencies_hz, default=0.0) for b in plant.manifest.flexible_bodies), default=0.0)
            pulses = [d.step_time for d in plant.drivers if d.kind == "steps"]
            A = plant.state_jacobian(
                0.0,
                plant.states.nominal(),
                plant.discrete.nominal(),
                plant.inputs.nominal(),
                plant.parameters.nominal(),
            )
            rho = float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
            h = min(
                [
                    plant.base_tick / 4,
                    *([1 / (8 * f_max)] if f_max else []),
                    *(t / 8 for t in pulses),
                    *([2.0 / rho] if rho > 0 else []),
                ]
            )
            total = math.ceil(plant.base_tick / h - 1e-9)
        return max(1, math.ceil(total / self.log_substeps))

    def rk_steps_per_base_tick(self, plant: Plant) -> int:
        """RK4 steps over one base tick: :meth:`rk_steps` per output substep, ``log_substeps`` times
        (what the tick loop takes, and the co-simulation FMU)."""
        return self.rk_steps(plant) * self.log_substeps

    def cvodes_options(self, plant: Plant) -> dict:
        # Adams with functional iteration needs no Jacobian (measured 7x faster than Newton
        # on a 30-state observatory); BDF keeps Newton with Jacobians from fwd1_ode.
        iteration = {"nonlinear_solver_iteration": "functional"} if self.method == "adams" else {}
        opts = {
            "linear_multistep_method": self.method,
            "reltol": self.reltol,
            "abstol": self.abstol,
            "max_num_steps": 100000,
            **iteration,
            **self.extra,
        }
        max_step = self.max_step or min((d.step_time / 4 for d in plant.drivers if d.kind == "steps"), default=0.0)
        if max_step:
            opts["max_step_size"] = max_step
        return opts


@dataclass
class Trajectory:
    """Outputs sampled ``log_substeps`` times per tick, final state, final discrete state."""

    time: np.ndarray
    y: np.ndarray  # (n_samples, n_outputs)
    x_final: np.ndarray
    zd_final: np.ndarray
    plant: Plant

    def signal(self, label: str) -> np.ndarray:
        """(n,) for a scalar output or an indexed component, (n, size) for a vector."""
        y = self.y[:, self.plant.outputs.index(label)]
        return y[:, 0] if y.ndim == 2 and y.shape[1] == 1 else y


class Stepper:
    """The compiled tick loop of one plant and one set of integrator settings. ``differentiable``:
    the updates and outputs come from the saved CasADi graphs instead of the generated C (which carries
    first derivatives of the ode only), so the loop can be differentiated; with CVODES the ode too
    (its sensitivity equations need second derivatives; the CasADi virtual machine runs some 10x
    slower), while RK4 steps differentiate with the generated first derivatives. etd (fixed steps)
    is differentiated outside this loop, by :mod:`csisynth.runtime.exponential_sensitivity`."""

    def __init__(self, plant: Plant, settings: IntegratorSettings = IntegratorSettings(), differentiable: bool = False):
        if (
            differentiable
            and settings.method == "etd"
            and settings.etd_error_control
            and not settings.etd_steps_per_substep
        ):
            raise PlantError(
                "integrator.method = 'etd' has derivatives of its fixed steps only: set integrator.etd_error_control "
                "= false, or use auto, adams, bdf or rk4"
            )
        settings, self.note = settings.resolve(plant, differentiable)
        self._noted = False  # the note is logged once, when the loop first runs (after the caller's checks)
        self.plant, self.settings = plant, settings
        self._etd_key: bytes | None = None  # the run start the etd step matrices were made for
        self._drivers: list = []  # etd: (index in plant.drivers, amplitude of each pulse of its cycle) per driver
        self._held = np.zeros(plant.discrete.size, dtype=bool)  # etd: the entries of zd the ode reads
        self._switches, self._switch_said = SwitchCrossings(None), False  # etd: the ode's switches; said it gave up
        self._loops: dict[int, ca.Function] = {}
        if settings.method == "etd":
            self.integrator = self.step = None  # the compiled loop of tickloop.c instead
            sizes = (
                plant.states.size,
                plant.discrete.size,
                plant.inputs.size,
                plant.parameters.size,
                plant.outputs.size,
            )
            self._etd = exponential.TickLoop(plant.library, sizes, plant.base_tick)
            return
        # CVODES's sensitivity equations need second derivatives of the ode: the graph's; RK4 steps
        # differentiate with the first derivatives that the generated C carries (fwd1_ode)
        ode_fn = plant.graph("ode") if differentiable and settings.method != "rk4" else plant.ode
        self._update, self._outputs = (
            (plant.graph("update"), plant.output_graph) if differentiable else (plant.update_fn, plant.output_fn)
        )
        dt, m = plant.base_tick, settings.log_substeps
        tau, x = ca.MX.sym("tau"), ca.MX.sym("x", plant.states.size)
        pa = ca.MX.sym("p_aug", 1 + plant.parameters.size + plant.discrete.size + plant.inputs.size)  # [t_k, p, zd, u]
        ode = ode_fn(pa[0] + tau, x, ca.MX(0, 1), pa[1:], ca.MX(0, 1))[0]
        dae = ca.Function(
            "tick_ode",
            [tau, x, ca.MX(0, 1), pa, ca.MX(0, 1)],
            [ode, ca.MX(0, 1), ca.MX(0, 1), ca.MX(0, 1)],
            ca.dyn_in(),
            ca.dyn_out(),
        )
        grid = [dt * (i + 1) / m for i in range(m)]
        if settings.method == "rk4":
            # number_of_finite_elements counts the steps over the whole tick, all output times
            self.integrator = ca.integrator(
                "tick",
                "rk",
                dae,
                0.0,
                grid,
                {"number_of_finite_elements": settings.rk_steps_per_base_tick(plant), "error_on_fail": True},
            )
        else:
            try:
                self.integrator = ca.integrator(
                    "tick", "cvodes", dae, 0.0, grid, {**settings.cvodes_options(plant), "error_on_fail": True}
                )
            except RuntimeError as exc:  # CasADi's check of the options: the user's extra ones, if any
                if not settings.extra:
                    raise
                # ".../options.cpp:255: Unknown option: foo", or an assertion and its explanation on the next line
                lines = [re.sub(r"^\S+:\d+: ", "", line).strip() for line in str(exc).splitlines() if line.strip()]
                reason = " ".join(lines[:2] if lines[0].endswith(":") else lines[:1])
                raise SettingsError(f"integrator.extra: CVODES refuses {settings.extra}: {reason}") from None
        self.step = self._tick()

    def _tick(self) -> ca.Function:
        """The step of one tick: update the discrete blocks, integrate the tick (the states at
        the m output substeps after t_k), evaluate the outputs at the substeps."""
        plant, dt, m = self.plant, self.plant.base_tick, self.settings.log_substeps
        xk, zk = ca.MX.sym("x", plant.states.size), ca.MX.sym("zd", plant.discrete.size)
        k, u, p = ca.MX.sym("k"), ca.MX.sym("u", plant.inputs.size), ca.MX.sym("p", plant.parameters.size)
        tk = k * dt
        z_new = self._update(tk, k, xk, zk, u, p)
        xf = self.integrator(x0=xk, p=ca.vertcat(tk, p, z_new, u))["xf"]
        x_log = ca.horzcat(xk, xf[:, :-1])
        t_log = tk + ca.DM([dt * i / m for i in range(m)]).T
        y_log = self._outputs.map(m)(t_log, x_log, z_new, u, p)
        return ca.Function(
            "step",
            [xk, zk, k, u, p],
            [xf[:, -1], z_new, y_log, x_log],
            ["x", "zd", "k", "u", "p"],
            ["x_next", "zd_next", "y", "x_log"],
        )

    def prepare(self, x, zd, u, p) -> None:
        """For etd: the step for a run starting at (x, zd, u, p), its matrices from the
        Jacobian there (kept while the start repeats); refuses, before any result file is
        opened, a run it cannot integrate. Called by :meth:`run`."""
        if self.settings.method != "etd":
            return
        key = np.concatenate([x, zd, u, p]).tobytes()
        if key == self._etd_key:
            return
        s, plant = self.settings, self.plant
        control = None
        if s.etd_error_control and not s.etd_steps_per_substep:
            control = exponential.ErrorControl(
                s.reltol,
                s.abstol,
                lambda t, x_t, zd_t: plant.state_jacobian(t, x_t, zd_t, u, p),
                jacobian_times=lambda t, x_t, zd_t, v: plant.state_jacobian_times(t, x_t, zd_t, u, p, v),
            )
        held, switches = ode_structure(plant, u, p)
        drivers = driver_responses(plant, x, zd, u, p)
        self._etd.set_step(
            plant.state_jacobian(0.0, x, zd, u, p),
            held & ~delay_samples(plant),
            s.log_substeps,
            s.etd_steps(plant),
            stepper_pulses(plant, x, zd, u, p),
            control,
            [(omega, v) for _, omega, v, _ in drivers],
        )
        self._drivers = [(i, amplitudes) for i, _, _, amplitudes in drivers]
        self._held = held
        self._etd_key = key
        self._switches = SwitchCrossings(switches)

    @property
    def rhs_calls(self) -> int:
        """For etd: the right-hand sides its loop has evaluated (outputs with xdot, and ode)."""
        return int(self._etd.calls.sum())

    @property
    def etd_stats(self) -> dict:
        """For etd: the steps of the last run and its error control's decisions (ticks rejected,
        re-linearisations, shorter and longer steps)."""
        return dict(self._etd.stats)

    def _say_note(self) -> None:
        """Log, once, the line saying why "auto" fell back to CVODES."""
        if self.note and not self._noted:
            log.warning(self.note)
            self._noted = True

    def loop(self, n: int) -> ca.Function:
        """The CasADi loop over n ticks (CVODES and RK4; etd has its C loop)."""
        self._say_note()
        if self.step is None:
            raise PlantError("integrator.method = 'etd' has no CasADi tick loop: use adams, bdf or rk4")
        if n not in self._loops:
            self._loops[n] = self.step.mapaccum("loop", n, [0, 1], [0, 1])
        return self._loops[n]

    def run(
        self, duration: float, x0=None, zd0=None, u=None, p=None, sink=None, progress=None, keep: bool = True
    ) -> Trajectory:
        """Simulate whole ticks from t = 0 to the first tick boundary at or after ``duration`` s.
        ``sink(t, y, x, zd)`` receives each chunk as it is done (rows: samples; ``zd`` the held
        discrete state, i.e. after the update of the tick); the last row is the final state (with
        the update due at its tick, as a longer run's row there). The chunks reach it in order, one
        at a time, on a worker thread while the next chunk integrates (:class:`ChunkDelivery`); the
        last row, and a failed run's good ticks, come from the caller's thread once the worker has
        every chunk before them (never two calls at once). Its exception ends the run. With ``keep``
        False, ``y`` is a buffer filled again two chunks later: the sink copies what it keeps.
        ``keep``: the returned Trajectory holds every sample; False (with a sink): only the
        final one, so that memory stays that of two chunks (the sink has the rest)."""
        self._say_note()
        plant, s = self.plant, self.settings
        self._switch_said = False
        n_ticks = tick_count(duration, plant.base_tick)
        x = plant.states.nominal() if x0 is None else np.asarray(x0, dtype=float)
        zd = plant.discrete.nominal() if zd0 is None else np.asarray(zd0, dtype=float)
        u = plant.inputs.nominal() if u is None else np.asarray(u, dtype=float)
        p = plant.parameters.nominal() if p is None else np.asarray(p, dtype=float)
        self.prepare(x, zd, u, p)
        m = s.log_substeps
        times = np.append(sample_times(0, n_ticks, m, plant.base_tick), n_ticks * plant.base_tick)
        if not keep and sink is None:
            raise ValueError("Stepper.run(keep=False) needs a sink for the samples it does not keep")
        rows_kept = times.size if keep else min(s.ticks_per_chunk, n_ticks) * m + 1
        ys = np.empty((rows_kept, plant.outputs.size))  # filled chunk by chunk (keep=False: a chunk's buffer)
        # keep=False: the chunks alternate between two buffers, one integrated while the sink has the other
        buffers = (ys,) if keep or n_ticks <= s.ticks_per_chunk else (ys, np.empty_like(ys))
        history = self._etd.new_history() if s.method == "etd" else None  # etd's multistep history
        delivery = ChunkDelivery(sink)
        k0 = 0
        with delivery:
            while k0 < n_ticks:
                n = min(s.ticks_per_chunk, n_ticks - k0)
                rows = slice(k0 * m, (k0 + n) * m)
                y_out = ys[rows] if keep else buffers[(k0 // s.ticks_per_chunk) % len(buffers)][: n * m]
                start = None if history is None else history.copy()
                try:
                    x_end, Z, XL, y = self._chunk(x, zd, k0, n, u, p, history, y_out)
                except RuntimeError as exc:
                    delivery.wait()  # the sink has every chunk before the failed one, then its good ticks
                    self._locate_failure(x, zd, k0, n, u, p, start, sink, str(exc))
                if not (np.isfinite(x_end).all() and np.isfinite(XL).all() and np.isfinite(y).all()):
                    delivery.wait()
                    self._locate_failure(x, zd, k0, n, u, p, start, sink, "non-finite state")
                x, zd = x_end, Z[-1]
                delivery.submit(times[rows], y, XL, np.repeat(Z, m, axis=0))
                if progress is not None:
                    progress(n)
                k0 += n
            delivery.wait()
            # the last row as every other: the discrete state after the update due at its tick (the
            # row at t_n does not depend on whether the run goes on); zd_final stays the held state
            zd_row = plant.update(times[-1], n_ticks, x, zd, u, p)
            ys[-1] = plant.y(times[-1], x, zd_row, u, p)
            if sink is not None:
                sink(times[-1:], ys[-1:], x[None, :], zd_row[None, :])
        if not keep:
            return Trajectory(times[-1:], ys[-1:].copy(), x, zd, plant)
        return Trajectory(times, ys, x, zd, plant)

    def _chunk(self, x, zd, k0: int, n: int, u, p, history=None, y_out=None):
        """Ticks k0 .. k0 + n - 1 in compiled code: (x at the end, held zd per tick (n, n_zd),
        states (n m, n_x) and outputs (n m, n_y) at the output substeps; the outputs in
        ``y_out`` if given; etd's ``history`` updated in place)."""
        if self.settings.method == "etd":
            plant, dt = self.plant, self.plant.base_tick
            # the drivers in closed form split the steps at their pulses' ends themselves (their runs)
            kinks = scheduled_kinks(plant, p, self._held, k0 * dt, (k0 + n) * dt, exclude=[i for i, _ in self._drivers])
            pulses = driver_pulses(plant, p, k0 * dt, (k0 + n) * dt)
            runs = [
                np.column_stack([np.full(len(j), k), t, t + plant.drivers[i].step_time, amplitudes[j]])
                for k, (i, amplitudes) in enumerate(self._drivers)
                for t, j in [pulses[i]]
            ]
            runs = np.concatenate(runs) if runs else None
            start, control, located = history.copy(), self._etd.control_state(), []
            while True:  # again from the chunk's start with each crossing of a switch found as a kink
                out = self._etd.run(x, zd, k0, n, u, p, history, np.r_[kinks, located], y_out, runs)
                crossing = self._locate_switches(k0, n, out, located)
                if crossing is None:
                    return out
                if len(located) == SPLITS_PER_CHUNK:
                    if not self._switch_said:
                        log.warning(
                            f"etd: the state crosses the ode's switches (saturations, limits on the state) more than "
                            f"{SPLITS_PER_CHUNK} times in ticks {k0}..{k0 + n}; the steps are split at the first "
                            f"{SPLITS_PER_CHUNK} of each chunk, so the result is second order near the others"
                        )
                        self._switch_said = True
                    return out
                located.append(crossing)
                history[:] = start
                self._etd.restore_control(control)
        ticks = np.arange(k0, k0 + n, dtype=float)[None, :]
        X, Z, Y, XL = (np.array(a) for a in self.loop(n)(x, zd, ticks, u, p))
        if y_out is None:
            return X[:, -1], Z.T, XL.T, Y.T
        y_out[:] = Y.T
        return X[:, -1], Z.T, XL.T, y_out

    def _locate_switches(self, k0: int, n: int, out, located) -> float | None:
        """etd: the time (s) where the state first crosses a switch of the ode (:func:`state_switches`)
        in ticks k0 .. k0 + n - 1 of the chunk's result ``out``, but at the crossings ``located``
        already: between two output samples (the chunk's end included) where a switch changes its
        sign, at the zero of its linear interpolation; None if there is none. A crossing and its
        return between two samples go unseen (:meth:`SwitchCrossings.first`)."""
        return self._switches.first(self.plant, self.settings.log_substeps, k0, n, out[0], out[1], out[2], located)

    def _locate_failure(self, x, zd, k0, n, u, p, history, sink, reason: str):
        """Re-run a failed chunk tick by tick (the same steps, from etd's ``history`` at the
        chunk's start), keep the good ticks, and say where it failed."""
        plant = self.plant
        for k in range(k0, k0 + n):
            try:
                x_next, Z, XL, y = self._chunk(x, zd, k, 1, u, p, history)
                good = np.isfinite(x_next).all() and np.isfinite(y).all()
            except RuntimeError:
                good = False
            if not good:
                t = k * plant.base_tick
                dx = plant.xdot(t, x, zd, u, p)
                worst = np.argsort(-np.abs(np.nan_to_num(dx, nan=np.inf)))[:3]
                names = ", ".join(f"{plant.states.scalar_labels()[i]} (rate {dx[i]:.3g})" for i in worst)
                raise SimulationError(
                    f"integration failed between t = {t:.6g} s and {t + plant.base_tick:.6g} s "
                    f"(results kept up to t = {t:.6g} s); fastest states: {names}"
                ) from None
            if sink is not None:
                m = self.settings.log_substeps
                sink(sample_times(k, 1, m, plant.base_tick), y, XL, np.repeat(Z, m, axis=0))
            x, zd = x_next, Z[-1]
        raise SimulationError(f"integration failed in ticks {k0}..{k0 + n} ({reason}) but not when rerun tick by tick")
