"""Modal data bookkeeping: truncation keeps the static compliance at the nodes."""

import numpy as np
from test_structure import cantilever

from csisynth.modelgen.structure.fe import cantilever_modes, modal_data


def test_truncation_moves_dropped_modes_into_the_residual_flexibility():
    model = cantilever(10)
    full = modal_data(model, cantilever_modes(model, 400.0), damping_ratio=0.01, second_order=False)
    cut = full.truncated(40.0)
    assert 0 < cut.n_modes < full.n_modes

    def static_compliance(d):
        shapes = np.concatenate([d.node_translation, d.node_rotation], axis=1)
        omega2 = (2 * np.pi * d.frequency) ** 2
        return d.node_residual_flexibility + np.einsum("kim,kjm,m->kij", shapes, shapes, 1 / omega2)

    # kept modes + residual = K^-1 at the nodes, whatever the cutoff (round-off of a sum of
    # positive terms of the size of the tip compliance)
    np.testing.assert_allclose(
        static_compliance(cut), static_compliance(full), rtol=1e-10, atol=1e-12 * np.abs(static_compliance(full)).max()
    )
    assert np.abs(cut.node_residual_flexibility - full.node_residual_flexibility).max() > 0
