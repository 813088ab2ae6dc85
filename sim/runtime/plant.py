"""A compiled System loaded from its manifest: read-only, shared by every run in a process.

Needs no model sources: only ``manifest.json``, the shared library and the serialised graphs
in ``generated/<system>/``.
"""

from __future__ import annotations

import difflib
import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np

from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.contract.errors import UserError

SUPPORTED_MANIFEST = 1


class PlantError(UserError):
    """A user-facing problem with a generated system or a name looked up in it."""


@dataclass(frozen=True)
class Entry:
    label: str
    offset: int
    size: int
    unit: str
    nominal: tuple[float, ...] = ()

    @property
    def slice(self) -> slice:
        return slice(self.offset, self.offset + self.size)


class Table:
    """Labelled layout of one vector (states, inputs, parameters or outputs)."""

    def __init__(self, kind: str, entries: list[dict]):
        self.kind = kind
        self.entries = [
            Entry(e["label"], e["offset"], e["size"], e["unit"], tuple(e.get("nominal", ()))) for e in entries
        ]
        self.by_label = {e.label: e for e in self.entries}
        self.size = sum(e.size for e in self.entries)

    def __contains__(self, label: str) -> bool:
        return label in self.by_label or label.split("[")[0] in self.by_label

    def entry(self, label: str) -> Entry:
        try:
            return self.by_label[label]
        except KeyError:
            raise PlantError(self.unknown(label)) from None

    def unknown(self, label: str) -> str:
        names = list(dict.fromkeys(list(self.by_label) + self.scalar_labels()))
        close = difflib.get_close_matches(label, names, n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        return f"unknown {self.kind} {label!r}{hint}"

    def index(self, label: str) -> int | slice:
        """Index of ``name`` (a slice) or ``name[i]`` (an int) in the vector; labels that
        carry their own index (``im.damping[3]``, one parameter each) match as they are."""
        if label in self.by_label:
            return self.by_label[label].slice
        base, _, rest = label.partition("[")
        e = self.entry(base)
        if not rest:
            return e.slice
        try:
            i = int(rest.rstrip("]"))
        except ValueError:
            raise PlantError(f"bad index in {self.kind} {label!r}") from None
        if not 0 <= i < e.size:
            raise PlantError(f"{self.kind} {label!r}: index out of range (size {e.size})")
        return e.offset + i

    def scalar_index(self, label: str) -> int:
        """Index of one scalar (``name[i]``, or a size-1 ``name``)."""
        i = self.index(label)
        if isinstance(i, slice):
            if i.stop - i.start != 1:
                raise PlantError(f"{label!r}: give a scalar {self.kind} (e.g. '{label}[0]')")
            i = i.start
        return i

    def scalar_labels(self) -> list[str]:
        out = []
        for e in self.entries:
            out += [e.label] if e.size == 1 else [f"{e.label}[{i}]" for i in range(e.size)]
        return out

    def nominal(self) -> np.ndarray:
        v = np.zeros(self.size)
        for e in self.entries:
            if e.nominal:
                v[e.slice] = e.nominal
        return v

    def vector(self, values: dict[str, float | np.ndarray] | None = None, base: np.ndarray | None = None) -> np.ndarray:
        """The nominal vector (or ``base``) with ``values`` set by label."""
        v = self.nominal() if base is None else np.array(base, dtype=float)
        for label, value in (values or {}).items():
            idx = self.index(label)
            v[idx] = value
        return v


class Plant:
    """The compiled functions of a generated system and the labels of their vectors."""

    def __init__(self, directory: str | Path):
        self.directory = Path(directory).resolve()
        mf = self.directory / "manifest.json"
        try:
            self.manifest = json.loads(mf.read_text())
        except FileNotFoundError:
            raise PlantError(f"{mf}: no generated system here; run 'csi generate' (or 'make generate') first") from None
        except (OSError, json.JSONDecodeError) as exc:
            raise PlantError(f"{mf}: unreadable manifest ({exc})") from None
        if self.manifest.get("manifest_version") != SUPPORTED_MANIFEST:
            raise PlantError(f"{mf}: manifest version {self.manifest.get('manifest_version')} not supported")
        self.library = self.directory / self.manifest["library"]
        if not self.library.is_file() or self.manifest["model_hash"][:12] not in self.library.name:
            raise PlantError(f"{self.library}: library missing or not of this manifest; regenerate")
        if "-mfma" in self.manifest.get("cflags", []) and not codegen.fma_flags():
            raise PlantError(
                f"{self.library}: built for a processor with fused multiply-add, which this one lacks; regenerate here"
            )
        m = self.manifest
        self.name = m["system"]
        self.base_tick = float(m["base_tick"])
        self.states = Table("state", m["states"])
        self.discrete = Table("discrete state", m["discrete_states"])
        self.inputs = Table("input", m["inputs"])
        self.parameters = Table("parameter", m["parameters"])
        self.outputs = Table("output", m["outputs"])
        self.blocks = m["blocks"]
        self.drivers = m["drivers"]

    def function(self, name: str) -> ca.Function:
        """A compiled Function of the system (C, through casadi.external)."""
        return ca.external(name, str(self.library))

    def graph(self, name: str) -> ca.Function:
        """The same Function as a CasADi graph, differentiable to any order (slower to evaluate)."""
        path = self.directory / f"{name}.casadi"
        if not path.is_file():
            raise PlantError(f"{path}: missing; regenerate the system")
        return ca.Function.load(str(path))

    @cached_property
    def ode(self) -> ca.Function:
        return self.function("ode")

    @cached_property
    def output_fn(self) -> ca.Function:
        """outputs(t, x, zd, u, p) -> y (the library's outputs also give xdot, for the tick loop)."""
        return self.function("outputs").slice("y", list(range(5)), [0])

    @cached_property
    def output_graph(self) -> ca.Function:
        """:attr:`output_fn` as a CasADi graph, differentiable to any order."""
        return self.graph("outputs").slice("y", list(range(5)), [0])

    @cached_property
    def update_fn(self) -> ca.Function:
        return self.function("update")

    @cached_property
    def mass_matrix_fn(self) -> ca.Function:
        return self.function("mass_matrix")

    # ---- numeric evaluation ---------------------------------------------------
    def xdot(self, t, x, zd, u, p) -> np.ndarray:
        return np.array(self.ode(t, x, [], np.concatenate([p, zd, u]), [])[0]).ravel()

    def y(self, t, x, zd, u, p) -> np.ndarray:
        return np.array(self.output_fn(t, x, zd, u, p)).ravel()

    def output(self, label: str, t, x, zd, u, p) -> np.ndarray:
        return self.y(t, x, zd, u, p)[self.outputs.index(label)]

    def update(self, t, tick, x, zd, u, p) -> np.ndarray:
        return np.array(self.update_fn(t, tick, x, zd, u, p)).ravel()

    @cached_property
    def _state_jacobian_fn(self) -> ca.Function:
        t, x = ca.MX.sym("t"), ca.MX.sym("x", self.states.size)
        pa = ca.MX.sym("pa", self.parameters.size + self.discrete.size + self.inputs.size)
        f = self.ode(t, x, ca.MX(0, 1), pa, ca.MX(0, 1))[0]
        return ca.Function("state_jacobian", [t, x, pa], [ca.jacobian(f, x)])

    def state_jacobian(self, t, x, zd, u, p) -> np.ndarray:
        """d(xdot)/dx, exact (forward AD through the generated fwd1_ode)."""
        return np.array(self._state_jacobian_fn(t, x, np.concatenate([p, zd, u])))

    def mass_matrix(self, t, x, zd, u, p) -> np.ndarray:
        return np.array(self.mass_matrix_fn(t, x, zd, u, p))

    def check_mass_matrix(self, x, p) -> None:
        """Raise PlantError if the mass matrix at (x, p) is not positive definite."""
        M = self.mass_matrix(0.0, x, self.discrete.nominal(), self.inputs.nominal(), p)
        eig = np.linalg.eigvalsh(0.5 * (M + M.T))
        if eig[0] <= 0:
            raise PlantError(
                f"{self.name}: mass matrix not positive definite with these parameters "
                f"(smallest eigenvalue {eig[0]:.3g}); check masses and inertias"
            )
