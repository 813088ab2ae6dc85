"""Modal data of one flexible body: the invariants the equations of motion need.

Everything is expressed in the body frame, whose origin is the attachment point
(the node where the body is cantilevered to its parent). Units are SI: kg, m, s;
frequencies in Hz. Mode shapes are mass-normalised (Phi^T M Phi = I).

The first-order invariants (mass, first moment, inertia, participation matrices)
come from the finite-element mass matrix. The second-order invariants, needed only
with ``second_order_terms = true``, come from a lumped translational mass per node
(:func:`lumped_second_order_invariants`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class SecondOrderInvariants:
    """Integrals that make the mass properties depend on the deformation.

    a[k]    = sum_i m_i skew(rho_i)^T skew(phi_ik)            (n, 3, 3)
    b[k, l] = sum_i m_i skew(phi_ik)^T skew(phi_il)           (n, n, 3, 3)
    c[k]    = sum_i m_i skew(phi_ik) phi_i                    (n, 3, n)
    so that J(eta) = J + sum_k eta_k (a_k + a_k^T) + sum_kl eta_k eta_l b_kl and
    H(eta) = H + sum_k eta_k c_k.
    """

    a: np.ndarray
    b: np.ndarray
    c: np.ndarray


@dataclass(frozen=True)
class ModalData:
    """Cantilevered modes of a flexible body and its rigid mass properties.

    frequency            (n,)      natural frequencies of the cantilevered modes, Hz
    damping              (n,)      modal damping ratios
    mass                           total mass, kg
    first_moment         (3,)      integral of rho dm about the attachment point, kg m
    inertia              (3, 3)    inertia about the attachment point, kg m^2
    translation_participation (3, n)  integral of Phi dm, kg^0.5
    rotation_participation    (3, n)  integral of rho x Phi dm about the attachment, kg^0.5 m
    node_names           (k,)      names of the output / attachment nodes
    node_positions       (k, 3)    undeformed node positions, m
    node_translation     (k, 3, n) mode-shape translations at the nodes, m kg^-0.5
    node_rotation        (k, 3, n) mode-shape rotations at the nodes, rad kg^-0.5
    node_residual_flexibility (k, 6, 6) static compliance of the truncated modes at
                                   each node (translations then rotations), SI
    second_order         optional :class:`SecondOrderInvariants`
    units_note           free text kept for the data sheet (source units, origin)
    sources              lines for the data sheet: which file gave which ingredient and the
                         consistency checks it passed (``csi modes`` prints them)
    """

    frequency: np.ndarray
    damping: np.ndarray
    mass: float
    first_moment: np.ndarray
    inertia: np.ndarray
    translation_participation: np.ndarray
    rotation_participation: np.ndarray
    node_names: tuple[str, ...]
    node_positions: np.ndarray
    node_translation: np.ndarray
    node_rotation: np.ndarray
    node_residual_flexibility: np.ndarray | None = None
    second_order: SecondOrderInvariants | None = None
    units_note: str = field(default="SI")
    sources: tuple[str, ...] = ()

    @property
    def n_modes(self) -> int:
        return int(self.frequency.shape[0])

    def node_index(self, name: str) -> int:
        return self.node_names.index(name)

    def check_shapes(self) -> list[str]:
        """Return a list of 'field: expected shape' problems (empty when consistent)."""
        n, k = self.n_modes, len(self.node_names)
        expected = {
            "damping": (n,),
            "first_moment": (3,),
            "inertia": (3, 3),
            "translation_participation": (3, n),
            "rotation_participation": (3, n),
            "node_positions": (k, 3),
            "node_translation": (k, 3, n),
            "node_rotation": (k, 3, n),
        }
        problems = [
            f"{name}: expected shape {shape}, got {np.shape(getattr(self, name))}"
            for name, shape in expected.items()
            if np.shape(getattr(self, name)) != shape
        ]
        if self.node_residual_flexibility is not None and np.shape(self.node_residual_flexibility) != (k, 6, 6):
            problems.append(f"node_residual_flexibility: expected shape {(k, 6, 6)}")
        if self.second_order is not None:
            so = self.second_order
            for name, shape in (("a", (n, 3, 3)), ("b", (n, n, 3, 3)), ("c", (n, 3, n))):
                if np.shape(getattr(so, name)) != shape:
                    problems.append(f"second_order.{name}: expected shape {shape}")
        return problems

    def truncated(self, max_frequency_hz: float) -> ModalData:
        """The same body keeping only the modes at or below ``max_frequency_hz``."""
        keep = np.flatnonzero(self.frequency <= max_frequency_hz)
        drop = np.flatnonzero(self.frequency > max_frequency_hz)
        residual = self.node_residual_flexibility
        if residual is not None and drop.size:
            # the dropped modes' static compliance joins the residual flexibility
            shapes = np.concatenate([self.node_translation[:, :, drop], self.node_rotation[:, :, drop]], axis=1)
            omega2 = (2 * np.pi * self.frequency[drop]) ** 2
            residual = residual + np.einsum("kim,kjm,m->kij", shapes, shapes, 1 / omega2)
        so = self.second_order
        if so is not None:
            so = SecondOrderInvariants(a=so.a[keep], b=so.b[np.ix_(keep, keep)], c=so.c[np.ix_(keep, [0, 1, 2], keep)])
        return ModalData(
            frequency=self.frequency[keep],
            damping=self.damping[keep],
            mass=self.mass,
            first_moment=self.first_moment,
            inertia=self.inertia,
            translation_participation=self.translation_participation[:, keep],
            rotation_participation=self.rotation_participation[:, keep],
            node_names=self.node_names,
            node_positions=self.node_positions,
            node_translation=self.node_translation[:, :, keep],
            node_rotation=self.node_rotation[:, :, keep],
            node_residual_flexibility=residual,
            second_order=so,
            units_note=self.units_note,
            sources=self.sources,
        )


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrix: skew(a) @ b == cross(a, b)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def lumped_second_order_invariants(
    masses: np.ndarray, positions: np.ndarray, translations: np.ndarray
) -> SecondOrderInvariants:
    """Second-order invariants of a body represented by lumped point masses.

    masses (p,) kg, positions (p, 3) m, translations (p, 3, n) mass-normalised shapes.
    """
    n = translations.shape[2]
    a = np.zeros((n, 3, 3))
    b = np.zeros((n, n, 3, 3))
    c = np.zeros((n, 3, n))
    for m_i, rho_i, phi_i in zip(masses, positions, translations):
        skews = [skew(phi_i[:, k]) for k in range(n)]
        rho_t = skew(rho_i).T
        for k in range(n):
            a[k] += m_i * rho_t @ skews[k]
            c[k] += m_i * skews[k] @ phi_i
            for l in range(n):
                b[k, l] += m_i * skews[k].T @ skews[l]
    return SecondOrderInvariants(a=a, b=b, c=c)


_ARRAY_FIELDS = (
    "frequency",
    "damping",
    "first_moment",
    "inertia",
    "translation_participation",
    "rotation_participation",
    "node_positions",
    "node_translation",
    "node_rotation",
)


def save_npz(path, data: ModalData) -> None:
    """Write modal data to a NumPy ``.npz`` archive (the project's native format)."""
    arrays = {name: np.asarray(getattr(data, name), dtype=float) for name in _ARRAY_FIELDS}
    arrays["mass"] = np.array(data.mass)
    arrays["node_names"] = np.array(data.node_names, dtype=str)
    arrays["units_note"] = np.array(data.units_note)
    arrays["sources"] = np.array(data.sources, dtype=str)
    if data.node_residual_flexibility is not None:
        arrays["node_residual_flexibility"] = data.node_residual_flexibility
    if data.second_order is not None:
        arrays["so_a"], arrays["so_b"], arrays["so_c"] = (
            data.second_order.a,
            data.second_order.b,
            data.second_order.c,
        )
    np.savez(path, **arrays)


def load_npz(path) -> ModalData:
    """Read modal data written by :func:`save_npz`. Raises KeyError for a missing field."""
    with np.load(path, allow_pickle=False) as f:
        second = None
        if "so_a" in f:
            second = SecondOrderInvariants(a=f["so_a"], b=f["so_b"], c=f["so_c"])
        return ModalData(
            **{name: np.array(f[name], dtype=float) for name in _ARRAY_FIELDS},
            mass=float(f["mass"]),
            node_names=tuple(str(s) for s in f["node_names"]),
            node_residual_flexibility=(
                np.array(f["node_residual_flexibility"]) if "node_residual_flexibility" in f else None
            ),
            second_order=second,
            units_note=str(f["units_note"]) if "units_note" in f else "SI",
            sources=tuple(str(s) for s in f["sources"]) if "sources" in f else (),
        )


def from_lumped_masses(
    masses: np.ndarray,
    positions: np.ndarray,
    shapes: np.ndarray,
    frequency_hz: np.ndarray,
    damping: np.ndarray,
    node_names: tuple[str, ...],
    node_rotation: np.ndarray | None = None,
) -> ModalData:
    """Modal data of point masses (p,) at ``positions`` (p, 3) m with translation shapes
    (p, 3, n), mass-orthonormalised here; the nodes are the mass points, in order. Rotations
    at the nodes (p, 3, n) default to zero (a point mass has none of its own)."""
    masses = np.asarray(masses, dtype=float)
    positions = np.asarray(positions, dtype=float)
    phi = np.array(shapes, dtype=float)
    # mass-orthonormalise (Phi^T M Phi = I, as the equations assume): phi <- phi L^-T
    gram = np.einsum("p,pik,pil->kl", masses, phi, phi)
    phi = np.einsum("pil,lk->pik", phi, np.linalg.inv(np.linalg.cholesky(gram)).T)
    n = phi.shape[2]
    first = masses @ positions
    inertia = sum(m * (r @ r * np.eye(3) - np.outer(r, r)) for m, r in zip(masses, positions))
    rot = np.zeros_like(phi) if node_rotation is None else np.asarray(node_rotation, dtype=float)
    return ModalData(
        frequency=np.asarray(frequency_hz, dtype=float).reshape(n),
        damping=np.broadcast_to(np.asarray(damping, dtype=float), (n,)).copy(),
        mass=float(masses.sum()),
        first_moment=first,
        inertia=inertia,
        translation_participation=np.einsum("p,pik->ik", masses, phi),
        rotation_participation=np.einsum("p,pij,pjk->ik", masses, np.array([skew(r) for r in positions]), phi),
        node_names=tuple(node_names),
        node_positions=positions,
        node_translation=phi,
        node_rotation=rot,
        second_order=lumped_second_order_invariants(masses, positions, phi),
        units_note="lumped point masses, SI",
    )
