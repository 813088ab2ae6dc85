"""A scenario streamed to HDF5 in blocks holds, bit for bit, what the same run gives in memory."""

from __future__ import annotations

import numpy as np
import pytest

from csisynth.modelgen.embedded import default_model
from csisynth.runtime import session
from csisynth.runtime.results import read_result
from csisynth.runtime.run import Stepper
from csisynth.runtime.scenario import named_scenario


@pytest.mark.parametrize("block_bytes", [session.BLOCK_BYTES, 3 << 20])
def test_streamed_file_equals_the_run_in_memory(uars_plant, tmp_path, monkeypatch, block_bytes):
    """mls-scan for 100 s (782 ticks, 3129 samples at four per tick): in one block, and in blocks of
    three chunks of at most 256 rows (241: the 3129 samples in 13 equal chunks), the last block partial."""
    monkeypatch.setattr(session, "BLOCK_BYTES", block_bytes)
    monkeypatch.setattr(session, "CHUNK_ROWS", 256 if block_bytes != session.BLOCK_BYTES else session.CHUNK_ROWS)
    plant = uars_plant
    sc = named_scenario(default_model(), "mls-scan", duration=100.0)
    path = tmp_path / "run.h5"
    final = session.run_scenario(plant, sc, path, progress=False, log=lambda *_: None, keep=False)

    x0, u, p = sc.checked_vectors(plant)
    kept = {"x": [], "zd": []}

    def sink(t, y, x, zd):
        kept["x"].append(x.copy())
        kept["zd"].append(zd.copy())

    memory = Stepper(plant, sc.integrator).run(sc.duration, x0=x0, u=u, p=p, sink=sink)
    result = read_result(path)
    assert result.metadata["status"] == "completed"
    assert result.time.tobytes() == memory.time.tobytes()
    for e in plant.outputs.entries:
        expected = memory.y[:, e.slice]
        assert result.signals[e.label].tobytes() == (expected[:, 0] if e.size == 1 else expected).tobytes(), e.label
    assert result.states["x"].tobytes() == np.concatenate(kept["x"]).tobytes()
    assert result.states["zd"].tobytes() == np.concatenate(kept["zd"]).tobytes()
    assert final.x_final.tobytes() == memory.x_final.tobytes()
