"""The assembled UARS observatory: totals from the equations of motion vs the data sheet."""

from __future__ import annotations

import numpy as np
import pytest
from models import UARS_INERTIA_ABOUT_COM


@pytest.fixture(scope="module")
def uars(uars_plant):
    return uars_plant


def test_mass_and_inertia_of_the_assembled_observatory(uars):
    """The rigid block of the mass matrix at rest is the observatory's mass, first moment and
    inertia about the bus origin; DATASHEET.md gives 5900.2 kg, centre of mass
    (2.1486, -0.2284, -0.1174) m and the inertia about it (array at zero drive angle, undeformed),
    summed from the parts' own mass properties independently of the equations."""
    x = uars.states.nominal()
    M = uars.mass_matrix(0.0, x, uars.discrete.nominal(), uars.inputs.nominal(), uars.parameters.nominal())
    mass = M[0, 0]
    np.testing.assert_allclose(np.diag(M[:3, :3]), mass, rtol=1e-12)
    # M[3:6, 0:3] = m skew(c): the first moment about the bus origin
    s = M[3:6, 0:3]
    com = np.array([s[2, 1], s[0, 2], s[1, 0]]) / mass
    J_origin = M[3:6, 3:6]
    J_com = J_origin - mass * (com @ com * np.eye(3) - np.outer(com, com))
    # the data sheet rounds to 0.1 kg, 0.1 mm and 1 kg m^2 (the wheels it leaves out add < 0.3)
    assert mass == pytest.approx(5900.2, abs=0.1)
    np.testing.assert_allclose(com, [2.1486, -0.2284, -0.1174], atol=1e-4)
    np.testing.assert_allclose(J_com, UARS_INERTIA_ABOUT_COM, atol=1.0)


def test_modal_content_as_in_the_study(uars):
    bodies = {b.name: b for b in uars.manifest.flexible_bodies}
    im, array = np.array(bodies["im"].frequencies_hz), np.array(bodies["array"].frequencies_hz)
    assert len(im) == 13 and len(array) == 20
    assert np.all(im < 16.0) and np.all(array < 16.0)
    # 0.8 and 0.9 Hz ZEPS boom modes, 0.25 Hz array mode (calibrated to 1e-12 in the data
    # sheet); the IM is read from its OP2 file, which holds 32-bit floats (about 1e-7)
    assert im[:2] == pytest.approx([0.8, 0.9], rel=1e-6)
    assert array[0] == pytest.approx(0.25, rel=1e-9)
