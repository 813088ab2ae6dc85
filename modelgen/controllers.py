"""Sampled controller blocks as CasADi expressions.

A block with sample period T keeps an internal state s and a held output y (both
discrete states of the System). At each of its sampling instants it reads its inputs,
computes y and the next s; between instants y is held (zero-order hold). Block gains are
parameters ``<block>.<setting>`` so tuning needs no regeneration.

Kinds: gain, pid (with anti-windup), saturation, state_space (discrete), digital_delay.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import ModelError
from .spec import Block
from .symbols import SymbolTable

# kind -> {setting: required?}
SETTINGS = {
    "gain": {"gain": True},
    "pid": {"kp": True, "ki": False, "kd": False, "limit": False, "setpoint": False},
    "saturation": {"lower": True, "upper": True},
    "state_space": {"a": True, "b": True, "c": True, "d": False},
    "digital_delay": {"samples": True},
}


def check_block_settings(source: str, path: str, block: Block) -> None:
    """Validate kind and settings of a block; errors name the key."""
    if block.kind not in SETTINGS:
        raise ModelError(source, f"{path}.kind", f"expected one of {', '.join(SETTINGS)}, got {block.kind!r}")
    if block.period == 0:
        raise ModelError(source, f"{path}.period", "continuous (period 0) blocks are not available yet; give a sample period")
    allowed = SETTINGS[block.kind]
    for key in block.settings:
        if key not in allowed:
            raise ModelError(source, f"{path}.{key}", f"unknown setting for a {block.kind} block")
    for key, required in allowed.items():
        if required and key not in block.settings:
            raise ModelError(source, f"{path}.{key}", f"missing required setting of a {block.kind} block")
    for key, value in block.settings.items():
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise ModelError(source, f"{path}.{key}", f"expected a number or a numeric matrix, got {value!r}") from None
        if not np.all(np.isfinite(arr)):
            raise ModelError(source, f"{path}.{key}", "expected finite numbers")
    if block.kind == "digital_delay":
        n = block.settings["samples"]
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ModelError(source, f"{path}.samples", f"expected a whole number of samples >= 1, got {n!r}")
    if block.kind == "state_space":
        a, b, c = (np.atleast_2d(np.array(block.settings[k], dtype=float)) for k in "abc")
        if a.shape[0] != a.shape[1] or b.shape[0] != a.shape[0] or c.shape[1] != a.shape[0]:
            raise ModelError(source, f"{path}.a", f"inconsistent state-space sizes a{a.shape} b{b.shape} c{c.shape}")


@dataclass
class BlockModel:
    """Symbols and update law of one block."""

    block: Block
    n_in: int
    state: ca.SX
    output: ca.SX
    params: dict

    def step(self, inp: ca.SX) -> tuple[ca.SX, ca.SX]:
        """(next internal state, output) at a sampling instant, given the input vector."""
        return _LAWS[self.block.kind](self, inp)


def _param(params: SymbolTable, label: str, value, unit: str = "") -> ca.SX:
    arr = np.atleast_1d(np.array(value, dtype=float))
    if arr.ndim == 1:
        return params.add(label, arr.size, unit, arr)
    sym = params.add(label, arr.size, unit, arr.ravel(order="F"))
    return ca.reshape(sym, arr.shape[0], arr.shape[1])


def make_block(block: Block, n_in: int, zd: SymbolTable, params: SymbolTable) -> BlockModel:
    """Declare the discrete states and parameters of a block with ``n_in`` inputs."""
    s = block.settings
    matrix = block.kind == "state_space"
    p = {key: _param(params, f"{block.name}.{key}", np.atleast_2d(value) if matrix else value)
         for key, value in s.items() if key != "samples"}
    if block.kind == "gain":
        gain = np.atleast_1d(np.array(s["gain"], dtype=float))
        n_out, n_state = (gain.shape[0] if gain.ndim == 2 else n_in), 0
    elif block.kind == "pid":
        n_out, n_state = n_in, 2 * n_in
    elif block.kind == "saturation":
        n_out, n_state = n_in, 0
    elif block.kind == "state_space":
        c = np.atleast_2d(np.array(s["c"], dtype=float))
        n_out, n_state = c.shape[0], np.atleast_2d(np.array(s["a"], dtype=float)).shape[0]
    else:  # digital_delay
        n_out, n_state = n_in, n_in * s["samples"]
    state = zd.add(f"{block.name}.state", n_state, "") if n_state else ca.SX(0, 1)
    output = zd.add(f"{block.name}.output", n_out, "")
    return BlockModel(block, n_in, state, output, p)


def _apply(b: BlockModel, key: str, u):
    """A setting applied to a vector: matrix product for a matrix, element-wise otherwise."""
    if key not in b.params:
        return 0
    is_matrix = np.ndim(b.block.settings[key]) == 2
    return b.params[key] @ u if is_matrix else b.params[key] * u


def _gain(b: BlockModel, u):
    return b.state, _apply(b, "gain", u)


def _pid(b: BlockModel, u):
    T = b.block.period
    n = b.n_in
    P = b.params
    setpoint = P.get("setpoint", ca.SX.zeros(n))
    e = setpoint - u
    integ, e_prev = b.state[:n], b.state[n:]
    ki = P.get("ki", 0)
    kd = P.get("kd", 0)
    raw = P["kp"] * e + ki * integ + kd * (e - e_prev) / T
    if "limit" in P:
        lim = P["limit"]
        y = ca.fmin(ca.fmax(raw, -lim), lim)
        # anti-windup: integrate only while the output is not saturated
        integ_next = ca.if_else(ca.fabs(raw) < lim, integ + e * T, integ)
    else:
        y = raw
        integ_next = integ + e * T
    return ca.vertcat(integ_next, e), y


def _saturation(b: BlockModel, u):
    return b.state, ca.fmin(ca.fmax(u, b.params["lower"]), b.params["upper"])


def _state_space(b: BlockModel, u):
    P = b.params
    return P["a"] @ b.state + P["b"] @ u, P["c"] @ b.state + _apply(b, "d", u)


def _digital_delay(b: BlockModel, u):
    n = b.n_in
    buf = b.state  # newest first: [u(k-1), u(k-2), ..., u(k-N)]
    return ca.vertcat(u, buf[:-n]), buf[-n:]


_LAWS = {"gain": _gain, "pid": _pid, "saturation": _saturation, "state_space": _state_space,
         "digital_delay": _digital_delay}
