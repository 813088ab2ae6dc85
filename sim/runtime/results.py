"""Streaming HDF5 storage of simulation results.

File layout::

    /time               float64 (n,), attribute units = "s"
    /signals/<label>    float64 (n, width), or (n,) for width 1; attribute units
    /states/<name>      float64 (n, width): the continuous state "x" and the held discrete
                        state "zd" at every sample; attribute labels (JSON list)
    /run/<name>         float64 (width,): the run's constant vectors, inputs "u" and
                        parameters "p"; attribute labels (JSON list)
    /committed_rows     int64 scalar: rows complete in every dataset
    root attributes     format, model_hash, scenario, settings (JSON), seed,
                        csisynth_version, start_time, status

Crash consistency: all objects are created first, then the file switches to
HDF5 SWMR (single-writer/multiple-reader) mode, in which the library orders its
metadata writes so the file on disk is always valid for a reader.  Datasets are
extended one by one, so after a crash their lengths may differ; each write
therefore flushes the data, then advances ``/committed_rows`` and flushes again.
Readers take ``/committed_rows`` as the length of the run, so a writer killed at
any moment leaves a file holding every row written: by default every row of
every ``append`` that returned; with ``block_bytes`` the appends are collected
and written in blocks of whole chunks (a few large writes instead of one per
dataset and append: measured 3x faster for UARS), and a kill loses at most the
block being collected (a run hands its chunks to the writer on a worker thread,
:class:`csisynth.runtime.run.ChunkDelivery`, so the writes overlap the
integration).  The status attribute is a fixed-size string rewritten
in place at close, still in SWMR mode, so a kill at that moment leaves the file
readable.  This covers a killed process (data handed to the OS survives it), not
a power loss.
"""

from __future__ import annotations

import datetime
import difflib
import json
import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from h5py import h5s

import csisynth
from csisynth.modelgen.contract.errors import OutputExists, UserError
from csisynth.modelgen.contract.labels import Label, LabelError

__all__ = [
    "FORMAT",
    "Result",
    "ResultFileError",
    "ResultWriter",
    "RunMetadata",
    "UnknownSignalError",
    "csisynth_version",
    "read_result",
]

log = logging.getLogger(__name__)

FORMAT = "csisynth-result/1"
_LIBVER = ("v110", "latest")  # v110 is the oldest file format that supports SWMR
_STATUS_BYTES = 256
# one line for both ways in: the csi commands' flag and the Python API's argument
_EXISTS = "result file {} already exists; --overwrite (csi) or overwrite=True (Python API) replaces it"


class ResultFileError(UserError):
    """A path that is not a readable csisynth result file."""


class UnknownSignalError(UserError, KeyError):
    """A signal label absent from a result."""

    def __str__(self) -> str:
        return str(self.args[0])


@dataclass(frozen=True)
class RunMetadata:
    """What identifies a run: model, scenario, solver/run settings and seed."""

    model_hash: str
    scenario: str
    settings: Mapping[str, Any] = field(default_factory=dict)
    seed: int | None = None


@dataclass(frozen=True)
class Result:
    """A simulation result read back from disk."""

    time: np.ndarray
    signals: dict[str, np.ndarray]
    units: dict[str, str]
    metadata: dict[str, Any]
    states: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (n, width)
    vectors: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (width,)
    labels: dict[str, list[str]] = field(default_factory=dict)  # scalar labels of states and vectors

    def signal(self, label: str) -> np.ndarray:
        """The samples of ``label``: (n,) for a scalar signal or one component ``name[index]`` of a vector
        (as `csisynth.runtime.run.Trajectory.signal`), (n, size) for a vector; unknown labels name close
        matches."""
        if label in self.signals:
            return self.signals[label]
        try:
            ref = Label.parse(label)
        except LabelError:
            ref = None
        if ref is not None and ref.index is not None and ref.name in self.signals:
            data = self.signals[ref.name]
            width = 1 if data.ndim == 1 else data.shape[1]
            if ref.index >= width:
                if data.ndim == 1:
                    raise UnknownSignalError(f"{label!r}: signal {ref.name!r} is a scalar; drop the index")
                raise UnknownSignalError(
                    f"{label!r}: index out of range (signal {ref.name!r} has {width} components, 0..{width - 1})"
                )
            return data if data.ndim == 1 else data[:, ref.index]
        matches = difflib.get_close_matches(label, self.signals, n=3)
        hint = f"did you mean {', '.join(matches)}?" if matches else (f"available: {', '.join(self.signals) or 'none'}")
        raise UnknownSignalError(f"unknown signal {label!r}; {hint}")


class ResultWriter:
    """Write a run to an HDF5 file chunk by chunk, readable after a crash.

    Parameters
    ----------
    path : str or Path
        The result file.
    signals : mapping of str to (int, str)
        label -> (width, units), in output order.
    metadata : RunMetadata
    chunk_rows : int
        Rows per HDF5 chunk.
    overwrite : bool
        Replace an existing file.
    states : mapping of str to list of str, optional
        A state's name ("x", "zd") -> its scalar labels.
    vectors : mapping of str to (ndarray, list of str), optional
        A constant vector's name ("u", "p") -> (values, scalar labels).
    block_bytes : int
        0: each append is written when it returns; else appends are collected in
        memory blocks of about this many bytes (whole chunks, one at least) and
        written block by block (the module doc).

    Use as a context manager: a normal exit records status "completed", an
    exception records "failed: <exception>" and keeps the data written so far.
    """

    def __init__(
        self,
        path: str | Path,
        signals: Mapping[str, tuple[int, str]],
        metadata: RunMetadata,
        chunk_rows: int = 1024,
        overwrite: bool = False,
        states: Mapping[str, list[str]] | None = None,
        vectors: Mapping[str, tuple[np.ndarray, list[str]]] | None = None,
        block_bytes: int = 0,
    ) -> None:
        self.path = Path(path)
        if chunk_rows < 1:
            raise ValueError(f"chunk_rows must be positive, got {chunk_rows}")
        self._widths: dict[str, int] = {}
        units: dict[str, str] = {}
        for label, (width, unit) in signals.items():
            Label.check_name(label)
            if not isinstance(width, (int, np.integer)) or width < 1:
                raise ValueError(f"signal {label!r}: width must be a positive integer, got {width!r}")
            self._widths[label] = int(width)
            units[label] = str(unit)
        settings = json.dumps(dict(metadata.settings), sort_keys=True)

        if not overwrite and self.path.exists():
            raise OutputExists(_EXISTS.format(self.path))
        row_bytes = 8 * (1 + sum(self._widths.values()) + sum(len(labels) for labels in (states or {}).values()))
        self._block_rows = max(1, block_bytes // (row_bytes * chunk_rows)) * chunk_rows if block_bytes else 0
        # without a block, appends need not cover whole chunks: HDF5's chunk cache (1 MiB per dataset)
        # keeps a partly written chunk; blocks are whole chunks, written once, needing none
        cache = 0 if self._block_rows else 1 << 20
        try:
            self._file = h5py.File(self.path, "w" if overwrite else "w-", libver=_LIBVER, rdcc_nbytes=cache)
        except FileExistsError:
            raise OutputExists(_EXISTS.format(self.path)) from None

        attrs = self._file.attrs
        attrs["format"] = FORMAT
        attrs["model_hash"] = metadata.model_hash
        attrs["scenario"] = metadata.scenario
        attrs["settings"] = settings
        if metadata.seed is not None:
            attrs["seed"] = int(metadata.seed)
        attrs["csisynth_version"] = csisynth_version()
        attrs["start_time"] = datetime.datetime.now(datetime.UTC).isoformat()
        attrs.create("status", _status_bytes("running"), dtype=f"S{_STATUS_BYTES}")

        self._time = self._file.create_dataset("time", shape=(0,), maxshape=(None,), chunks=(chunk_rows,), dtype="f8")
        self._time.attrs["units"] = "s"
        group = self._file.create_group("signals", track_order=True)
        self._datasets: dict[str, h5py.Dataset] = {}
        for label, width in self._widths.items():
            shape = (0,) if width == 1 else (0, width)
            ds = group.create_dataset(
                label, shape=shape, maxshape=(None,) + shape[1:], chunks=(chunk_rows,) + shape[1:], dtype="f8"
            )
            ds.attrs["units"] = units[label]
            self._datasets[label] = ds
        self._states: dict[str, h5py.Dataset] = {}
        if states:
            group = self._file.create_group("states", track_order=True)
            for name, labels in states.items():
                ds = group.create_dataset(
                    name,
                    shape=(0, len(labels)),
                    maxshape=(None, len(labels)),
                    chunks=(chunk_rows, len(labels)) if labels else True,
                    dtype="f8",
                )
                ds.attrs["labels"] = json.dumps(list(labels))
                self._states[name] = ds
        if vectors:
            group = self._file.create_group("run", track_order=True)
            for name, (values, labels) in vectors.items():
                group.create_dataset(name, data=np.asarray(values, dtype="f8")).attrs["labels"] = json.dumps(
                    list(labels)
                )
        self._committed = self._file.create_dataset("committed_rows", data=np.int64(0))
        self._rows = 0
        # the block: one array per dataset (time, signals, states), filled up to _filled rows
        self._targets = [self._time, *self._datasets.values(), *self._states.values()]
        self._block = [np.empty((self._block_rows, *ds.shape[1:])) for ds in self._targets] if self._block_rows else []
        self._filled = 0
        self._file.swmr_mode = True
        self._file.flush()

    @property
    def rows(self) -> int:
        """Number of committed rows (with ``block_bytes``, the collected ones are not yet)."""
        return self._rows

    def append(
        self, t: np.ndarray, values: Mapping[str, np.ndarray], states: Mapping[str, np.ndarray] | None = None
    ) -> None:
        """Append samples at times ``t`` (m,); ``values[label]`` is (m, width),
        ``states[name]`` (m, width) for every state the file was created with.

        Width-1 signals may also be given as (m,).  Returns once the chunk is
        committed to the file, or, with ``block_bytes``, collected in the block
        (written when the block is full and at close).
        """
        if self._file is None:
            raise ValueError(f"result file {self.path} is closed")
        t = np.asarray(t, dtype=np.float64)
        if t.ndim != 1:
            raise ValueError(f"time must have shape (m,), got {t.shape}")
        m = t.shape[0]
        missing = [label for label in self._widths if label not in values]
        extra = [label for label in values if label not in self._widths]
        if missing or extra:
            raise ValueError(f"append: missing signals {missing}, unexpected signals {extra}")
        rows = {label: self._checked(label, values[label], m) for label in self._widths}
        states = states or {}
        if set(states) != set(self._states):
            raise ValueError(f"append: states {sorted(states)}, expected {sorted(self._states)}")
        for name, ds in self._states.items():
            if np.shape(states[name]) != (m, ds.shape[1]):
                raise ValueError(f"state {name!r}: expected shape {(m, ds.shape[1])}, got {np.shape(states[name])}")
        if m == 0:
            return
        columns = [t, *rows.values(), *(states[k] for k in self._states)]
        if not self._block_rows:
            self._write(list(zip(self._targets, columns)))
            return
        done = 0
        while done < m:
            n = min(m - done, self._block_rows - self._filled)
            for block, data in zip(self._block, columns):
                block[self._filled : self._filled + n] = data[done : done + n]
            self._filled += n
            done += n
            if self._filled == self._block_rows:
                self._write_block()

    def _write_block(self) -> None:
        """Write the collected rows, if any, and empty the block."""
        if self._filled:
            self._write([(ds, block[: self._filled]) for ds, block in zip(self._targets, self._block)])
            self._filled = 0

    def _write(self, columns: list[tuple[h5py.Dataset, np.ndarray]]) -> None:
        """Extend every dataset by the rows given, write them, then commit them (the module doc).
        Through h5py's low-level calls: for a write of one chunk of UARS's 93 datasets, the
        high-level ones (resize, slice assignment) took 0.2 ms per dataset more."""
        start = self._rows
        stop = start + len(columns[0][1])
        for ds, data in columns:
            data = np.ascontiguousarray(data, dtype=np.float64)
            ds.id.set_extent((stop, *data.shape[1:]))
            if not data.size:  # a state without entries (zd of a system without blocks)
                continue
            selected = ds.id.get_space()
            selected.select_hyperslab((start,) + (0,) * (data.ndim - 1), data.shape)
            ds.id.write(h5s.create_simple(data.shape), selected, data)
        self._file.flush()
        self._committed[()] = stop
        self._file.flush()
        self._rows = stop

    def _checked(self, label: str, value: np.ndarray, m: int) -> np.ndarray:
        width = self._widths[label]
        array = np.asarray(value, dtype=np.float64)
        if width == 1 and array.shape == (m, 1):
            array = array[:, 0]
        expected = (m,) if width == 1 else (m, width)
        if array.shape != expected:
            raise ValueError(f"signal {label!r}: expected shape {expected}, got {array.shape}")
        return array

    def close(self, status: str = "completed") -> None:
        """Close the file and record ``status`` ("completed" or "failed: <reason>")."""
        if status != "completed" and not status.startswith("failed: "):
            raise ValueError(f"status must be 'completed' or 'failed: <reason>', got {status!r}")
        if self._file is None:
            return
        try:
            self._write_block()
        except BaseException as exc:
            status = f"failed: {_one_line(exc)}"
            raise
        finally:
            self._file.attrs.modify("status", _status_bytes(status))
            self._file.close()
            self._file = None

    def __enter__(self) -> ResultWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("completed" if exc is None else f"failed: {_one_line(exc)}")


def read_result(path: str | Path) -> Result:
    """Read a result file, complete or left behind by a crashed writer.

    A run that did not complete (killed: status "running"; or "failed: ...") is read up to its last
    committed row, and a warning (logging) says so, with the status and the time of its last sample;
    a file without a committed row is refused (`ResultFileError`)."""
    path = Path(path)
    if not path.is_file():
        raise ResultFileError(f"{path}: no such result file")
    try:
        f = h5py.File(path, "r", swmr=True)
    except OSError as exc:
        if "not already open for SWMR writing" in str(exc):
            raise ResultFileError(
                f"{path}: left open by a writer that stopped while creating it, before any data was committed"
            ) from None
        raise ResultFileError(f"{path}: not a readable HDF5 file ({_one_line(exc)})") from None
    with f:
        if f.attrs.get("format") != FORMAT:
            raise ResultFileError(f"{path}: not a csisynth result file")
        try:
            rows = int(f["committed_rows"][()])
            time = _committed(path, f["time"], rows)
            group = f["signals"]
            signals = {label: _committed(path, group[label], rows) for label in group}
            units = {label: str(group[label].attrs["units"]) for label in group}
            states = {name: _committed(path, ds, rows) for name, ds in f.get("states", {}).items()}
            vectors = {name: ds[()] for name, ds in f.get("run", {}).items()}
            labels = {
                name: json.loads(ds.attrs["labels"])
                for name, ds in [*f.get("states", {}).items(), *f.get("run", {}).items()]
            }
        except KeyError as exc:
            raise ResultFileError(f"{path}: incomplete csisynth result file ({_one_line(exc)})") from None
        metadata = {key: _python(value) for key, value in f.attrs.items() if key != "format"}
    metadata["settings"] = json.loads(metadata["settings"])
    metadata.setdefault("seed", None)
    status = metadata.get("status", "")
    if not time.size:
        raise ResultFileError(f"{path}: the run committed no sample (status {status!r}): nothing to analyse")
    if status != "completed":
        duration = metadata["settings"].get("duration")
        of = f" of {duration:g} s" if isinstance(duration, (int, float)) else ""
        log.warning(f"{path}: incomplete run (status {status!r}): its last sample is at t = {time[-1]:g} s{of}")
    return Result(
        time=time, signals=signals, units=units, metadata=metadata, states=states, vectors=vectors, labels=labels
    )


def _committed(path: Path, ds: h5py.Dataset, rows: int) -> np.ndarray:
    if ds.shape[0] < rows:
        raise ResultFileError(f"{path}: dataset {ds.name} holds {ds.shape[0]} rows, fewer than the {rows} committed")
    return ds[:rows]


def _python(value: Any) -> Any:
    value = value.item() if isinstance(value, np.generic) else value
    return value.decode("utf-8", errors="ignore") if isinstance(value, bytes) else value


def _status_bytes(status: str) -> np.bytes_:
    return np.bytes_(status.encode("utf-8")[:_STATUS_BYTES])


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def csisynth_version() -> str:
    """The csisynth version (stored with every result): ``csisynth.__version__``, the installed one."""
    return csisynth.__version__
