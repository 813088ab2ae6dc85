"""The embedded UARS appendages re-imported through the new NASTRAN paths give today's modal data.

Reference: the stored OP4 (MGG, KGG, GRIDS, PHG, LAMA), read as before. The new paths write the
same model with pyNastran's writers: an input deck (GRIDs, the SPC set at the attachment grid), a
DMIG punch of MGG/KGG (PARAM,EXTOUT,DMIGPCH), the matrices as DMAP OUTPUT2 tables of an OP2 (the
test fixture of test_nastran_op2_matrices), and the shapes as punch (11 digits) or as an OP2
with geometry and grid point weight tables (32-bit).
"""

import numpy as np
import pytest
import scipy.sparse
from pyNastran.bdf.bdf import BDF, CaseControlDeck
from pyNastran.op4.op4 import write_op4
from test_nastran_op2_matrices import output2_matrices
from test_uars_structure import stored_model

from csisynth.modelgen.structure import nastran, uars
from csisynth.modelgen.structure.deck import quiet_log

FIELDS = (
    "frequency",
    "translation_participation",
    "rotation_participation",
    "node_translation",
    "node_rotation",
    "first_moment",
    "inertia",
    "node_positions",
)


def write_deck(path, model, attachment: int) -> None:
    """The SOL 103 deck of an appendage: its GRIDs (large-field double) and the SPC set clamping the attachment."""
    deck = BDF(log=quiet_log(), debug=None)
    deck.sol = 103
    deck.case_control_deck = CaseControlDeck(["SUBCASE 1", "  METHOD = 1", "  SPC = 1"], log=quiet_log())
    for g, xyz in zip(model.grid_ids, model.coordinates):
        deck.add_grid(int(g), xyz)
    deck.add_spc1(1, "123456", [attachment])
    deck.add_eigrl(1, nd=len(model.grid_ids), norm="MASS")
    deck.write_bdf(str(path), size=16, is_double=True)


def assert_same(a, b, rtol, residual_rtol=None):
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert np.abs(x - y).max() <= rtol * np.abs(y).max(), name
    # the residual flexibility is K^-1 minus the kept modes: compare to K^-1's scale at the nodes
    phi = np.concatenate([b.node_translation, b.node_rotation], axis=1)
    static = b.node_residual_flexibility + np.einsum("kin,kjn->kij", phi / (2 * np.pi * b.frequency) ** 2, phi)
    difference = np.abs(a.node_residual_flexibility - b.node_residual_flexibility).max()
    assert difference <= (residual_rtol or rtol) * np.abs(static).max()
    assert a.mass == pytest.approx(b.mass, rel=rtol) and a.node_names == b.node_names


@pytest.fixture(scope="module", params=sorted(uars.BUILDERS))
def appendage(request, tmp_path_factory):
    name = request.param
    d = tmp_path_factory.mktemp(name)
    # the stored model, not a fresh rebuild: the calibrated stiffnesses of a rebuild differ by up to
    # 1e-7 between machines (tests/test_uars_structure.py), which would show as a difference here
    model, modes = stored_model(name)
    attachment = next(iter(uars.GRIDS[name].values()))
    write_deck(d / "model.bdf", model, attachment)
    nastran.write_dmig(d / "matrices.pch", model)
    # an OP4 with the names a DMAP alter might give (mapped with mass_matrix / stiffness_matrix)
    write_op4(
        str(d / "matrices.op4"),
        {"MAAX": (6, scipy.sparse.coo_matrix(model.mass)), "KAAX": (6, scipy.sparse.coo_matrix(model.stiffness))},
        precision="double",
        is_binary=False,
    )
    output2_matrices(d / "matrices.op2", {"MAAX": model.mass, "KAAX": model.stiffness})
    nastran.write_punch(d / "modes.pch", model, modes)
    nastran.write_op2(d / "modes.op2", model, modes, geometry=True, grid_point_weight=True)
    return name, d, uars.load_uars_appendage(name, ".op4")


def load(name, path, **kw):
    nodes = uars.GRIDS[name]
    return nastran.load_modal_data(path, nodes, next(iter(nodes.values())), damping_ratio=uars.DAMPING_RATIO, **kw)


MAPPED = {"mass_matrix": "MAAX", "stiffness_matrix": "KAAX"}


def test_deck_op4_and_punch_give_the_op4_data(appendage):
    name, d, reference = appendage
    data = load(name, d / "modes.pch", deck=d / "model.bdf", matrices=d / "matrices.op4", **MAPPED)
    # 11 significant digits in the punch fields and the GRID cards (5e-12), 17 in the ASCII OP4; the
    # residual flexibility subtracts the kept modes from K^-1 and loses about two more digits
    assert_same(data, reference, rtol=1e-9)
    text = "\n".join(data.sources)
    assert "geometry: model.bdf" in text and "mass: matrices.op4 (MAAX)" in text and "stiffness: matrices.op4" in text


def test_deck_dmig_and_punch_give_the_op4_data(appendage):
    name, d, reference = appendage
    data = load(name, d / "modes.pch", deck=d / "model.bdf", matrices=d / "matrices.pch")
    # Frequencies, shapes and mass properties to 1e-9 as above. The large-field DMIG cards keep 10
    # significant digits (K entries differ by up to 3e-10 of themselves) and K_ff of the array has a
    # condition number of 4.5e8, so K^-1, and with it the residual flexibility, can move by up to
    # ~0.1 of K^-1 at the nodes: observed 4e-3; 1e-2 is the test of that path's residual.
    assert_same(data, reference, rtol=1e-9, residual_rtol=1e-2)
    assert "mass: matrices.pch (MGG)" in "\n".join(data.sources)
    # NASTRAN punches the DMIG and the eigenvectors into one .pch: the same data from it
    (d / "run.pch").write_text((d / "matrices.pch").read_text() + (d / "modes.pch").read_text())
    both = load(name, d / "run.pch", deck=d / "model.bdf", matrices=d / "run.pch")
    assert_same(both, data, rtol=1e-14)


def test_op2_with_geometry_and_op4_matrices_give_the_op4_data(appendage):
    name, d, reference = appendage
    data = load(name, d / "modes.op2", matrices=d / "matrices.op4", **MAPPED)
    # OP2 results and GEOM1 positions are 32-bit (6e-8); sums over the DOF and the residual
    # flexibility difference amplify that to a few 1e-7 (as the OP4 + OP2 path of test_nastran)
    assert_same(data, reference, rtol=2e-6)
    assert any("grid point weight generator" in s for s in data.sources)


def test_deck_output2_matrices_and_punch_give_the_op4_data(appendage):
    name, d, reference = appendage
    data = load(name, d / "modes.pch", deck=d / "model.bdf", matrices=d / "matrices.op2", **MAPPED)
    # OUTPUT2 doubles are the matrices bit for bit: the punch and GRID digits (as the OP4 path) limit it
    assert_same(data, reference, rtol=1e-9)
    assert "mass: matrices.op2 (MAAX)" in "\n".join(data.sources)
