"""A compiled System loaded from its manifest: read-only, shared by every run in a process.

Needs no model sources: only ``manifest.json``, the shared library and the serialised graphs
in ``generated/<system>/``.
"""

from __future__ import annotations

from functools import cached_property
from pathlib import Path

import casadi as ca
import numpy as np

from csisynth.modelgen.contract import toolchain
from csisynth.modelgen.contract.errors import PlantError
from csisynth.modelgen.contract.manifest import Manifest
from csisynth.modelgen.contract.tables import SignalTable

__all__ = ["Plant", "PlantError"]


class Plant:
    """The compiled functions of a generated system and the labels of their vectors.

    Parameters
    ----------
    directory : str or Path
        The system's folder ``generated/<system>/`` (manifest, library, serialised graphs).

    Attributes
    ----------
    manifest : Manifest
        What the compiler recorded (:class:`csisynth.modelgen.contract.manifest.Manifest`).
    name : str
        The system's name.
    base_tick : float
        Base sampling period, s.
    states, discrete, inputs, parameters, outputs : SignalTable
        Layouts of x, zd, u, p and y, by label.
    blocks : tuple of BlockDescriptor
    drivers : tuple of DriverDescriptor

    Raises
    ------
    PlantError
        No generated system there, a manifest of another version or malformed, a library
        missing or of another model, or built for a processor with fused multiply-add on
        one without.
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory).resolve()
        mf = self.directory / "manifest.json"
        if not mf.is_file():
            raise PlantError(f"{mf}: no generated system here; run 'csi generate' (or 'make generate') first")
        self.manifest = m = Manifest.from_json(mf)
        self.library = self.directory / m.library
        if not self.library.is_file() or m.model_hash[:12] not in self.library.name:
            raise PlantError(f"{self.library}: library missing or not of this manifest; regenerate")
        if not toolchain.runs_here(m.cflags):
            raise PlantError(
                f"{self.library}: built for a processor with fused multiply-add, which this one lacks; regenerate here"
            )
        self.name = m.system
        self.base_tick = m.base_tick
        self.states: SignalTable = m.states
        self.discrete: SignalTable = m.discrete_states
        self.inputs: SignalTable = m.inputs
        self.parameters: SignalTable = m.parameters
        self.outputs: SignalTable = m.outputs
        self.blocks = m.blocks
        self.drivers = m.drivers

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
    def surrogates(self) -> dict[str, str]:
        """The blocks the linear analyses take under their linear surrogates, and what each is in words
        (`BlockDescriptor.surrogate`); empty when none."""
        return {b.name: b.surrogate for b in self.blocks if b.surrogate}

    def linear_graph(self, name: str) -> ca.Function:
        """The graph ``name`` (``ode``, ``outputs``, ``update``) of the system under its blocks' linear
        surrogates (``linear_<name>``): what linearisation, Bode, frequency-domain jitter, margins and the
        frequency-domain tuner differentiate; the graph itself for a system without surrogates."""
        return self.graph(f"linear_{name}" if self.surrogates else name)

    @cached_property
    def linear_output_graph(self) -> ca.Function:
        """:attr:`output_graph` under the blocks' linear surrogates (`linear_graph`)."""
        return self.linear_graph("outputs").slice("y", list(range(5)), [0])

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

    def xdot_at(self, times, x, zd, u, p) -> np.ndarray:
        """(N, n_x): :meth:`xdot` at each of the N ``times`` (s) at one state (x, zd, u, p), in one call
        of the ode mapped over the times (the same C per column: the same numbers as N calls)."""
        times = np.asarray(times, dtype=float).reshape(1, -1)
        return np.ascontiguousarray(
            np.array(self.ode.map(times.shape[1])(times, x, [], np.concatenate([p, zd, u]), [])[0]).T
        )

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

    @cached_property
    def _state_jacobian_times_fn(self) -> ca.Function:
        t, x, v = ca.MX.sym("t"), ca.MX.sym("x", self.states.size), ca.MX.sym("v", self.states.size)
        pa = ca.MX.sym("pa", self.parameters.size + self.discrete.size + self.inputs.size)
        f = self.ode(t, x, ca.MX(0, 1), pa, ca.MX(0, 1))[0]
        return ca.Function("state_jacobian_times", [t, x, pa, v], [ca.jtimes(f, x, v)])

    def state_jacobian_times(self, t, x, zd, u, p, v) -> np.ndarray:
        """d(xdot)/dx v, exact (one forward derivative through the generated fwd1_ode): (n_x,)."""
        return np.array(self._state_jacobian_times_fn(t, x, np.concatenate([p, zd, u]), v)).ravel()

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
