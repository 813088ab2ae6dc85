"""A Craig-Bampton model computed here from the full M and K of a frame, read back as a flexible body.

Boundary: the root grid (the attachment, clamped) and the tip grid (a gimbal node, free); 6
fixed-interface modes. Physics checked: the rigid mass properties are exact (constraint modes carry
the rigid-body motion), the static flexibility at the free boundary grid is exact (constraint modes
are the static solution), and the frequencies are Rayleigh-Ritz upper bounds of the full model's.
"""

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse
from pyNastran.bdf.bdf import BDF, CaseControlDeck
from pyNastran.op4.op4 import write_op4
from test_nastran import l_frame
from test_spec_errors import GOOD

from csisynth.modelgen.description import spec
from csisynth.modelgen.structure import nastran
from csisynth.modelgen.structure.deck import quiet_log
from csisynth.modelgen.structure.fe import cantilever_modes, modal_data
from csisynth.modelgen.structure.nastran import NastranError

BOUNDARY = (10, 70)  # root (attachment) and tip (gimbal) of the L frame
N_MODES = 6
NODES = {"root": 10, "tip": 70}


def reduction(model):
    """Craig-Bampton M_cb, K_cb on [u_b (12), q (6)]: constraint modes -K_ii^-1 K_ib and the lowest
    fixed-interface modes, mass-normalised."""
    b = np.concatenate([model.dofs(g) for g in BOUNDARY])
    i = np.setdiff1d(np.arange(model.mass.shape[0]), b)
    K, M = model.stiffness, model.mass
    psi = -np.linalg.solve(K[np.ix_(i, i)], K[np.ix_(i, b)])
    lam, phi = scipy.linalg.eigh(K[np.ix_(i, i)], M[np.ix_(i, i)], subset_by_index=[0, N_MODES - 1])
    T = np.zeros((M.shape[0], b.size + N_MODES))
    T[b, : b.size] = np.eye(b.size)
    T[np.ix_(i, np.arange(b.size))] = psi
    T[i, b.size :] = phi
    M_cb, K_cb = T.T @ M @ T, T.T @ K @ T
    return 0.5 * (M_cb + M_cb.T), 0.5 * (K_cb + K_cb.T), lam


@pytest.fixture(scope="module")
def frame():
    model = l_frame()
    full = modal_data(model, cantilever_modes(model), damping_ratio=0.005)
    return model, full, reduction(model)


def write_cb_op4(path, model, M_cb, K_cb):
    grids = np.array([[g, *model.coordinates[model.index(g)]] for g in BOUNDARY], dtype=float)
    write_op4(
        str(path),
        {"MAAX": (6, scipy.sparse.coo_matrix(M_cb)), "KAAX": (6, scipy.sparse.coo_matrix(K_cb)), "GRIDS": (2, grids)},
        precision="double",
        is_binary=False,
    )


def test_craig_bampton_mass_and_static_flexibility_are_exact(frame, tmp_path):
    model, full, (M_cb, K_cb, _) = frame
    write_cb_op4(tmp_path / "se.op4", model, M_cb, K_cb)
    everything = nastran.load_craig_bampton(tmp_path / "se.op4", NODES, 10)
    data = nastran.load_craig_bampton(tmp_path / "se.op4", NODES, 10, max_frequency_hz=everything.frequency[3])
    assert data.n_modes == 4 and np.abs(data.node_residual_flexibility).max() > 0.0
    # mass properties: R^T M_cb R = R^T M R exactly (rounding of the reduction ~1e-15)
    assert data.mass == pytest.approx(full.mass, rel=1e-12)
    assert data.first_moment == pytest.approx(full.first_moment, rel=1e-12)
    assert np.abs(data.inertia - full.inertia).max() <= 1e-12 * np.abs(full.inertia).max()
    # at the tip, residual + kept modes = the full model's static compliance K_ff^-1 (to 1e-9)
    free = model.free_dofs
    tip = np.searchsorted(free, model.dofs(70))
    static = np.linalg.inv(model.stiffness[np.ix_(free, free)])[np.ix_(tip, tip)]
    k = data.node_index("tip")
    phi = np.concatenate([data.node_translation[k], data.node_rotation[k]])
    compliance = data.node_residual_flexibility[k] + (phi / (2 * np.pi * data.frequency) ** 2) @ phi.T
    assert np.abs(compliance - static).max() <= 1e-9 * np.abs(static).max()
    # Rayleigh-Ritz: every Craig-Bampton frequency bounds the full model's from above
    n = everything.n_modes
    assert np.all(everything.frequency >= full.frequency[:n] * (1 - 1e-12))
    assert data.frequency[0] == pytest.approx(full.frequency[0], rel=1e-3)  # 6 modes + tip statics
    assert data.second_order is None and data.sources[0].startswith("Craig-Bampton: se.op4")


def test_craig_bampton_dmig_with_spoints_and_deck(frame, tmp_path):
    model, _, (M_cb, K_cb, _) = frame
    write_cb_op4(tmp_path / "se.op4", model, M_cb, K_cb)
    cutoff = nastran.load_craig_bampton(tmp_path / "se.op4", NODES, 10).frequency[3]  # 4 modes: a real residual
    reference = nastran.load_craig_bampton(tmp_path / "se.op4", NODES, 10, max_frequency_hz=cutoff)
    dofs = [(g, c) for g in BOUNDARY for c in range(1, 7)] + [(1001 + q, 0) for q in range(N_MODES)]
    punch = BDF(log=quiet_log(), debug=None)
    for name, a in (("MAAX", M_cb), ("KAAX", K_cb)):
        i, j = np.nonzero(np.triu(np.where(np.abs(a) > 1e-300, a, 0.0)))
        punch.add_dmig(name, 6, 2, 2, 0, len(dofs), [dofs[c] for c in j], [dofs[r] for r in i], a[i, j].tolist())
    punch.write_bdf(str(tmp_path / "se.pch"), size=16, is_double=True, enddata=False, write_header=False)
    deck = BDF(log=quiet_log(), debug=None)
    deck.sol = 103
    deck.case_control_deck = CaseControlDeck(["SUBCASE 1", "  METHOD = 1"], log=quiet_log())
    for g in model.grid_ids:
        deck.add_grid(int(g), model.coordinates[model.index(g)])
    deck.write_bdf(str(tmp_path / "se.bdf"), size=16, is_double=True)
    data = nastran.load_craig_bampton(tmp_path / "se.pch", NODES, 10, deck=tmp_path / "se.bdf", max_frequency_hz=cutoff)
    # large-field DMIG keeps 10 significant digits; K_ff of the frame is far better conditioned than
    # the UARS array's, so the modal data agree to 1e-7 of their scale
    for name in ("frequency", "node_translation", "node_rotation", "node_residual_flexibility", "inertia"):
        a, b = getattr(data, name), getattr(reference, name)
        assert np.abs(a - b).max() <= 1e-7 * np.abs(b).max(), name


def test_craig_bampton_dmig_needs_a_deck(frame, tmp_path):
    (tmp_path / "se.pch").write_text("")
    with pytest.raises(NastranError, match="needs 'deck' for the boundary grid positions"):
        nastran.load_craig_bampton(tmp_path / "se.pch", NODES, 10)


def test_a_description_names_a_craig_bampton_model(frame, tmp_path):
    model, _, (M_cb, K_cb, _) = frame
    write_cb_op4(tmp_path / "se.op4", model, M_cb, K_cb)
    body = 'modal_data = "se.op4"\ncraig_bampton = true\nattachment_grid = 10\nnastran_grids = { root = 10, n2 = 70 }'
    (tmp_path / "probe.toml").write_text(GOOD.replace('modal_data = "boom.npz"', body))
    boom = spec.load(tmp_path / "probe.toml").flexible_bodies[0]
    reference = nastran.load_craig_bampton(tmp_path / "se.op4", {"root": 10, "n2": 70}, 10).truncated(16.0)
    assert boom.modal.frequency == pytest.approx(reference.frequency, rel=1e-14)
    assert boom.modal.sources[0].startswith("Craig-Bampton")
