"""Controller blocks as CasADi expressions.

Every block has a sample period T (s), a whole multiple of the base tick h, or 0
(continuous). A sampled block keeps discrete states (in zd): an internal state and, for
most kinds, its held output. At each of its sampling instants it reads its inputs (all
``inputs`` concatenated into one vector u) and computes its next discrete state; between
instants the output is held (zero-order hold), or, for the analog delay and the stepper,
is a closed-form function of t inside the interval. A continuous block keeps its states in
x (states ``<block>.state``); its output is an algebraic function of x, t and its inputs.
Numeric settings are parameters ``<block>.<setting>`` so tuning needs no regeneration
(exceptions are named below). Settings of each kind (SI units)::

    gain              gain = k | [k, ...] | [[...], ...]   y = k u (matrix product for a matrix,
                      element-wise otherwise); period 0 allowed
    saturation        lower, upper                      y = min(max(u, lower), upper); period 0 allowed
    quantiser         step = q                          y = q floor(u / q + 1/2) (nearest, halves up)
    rate_limit        max_change = d                    y_k = y_(k-1) + clip(u_k - y_(k-1), -d, d),
                                                        d per sample; y before the first sample is 0
    pid               kp [, ki, kd, limit, setpoint]    e = setpoint - u,
                      y = clip(kp e + ki I + kd (e - e_prev) / T, -limit, limit); I += e T, except
                      (clamping anti-windup) while y is limited and ki e pushes further into the limit
    state_space       a, b, c [, d]                     sampled: s+ = a s + b u, y = c s + d u;
                                                        period 0: s' = a s + b u
    transfer_function num, den [, discretize]           SISO, coefficients highest power first: in s for
                      period 0, in z for a sampled block, or in s with discretize = "tustin" | "zoh",
                      converted at the block period at build time by scipy.signal (the parameters
                      are then <block>.num_z, <block>.den_z); realised in controllable canonical form
    lead_lag          gain, lead, lag [, discretize]    H(s) = gain (lead s + 1) / (lag s + 1), time
                      constants in s; a sampled one is discretised ("tustin" by default); parameters
                      <block>.num, <block>.den (or num_z, den_z) of that transfer function
    digital_delay     samples = N                       y_k = u_(k-N), exact
    analog_delay      delay = tau [, history = 2500]    period 0; y(t) = u(t - tau), see below
    mode_logic        modes, transitions, mode_output [, mode_gain, initial]    see below
    stepper           step_angle, step_time and pulse_rate | inputs | pulse_times    see below

analog_delay: the input is recorded at every base tick into a FIFO (``<block>.history``,
newest first; zero before t = 0) of m + 1 samples, where tau = (m + f) h, 1 <= m, 0 <= f < 1.
The delayed time t - tau of the coming tick [t_k, t_k + h] lies between the samples at
t_k - (m + 1) h and t_k - (m - 1) h, all recorded already; the update copies those three
samples and the time of the oldest into ``<block>.held``, and the ODE sees the
piecewise-linear interpolation at t - tau between them: a cheap expression, exact for any
integration step. Its error is that of linear interpolation of the input sampled at h:
at most h^2 max|u''| / 8 (for a sinusoid of amplitude A and angular frequency w,
A (w h)^2 / 8). ``history`` (default 2500 samples, as in the reference study) bounds the
delay to (history - 1) h; ``delay`` is a constant of the generated code, since the FIFO
is sized for it (in SX a run-time index into it would cost a sum over the whole buffer).

mode_logic: a state machine, e.g. ::

    modes = ["acquire", "scan", "track", "stow"]     # identifiers; initial = modes[0] unless given
    transitions = [{from = "acquire", to = "scan", when = "input[0] < 0.01 and input[1] >= 0.5"},
                   {from = "scan", to = "track", after = 30.0},            # time in mode >= 30 s
                   {from = "track", to = "stow", when = "input[0] > 0.2", after = 5.0}]
    mode_output = {acquire = [0.01], scan = [0.002], track = [0.0], stow = [-0.01]}

At each sampling instant the first transition (in the order given) out of the current mode
whose conditions all hold fires (at most one per instant); the timer restarts on entry.
``when`` is a conjunction of ``input[i] OP number`` with OP one of < <= > >=, joined by
``and``, read by a small parser (never evaluated as code); thresholds and timers are
constants, ``<block>.mode_output`` (one row per mode) is a parameter. An optional
``mode_gain`` table (mode -> n_out x n_in matrix, a list of n_in for one output; modes left
out have zero gain) makes the output a gain-scheduled law of the inputs sampled at the
instant: y = mode_output[mode] + mode_gain[mode] u, e.g. a tracking loop closed only in its
track mode; the parameter ``<block>.mode_gain`` stacks the matrices mode by mode (n_modes
n_out rows). Outputs: the held ``<block>.output`` and ``<block>.mode`` (the mode's index).

stepper: drives ``<joint>.axisN.motor_rate`` of a dynamic drive. Each pulse turns the
motor shaft by ``step_angle`` (rad) at the preset rate step_angle / step_time: the rate
jumps to that value when a pulse starts and back to 0 step_time (s) later. Pulses come
either from a commanded pulse rate (pulses/s, the sign giving the direction; the one scalar
input, or the constant parameter ``pulse_rate``; limited to 1 / step_time) through a phase
accumulator, the first pulse one pulse interval after the command starts; or from a
schedule ``pulse_times`` (s after ``t0``, pulses at least step_time apart) with optional
``directions`` (+1 / -1 each) and ``pulse_period`` (repeat). At each sampling instant the
block places the pulses starting before its next instant exactly, as held start times
(``<block>.slots``), so the ODE sees the rate as a function of t inside the tick; each
pulse changes the motor angle by exactly step_angle whatever the base tick. Outputs:
``<block>.output`` (the rate, rad/s) and ``<block>.angle``, the commanded motor-shaft angle
(rad, from 0 at t = 0) in closed form.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.description.spec import Block, check_identifier
from csisynth.modelgen.equations.symbols import SymbolTable

# kind -> {setting: required?}
SETTINGS = {
    "gain": {"gain": True},
    "saturation": {"lower": True, "upper": True},
    "quantiser": {"step": True},
    "rate_limit": {"max_change": True},
    "pid": {"kp": True, "ki": False, "kd": False, "limit": False, "setpoint": False},
    "state_space": {"a": True, "b": True, "c": True, "d": False},
    "transfer_function": {"num": True, "den": True, "discretize": False},
    "lead_lag": {"gain": True, "lead": True, "lag": True, "discretize": False},
    "digital_delay": {"samples": True},
    "analog_delay": {"delay": True, "history": False},
    "mode_logic": {"modes": True, "transitions": True, "mode_output": True, "mode_gain": False, "initial": False},
    "stepper": {
        "step_angle": True,
        "step_time": True,
        "pulse_rate": False,
        "pulse_times": False,
        "directions": False,
        "pulse_period": False,
        "t0": False,
    },
}
CONTINUOUS = {"gain", "saturation", "state_space", "transfer_function", "lead_lag", "analog_delay"}
NOT_NUMERIC = {"discretize", "modes", "transitions", "mode_output", "mode_gain", "initial"}
NEVER = 1e30  # start time of an unused stepper pulse slot, s
DEFAULT_HISTORY = 2500  # samples of the analog-delay FIFO (the reference study needed 2500)


class Clock(NamedTuple):
    """The sampling instant of an update: time t (s) = tick * base_tick."""

    t: ca.SX
    tick: ca.SX
    base_tick: float


def check_block_settings(source: str, path: str, block: Block) -> None:
    """Validate kind, period and settings of a block; errors name the key."""
    if block.kind not in SETTINGS:
        raise ModelError(source, f"{path}.kind", f"expected one of {', '.join(SETTINGS)}, got {block.kind!r}")
    if block.kind == "analog_delay" and block.period != 0:
        raise ModelError(source, f"{path}.period", "an analog_delay is continuous: give period = 0")
    if block.period == 0 and block.kind not in CONTINUOUS:
        raise ModelError(
            source,
            f"{path}.period",
            f"a {block.kind} block needs a sample period > 0 (continuous kinds: {', '.join(sorted(CONTINUOUS))})",
        )
    allowed = SETTINGS[block.kind]
    for key in block.settings:
        if key not in allowed:
            raise ModelError(source, f"{path}.{key}", f"unknown setting for a {block.kind} block")
    for key, required in allowed.items():
        if required and key not in block.settings:
            raise ModelError(source, f"{path}.{key}", f"missing required setting of a {block.kind} block")
    for key, value in block.settings.items():
        if key in NOT_NUMERIC:
            continue
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ModelError(source, f"{path}.{key}", f"expected a number or a numeric matrix, got {value!r}") from None
        if not np.all(np.isfinite(arr)):
            raise ModelError(source, f"{path}.{key}", "expected finite numbers")
    _CHECKS.get(block.kind, lambda *_: None)(source, path, block)


def _whole(source, key, n, least):
    if isinstance(n, bool) or not isinstance(n, int) or n < least:
        raise ModelError(source, key, f"expected a whole number >= {least}, got {n!r}")


def _positive(source, key, value):
    if np.ndim(value) != 0 or float(value) <= 0:
        raise ModelError(source, key, f"expected a positive number, got {value!r}")


def _check_digital_delay(source, path, block):
    _whole(source, f"{path}.samples", block.settings["samples"], 1)


def _check_state_space(source, path, block):
    a, b, c = (np.atleast_2d(np.array(block.settings[k], dtype=float)) for k in "abc")
    if a.shape[0] != a.shape[1] or b.shape[0] != a.shape[0] or c.shape[1] != a.shape[0]:
        raise ModelError(source, f"{path}.a", f"inconsistent state-space sizes a{a.shape} b{b.shape} c{c.shape}")
    if "d" in block.settings:
        d = np.atleast_2d(np.array(block.settings["d"], dtype=float))
        if d.shape != (c.shape[0], b.shape[1]):
            raise ModelError(source, f"{path}.d", f"expected shape {(c.shape[0], b.shape[1])}, got {d.shape}")


def _check_discretize(source, path, block):
    method = block.settings.get("discretize")
    if method is None:
        return
    if method not in ("tustin", "zoh"):
        raise ModelError(source, f"{path}.discretize", f"expected 'tustin' or 'zoh', got {method!r}")
    if block.period == 0:
        raise ModelError(source, f"{path}.discretize", "only a sampled block (period > 0) is discretised")


def _check_transfer_function(source, path, block):
    for key in ("num", "den"):
        if np.ndim(block.settings[key]) != 1 or not block.settings[key]:
            raise ModelError(source, f"{path}.{key}", "expected a list of coefficients, highest power first")
    num, den = (np.trim_zeros(np.array(block.settings[k], dtype=float), "f") for k in ("num", "den"))
    if den.size == 0:
        raise ModelError(source, f"{path}.den", "the denominator is zero")
    if num.size > den.size:
        raise ModelError(source, f"{path}.num", "improper transfer function (numerator degree above the denominator's)")
    if block.settings["den"][0] == 0:
        raise ModelError(source, f"{path}.den", "the leading coefficient must not be 0")
    _check_discretize(source, path, block)


def _check_lead_lag(source, path, block):
    for key in ("gain", "lead", "lag"):
        if np.ndim(block.settings[key]) != 0:
            raise ModelError(source, f"{path}.{key}", "expected a number")
    for key in ("lead", "lag"):
        if block.settings[key] < 0:
            raise ModelError(source, f"{path}.{key}", "expected a time constant >= 0 s")
    _check_discretize(source, path, block)


def _check_positive_settings(*keys):
    def check(source, path, block):
        for key in keys:
            if key in block.settings:
                _positive(source, f"{path}.{key}", block.settings[key])

    return check


def _check_analog_delay(source, path, block):
    _positive(source, f"{path}.delay", block.settings["delay"])
    _whole(source, f"{path}.history", block.settings.get("history", DEFAULT_HISTORY), 3)


def _check_stepper(source, path, block):
    s = block.settings
    _positive(source, f"{path}.step_time", s["step_time"])
    if np.ndim(s["step_angle"]) != 0:
        raise ModelError(source, f"{path}.step_angle", "expected a number (rad per pulse)")
    if "pulse_times" in s:
        if "pulse_rate" in s or block.inputs:
            raise ModelError(
                source, f"{path}.pulse_times", "give either a schedule or a pulse rate (input or pulse_rate)"
            )
        times = np.array(s["pulse_times"], dtype=float)
        if times.ndim != 1 or times.size == 0:
            raise ModelError(source, f"{path}.pulse_times", "expected a list of pulse times (s)")
        d = s["step_time"]
        if np.any(np.diff(times) < d):
            raise ModelError(source, f"{path}.pulse_times", f"pulses must start at least step_time = {d} s apart")
        if "directions" in s:
            dirs = np.array(s["directions"], dtype=float)
            if dirs.shape != times.shape or not np.all(np.abs(dirs) == 1):
                raise ModelError(source, f"{path}.directions", "expected +1 or -1 for each pulse time")
        if "pulse_period" in s:
            period = s["pulse_period"]
            _positive(source, f"{path}.pulse_period", period)
            if times[0] < 0 or times[-1] + d > period + times[0] or period < block.period:
                raise ModelError(
                    source,
                    f"{path}.pulse_period",
                    "the schedule (and step_time after its last pulse) "
                    "must fit in one period, itself at least the block period",
                )
    else:
        for key in ("directions", "pulse_period", "t0"):
            if key in s:
                raise ModelError(source, f"{path}.{key}", "only used with pulse_times")
        if ("pulse_rate" in s) == bool(block.inputs):
            raise ModelError(
                source,
                f"{path}.pulse_rate",
                "give the commanded pulse rate either as one input or as pulse_rate (pulses/s), or give pulse_times",
            )


def _check_mode_logic(source, path, block):
    s = block.settings
    modes = s["modes"]
    if not isinstance(modes, list) or not modes:
        raise ModelError(source, f"{path}.modes", "expected a list of mode names")
    for i, m in enumerate(modes):
        check_identifier(source, f"{path}.modes[{i}]", m)
    if len(set(modes)) != len(modes):
        raise ModelError(source, f"{path}.modes", "duplicate mode name")
    if s.get("initial", modes[0]) not in modes:
        raise ModelError(source, f"{path}.initial", f"unknown mode {s.get('initial')!r}")
    out = s["mode_output"]
    if not isinstance(out, dict) or set(out) != set(modes):
        raise ModelError(source, f"{path}.mode_output", "expected a table with one output per mode")
    widths = {np.size(np.array(v, dtype=float)) for v in out.values() if _numeric(v)}
    if len(widths) != 1 or not all(_numeric(v) and np.ndim(v) <= 1 for v in out.values()):
        raise ModelError(
            source, f"{path}.mode_output", "expected a number or a list of numbers of the same length for each mode"
        )
    gains = s.get("mode_gain", {})
    if not isinstance(gains, dict):
        raise ModelError(source, f"{path}.mode_gain", "expected a table of gain matrices keyed by mode names")
    for m, g in gains.items():
        if m not in modes:
            raise ModelError(source, f"{path}.mode_gain", f"unknown mode {m!r} (modes: {', '.join(modes)})")
        if not _numeric(g) or np.ndim(g) > 2 or any(isinstance(v, bool) for v in np.ravel(np.array(g, dtype=object))):
            raise ModelError(source, f"{path}.mode_gain.{m}", "expected a matrix (a list of rows) of numbers")
    trans = s["transitions"]
    if not isinstance(trans, list):
        raise ModelError(source, f"{path}.transitions", "expected a list of tables {from, to, when, after}")
    for j, tr in enumerate(trans):
        key = f"{path}.transitions[{j}]"
        if not isinstance(tr, dict) or not {"from", "to"} <= set(tr) or not set(tr) <= {"from", "to", "when", "after"}:
            raise ModelError(source, key, "expected a table with from, to and at least one of when, after")
        if not ({"when", "after"} & set(tr)):
            raise ModelError(source, key, "a transition needs a condition (when) or a timer (after)")
        for end in ("from", "to"):
            if tr[end] not in modes:
                raise ModelError(source, f"{key}.{end}", f"unknown mode {tr[end]!r}")
        if "after" in tr:
            v = tr["after"]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ModelError(source, f"{key}.after", f"expected a time >= 0 s, got {v!r}")
        if "when" in tr:
            parse_condition(source, f"{key}.when", tr["when"])


def _numeric(v) -> bool:
    try:
        return bool(np.all(np.isfinite(np.array(v, dtype=float))))
    except (TypeError, ValueError):
        return False


_CHECKS = {
    "digital_delay": _check_digital_delay,
    "state_space": _check_state_space,
    "transfer_function": _check_transfer_function,
    "lead_lag": _check_lead_lag,
    "quantiser": _check_positive_settings("step"),
    "rate_limit": _check_positive_settings("max_change"),
    "pid": _check_positive_settings("limit"),
    "analog_delay": _check_analog_delay,
    "stepper": _check_stepper,
    "mode_logic": _check_mode_logic,
}

# ---- the condition grammar of mode transitions ----------------------------------------
_TOKEN = re.compile(r"\s*(?:(input)\s*\[\s*(\d+)\s*\]|(<=|>=|<|>)|([-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?)|(and)\b)")
_OPS = {"<": lambda a, b: a < b, "<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b}


def parse_condition(source: str, key: str, text: Any) -> list[tuple[int, str, float]]:
    """``input[i] OP number [and ...]`` -> [(i, OP, number), ...]; anything else is an error."""
    if not isinstance(text, str):
        raise ModelError(source, key, f"expected a condition string, got {text!r}")
    terms, pos = [], 0
    expect = ("input",)
    while True:
        m = _TOKEN.match(text, pos)
        if not m:
            if pos == len(text.rstrip()) and expect == ("and",):
                return terms
            raise ModelError(
                source,
                key,
                f"cannot read {text[pos:].strip()!r} in {text!r}: expected 'input[i] < number' terms joined by 'and'",
            )
        pos = m.end()
        kind = "input" if m.group(1) else "op" if m.group(3) else "number" if m.group(4) else "and"
        if kind not in expect:
            raise ModelError(source, key, f"unexpected {m.group(0).strip()!r} in {text!r}")
        if kind == "input":
            terms.append([int(m.group(2))])
            expect = ("op",)
        elif kind == "op":
            terms[-1].append(m.group(3))
            expect = ("number",)
        elif kind == "number":
            terms[-1].append(float(m.group(4)))
            terms[-1] = tuple(terms[-1])
            expect = ("and",)
        else:
            expect = ("input",)


# ---- block models -----------------------------------------------------------------------
@dataclass
class BlockModel:
    """Symbols and laws of one block.

    ``z``: its discrete states (contiguous in zd, updated at its instants); ``xc``: its
    continuous states."""

    block: Block
    n_in: int
    n_out: int
    params: dict
    z: ca.SX
    xc: ca.SX
    sym: dict = field(default_factory=dict)

    @property
    def sampled(self) -> bool:
        return self.z.shape[0] > 0

    def ticks(self, base_tick: float) -> int:
        """Base ticks between its instants (the analog delay records at every tick)."""
        return max(1, round(self.block.period / base_tick))

    def update(self, u: ca.SX, clock: Clock) -> ca.SX:
        """Next discrete state at a sampling instant, given the input vector."""
        return _UPDATES[self.block.kind](self, u, clock)

    def derivative(self, u: ca.SX) -> ca.SX:
        """Time derivative of the continuous states."""
        A, B, _, _ = self.sym["abcd"]
        return A @ self.xc + B @ u

    def output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        """The output as an expression of (t, x, zd, inputs)."""
        return _OUTPUTS[self.block.kind](self, u, t)

    def extra_outputs(self, t: ca.SX) -> list[tuple[str, ca.SX, str]]:
        name = self.block.name
        if self.block.kind == "mode_logic":
            return [(f"{name}.mode", self.sym["mode"], "1")]
        if self.block.kind == "stepper":
            return [(f"{name}.angle", _stepper_angle(self, t), "rad")]
        return []


def _param(params: SymbolTable, label: str, value, unit: str = "") -> ca.SX:
    arr = np.atleast_1d(np.array(value, dtype=float))
    if arr.ndim == 1:
        return params.add(label, arr.size, unit, arr)
    sym = params.add(label, arr.size, unit, arr.ravel(order="F"))
    return ca.reshape(sym, arr.shape[0], arr.shape[1])


def make_block(
    source: str,
    path: str,
    block: Block,
    n_in: int,
    x: SymbolTable,
    zd: SymbolTable,
    params: SymbolTable,
    base_tick: float,
) -> BlockModel:
    """Declare the states and parameters of a block with ``n_in`` inputs."""
    s, kind, name = block.settings, block.kind, block.name
    continuous = block.period == 0
    p: dict[str, ca.SX] = {}
    sym: dict[str, Any] = {}

    def need_inputs(n):
        if n_in != n:
            raise ModelError(source, f"{path}.inputs", f"a {kind} block takes {n} scalar input(s), got {n_in}")

    def discrete(label_sizes, nominals=None):
        nominals = nominals or {}
        parts = [zd.add(f"{name}.{lab}", size, "", nominals.get(lab, 0.0)) for lab, size in label_sizes if size]
        return ca.vertcat(*parts) if parts else ca.SX(0, 1)

    xc, n_out = ca.SX(0, 1), n_in
    if kind in ("gain", "saturation", "quantiser", "rate_limit", "pid", "digital_delay"):
        for key, value in s.items():
            if key != "samples":
                p[key] = _param(params, f"{name}.{key}", value)
        if kind == "gain":
            gain = np.atleast_1d(np.array(s["gain"], dtype=float))
            if gain.ndim == 2 and gain.shape[1] != n_in:
                raise ModelError(source, f"{path}.gain", f"a {gain.shape} gain matrix for {n_in} inputs")
            n_out = gain.shape[0] if gain.ndim == 2 else n_in
        n_state = {"pid": 2 * n_in, "digital_delay": n_in * s.get("samples", 0)}.get(kind, 0)
        z = ca.SX(0, 1) if continuous else discrete([("state", n_state), ("output", n_out)])
    elif kind in ("state_space", "transfer_function", "lead_lag"):
        A, B, C, D = _linear_realisation(source, path, block, params, n_in)
        n_out, ns = C.shape[0], A.shape[0]
        if B.shape[1] != n_in:
            raise ModelError(source, f"{path}.inputs", f"the {kind} block takes {B.shape[1]} scalar inputs, got {n_in}")
        if continuous:
            xc = x.add(f"{name}.state", ns, "") if ns else ca.SX(0, 1)
            z = ca.SX(0, 1)
        else:
            z = discrete([("state", ns), ("output", n_out)])
        sym["abcd"] = (A, B, C, D)
    elif kind == "analog_delay":
        tau, history = float(s["delay"]), s.get("history", DEFAULT_HISTORY)
        m = math.floor(tau / base_tick + 1e-9)
        if m < 1 or m + 1 > history:
            raise ModelError(
                source,
                f"{path}.delay",
                f"expected a delay between one base tick ({base_tick} s) and "
                f"history - 1 ticks ({(history - 1) * base_tick:g} s), got {tau} s",
            )
        z = discrete([("history", n_in * (m + 1)), ("held", 3 * n_in + 1)])
        sym.update(delay=tau, lag_ticks=m, base_tick=base_tick)
    elif kind == "mode_logic":
        modes = s["modes"]
        rows = [np.atleast_1d(np.array(s["mode_output"][m], dtype=float)) for m in modes]
        n_out = rows[0].size
        p["mode_output"] = _param(params, f"{name}.mode_output", np.vstack(rows))
        if "mode_gain" in s:
            p["mode_gain"] = _param(
                params,
                f"{name}.mode_gain",
                np.vstack(
                    [_mode_gain(source, f"{path}.mode_gain.{m}", s["mode_gain"].get(m), n_out, n_in) for m in modes]
                ),
            )
        initial = modes.index(s.get("initial", modes[0]))
        sym["transitions"] = []
        for j, tr in enumerate(s["transitions"]):
            terms = parse_condition(source, f"{path}.transitions[{j}].when", tr["when"]) if "when" in tr else []
            for i, _, _ in terms:
                if i >= n_in:
                    raise ModelError(
                        source, f"{path}.transitions[{j}].when", f"input[{i}] out of range ({n_in} inputs)"
                    )
            sym["transitions"].append((modes.index(tr["from"]), modes.index(tr["to"]), terms, tr.get("after")))
        z = discrete([("state", 2), ("output", n_out)], {"state": [initial, 0.0], "output": rows[initial]})
        sym["mode"] = z[0]
    else:  # stepper
        _stepper_setup(source, path, block, n_in, p, sym, params, need_inputs)
        n_out = 1
        K = sym["slots"]
        z = discrete([("state", 2), ("slots", 2 * K)], {"slots": [NEVER] * K + [0.0] * K})
    return BlockModel(block, n_in, n_out, p, z, xc, sym)


def _mode_gain(source, key, value, n_out, n_in) -> np.ndarray:
    """One mode's gain matrix (n_out x n_in); zero for a mode without one."""
    if value is None:
        return np.zeros((n_out, n_in))
    g = np.array(value, dtype=float)
    if g.ndim < 2 and n_out == 1:
        g = g.reshape(1, -1)
    if g.shape != (n_out, n_in):
        raise ModelError(
            source, key, f"expected a {n_out} x {n_in} matrix ({n_out} outputs, {n_in} inputs), got shape {g.shape}"
        )
    return g


# ---- linear blocks ----------------------------------------------------------------------
def _linear_realisation(source, path, block, params, n_in):
    """(A, B, C, D) of a state_space, transfer_function or lead_lag block, in parameters."""
    s, name = block.settings, block.name
    if block.kind == "state_space":
        mats = {k: _param(params, f"{name}.{k}", np.atleast_2d(np.array(s[k], dtype=float))) for k in s}
        D = mats.get("d", ca.SX.zeros(mats["c"].shape[0], mats["b"].shape[1]))
        return mats["a"], mats["b"], mats["c"], D
    if n_in != 1:
        raise ModelError(source, f"{path}.inputs", f"a {block.kind} block takes one scalar input, got {n_in}")
    if block.kind == "lead_lag":
        num = [s["gain"] * s["lead"], s["gain"]] if s["lead"] else [s["gain"]]
        den = [s["lag"], 1.0] if s["lag"] else [1.0]
        method = s.get("discretize", "tustin" if block.period else None)
    else:
        num, den, method = list(s["num"]), list(s["den"]), s.get("discretize")
    suffix = ""
    if method:
        import scipy.signal

        nz, dz, _ = scipy.signal.cont2discrete(
            (np.array(num, float), np.array(den, float)),
            block.period,
            method="bilinear" if method == "tustin" else "zoh",
        )
        nz = np.ravel(nz)
        lead = np.flatnonzero(np.abs(nz) > 1e-12 * np.max(np.abs(nz)))  # zoh leaves a round-off leading term
        num, den, suffix = nz[lead[0] :] if lead.size else [0.0], np.ravel(dz), "_z"
    num_p = _param(params, f"{name}.num{suffix}", num)
    den_p = _param(params, f"{name}.den{suffix}", den)
    return _canonical(num_p, den_p)


def _canonical(num: ca.SX, den: ca.SX):
    """Controllable canonical form of num/den (highest power first), as scipy.signal.tf2ss."""
    n = den.shape[0] - 1
    a = den[1:] / den[0]
    b = ca.vertcat(ca.SX.zeros(n + 1 - num.shape[0]), num) / den[0]
    D = ca.reshape(b[0], 1, 1)
    if n == 0:
        return ca.SX(0, 0), ca.SX(0, 1), ca.SX(1, 0), D
    A = ca.vertcat(-a.T, ca.horzcat(ca.SX.eye(n - 1), ca.SX.zeros(n - 1, 1))) if n > 1 else -a.T
    B = ca.vertcat(1, ca.SX.zeros(n - 1, 1))
    C = (b[1:] - a * b[0]).T
    return A, B, C, D


# ---- discrete updates -------------------------------------------------------------------
def _apply(b: BlockModel, key: str, u):
    """A setting applied to a vector: matrix product for a matrix, element-wise otherwise."""
    if key not in b.params:
        return 0
    is_matrix = np.ndim(b.block.settings[key]) == 2
    return b.params[key] @ u if is_matrix else b.params[key] * u


def _memoryless(b: BlockModel, u):
    P = b.params
    kind = b.block.kind
    if kind == "gain":
        return _apply(b, "gain", u)
    if kind == "saturation":
        return ca.fmin(ca.fmax(u, P["lower"]), P["upper"])
    if kind == "quantiser":
        return P["step"] * ca.floor(u / P["step"] + 0.5)
    held = b.z[-b.n_out :]  # rate_limit
    return held + ca.fmin(ca.fmax(u - held, -P["max_change"]), P["max_change"])


def _update_memoryless(b, u, clock):
    return _memoryless(b, u)


def _update_pid(b: BlockModel, u, clock):
    T, n, P = b.block.period, b.n_in, b.params
    e = P.get("setpoint", ca.SX.zeros(n)) - u
    integ, e_prev = b.z[:n], b.z[n : 2 * n]
    ki = P.get("ki", 0)
    raw = P["kp"] * e + ki * integ + P.get("kd", 0) * (e - e_prev) / T
    if "limit" in P:
        lim = P["limit"]
        y = ca.fmin(ca.fmax(raw, -lim), lim)
        # clamping anti-windup: hold the integral while the output is limited and the error
        # would drive it further into the limit; let it unwind as soon as the error reverses
        winding = ca.logic_and(ca.fabs(raw) >= lim, ki * e * raw > 0)
        integ_next = ca.if_else(winding, integ, integ + e * T)
    else:
        y, integ_next = raw, integ + e * T
    return ca.vertcat(integ_next, e, y)


def _update_linear(b: BlockModel, u, clock):
    A, B, C, D = b.sym["abcd"]
    ns = A.shape[0]
    s = b.z[:ns]
    return ca.vertcat(A @ s + B @ u, C @ s + D @ u)


def _update_digital_delay(b: BlockModel, u, clock):
    n = b.n_in
    buf = b.z[:-n]  # newest first: [u(k-1), u(k-2), ..., u(k-N)]
    return ca.vertcat(u, buf[:-n], buf[-n:])


def _update_analog_delay(b: BlockModel, u, clock):
    n, m, h = b.n_in, b.sym["lag_ticks"], clock.base_tick
    full = ca.vertcat(u, b.z[: n * (m + 1)])  # newest first: u(t_k), u(t_k - h), ..., u(t_k - (m + 1) h)
    oldest, middle, newest = (full[n * i : n * (i + 1)] for i in (m + 1, m, m - 1))
    return ca.vertcat(full[: n * (m + 1)], oldest, middle, newest, clock.t - (m + 1) * h)


def _update_mode_logic(b: BlockModel, u, clock):
    mode, entered = b.z[0], b.z[1]
    elapsed = (clock.tick - entered) * clock.base_tick
    new_mode, fired = mode, 0
    for src, dst, terms, after in reversed(b.sym["transitions"]):
        cond = mode == src
        for i, op, value in terms:
            cond = ca.logic_and(cond, _OPS[op](u[i], value))
        if after is not None:
            cond = ca.logic_and(cond, elapsed >= after - 1e-9 * max(1.0, after))
        new_mode = ca.if_else(cond, dst, new_mode)
        fired = ca.logic_or(fired, cond)
    rows, n = b.params["mode_output"], b.n_out
    laws = [rows[k, :].T for k in range(rows.shape[0])]
    if "mode_gain" in b.params:
        laws = [law + b.params["mode_gain"][k * n : (k + 1) * n, :] @ u for k, law in enumerate(laws)]
    y = sum(((new_mode == k) * law for k, law in enumerate(laws)), ca.SX.zeros(n))
    return ca.vertcat(new_mode, ca.if_else(fired, clock.tick, entered), y)


# ---- stepper ----------------------------------------------------------------------------
def _stepper_setup(source, path, block, n_in, p, sym, params, need_inputs):
    s, name, T = block.settings, block.name, block.period
    d = float(s["step_time"])
    p["step_angle"] = _param(params, f"{name}.step_angle", s["step_angle"], "rad")
    sym["step_time"] = d
    if "pulse_times" in s:
        times = np.array(s["pulse_times"], dtype=float)
        dirs = np.array(s.get("directions", np.ones_like(times)), dtype=float)
        period = s.get("pulse_period", 0.0)
        reps = 3 if period else 1  # three periods cover every window for the count below
        starts = np.concatenate([times + k * period for k in range(reps)])
        sym["schedule"] = (times, dirs, period, float(s.get("t0", 0.0)))
        most = max(int(np.sum((starts >= t) & (starts < t + T))) for t in starts)
    else:
        if n_in:
            need_inputs(1)
        else:
            p["pulse_rate"] = _param(params, f"{name}.pulse_rate", s["pulse_rate"], "1/s")
        most = math.ceil(T / d - 1e-9)
    sym["slots"] = 1 + most  # the pulse that may still be running, then the new ones


def _update_stepper(b: BlockModel, u, clock):
    K, d, T = b.sym["slots"], b.sym["step_time"], b.block.period
    phase, count = b.z[0], b.z[1]
    starts, dirs = b.z[2 : 2 + K], b.z[2 + K :]
    t = clock.t
    # carry the latest pulse started by now (it may still run); count the others as done
    carry_s, carry_d, done = ca.SX(NEVER), ca.SX(0), ca.SX(0)
    for j in range(K):
        started = starts[j] <= t + 1e-9
        carry_s = ca.if_else(started, starts[j], carry_s)
        carry_d = ca.if_else(started, dirs[j], carry_d)
        done += ca.if_else(started, dirs[j], 0)
    count_next = count + done - carry_d
    if "schedule" in b.sym:
        new_s, new_d = _scheduled_pulses(b, clock, K - 1)
        phase_next = phase
    else:
        rate = b.params["pulse_rate"] if "pulse_rate" in b.params else u[0]
        rate = ca.fmin(ca.fmax(rate, -1 / d), 1 / d)
        a = ca.fabs(rate)
        crossings = ca.floor(phase + a * T)
        a_safe = ca.fmax(a, 1e-300)
        new_s = [ca.if_else(j <= crossings, t + (j - phase) / a_safe, NEVER) for j in range(1, K)]
        new_d = [ca.if_else(j <= crossings, ca.sign(rate), 0) for j in range(1, K)]
        phase_next = phase + a * T - crossings
    return ca.vertcat(phase_next, count_next, carry_s, *new_s, carry_d, *new_d)


def _scheduled_pulses(b: BlockModel, clock: Clock, n: int):
    """Start times and directions of the (at most n) scheduled pulses starting in
    [t_k, t_k + T), T the block period; NEVER and 0 for unused slots."""
    times, dirs, period, t0 = b.sym["schedule"]
    ticks = b.ticks(clock.base_tick)
    w0, w1 = clock.tick * clock.base_tick, (clock.tick + ticks) * clock.base_tick
    if period:
        base = t0 + ca.floor((w0 - t0) / period) * period
        cand = [base + k * period + ti for k in (0, 1) for ti in times]
        cdir = list(dirs) * 2
    else:
        cand, cdir = [t0 + ti for ti in times], list(dirs)
    before = sum((c < w0 for c in cand), ca.SX(0))
    out_s, out_d = [], []
    for j in range(n):
        s = sum(((before + j == i) * c for i, c in enumerate(cand)), ca.SX(0))
        dj = sum(((before + j == i) * cd for i, cd in enumerate(cdir)), ca.SX(0))
        valid = ca.logic_and(ca.logic_and(before + j < len(cand), s < w1), s >= t0)
        out_s.append(ca.if_else(valid, s, NEVER))
        out_d.append(ca.if_else(valid, dj, 0))
    return out_s, out_d


def _stepper_pulses(b: BlockModel):
    K = b.sym["slots"]
    return b.z[2 : 2 + K], b.z[2 + K :]


def _stepper_angle(b: BlockModel, t):
    d = b.sym["step_time"]
    starts, dirs = _stepper_pulses(b)
    progress = ca.fmin(ca.fmax((t - starts) / d, 0), 1)
    return b.params["step_angle"] * (b.z[1] + ca.dot(dirs, progress))


# ---- outputs ------------------------------------------------------------------------------
def _output_held(b: BlockModel, u, t):
    return b.z[-b.n_out :]


def _output_memoryless(b: BlockModel, u, t):
    return _memoryless(b, u) if b.block.period == 0 else _output_held(b, u, t)


def _output_linear(b: BlockModel, u, t):
    if b.block.period:
        return _output_held(b, u, t)
    _, _, C, D = b.sym["abcd"]
    return C @ b.xc + D @ u


def _output_analog_delay(b: BlockModel, u, t):
    n = b.n_in
    held = b.z[n * (b.sym["lag_ticks"] + 1) :]
    u0, u1, u2, oldest = held[:n], held[n : 2 * n], held[2 * n : 3 * n], held[3 * n]
    s = (t - b.sym["delay"] - oldest) / b.sym["base_tick"]  # in [1 - f, 2 - f] inside the tick
    return ca.if_else(s < 1, u0 + s * (u1 - u0), u1 + (s - 1) * (u2 - u1))


def _output_stepper(b: BlockModel, u, t):
    d = b.sym["step_time"]
    starts, dirs = _stepper_pulses(b)
    running = ca.logic_and(t >= starts, t < starts + d)
    return b.params["step_angle"] / d * ca.dot(dirs, running)


_UPDATES = {
    "gain": _update_memoryless,
    "saturation": _update_memoryless,
    "quantiser": _update_memoryless,
    "rate_limit": _update_memoryless,
    "pid": _update_pid,
    "state_space": _update_linear,
    "transfer_function": _update_linear,
    "lead_lag": _update_linear,
    "digital_delay": _update_digital_delay,
    "analog_delay": _update_analog_delay,
    "mode_logic": _update_mode_logic,
    "stepper": _update_stepper,
}
_OUTPUTS = {
    "gain": _output_memoryless,
    "saturation": _output_memoryless,
    "quantiser": _output_held,
    "rate_limit": _output_held,
    "pid": _output_held,
    "state_space": _output_linear,
    "transfer_function": _output_linear,
    "lead_lag": _output_linear,
    "digital_delay": _output_held,
    "analog_delay": _output_analog_delay,
    "mode_logic": _output_held,
    "stepper": _output_stepper,
}
