"""Controller blocks as CasADi expressions: the machinery shared by every block kind.

Every block has a sample period T (s), a whole multiple of the base tick h, or 0
(continuous). A sampled block keeps discrete states (in zd): an internal state and, for
most kinds, its held output. At each of its sampling instants it reads its inputs (all
``inputs`` concatenated into one vector u) and computes its next discrete state; between
instants the output is held (zero-order hold), or, for the analog delay and the stepper,
is a closed-form function of t inside the interval. A continuous block keeps its states in
x (states ``<block>.state``); its output is an algebraic function of x, t and its inputs.
Numeric settings are parameters ``<block>.<setting>`` so tuning needs no regeneration
(the exceptions are named in each kind's docstring).

A kind is one subclass of `BlockKind`, registered with `register`: it declares its
settings (`Setting`), whether a period of 0 is allowed, its own checks, its states and
parameters (`BlockKind.declare`), its discrete update, its output and its extra outputs.
The kinds live by family in `memoryless`, `linear`, `delay`, `mode_logic` and `stepper`;
`KINDS` maps each kind's name to its class.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import casadi as ca
import numpy as np

from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.equations.symbols import Output, SymbolTable

# what the discrete states that the kinds declare (`BlockKind.declare_discrete`) hold
DISCRETE_STATES = {
    "state": "internal state",
    "output": "held output (zero-order hold between its sampling instants)",
    "history": "recorded input samples",
    "held": "interpolation data of the held interval",
    "slots": "queued step pulses (start times, then directions)",
}


@dataclass(frozen=True)
class Block:
    """A controller block as described: one instance of a kind of `KINDS`.

    Parameters
    ----------
    name : str
        The block's name (an identifier); its signals are ``<name>.output`` and others.
    kind : str
        A key of `KINDS`, e.g. ``"pid"``.
    period : float
        Sample period (s), a whole multiple of the base tick; 0 for a continuous block.
    inputs : tuple of str
        Signals read, concatenated into one input vector (``label`` or ``label[i]``).
    drives : tuple of str
        Plant inputs driven by the block's output.
    settings : dict
        The kind's settings (see the kind's class docstring).
    """

    name: str
    kind: str
    period: float
    inputs: tuple[str, ...]
    drives: tuple[str, ...]
    settings: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Setting:
    """How a kind reads one of its settings; the generic checks of `BlockKind.validate`.

    Parameters
    ----------
    required : bool
        The block must give it.
    numeric : bool
        A number or a numeric matrix of finite numbers (else the kind's own check reads it).
    unit : str
        Its SI unit where fixed (the unit of its parameter, if it becomes one); ``""`` when it
        is that of the block's signals, or a count.
    positive : bool
        A number > 0.
    least : int or None
        A whole number >= ``least``.
    doc : str
        What it is, in words: the description of its parameter.
    of_output : bool
        In the unit of the block's output (where what the block drives fixes it).
    """

    required: bool = False
    numeric: bool = True
    unit: str = ""
    positive: bool = False
    least: int | None = None
    doc: str = ""
    of_output: bool = False


class Clock(NamedTuple):
    """The sampling instant of an update: time t (s) = tick * base_tick."""

    t: ca.SX
    tick: ca.SX
    base_tick: float


@dataclass(frozen=True)
class Scope:
    """Where a block being built declares its symbols, and how its errors name the key.

    Parameters
    ----------
    source : str
        The model file, for error messages.
    path : str
        The block's key path, e.g. ``block[3]``.
    x, zd, params : SymbolTable
        Continuous states, discrete states and parameters of the system.
    base_tick : float
        The system's base tick h (s).
    output_unit : str
        The SI unit of the block's output where what it drives fixes it, else ``""``.
    """

    source: str
    path: str
    x: SymbolTable
    zd: SymbolTable
    params: SymbolTable
    base_tick: float
    output_unit: str = ""

    def error(self, key: str, problem: str) -> ModelError:
        """The error about the block's setting ``key``."""
        return ModelError(self.source, f"{self.path}.{key}", problem)


class BlockKind(ABC):
    """One kind of controller block; an instance is one block of it built into a system.

    A subclass declares the class attributes below and implements `declare`, `update` and
    `output` (and `derivative` if it has continuous states, `extra_outputs` if it has more
    outputs than ``<block>.output``); `register` adds it to `KINDS`. A kind whose law has a
    zero or no derivative where a control engineer linearises something else (a quantiser, a
    rate-commanded stepper) also gives `linear_update` / `linear_output` and `surrogate`: the
    linear analyses (linearisation, Bode, frequency-domain jitter, margins, the frequency-domain
    tuner) use them, the simulation never does.

    Attributes
    ----------
    kind : str
        The name of the kind in descriptions (``kind = "..."``).
    settings : dict of str to Setting
        Its settings, in the order of their generic checks.
    may_be_continuous, may_be_sampled : bool
        Whether a period of 0, and a period > 0, are allowed.
    block : Block
        The block described.
    n_in, n_out : int
        Scalar inputs and outputs.
    z : casadi.SX
        Its discrete states (contiguous in zd, updated at its instants); empty if none.
    xc : casadi.SX
        Its continuous states (in x); empty if none.
    """

    kind: ClassVar[str]
    settings: ClassVar[dict[str, Setting]]
    may_be_continuous: ClassVar[bool] = False
    may_be_sampled: ClassVar[bool] = True

    def __init__(self, block: Block, n_in: int, scope: Scope):
        self.block, self.n_in, self.n_out = block, n_in, n_in
        self.z, self.xc = ca.SX(0, 1), ca.SX(0, 1)
        self.declare(scope)

    # ---- description ------------------------------------------------------------------
    @classmethod
    def validate(cls, source: str, path: str, block: Block) -> None:
        """Check the period and settings of ``block`` (generic checks, then `check`).

        Raises
        ------
        ModelError
            Naming the key (``<path>.period``, ``<path>.<setting>``) and the problem.
        """
        if block.period != 0 and not cls.may_be_sampled:
            article = "an" if cls.kind[0] in "aeiou" else "a"
            raise ModelError(source, f"{path}.period", f"{article} {cls.kind} is continuous: give period = 0")
        if block.period == 0 and not cls.may_be_continuous:
            continuous = sorted(k for k, c in KINDS.items() if c.may_be_continuous)
            raise ModelError(
                source,
                f"{path}.period",
                f"a {cls.kind} block needs a sample period > 0 (continuous kinds: {', '.join(continuous)})",
            )
        for key in block.settings:
            if key not in cls.settings:
                raise ModelError(source, f"{path}.{key}", f"unknown setting for a {cls.kind} block")
        for key, setting in cls.settings.items():
            if setting.required and key not in block.settings:
                raise ModelError(source, f"{path}.{key}", f"missing required setting of a {cls.kind} block")
        for key, value in block.settings.items():
            if not cls.settings[key].numeric:
                continue
            try:
                arr = np.array(value, dtype=float)
            except (TypeError, ValueError):
                raise ModelError(
                    source, f"{path}.{key}", f"expected a number or a numeric matrix, got {value!r}"
                ) from None
            if not np.all(np.isfinite(arr)):
                raise ModelError(source, f"{path}.{key}", "expected finite numbers")
        for key, setting in cls.settings.items():
            if key not in block.settings:
                continue
            if setting.positive:
                check_positive(source, f"{path}.{key}", block.settings[key])
            if setting.least is not None:
                check_whole(source, f"{path}.{key}", block.settings[key], setting.least)
        cls.check(source, path, block)

    @classmethod  # noqa: B027 (an optional hook, empty by default)
    def check(cls, source: str, path: str, block: Block) -> None:
        """The kind's own checks of ``block``, after the generic ones (none by default)."""

    # ---- symbols and laws -------------------------------------------------------------
    @abstractmethod
    def declare(self, scope: Scope) -> None:
        """Declare the block's parameters and states in ``scope``; set n_out, z, xc."""

    @abstractmethod
    def update(self, u: ca.SX, clock: Clock) -> ca.SX:
        """Next discrete state at a sampling instant, given the input vector ``u``."""

    @abstractmethod
    def output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        """The output ``<block>.output`` as an expression of (t, x, zd, inputs)."""

    def derivative(self, u: ca.SX) -> ca.SX:
        """Time derivative of the continuous states (none by default)."""
        return ca.SX(0, 1)

    # ---- the linear surrogate (frequency-domain analysis only; the time domain runs the laws above)
    @property
    def surrogate(self) -> str:
        """What the block's linear surrogate is, in words; ``""`` for none (its laws are their own
        linearisation)."""
        return ""

    def linear_update(self, u: ca.SX, clock: Clock) -> ca.SX:
        """The next discrete state under the block's linear surrogate (`surrogate`): what a control
        engineer linearises instead of a law whose derivative is zero or absent; default `update`."""
        return self.update(u, clock)

    def linear_output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        """The output ``<block>.output`` under the block's linear surrogate; default `output`."""
        return self.output(u, t)

    def extra_outputs(self, t: ca.SX) -> list[Output]:
        """Outputs besides ``<block>.output``; none by default."""
        return []

    def describe(self, what: str) -> str:
        """The description of one of the block's signals: ``<block> (<kind> block): <what>``."""
        return f"{self.block.name} ({self.kind} block): {what}"

    @property
    def sampled(self) -> bool:
        """Whether the block has discrete states, updated at its instants."""
        return self.z.shape[0] > 0

    def ticks(self, base_tick: float) -> int:
        """Base ticks between its instants (the analog delay records at every tick)."""
        return max(1, round(self.block.period / base_tick))

    # ---- helpers of the kinds ---------------------------------------------------------
    def parameter(self, scope: Scope, key: str, value: Any, unit: str = "", doc: str = "") -> ca.SX:
        """Declare the parameter ``<block>.<key>`` of nominal ``value`` (a matrix is stored
        column-major and returned as a matrix), described by ``doc`` (default: its setting's)."""
        arr = np.atleast_1d(np.array(value, dtype=float))
        label = f"{self.block.name}.{key}"
        setting = self.settings.get(key)
        description = self.describe(doc or (setting.doc if setting else key))
        if arr.ndim == 1:
            return scope.params.add(label, arr.size, unit, arr, description)
        described = f"{description} ({arr.shape[0]} x {arr.shape[1]}, column by column)"
        sym = scope.params.add(label, arr.size, unit, arr.ravel(order="F"), described)
        return ca.reshape(sym, arr.shape[0], arr.shape[1])

    def setting_unit(self, scope: Scope, key: str) -> str:
        """The SI unit of the parameter of setting ``key``."""
        setting = self.settings[key]
        return scope.output_unit if setting.of_output else setting.unit

    def settings_as_parameters(self, scope: Scope) -> dict[str, ca.SX]:
        """Every setting given, in the given order, as a parameter ``<block>.<setting>`` of its unit."""
        return {
            key: self.parameter(scope, key, value, self.setting_unit(scope, key))
            for key, value in self.block.settings.items()
        }

    def declare_discrete(
        self, scope: Scope, label_sizes: list[tuple[str, int]], nominals: dict[str, Any] | None = None
    ) -> None:
        """Declare the discrete states ``<block>.<label>`` (zero-sized ones left out) as z; the held
        ``output`` in the block's output unit."""
        nominals = nominals or {}
        name = self.block.name
        parts = [
            scope.zd.add(
                f"{name}.{lab}",
                size,
                scope.output_unit if lab == "output" else "",
                nominals.get(lab, 0.0),
                self.describe(DISCRETE_STATES.get(lab, lab)),
            )
            for lab, size in label_sizes
            if size
        ]
        self.z = ca.vertcat(*parts) if parts else ca.SX(0, 1)

    def held(self) -> ca.SX:
        """The held output: the last n_out discrete states."""
        return self.z[-self.n_out :]

    def need_inputs(self, scope: Scope, n: int) -> None:
        """Refuse a block that does not have ``n`` scalar inputs."""
        if self.n_in != n:
            raise scope.error("inputs", f"a {self.kind} block takes {n} scalar input(s), got {self.n_in}")


KINDS: dict[str, type[BlockKind]] = {}


def register(cls: type[BlockKind]) -> type[BlockKind]:
    """Class decorator: add a kind to `KINDS` under ``cls.kind``."""
    if cls.kind in KINDS:
        raise ValueError(f"block kind {cls.kind!r} registered twice ({KINDS[cls.kind].__name__}, {cls.__name__})")
    KINDS[cls.kind] = cls
    return cls


def check_block_settings(source: str, path: str, block: Block) -> None:
    """Validate kind, period and settings of a block; errors name the key.

    Parameters
    ----------
    source : str
        The model file, for error messages.
    path : str
        The block's key path, e.g. ``block[3]``.
    block : Block
        The block described.

    Raises
    ------
    ModelError
        Naming the key (``<path>.kind``, ``<path>.period``, ``<path>.<setting>``).
    """
    if block.kind not in KINDS:
        raise ModelError(source, f"{path}.kind", f"expected one of {', '.join(KINDS)}, got {block.kind!r}")
    KINDS[block.kind].validate(source, path, block)


def build_block(
    source: str,
    path: str,
    block: Block,
    n_in: int,
    x: SymbolTable,
    zd: SymbolTable,
    params: SymbolTable,
    base_tick: float,
    output_unit: str = "",
) -> BlockKind:
    """Declare the states and parameters of a (validated) block with ``n_in`` scalar inputs.

    Parameters
    ----------
    source, path : str
        The model file and the block's key path, for error messages.
    block : Block
        The block described.
    n_in : int
        Scalar inputs (the widths of ``block.inputs`` summed).
    x, zd, params : SymbolTable
        The system's continuous states, discrete states and parameters, added to.
    base_tick : float
        The system's base tick h (s).
    output_unit : str
        The SI unit of its output where what it drives fixes it.

    Returns
    -------
    BlockKind
        The block built: its symbols and laws.

    Raises
    ------
    ModelError
        If the block is invalid (`check_block_settings`; a block built in Python has not been
        checked yet) or does not fit its inputs.
    """
    check_block_settings(source, path, block)
    return KINDS[block.kind](block, n_in, Scope(source, path, x, zd, params, base_tick, output_unit))


# ---- checks shared by the kinds --------------------------------------------------------
def check_whole(source: str, key: str, n: Any, least: int) -> None:
    """Refuse anything but a whole number >= ``least``."""
    if isinstance(n, bool) or not isinstance(n, int) or n < least:
        raise ModelError(source, key, f"expected a whole number >= {least}, got {n!r}")


def check_positive(source: str, key: str, value: Any) -> None:
    """Refuse anything but a (numeric) number > 0."""
    if np.ndim(value) != 0 or float(value) <= 0:
        raise ModelError(source, key, f"expected a positive number, got {value!r}")


def is_numeric(value: Any) -> bool:
    """Whether ``value`` is a number or an array of finite numbers."""
    try:
        return bool(np.all(np.isfinite(np.array(value, dtype=float))))
    except (TypeError, ValueError):
        return False
