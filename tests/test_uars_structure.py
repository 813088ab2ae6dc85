"""The stored UARS appendage files: mode counts and frequencies of the reference study, and
equality with a fresh rebuild."""

import dataclasses

import numpy as np
import pytest
import scipy.linalg
from pyNastran.op4.op4 import read_op4

from csisynth.modelgen.structure import uars
from csisynth.modelgen.structure.fe import Modes, cantilever_modes

CUTOFF = 16.0  # Hz, the study's modal cutoff


@pytest.fixture(scope="module", params=sorted(uars.BUILDERS))
def appendage(request):
    name = request.param
    return name, uars.load_uars_appendage(name), uars.build(name)


def stored_matrices(name):
    raw = read_op4(str(uars.DATA_DIR / f"{name}.op4"), precision="double")
    return {k.strip(): (v.data.toarray() if hasattr(v.data, "toarray") else v.data) for k, v in raw.items()}


def stored_model(name):
    """(FEModel, Modes) of the stored files: a rebuild's grids and names with the stored M, K and modes."""
    model = uars.BUILDERS[name]()
    stored = stored_matrices(name)
    assert np.array_equal(stored["GRIDS"][:, 0], model.grid_ids)
    modes = Modes(frequency_hz=np.sqrt(stored["LAMA"].ravel()) / (2 * np.pi), shapes=stored["PHG"])
    return dataclasses.replace(model, mass=stored["MGG"], stiffness=stored["KGG"]), modes


def test_mode_count_below_16_hz_from_the_stored_matrices(appendage):
    """Counted on the stored M and K (clamped at the attachment) independently of the stored modes."""
    name, data, (model, _) = appendage
    stored = stored_matrices(name)
    free = model.free_dofs
    eigenvalues = scipy.linalg.eigh(
        stored["KGG"][np.ix_(free, free)], stored["MGG"][np.ix_(free, free)], eigvals_only=True
    )
    frequencies = np.sqrt(eigenvalues) / (2 * np.pi)
    assert (frequencies < CUTOFF).sum() == uars.EXPECTED_MODES[name] == data.n_modes
    assert np.all(data.frequency < CUTOFF)
    # the stored modes are exactly those below the cutoff (ASCII OP4: 17 digits)
    assert np.allclose(data.frequency, frequencies[: data.n_modes], rtol=1e-10)


def test_instrument_module_zeps_boom_modes():
    data = uars.load_uars_appendage("instrument_module")
    assert data.n_modes == 13
    # the two lowest modes are the ZEPS boom bending pair; 2 % is the accuracy asked of the calibration
    assert np.allclose(data.frequency[:2], [0.8, 0.9], rtol=0.02)
    tip = data.node_translation[data.node_index("zeps_tip")]
    assert np.argmax(np.abs(tip[:, 0])) == 0 and np.argmax(np.abs(tip[:, 1])) == 1  # tip along x, then y
    assert data.frequency[2] > 5.0  # the rest are IM, mast and higher boom modes, well apart


def test_solar_array_lowest_mode():
    data = uars.load_uars_appendage("solar_array")
    assert data.n_modes == 20
    assert data.frequency[0] == pytest.approx(0.25, rel=0.02)  # calibration target, 2 %
    tip = data.node_translation[data.node_index("tip"), :, 0]
    assert np.argmax(np.abs(tip)) == 2  # out of the panel plane


@pytest.mark.parametrize("suffix, rtol", [(".op2", 1e-6), (".pch", 1e-10)])
def test_op2_and_punch_files_agree_with_the_op4(appendage, suffix, rtol):
    """OP2 holds 32-bit floats (rounding 6e-8), punch 11 digits; the OP4 is the reference."""
    name, data, _ = appendage
    other = uars.load_uars_appendage(name, suffix)
    assert np.allclose(other.frequency, data.frequency, rtol=rtol)
    scale = np.abs(data.rotation_participation).max()
    assert np.abs(other.rotation_participation - data.rotation_participation).max() < 10 * rtol * scale


def test_stored_files_equal_a_fresh_rebuild(appendage):
    name, data, (model, modes) = appendage
    stored = stored_matrices(name)
    # the mass is assembled from fixed data: equal but for a different BLAS's last bits of T^T m T
    assert np.abs(stored["MGG"] - model.mass).max() <= 1e-12 * np.abs(model.mass).max()
    assert np.array_equal(stored["GRIDS"][:, 0], model.grid_ids)
    # The stiffness carries the calibrated stiffnesses (the array's yoke root, the ZEPS boom's EI),
    # roots of the lowest frequencies, which move by only 0.04 of a root stiffness's relative change
    # (the array) and are computed to ~1e-8 on this ill-conditioned model (K_ff's condition number
    # 4.5e8): a root found on another machine differs by up to ~2e-7 (seen: 8.5e-8). Every entry is
    # compared to 1e-6 of itself (plus round-off of the largest): an entry the roots do not feed
    # comes out the same to round-off, so a changed element formula shows unless it moves entries by
    # less than 1e-6 of themselves.
    difference = np.abs(stored["KGG"] - model.stiffness)
    assert np.all(difference <= 1e-12 * np.abs(model.stiffness).max() + 1e-6 * np.abs(model.stiffness)), "KGG"
    # an eigenvalue moves by at most the relative change of a stiffness (lambda is at most
    # proportional to it): 1e-6
    assert np.allclose(stored["LAMA"].ravel(), modes.eigenvalues, rtol=1e-6)
    # the stored modes are those of the stored matrices; eigenvectors move by ~eps / (relative gap
    # between frequencies), gaps here > 0.3 %
    again = cantilever_modes(stored_model(name)[0], uars.CUTOFF_HZ)
    assert np.allclose(stored["LAMA"].ravel(), again.eigenvalues, rtol=1e-10)
    assert np.abs(stored["PHG"] - again.shapes).max() <= 1e-9 * np.abs(again.shapes).max()


def test_named_grids_match_the_builders(appendage):
    name, data, (model, _) = appendage
    assert uars.GRIDS[name] == model.node_names
    assert data.node_names == tuple(model.node_names)
