"""Small finite-element models of flexible bodies and their cantilevered modal data.

Elements: 3-D Euler-Bernoulli beams (12 DOF, *consistent* mass matrix, no shear
deformation and no cross-section rotary inertia in bending) and lumped masses with
rotary inertia at nodes. Every node carries 6 DOF in the model frame, ordered
(T1, T2, T3, R1, R2, R3); node i owns rows 6 i .. 6 i + 5 (the NASTRAN g-set order for
grids sorted by id). M and K are assembled free-free; the attachment node is
constrained (cantilever) only when the modes are computed.

Units are SI throughout: m, kg, N, s, rad; frequencies in Hz.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from csisynth.modelgen.structure.modal import ModalData, lumped_second_order_invariants, skew


@dataclass(frozen=True)
class BeamSection:
    """Equivalent properties of a uniform beam, SI.

    axial_stiffness          E A, N
    bending_stiffness_y      E I_y, N m^2 (bending in the local x-z plane)
    bending_stiffness_z      E I_z, N m^2 (bending in the local x-y plane)
    torsional_stiffness      G J, N m^2
    mass_per_length          kg/m (structure plus any non-structural mass)
    polar_inertia_per_length mass moment of inertia about the beam axis per length, kg m
    """

    axial_stiffness: float
    bending_stiffness_y: float
    bending_stiffness_z: float
    torsional_stiffness: float
    mass_per_length: float
    polar_inertia_per_length: float


@dataclass(frozen=True)
class FEModel:
    """A free-free finite-element model with named nodes and an attachment node.

    grid_ids     (g,)       node ids, ascending
    coordinates  (g, 3)     node positions in the model frame, m
    mass         (6g, 6g)   mass matrix, SI
    stiffness    (6g, 6g)   stiffness matrix, SI; None when only the modes and the mass are known
                            (no residual flexibility then)
    node_names   name -> node id of the output nodes (the attachment included)
    attachment   name of the node where the body is cantilevered
    units_note   provenance text passed on to :class:`ModalData`
    clamped_grids  further node ids clamped with the attachment node (a multi-grid interface that
                   moves as one rigid body with the attachment node)
    modal_coordinates  number of generalised DOF after the 6g grid DOF: the fixed-interface modes
                   of a Craig-Bampton model, whose grids are its boundary grids (they take no
                   part in rigid-body motion: the constraint modes carry it)
    """

    grid_ids: np.ndarray
    coordinates: np.ndarray
    mass: np.ndarray
    stiffness: np.ndarray | None
    node_names: dict[str, int]
    attachment: str
    units_note: str = field(default="SI")
    clamped_grids: tuple[int, ...] = ()
    modal_coordinates: int = 0

    def index(self, grid_id: int) -> int:
        """Position of a node id in ``grid_ids``; ValueError for an unknown id."""
        i = int(np.searchsorted(self.grid_ids, grid_id))
        if i >= len(self.grid_ids) or self.grid_ids[i] != grid_id:
            raise ValueError(f"unknown grid id {grid_id}")
        return i

    def dofs(self, grid_id: int) -> np.ndarray:
        """The 6 matrix rows of a node (T1, T2, T3, R1, R2, R3)."""
        return 6 * self.index(grid_id) + np.arange(6)

    @property
    def attachment_grid(self) -> int:
        return self.node_names[self.attachment]

    @property
    def interface_grids(self) -> tuple[int, ...]:
        """The clamped nodes: the attachment node first, then ``clamped_grids``."""
        return (self.attachment_grid, *(g for g in self.clamped_grids if g != self.attachment_grid))

    @property
    def free_dofs(self) -> np.ndarray:
        """Rows left when the interface nodes are clamped."""
        clamped = np.concatenate([self.dofs(g) for g in self.interface_grids])
        return np.setdiff1d(np.arange(self.mass.shape[0]), clamped)

    @property
    def positions(self) -> np.ndarray:
        """Node positions relative to the attachment node, m (g, 3)."""
        return self.coordinates - self.coordinates[self.index(self.attachment_grid)]


@dataclass(frozen=True)
class Modes:
    """Cantilevered modes: frequencies (n,) in Hz and mass-normalised shapes (6g, n)
    over all DOF of the model (zero rows at the attachment)."""

    frequency_hz: np.ndarray
    shapes: np.ndarray

    @property
    def eigenvalues(self) -> np.ndarray:
        """omega^2, rad^2/s^2."""
        return (2.0 * np.pi * self.frequency_hz) ** 2


# --- elements -------------------------------------------------------------------------


def _hermite_stiffness(length: float, ei: float) -> np.ndarray:
    """Bending stiffness of a beam in one plane, DOF (v1, theta1, v2, theta2), theta = dv/dx."""
    L = length
    return (
        ei
        / L**3
        * np.array(
            [
                [12, 6 * L, -12, 6 * L],
                [6 * L, 4 * L**2, -6 * L, 2 * L**2],
                [-12, -6 * L, 12, -6 * L],
                [6 * L, 2 * L**2, -6 * L, 4 * L**2],
            ]
        )
    )


def _hermite_mass(length: float, mass_per_length: float) -> np.ndarray:
    """Consistent bending mass in one plane, same DOF as :func:`_hermite_stiffness`."""
    L = length
    return (
        mass_per_length
        * L
        / 420.0
        * np.array(
            [
                [156, 22 * L, 54, -13 * L],
                [22 * L, 4 * L**2, 13 * L, -3 * L**2],
                [54, 13 * L, 156, -22 * L],
                [-13 * L, -3 * L**2, -22 * L, 4 * L**2],
            ]
        )
    )


def _bar(value: float) -> np.ndarray:
    """Two-node bar (axial or torsion) matrix shape [[1, -1], [-1, 1]] scaled by value."""
    return value * np.array([[1.0, -1.0], [-1.0, 1.0]])


# Local DOF indices of the element (u, v, w, rx, ry, rz at node 1, then node 2).
_AXIAL, _TORSION = [0, 6], [3, 9]
_PLANE_XY = [1, 5, 7, 11]  # v, rz: rz = +dv/dx
_PLANE_XZ = [2, 4, 8, 10]  # w, ry: ry = -dw/dx
_FLIP_XZ = np.diag([1.0, -1.0, 1.0, -1.0])


def beam_local_matrices(length: float, section: BeamSection) -> tuple[np.ndarray, np.ndarray]:
    """Stiffness and consistent mass (12 x 12) of a beam in its local axes."""
    k = np.zeros((12, 12))
    m = np.zeros((12, 12))
    s = section
    k[np.ix_(_AXIAL, _AXIAL)] = _bar(s.axial_stiffness / length)
    k[np.ix_(_TORSION, _TORSION)] = _bar(s.torsional_stiffness / length)
    k[np.ix_(_PLANE_XY, _PLANE_XY)] = _hermite_stiffness(length, s.bending_stiffness_z)
    k[np.ix_(_PLANE_XZ, _PLANE_XZ)] = _FLIP_XZ @ _hermite_stiffness(length, s.bending_stiffness_y) @ _FLIP_XZ
    bar_mass = np.array([[2.0, 1.0], [1.0, 2.0]]) * length / 6.0
    m[np.ix_(_AXIAL, _AXIAL)] = s.mass_per_length * bar_mass
    m[np.ix_(_TORSION, _TORSION)] = s.polar_inertia_per_length * bar_mass
    m[np.ix_(_PLANE_XY, _PLANE_XY)] = _hermite_mass(length, s.mass_per_length)
    m[np.ix_(_PLANE_XZ, _PLANE_XZ)] = _FLIP_XZ @ _hermite_mass(length, s.mass_per_length) @ _FLIP_XZ
    return k, m


def beam_axes(start: np.ndarray, end: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """Rows: local x (start -> end), y (in the plane of x and ``orientation``), z = x cross y."""
    x = end - start
    x = x / np.linalg.norm(x)
    z = np.cross(x, orientation)
    if np.linalg.norm(z) < 1e-9 * np.linalg.norm(orientation):
        raise ValueError("beam orientation vector is parallel to the beam axis")
    z = z / np.linalg.norm(z)
    return np.vstack([x, np.cross(z, x), z])


# --- assembly -------------------------------------------------------------------------


class FEModelBuilder:
    """Collects nodes, beams and lumped masses, then assembles an :class:`FEModel`."""

    def __init__(self) -> None:
        self._nodes: dict[int, np.ndarray] = {}
        self._names: dict[str, int] = {}
        self._beams: list[tuple[int, int, BeamSection, np.ndarray]] = []
        self._masses: list[tuple[int, float, np.ndarray]] = []

    def node(self, grid_id: int, position, name: str | None = None) -> int:
        """Add a node at ``position`` (m); a name makes it an output node."""
        if grid_id in self._nodes:
            raise ValueError(f"duplicate grid id {grid_id}")
        self._nodes[grid_id] = np.asarray(position, dtype=float)
        if name is not None:
            self._names[name] = grid_id
        return grid_id

    def beam(self, start: int, end: int, section: BeamSection, orientation=(0.0, 0.0, 1.0)) -> None:
        """A beam between two nodes; ``orientation`` lies in the local x-y plane."""
        self._beams.append((start, end, section, np.asarray(orientation, dtype=float)))

    def lumped_mass(self, grid_id: int, mass: float, inertia=None) -> None:
        """A point mass (kg) with inertia about the node (kg m^2, model axes)."""
        self._masses.append(
            (grid_id, float(mass), np.zeros((3, 3)) if inertia is None else np.asarray(inertia, dtype=float))
        )

    def build(self, attachment: str, units_note: str = "SI") -> FEModel:
        grid_ids = np.array(sorted(self._nodes), dtype=int)
        row = {g: 6 * i for i, g in enumerate(grid_ids)}
        n = 6 * len(grid_ids)
        K = np.zeros((n, n))
        M = np.zeros((n, n))
        for start, end, section, orientation in self._beams:
            p1, p2 = self._nodes[start], self._nodes[end]
            k, m = beam_local_matrices(float(np.linalg.norm(p2 - p1)), section)
            T = np.kron(np.eye(4), beam_axes(p1, p2, orientation))
            idx = np.r_[row[start] : row[start] + 6, row[end] : row[end] + 6]
            K[np.ix_(idx, idx)] += T.T @ k @ T
            M[np.ix_(idx, idx)] += T.T @ m @ T
        for grid_id, mass, inertia in self._masses:
            r = row[grid_id]
            M[r : r + 3, r : r + 3] += mass * np.eye(3)
            M[r + 3 : r + 6, r + 3 : r + 6] += inertia
        return FEModel(
            grid_ids=grid_ids,
            coordinates=np.array([self._nodes[g] for g in grid_ids]),
            mass=0.5 * (M + M.T),
            stiffness=0.5 * (K + K.T),
            node_names=dict(self._names),
            attachment=attachment,
            units_note=units_note,
        )


# --- modes and invariants -------------------------------------------------------------


def cantilever_modes(model: FEModel, max_frequency_hz: float | None = None) -> Modes:
    """Modes with the interface nodes clamped, at or below ``max_frequency_hz`` (all if None).

    Massless DOF (zero rows of a lumped, positive semi-definite mass matrix) are condensed out
    statically, which is exact for them: K_00 x_0 + K_0m x_m = 0. Shapes are mass-normalised
    (scipy.linalg.eigh) and signed so that each mode's largest component is positive, which makes
    the result reproducible.
    """
    if model.stiffness is None:
        raise ValueError("no stiffness matrix: the modes cannot be computed")
    free = model.free_dofs
    K = model.stiffness[np.ix_(free, free)]
    M = model.mass[np.ix_(free, free)]
    massless = ~np.any(M != 0.0, axis=1)
    m, z = np.flatnonzero(~massless), np.flatnonzero(massless)
    recover = np.zeros((z.size, m.size))
    K_mm = K[np.ix_(m, m)]
    if z.size:
        try:
            recover = -scipy.linalg.solve(K[np.ix_(z, z)], K[np.ix_(z, m)], assume_a="sym")
        except np.linalg.LinAlgError:
            raise ValueError("the massless DOF have no stiffness of their own (mechanism)") from None
        K_mm = K_mm + K[np.ix_(m, z)] @ recover
        K_mm = 0.5 * (K_mm + K_mm.T)
    # All eigenpairs (LAPACK sygvd): the bisection driver behind subset_by_value loses the lowest
    # eigenvalues when the stiffnesses span many decades (a soft boom on a stiff truss).
    try:
        eigenvalues, vectors_m = scipy.linalg.eigh(K_mm, M[np.ix_(m, m)])
    except np.linalg.LinAlgError:
        raise ValueError("the mass matrix of the DOF that carry mass is not positive definite") from None
    if eigenvalues[0] <= 0.0:
        raise ValueError(f"non-positive eigenvalue {eigenvalues[0]:.3g}: the clamped model has a mechanism")
    if max_frequency_hz is not None:
        keep = eigenvalues <= (2.0 * np.pi * max_frequency_hz) ** 2
        eigenvalues, vectors_m = eigenvalues[keep], vectors_m[:, keep]
    vectors = np.zeros((free.size, eigenvalues.size))
    vectors[m] = vectors_m
    vectors[z] = recover @ vectors_m
    largest = vectors[np.argmax(np.abs(vectors), axis=0), np.arange(vectors.shape[1])]
    shapes = np.zeros((model.mass.shape[0], eigenvalues.size))
    shapes[free] = vectors * np.sign(largest)
    return Modes(frequency_hz=np.sqrt(eigenvalues) / (2.0 * np.pi), shapes=shapes)


def mass_normalised(mass: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """Shapes scaled so that diag(Phi^T M Phi) = 1 (any prior normalisation, e.g. NASTRAN MAX)."""
    generalised = np.einsum("ik,ij,jk->k", shapes, mass, shapes)
    if np.any(generalised <= 0.0):
        raise ValueError("a mode shape has zero or negative generalised mass")
    return shapes / np.sqrt(generalised)


def rigid_body_modes(model: FEModel) -> np.ndarray:
    """R (6g, 6): node motions for unit translations x, y, z and unit rotations about
    x, y, z of the attachment point (translation of node i under rotation: theta x r_i)."""
    R = np.zeros((model.mass.shape[0], 6))
    R[: 6 * len(model.grid_ids)] = rigid_body_motions(model.positions)
    return R


def rigid_body_motions(positions: np.ndarray) -> np.ndarray:
    """R (6g, 6) of nodes at ``positions`` (g, 3) relative to the reference point, m: unit
    translations x, y, z and unit rotations about x, y, z of that point."""
    R = np.zeros((6 * len(positions), 6))
    for i, r in enumerate(positions):
        R[6 * i : 6 * i + 3, 0:3] = np.eye(3)
        R[6 * i : 6 * i + 3, 3:6] = -skew(r)
        R[6 * i + 3 : 6 * i + 6, 3:6] = np.eye(3)
    return R


def rigid_mass_properties(model: FEModel) -> tuple[float, np.ndarray, np.ndarray]:
    """Mass (kg), first moment about the attachment (kg m) and inertia about it (kg m^2),
    all from the rigid-body mass matrix R^T M R."""
    R = rigid_body_modes(model)
    rigid = R.T @ model.mass @ R
    coupling = -rigid[0:3, 3:6]  # = skew(first moment)
    first_moment = np.array([coupling[2, 1], coupling[0, 2], coupling[1, 0]])
    return float(np.trace(rigid[0:3, 0:3]) / 3.0), first_moment, rigid[3:6, 3:6]


def nodal_translational_masses(model: FEModel) -> np.ndarray:
    """Lumped translational mass per node (g,), kg: row sums of the mass matrix over the
    translational DOF of the same direction (exactly m L / 2 per beam end), averaged over x, y, z."""
    g = len(model.grid_ids)
    rows = model.mass.reshape(g, 6, g, 6)
    return np.mean([rows[:, d, :, d].sum(axis=1) for d in range(3)], axis=0)


def residual_flexibility(model: FEModel, modes: Modes, grid_ids) -> np.ndarray:
    """Static compliance of the modes not kept, at each node (k, 6, 6), SI:
    (K_ff^-1 - Phi diag(omega^-2) Phi^T) restricted to the node's 6 DOF. Zero at the clamped
    interface nodes. None when the model has no stiffness matrix."""
    if model.stiffness is None:
        return None
    free = model.free_dofs
    factor = scipy.linalg.cho_factor(model.stiffness[np.ix_(free, free)])
    out = np.zeros((len(grid_ids), 6, 6))
    where = {dof: i for i, dof in enumerate(free)}
    for k, grid_id in enumerate(grid_ids):
        dofs = model.dofs(grid_id)
        if grid_id in model.interface_grids:
            continue
        unit = np.zeros((free.size, 6))
        unit[[where[d] for d in dofs], np.arange(6)] = 1.0
        static = scipy.linalg.cho_solve(factor, unit)[[where[d] for d in dofs]]
        phi = modes.shapes[dofs]
        out[k] = static - (phi / modes.eigenvalues) @ phi.T
    return 0.5 * (out + out.transpose(0, 2, 1))


def modal_data(model: FEModel, modes: Modes, damping_ratio: float, second_order: bool = True) -> ModalData:
    """Cantilevered modal data of ``model`` in its frame translated to the attachment node.

    ``second_order`` adds the invariants of :func:`modal.lumped_second_order_invariants` from the
    nodal translational masses (cost grows as nodes x modes^2).
    """
    mass, first_moment, inertia = rigid_mass_properties(model)
    R = rigid_body_modes(model)
    m_phi = model.mass @ modes.shapes
    names = tuple(model.node_names)
    grids = [model.node_names[name] for name in names]
    rows = np.array([model.dofs(g) for g in grids])  # (k, 6)
    second = None
    if second_order and not model.modal_coordinates:  # needs the physical DOF of every mass
        g = len(model.grid_ids)
        translations = modes.shapes.reshape(g, 6, -1)[:, 0:3, :]
        second = lumped_second_order_invariants(nodal_translational_masses(model), model.positions, translations)
    return ModalData(
        frequency=modes.frequency_hz.copy(),
        damping=np.full(modes.frequency_hz.shape, float(damping_ratio)),
        mass=mass,
        first_moment=first_moment,
        inertia=inertia,
        translation_participation=R[:, 0:3].T @ m_phi,
        rotation_participation=R[:, 3:6].T @ m_phi,
        node_names=names,
        node_positions=model.positions[[model.index(g) for g in grids]],
        node_translation=modes.shapes[rows[:, 0:3]],
        node_rotation=modes.shapes[rows[:, 3:6]],
        node_residual_flexibility=residual_flexibility(model, modes, grids),
        second_order=second,
        units_note=model.units_note,
    )


def effective_mass_fractions(data: ModalData) -> tuple[np.ndarray, np.ndarray]:
    """Effective modal masses and inertias per mode as fractions of the rigid mass and of the
    diagonal inertia about the attachment: (n, 3) translations x, y, z and (n, 3) rotations.

    With all modes the translational sum is the fraction of the mass that is not on the clamped
    node (the clamped node's share never participates)."""
    translation = data.translation_participation.T**2 / data.mass
    inertia = np.diag(data.inertia)
    # an axis without inertia (point masses on it) has no rotational participation either
    rotation = np.divide(
        data.rotation_participation.T**2, inertia, out=np.zeros_like(data.rotation_participation.T), where=inertia > 0
    )
    return translation, rotation
