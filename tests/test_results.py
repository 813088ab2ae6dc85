"""Tests for the streaming HDF5 result writer and reader."""

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from csisynth.runtime.results import (
    Result,
    ResultFileError,
    ResultWriter,
    RunMetadata,
    UnknownSignalError,
    read_result,
)

REPO = Path(__file__).resolve().parents[1]
SIGNALS = {"bus.rate": (3, "rad/s"), "mls.antenna.angle": (1, "rad")}
METADATA = RunMetadata(model_hash="3f2a9c", scenario="slew_90deg", settings={"rtol": 1e-8, "solver": "cvodes"}, seed=42)


def chunk(start: int, rows: int) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Deterministic samples for rows start..start+rows-1."""
    r = np.arange(start, start + rows, dtype=float)
    return r * 0.1, {"bus.rate": np.stack([r, 2 * r, 3 * r], axis=1), "mls.antenna.angle": -r}


def test_round_trip(tmp_path):
    path = tmp_path / "run.h5"
    t, values = chunk(0, 5)
    with ResultWriter(path, SIGNALS, METADATA) as writer:
        writer.append(t, values)
    result = read_result(path)
    assert isinstance(result, Result)
    np.testing.assert_array_equal(result.time, t)
    np.testing.assert_array_equal(result.signal("bus.rate"), values["bus.rate"])
    np.testing.assert_array_equal(result.signal("mls.antenna.angle"), values["mls.antenna.angle"])
    assert result.signal("mls.antenna.angle").shape == (5,)
    assert list(result.signals) == list(SIGNALS)
    assert result.units == {"bus.rate": "rad/s", "mls.antenna.angle": "rad"}
    meta = result.metadata
    assert meta["model_hash"] == "3f2a9c"
    assert meta["scenario"] == "slew_90deg"
    assert meta["settings"] == {"rtol": 1e-8, "solver": "cvodes"}
    assert meta["seed"] == 42
    assert meta["status"] == "completed"
    assert meta["csisynth_version"] and meta["start_time"]


def test_width_one_signal_accepts_column(tmp_path):
    path = tmp_path / "run.h5"
    t, values = chunk(0, 4)
    values["mls.antenna.angle"] = values["mls.antenna.angle"][:, None]
    with ResultWriter(path, SIGNALS, METADATA) as writer:
        writer.append(t, values)
    assert read_result(path).signal("mls.antenna.angle").shape == (4,)


def test_append_many_chunks(tmp_path):
    path = tmp_path / "run.h5"
    sizes = [1, 7, 64, 3, 100, 0, 29]
    with ResultWriter(path, SIGNALS, METADATA, chunk_rows=16) as writer:
        start = 0
        for size in sizes:
            writer.append(*chunk(start, size))
            start += size
        assert writer.rows == sum(sizes)
    result = read_result(path)
    t, values = chunk(0, sum(sizes))
    np.testing.assert_array_equal(result.time, t)
    np.testing.assert_array_equal(result.signal("bus.rate"), values["bus.rate"])


STATES = {"x": ["q0", "q1", "q2", "q3"], "zd": []}


def random_chunk(rng, rows: int):
    t = rng.normal(size=rows)
    values = {"bus.rate": rng.normal(size=(rows, 3)), "mls.antenna.angle": rng.normal(size=rows)}
    return t, values, {"x": rng.normal(size=(rows, 4)), "zd": np.zeros((rows, 0))}


@pytest.mark.parametrize("block_bytes", [1, 700, 20_000])
def test_blocks_write_what_appends_write(tmp_path, block_bytes):
    """Collected in blocks (of one chunk, several, more than the run), the file holds bit for bit
    what one write per append gives."""
    sizes = [1, 7, 64, 3, 100, 0, 29, 250, 16]
    chunks = [random_chunk(np.random.default_rng(i), m) for i, m in enumerate(sizes)]
    results = []
    for name, kwargs in [("appends.h5", {}), ("blocks.h5", {"block_bytes": block_bytes})]:
        with ResultWriter(tmp_path / name, SIGNALS, METADATA, chunk_rows=16, states=STATES, **kwargs) as writer:
            for t, values, states in chunks:
                writer.append(t, values, states)
            assert writer.rows <= sum(sizes)
        results.append(read_result(tmp_path / name))
    appends, blocks = results
    assert len(blocks.time) == sum(sizes)
    for a, b in [(appends.time, blocks.time), *zip(appends.signals.values(), blocks.signals.values())]:
        assert a.tobytes() == b.tobytes()
    assert appends.states["x"].tobytes() == blocks.states["x"].tobytes()
    assert blocks.states["zd"].shape == (sum(sizes), 0)


def test_failure_writes_the_collected_block(tmp_path):
    path = tmp_path / "run.h5"
    with pytest.raises(RuntimeError), ResultWriter(path, SIGNALS, METADATA, block_bytes=1 << 20) as writer:
        writer.append(*chunk(0, 8))
        assert writer.rows == 0  # collected, not yet written
        raise RuntimeError("CVODES step failed")
    result = read_result(path)
    assert result.metadata["status"] == "failed: RuntimeError: CVODES step failed"
    np.testing.assert_array_equal(result.time, chunk(0, 8)[0])


def test_failed_block_write_fails_the_run(tmp_path, monkeypatch):
    """A block's write fails (a full disk): the append raises it, the status names it, and the blocks
    written before it are read back."""
    path, writes = tmp_path / "run.h5", []
    write = ResultWriter._write

    def full_disk(self, columns):
        writes.append(len(columns[0][1]))
        if len(writes) >= 2:  # the disk stays full: the close's write of the block fails too
            raise OSError(28, "No space left on device")
        write(self, columns)

    monkeypatch.setattr(ResultWriter, "_write", full_disk)
    with (
        pytest.raises(OSError, match="No space left"),
        ResultWriter(path, SIGNALS, METADATA, chunk_rows=16, block_bytes=1) as writer,
    ):
        for k in range(8):  # blocks of one 16-row chunk: the second one's write fails
            writer.append(*chunk(16 * k, 16))
    assert writes == [16, 16, 16]  # the second append's write raised; the close's retry of its block too
    result = read_result(path)
    assert result.metadata["status"] == "failed: OSError: [Errno 28] No space left on device"
    np.testing.assert_array_equal(result.time, chunk(0, 16)[0])


def test_append_rejects_bad_shapes_and_labels(tmp_path):
    with ResultWriter(tmp_path / "run.h5", SIGNALS, METADATA) as writer:
        t, values = chunk(0, 3)
        with pytest.raises(ValueError, match="bus.rate"):
            writer.append(t, {**values, "bus.rate": values["bus.rate"][:, :2]})
        with pytest.raises(ValueError, match="missing signals"):
            writer.append(t, {"bus.rate": values["bus.rate"]})
        with pytest.raises(ValueError, match="unexpected signals"):
            writer.append(t, {**values, "bus.torque": values["bus.rate"]})
        assert writer.rows == 0


def test_a_component_is_one_column(tmp_path):
    """``label[index]`` is a component of a vector (as a Trajectory reads it); a scalar's only one is [0]."""
    path = tmp_path / "run.h5"
    t, values = chunk(0, 3)
    with ResultWriter(path, SIGNALS, METADATA) as writer:
        writer.append(t, values)
    result = read_result(path)
    np.testing.assert_array_equal(result.signal("bus.rate[2]"), values["bus.rate"][:, 2])
    np.testing.assert_array_equal(result.signal("mls.antenna.angle[0]"), values["mls.antenna.angle"])
    with pytest.raises(UnknownSignalError, match=r"'bus.rate\[3\]': index out of range .* 0..2"):
        result.signal("bus.rate[3]")
    with pytest.raises(UnknownSignalError, match="did you mean bus.rate"):
        result.signal("bus.rates[0]")


def test_unknown_label_lists_close_matches(tmp_path):
    path = tmp_path / "run.h5"
    with ResultWriter(path, SIGNALS, METADATA) as writer:
        writer.append(*chunk(0, 2))
    result = read_result(path)
    with pytest.raises(UnknownSignalError, match="did you mean bus.rate"):
        result.signal("bus.rates")
    with pytest.raises(KeyError, match="available: bus.rate, mls.antenna.angle"):
        result.signal("zzz")


@pytest.mark.parametrize("label", ["bus rate", "bus..rate", "1bus.rate", "bus.rate.", "bus/rate", ""])
def test_bad_label_rejected(tmp_path, label):
    with pytest.raises(ValueError, match="invalid signal label") as info:
        ResultWriter(tmp_path / "run.h5", {label: (1, "m")}, METADATA)
    assert repr(label) in str(info.value)
    assert not (tmp_path / "run.h5").exists()


def test_existing_file_protected(tmp_path):
    path = tmp_path / "run.h5"
    path.write_bytes(b"precious")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        ResultWriter(path, SIGNALS, METADATA)
    assert path.read_bytes() == b"precious"
    with ResultWriter(path, SIGNALS, METADATA, overwrite=True) as writer:
        writer.append(*chunk(0, 1))
    assert len(read_result(path).time) == 1


def test_failure_in_context_records_status(tmp_path):
    path = tmp_path / "run.h5"
    with pytest.raises(RuntimeError), ResultWriter(path, SIGNALS, METADATA) as writer:
        writer.append(*chunk(0, 8))
        raise RuntimeError("CVODES step failed\nat t=12.5")
    result = read_result(path)
    assert result.metadata["status"] == "failed: RuntimeError: CVODES step failed"
    assert len(result.time) == 8


def test_read_errors_name_the_path(tmp_path):
    missing = tmp_path / "missing.h5"
    with pytest.raises(ResultFileError, match="missing.h5"):
        read_result(missing)
    garbage = tmp_path / "garbage.h5"
    garbage.write_text("not hdf5")
    with pytest.raises(ResultFileError, match="garbage.h5.*not a readable HDF5 file"):
        read_result(garbage)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f["x"] = 1.0
    with pytest.raises(ResultFileError, match="foreign.h5.*not a csisynth result file"):
        read_result(foreign)


WRITER_SCRIPT = textwrap.dedent("""
    import sys
    import numpy as np
    from csisynth.runtime.results import ResultWriter, RunMetadata

    signals = {f"bus.wheel{i}.rate": (3, "rad/s") for i in range(12)}
    signals["mls.antenna.angle"] = (1, "rad")
    rows = 200
    with ResultWriter(sys.argv[1], signals, RunMetadata("h", "kill"), chunk_rows=256) as writer:
        start = 0
        while True:
            r = np.arange(start, start + rows, dtype=float)
            values = {label: np.stack([r, 2 * r, 3 * r], axis=1) for label in signals}
            values["mls.antenna.angle"] = -r
            writer.append(r * 0.01, values)
            start += rows
            print(start, flush=True)
""")


@pytest.mark.parametrize("chunks_before_kill, delay", [(1, 0.0), (2, 0.002), (4, 0.007), (7, 0.013)])
def test_sigkill_leaves_readable_file(tmp_path, chunks_before_kill, delay):
    script = tmp_path / "writer.py"
    script.write_text(WRITER_SCRIPT)
    path = tmp_path / "killed.h5"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, str(script), str(path)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        committed = [int(proc.stdout.readline()) for _ in range(chunks_before_kill)][-1]
        time.sleep(delay)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    committed = max([committed, *map(int, proc.stdout.read().split())])

    result = read_result(path)
    n = len(result.time)
    assert n >= committed
    assert all(len(v) == n for v in result.signals.values())
    assert result.metadata["status"] == "running"
    r = np.arange(n, dtype=float)
    np.testing.assert_array_equal(result.time, r * 0.01)
    np.testing.assert_array_equal(result.signal("bus.wheel11.rate")[:, 2], 3 * r)
    np.testing.assert_array_equal(result.signal("mls.antenna.angle"), -r)


def test_writer_killed_while_creating_file_is_reported(tmp_path):
    path = tmp_path / "stillborn.h5"
    code = (
        "import os, h5py, sys; f = h5py.File(sys.argv[1], 'w', libver=('v110', 'latest')); "
        "f.attrs['format'] = 'csisynth-result/1'; f.flush(); os.kill(os.getpid(), 9)"
    )
    subprocess.run([sys.executable, "-c", code, str(path)])
    with pytest.raises(ResultFileError, match="stillborn.h5.*stopped while creating it"):
        read_result(path)
