"""The physical checks of every physical parameter, one set for every path in.

The description parser (`csisynth.modelgen.description.spec`), ``--set`` and scenario files
(`csisynth.runtime.scenario`), Monte Carlo samples (a run whose sample breaks a check fails with its
reason) and the Python API check values with these functions, keyed by the kind of quantity: its
sign, its range, finiteness and a magnitude of at most `MAX_MAGNITUDE` in SI units (a mass of 1e308 kg
is a unit mistake, not a spacecraft); inertia tensors also positive definite with principal moments
that satisfy the triangle inequality. A runtime parameter's kind follows from its label and unit
(`parameter_kind`): ``bus.mass`` [kg] is a mass, ``sad.axis0.damping`` [N m s/rad] a drive damping,
``im.damping[3]`` [1] a modal damping ratio.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from csisynth.modelgen.contract.errors import UserError

__all__ = [
    "MAX_MAGNITUDE",
    "QUANTITIES",
    "PhysicalError",
    "Quantity",
    "check",
    "check_inertia",
    "check_parameters",
    "check_tuned_range",
    "parameter_kind",
]

MAX_MAGNITUDE = 1e12  # SI; beyond it a value is a unit mistake (1e12 kg, 1e12 kg m^2, 1e12 N m/rad)


class PhysicalError(UserError):
    """A physical value out of its range: the message names the parameter (``problem``: the rest)."""

    def __init__(self, name: str, problem: str):
        self.name, self.problem = name, problem
        super().__init__(f"{name}: {problem}" if name else problem)


@dataclass(frozen=True)
class Quantity:
    """A kind of physical value: what it is, its SI unit and its lower bound.

    Parameters
    ----------
    what : str
        The quantity, for messages ("a mass").
    unit : str
        Its SI unit ("kg"; "1" dimensionless).
    sign : str
        "positive" (> 0), "nonnegative" (>= 0), "any", or "switch" (0 or 1 exactly).
    """

    what: str
    unit: str
    sign: str = "positive"


QUANTITIES = {
    "mass": Quantity("a mass", "kg"),
    "moment_of_inertia": Quantity("a moment of inertia", "kg m^2"),
    "product_of_inertia": Quantity("a product of inertia", "kg m^2", "any"),
    "spin_inertia": Quantity("a wheel's spin inertia", "kg m^2"),
    "transverse_inertia": Quantity("a wheel's transverse inertia", "kg m^2", "nonnegative"),
    "length": Quantity("a position", "m", "any"),
    "frequency": Quantity("a frequency", "Hz"),
    "damping_ratio": Quantity("a damping ratio", "1", "nonnegative"),
    "gear_ratio": Quantity("a gear ratio", "1"),
    "stiffness": Quantity("a stiffness", "N m/rad"),
    "damping": Quantity("a damping", "N m s/rad", "nonnegative"),
    "compliance": Quantity("a compliance", "rad/(N m)", "nonnegative"),
    "period": Quantity("a period", "s", "nonnegative"),
    "duration": Quantity("a duration", "s"),
    "switch": Quantity("a switch, 1 on or 0 off", "1", "switch"),
}

# runtime parameters: (last part of the label without index, unit) -> kind
_PARAMETERS = {
    ("mass", "kg"): "mass",
    **{(f"inertia_{a}", "kg m^2"): "moment_of_inertia" for a in ("xx", "yy", "zz")},
    **{(f"inertia_{a}", "kg m^2"): "product_of_inertia" for a in ("xy", "xz", "yz")},
    ("spin_inertia", "kg m^2"): "spin_inertia",
    ("transverse_inertia", "kg m^2"): "transverse_inertia",
    ("center_of_mass", "m"): "length",
    ("frequency", "Hz"): "frequency",
    ("damping", "1"): "damping_ratio",
    ("gear_ratio", "1"): "gear_ratio",
    ("stiffness", "N m/rad"): "stiffness",
    ("damping", "N m s/rad"): "damping",
    ("residual_compliance", "rad/(N m)"): "compliance",
    ("enabled", "1"): "switch",  # a block's commands to the plant (descriptors.block_switch)
    ("gravity_gradient", "1"): "switch",  # the orbit's gravity-gradient torque
}
_INDEX = re.compile(r"\[\d+\]\Z")
_TENSOR = (("xx", "xy", "xz"), ("xy", "yy", "yz"), ("xz", "yz", "zz"))


def check(kind: str, value, name: str = "") -> float:
    """``value`` as a float if it is a valid quantity of ``kind`` (a key of `QUANTITIES`).

    Parameters
    ----------
    kind : str
        The kind of quantity.
    value : float
        The value, in the SI unit of the kind.
    name : str
        What it is called (a label or key path), first in the message.

    Returns
    -------
    float

    Raises
    ------
    PhysicalError
        Not a single finite number, of the wrong sign, or of a magnitude beyond `MAX_MAGNITUDE`.
    """
    q = QUANTITIES[kind]
    if isinstance(value, bool) or np.ndim(value) != 0:
        raise PhysicalError(name, f"expected one number ({q.what}, {q.unit}), got {value!r}")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise PhysicalError(name, f"expected a number ({q.what}, {q.unit}), got {value!r}") from None
    if not np.isfinite(v):
        raise PhysicalError(name, f"expected a finite number ({q.what}, {q.unit}), got {value!r}")
    if q.sign == "positive" and v <= 0:
        raise PhysicalError(name, f"expected a positive number ({q.what}, {q.unit}), got {value!r}")
    if q.sign == "switch" and v not in (0.0, 1.0):
        raise PhysicalError(name, f"expected 1 (on) or 0 (off), or true / false ({q.what}), got {value!r}")
    if q.sign == "nonnegative" and v < 0:
        raise PhysicalError(name, f"expected a number >= 0 ({q.what}, {q.unit}), got {value!r}")
    if abs(v) > MAX_MAGNITUDE:
        raise PhysicalError(name, f"{v:g} {q.unit} is beyond {MAX_MAGNITUDE:.0e} ({q.what}): a unit mistake?")
    return v


def check_inertia(inertia, name: str = "") -> None:
    """Raise `PhysicalError` unless ``inertia`` (3 x 3, kg m^2) is that of a physical body.

    Symmetric, components within `MAX_MAGNITUDE`, positive definite, principal moments satisfying
    the triangle inequality.
    """
    j = np.array(inertia, dtype=float)
    if j.shape != (3, 3) or not np.all(np.isfinite(j)):
        raise PhysicalError(name, "inertia must be a 3x3 matrix of finite numbers (kg m^2)")
    if np.max(np.abs(j)) > MAX_MAGNITUDE:
        raise PhysicalError(name, f"inertia beyond {MAX_MAGNITUDE:.0e} kg m^2: a unit mistake?")
    if np.max(np.abs(j - j.T)) > 1e-9 * max(1.0, np.max(np.abs(j))):
        raise PhysicalError(name, "inertia must be symmetric")
    eig = np.linalg.eigvalsh(j)
    if eig[0] <= 0:
        raise PhysicalError(name, f"inertia is not positive definite (principal moments {eig.round(6).tolist()})")
    if eig[2] > eig[0] + eig[1] + 1e-9 * eig[2]:
        raise PhysicalError(name, "principal moments violate the triangle inequality (not a physical body)")


def parameter_kind(label: str, unit: str) -> str | None:
    """The kind (a key of `QUANTITIES`) of the runtime parameter ``label`` of ``unit``, or None (a gain,
    a block setting: no physical check)."""
    return _PARAMETERS.get((_INDEX.sub("", label).rpartition(".")[2], unit))


def check_parameters(table, p) -> None:
    """Raise `PhysicalError` naming the first parameter of ``p`` out of its range.

    Parameters
    ----------
    table : csisynth.modelgen.contract.tables.SignalTable
        The parameter table (labels and units).
    p : numpy.ndarray
        A parameter vector of ``table``'s layout, SI units.
    """
    tensors: dict[str, dict[str, float]] = {}
    for e in table.entries:
        kind = parameter_kind(e.label, e.unit)
        if kind is None:
            continue
        for label, value in zip(e.scalar_labels(), p[e.slice]):
            check(kind, value, f"parameter {label}")
        owner, _, last = e.label.rpartition(".")
        if kind.endswith("_of_inertia") and e.size == 1:
            tensors.setdefault(owner, {})[last.removeprefix("inertia_")] = float(p[e.offset])
    for owner, parts in tensors.items():
        if len(parts) == 6:
            check_inertia([[parts[c] for c in row] for row in _TENSOR], f"parameters {owner}.inertia_*")


def check_tuned_range(table, label: str, lower: float, upper: float) -> None:
    """Raise `PhysicalError` unless a tuner may move the parameter ``label`` (a scalar label of ``table``)
    within [``lower``, ``upper``]: both ends within its kind's range (a modal frequency stays positive, a
    mass too), and not a switch, which has nothing between its 0 and its 1.

    Parameters
    ----------
    table : csisynth.modelgen.contract.tables.SignalTable
        The parameter table (labels and units).
    label : str
        The tuned parameter's scalar label.
    lower, upper : float
        Its range, in its SI unit.
    """
    kind = parameter_kind(label, table.owner(label).unit)
    if kind == "switch":
        raise PhysicalError(f"tuned parameter {label}", f"{QUANTITIES[kind].what}: nothing to tune between them")
    for end in (lower, upper) if kind else ():
        check(kind, end, f"tuned parameter {label}, range end")
