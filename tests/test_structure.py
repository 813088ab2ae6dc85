"""Finite-element modal data checked against closed forms (SI units throughout)."""

import numpy as np
import pytest

from csisynth.modelgen.structure.fe import (
    BeamSection,
    FEModelBuilder,
    cantilever_modes,
    effective_mass_fractions,
    modal_data,
)

LENGTH = 2.0  # m
EI_Y, EI_Z, EA, GJ = 3.0e4, 1.0e4, 1.0e8, 5.0e3  # N m^2, N m^2, N, N m^2
MASS_PER_LENGTH = 3.0  # kg/m
# Euler-Bernoulli cantilever roots of cos(bL) cosh(bL) = -1
BETA_L = np.array([1.875104068711961, 4.694091132974175, 7.854757438237613, 10.99554073487547])


def cantilever(elements: int, mass_per_length=MASS_PER_LENGTH, polar=0.01):
    b = FEModelBuilder()
    for i in range(elements + 1):
        b.node(i + 1, (LENGTH * i / elements, 0.0, 0.0), {0: "root", elements: "tip"}.get(i))
    section = BeamSection(EA, EI_Y, EI_Z, GJ, mass_per_length, polar)
    for i in range(elements):
        b.beam(i + 1, i + 2, section, orientation=(0.0, 1.0, 0.0))
    return b.build("root")


def bending_modes(modes, direction):
    """Indices of the modes that bend the beam (along x) in the x-y (direction 1) or x-z (2) plane:
    all their motion lies in (v, rz) or (w, ry)."""
    n = modes.shapes.shape[0]
    rows = np.r_[np.arange(direction, n, 6), np.arange(6 - direction, n, 6)]
    share = (modes.shapes[rows] ** 2).sum(axis=0) / (modes.shapes**2).sum(axis=0)
    return np.flatnonzero(share > 1 - 1e-9)


@pytest.mark.parametrize("direction, ei", [(1, EI_Z), (2, EI_Y)])
def test_first_four_bending_frequencies_match_euler_bernoulli(direction, ei):
    model = cantilever(20)
    modes = cantilever_modes(model)
    fe = modes.frequency_hz[bending_modes(modes, direction)][:4]
    exact = BETA_L**2 / (2 * np.pi) * np.sqrt(ei / (MASS_PER_LENGTH * LENGTH**4))
    # 20 consistent-mass Hermite elements converge as h^4 from above: mode 4 is ~0.01 % high;
    # 0.5 % is the accuracy asked of the mesh and would catch any wrong matrix term.
    assert np.all(np.abs(fe / exact - 1) < 5e-3)
    assert np.all(fe >= exact * (1 - 1e-9))  # consistent mass: an upper bound (Rayleigh-Ritz)


def test_effective_masses_match_closed_form_and_sum_to_the_rigid_mass():
    model = cantilever(80)
    modes = cantilever_modes(model)
    data = modal_data(model, modes, damping_ratio=0.01, second_order=False)
    translation, _ = effective_mass_fractions(data)
    z = translation[bending_modes(modes, 2), 2]
    # Uniform cantilever: m_eff / m = 4 sigma_r^2 / (beta_r L)^2 = 0.6131, 0.1883, 0.0647, 0.0331;
    # 80 elements reproduce them to < 0.5 % (the clamped node holds 0.37 % of the mass).
    sigma = (np.sinh(BETA_L) - np.sin(BETA_L)) / (np.cosh(BETA_L) + np.cos(BETA_L))
    assert np.allclose(z[:4], 4 * sigma**2 / BETA_L**2, rtol=5e-3)
    cumulative = np.cumsum(translation, axis=0)
    assert np.all(np.diff(cumulative, axis=0) >= 0.0)
    assert np.all(cumulative[-1] > 0.99)
    # With every mode, Phi Phi^T = M_ff^-1, so the sum is b^T M_ff^-1 b / m with b = M_f: R_x,
    # the inertia load of the free DOF under a unit rigid x translation (no eigenvectors involved).
    free = model.free_dofs
    b = model.mass[free] @ np.tile([1.0, 0, 0, 0, 0, 0], len(model.grid_ids))
    expected = b @ np.linalg.solve(model.mass[np.ix_(free, free)], b) / data.mass
    assert cumulative[-1, 0] == pytest.approx(expected, rel=1e-10)  # rounding over 480 DOF


def test_tip_mass_on_massless_beam_matches_hand_solution():
    """One massless element with a tip mass m and rotary inertia J: the y-bending pair (v, rz)
    solves det(K - w^2 M) = 0 with K = EI/L^3 [[12, -6L], [-6L, 4L^2]], M = diag(m, J)."""
    m, J = 50.0, 2.0
    b = FEModelBuilder()
    b.node(1, (0.0, 0.0, 0.0), "root")
    b.node(2, (LENGTH, 0.0, 0.0), "tip")
    b.beam(1, 2, BeamSection(EA, EI_Y, EI_Z, GJ, 0.0, 0.0), orientation=(0.0, 1.0, 0.0))
    b.lumped_mass(2, m, J * np.eye(3))
    model = b.build("root")
    modes = cantilever_modes(model)
    data = modal_data(model, modes, damping_ratio=0.02)
    k = EI_Z / LENGTH**3
    # m J w^4 - k (12 J + 4 m L^2) w^2 + 12 k^2 L^2 = 0
    lam = np.roots([m * J, -k * (12 * J + 4 * m * LENGTH**2), 12 * k**2 * LENGTH**2]).real
    lam.sort()
    for w2 in lam:
        ratio = (12 * k - w2 * m) / (6 * k * LENGTH)  # rz / v from the first row of (K - w^2 M) phi = 0
        v = 1.0 / np.sqrt(m + J * ratio**2)
        i = int(np.argmin(np.abs(modes.eigenvalues - w2)))
        sign = np.sign(data.node_translation[1, 1, i])
        assert modes.eigenvalues[i] == pytest.approx(w2, rel=1e-12)  # same arithmetic, 2x2
        assert sign * data.translation_participation[1, i] == pytest.approx(m * v, rel=1e-9)
        assert sign * data.rotation_participation[2, i] == pytest.approx(m * LENGTH * v + J * ratio * v, rel=1e-9)
    assert data.mass == m and np.allclose(data.first_moment, [m * LENGTH, 0, 0])
    assert np.allclose(data.inertia, J * np.eye(3) + m * LENGTH**2 * np.diag([0, 1, 1]))


@pytest.mark.parametrize("kept", [0, 2, 6, 20])
def test_residual_flexibility_plus_kept_modes_is_the_static_tip_compliance(kept):
    model = cantilever(12)
    all_modes = cantilever_modes(model)
    cutoff = all_modes.frequency_hz[kept - 1] * (1 + 1e-9) if kept else 0.0
    modes = cantilever_modes(model, cutoff)
    data = modal_data(model, modes, damping_ratio=0.01, second_order=False)
    tip = data.node_index("tip")
    phi = np.vstack([data.node_translation[tip], data.node_rotation[tip]])
    omega2 = (2 * np.pi * data.frequency) ** 2
    total = data.node_residual_flexibility[tip] + (phi / omega2) @ phi.T
    L = LENGTH
    # Hermite elements are exact for end loads, so the closed-form cantilever compliance holds
    exact = np.zeros((6, 6))
    exact[0, 0], exact[3, 3] = L / EA, L / GJ
    exact[1, 1], exact[5, 5], exact[1, 5] = L**3 / (3 * EI_Z), L / EI_Z, L**2 / (2 * EI_Z)
    exact[2, 2], exact[4, 4], exact[2, 4] = L**3 / (3 * EI_Y), L / EI_Y, -(L**2) / (2 * EI_Y)
    exact = exact + np.triu(exact, 1).T
    assert np.allclose(total, exact, rtol=1e-9, atol=1e-9 * np.abs(exact).max())  # conditioning ~1e4
    assert np.all(np.linalg.eigvalsh(data.node_residual_flexibility[tip]) > -1e-12 * np.abs(exact).max())
    assert np.allclose(data.node_residual_flexibility[data.node_index("root")], 0.0)
