"""What a generated system was built from, recorded so that an up-to-date system loads without its description.

Reading a description means parsing it and its modal-data files (pyNastran's readers, Cholesky
factors, residual flexibilities: about a second for UARS) only to find, from the model hash, that the
compiled system is up to date. So every build records, in ``generated/<system>/inputs.json``:

- the files the description's loader opened for reading (the description, its modal data, decks,
  matrices, INCLUDE files: whatever it opened, seen by an audit hook on ``open`` while it loads),
- the compiler's sources (every ``.py``, ``.c`` and ``.h`` of ``csisynth.modelgen``, as
  :func:`csisynth.modelgen.compiler.codegen.fingerprint` hashes them),
- each with its size, modification time (ns) and SHA-256, and the names of the files beside each
  read file that share its stem (``boom.*`` beside ``boom.op2``: a reader may take a sibling it
  finds, as the OP4 beside an OP2, so one appearing or vanishing makes the system not fresh),
- the Python, the installed packages the model hash or the loader depend on, and the compile flags
  (:func:`environment`),
- the model hash they gave, and products of the description memoised for commands that need only
  them (:func:`memo`: the modes table of ``csi modes``).

A system is fresh when every recorded file still has its recorded SHA-256, taken without reading the
file when its size and modification time are the recorded ones (as ``git status`` and ``make`` do),
and read again when they are not; when the compiler's sources are the same set of files; when the
environment is the same; and when the manifest still carries the recorded model hash. A file changed
on disk changes its size or modification time, so its hash is taken anew, and a changed hash makes the
system not fresh: the description is then read and the model hash decides as before. Files modified
within :data:`RACY_NS` of their recording are hashed anew at every check until they are older (a
modification in the same clock tick as the recording would keep both). The hook sees the files
opened through Python's ``open`` in the loading thread (the readers csisynth uses: tomllib, NumPy,
pyNastran); a reader opening files from C, or from another thread, would have to be added here.
"""

from __future__ import annotations

import contextlib
import contextvars
import glob
import hashlib
import importlib.util
import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from csisynth.modelgen.contract import toolchain

__all__ = [
    "RECORD",
    "FileRecord",
    "InputRecord",
    "compiler_sources",
    "environment",
    "fresh_system",
    "generate",
    "load_description",
    "memo",
    "siblings",
]

RECORD = "inputs.json"
RECORD_VERSION = 1
RACY_NS = 2_000_000_000  # 2 s: coarser than the modification-time resolution of any common file system
MODELGEN = Path(__file__).resolve().parents[1]
# the packages whose version the model hash (CasADi) or the loaded description (its readers) depend on
PACKAGES = ("casadi", "numpy", "scipy", "pyNastran", "dacite")
_SOURCE_SUFFIXES = (".py", ".c", ".h")
# files the loader may open that are not its input: Python's own (a module imported while loading)
_IMPORT_SUFFIXES = (".py", ".pyc", ".so", ".pth")
_SPECIAL = ("/proc/", "/sys/", "/dev/")
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_TRUNC


@dataclass(frozen=True)
class FileRecord:
    """One input file as recorded.

    Parameters
    ----------
    path : str
        Absolute path.
    size : int
        Size, bytes.
    mtime_ns : int
        Modification time, ns since the epoch; -1: hash it at every check (modified too recently
        when recorded, see :data:`RACY_NS`).
    sha256 : str
        SHA-256 (hex) of the contents.
    """

    path: str
    size: int
    mtime_ns: int
    sha256: str

    @classmethod
    def of(cls, path: str, now_ns: int | None = None) -> FileRecord | None:
        """The record of the file at ``path`` now (None if it is not a readable file)."""
        try:
            before = os.stat(path)
            digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
            after = os.stat(path)
        except OSError:
            return None
        now_ns = time.time_ns() if now_ns is None else now_ns
        steady = (before.st_size, before.st_mtime_ns) == (after.st_size, after.st_mtime_ns)
        trusted = steady and now_ns - after.st_mtime_ns > RACY_NS
        return cls(path, after.st_size, after.st_mtime_ns if trusted else -1, digest)

    def current(self) -> FileRecord | None:
        """This record if the file's size and modification time are unchanged, else the file's record now."""
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        if self.mtime_ns >= 0 and (st.st_size, st.st_mtime_ns) == (self.size, self.mtime_ns):
            return self
        return FileRecord.of(self.path)


@dataclass(frozen=True)
class InputRecord:
    """What a generated system was built from (the module doc).

    Parameters
    ----------
    model_hash : str
        The model hash the inputs gave (the manifest's).
    description : str
        Absolute path of the description.
    environment : str
        :func:`environment` at the build.
    read : tuple of FileRecord
        The files the description's loader opened for reading.
    sources : tuple of FileRecord
        The compiler's sources (:func:`compiler_sources`).
    siblings : tuple of str
        :func:`siblings` of the read files.
    products : dict of str to str
        Products of the description memoised by :func:`memo`, by name.
    record_version : int
    """

    model_hash: str
    description: str
    environment: str
    read: tuple[FileRecord, ...]
    sources: tuple[FileRecord, ...]
    siblings: tuple[str, ...] = ()
    products: dict[str, str] = field(default_factory=dict)
    record_version: int = RECORD_VERSION

    @classmethod
    def from_json(cls, path: Path) -> InputRecord | None:
        """The record at ``path``; None when missing, unreadable, malformed or of another version."""
        try:
            data = json.loads(path.read_text())
            if data.pop("record_version") != RECORD_VERSION:
                return None
            files = {key: tuple(FileRecord(**f) for f in data.pop(key)) for key in ("read", "sources")}
            names = tuple(data.pop("siblings"))
            return cls(**data, **files, siblings=names)
        except (OSError, ValueError, TypeError, KeyError, AttributeError):
            return None

    def to_json(self, path: Path) -> None:
        """Write the record to ``path`` atomically (a reader sees the old record or the whole new one)."""
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps(asdict(self), indent=1))
        os.replace(tmp, path)


def compiler_sources() -> list[str]:
    """The compiler's sources: every ``.py``, ``.c`` and ``.h`` file of ``csisynth.modelgen``, sorted."""
    return sorted(str(p) for p in MODELGEN.rglob("*") if p.suffix in _SOURCE_SUFFIXES and "__pycache__" not in p.parts)


def siblings(read: tuple[FileRecord, ...]) -> tuple[str, ...]:
    """The files beside each read file whose names share its stem (``boom.*`` for ``boom.op2``), sorted."""
    found = set()
    for r in read:
        path = Path(r.path)
        found.update(glob.glob(glob.escape(str(path.with_suffix(""))) + ".*"))
    return tuple(sorted(found))


def environment() -> str:
    """SHA-256 of what else the model hash or the loaded description depend on: the Python, the
    installed :data:`PACKAGES` (found, not imported: each one's path and the size and modification
    time of its ``__init__``, which installing another version rewrites) and the compile flags."""
    packages = []
    for name in PACKAGES:
        spec = importlib.util.find_spec(name)
        origin = None if spec is None else spec.origin
        st = os.stat(origin) if origin else None
        packages.append((name, origin, st and (st.st_size, st.st_mtime_ns)))
    flags = (
        toolchain.CFLAGS,
        toolchain.COLD_CFLAGS,
        toolchain.COLD_FUNCTIONS,
        toolchain.HOT_CFLAGS,
        toolchain.HOT_FUNCTIONS,
        toolchain.TICK_LOOP_CFLAGS,
    )
    return hashlib.sha256(repr((sys.version, sys.prefix, packages, flags)).encode()).hexdigest()


# ---------------------------------------------------------------------------------------- recording

_OPENED: contextvars.ContextVar[set[str] | None] = contextvars.ContextVar("csisynth_opened", default=None)
_hooked = False


def _audit(event: str, args: tuple) -> None:
    """Audit hook: while :func:`_recording` is active in this context, note each file opened for reading."""
    if event != "open":
        return
    opened = _OPENED.get()
    if opened is None:
        return
    try:
        path, mode, flags = args
        if path is None or isinstance(path, int):
            return
        if mode is None:
            if flags & _WRITE_FLAGS:
                return
        elif any(c in str(mode) for c in "wax+"):
            return
        opened.add(os.path.abspath(os.fsdecode(path)))
    except Exception:  # an audit hook must never make open() fail
        return


@contextlib.contextmanager
def _recording() -> Iterator[set[str]]:
    """The set of files opened for reading, in this thread or task, inside the block."""
    global _hooked
    if not _hooked:
        sys.addaudithook(_audit)  # cannot be removed: inactive outside _recording (one context lookup per open)
        _hooked = True
    opened: set[str] = set()
    token = _OPENED.set(opened)
    try:
        yield opened
    finally:
        _OPENED.reset(token)


def _inputs(opened: set[str]) -> list[str]:
    return sorted(
        p for p in opened if not p.endswith(_IMPORT_SUFFIXES) and not p.startswith(_SPECIAL) and "__pycache__" not in p
    )


def load_description(description: Path):
    """Read a description (:func:`csisynth.modelgen.description.spec.load`), noting the files its loader opens.

    Returns
    -------
    craft : Spacecraft
    read : tuple of FileRecord
        The files it opened for reading, recorded before the load returned.
    """
    # the description reader pulls in the structure readers (pyNastran) and blocks: only here
    from csisynth.modelgen.description import spec  # noqa: PLC0415

    with _recording() as opened:
        craft = spec.load(description)
    read = tuple(r for p in _inputs(opened) if (r := FileRecord.of(p)) is not None)
    return craft, read


# ------------------------------------------------------------------------------------------ checking


def _manifest_hash(directory: Path) -> str | None:
    """The model hash of the manifest in ``directory``, if it and its library are there."""
    try:
        data = json.loads((directory / "manifest.json").read_text())
        if not (directory / data["library"]).is_file():
            return None
        return data["model_hash"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _check(record: InputRecord, directory: Path) -> InputRecord | None:
    """``record`` brought up to date (new stats for files whose contents are the recorded ones), or
    None if the system is not fresh."""
    if record.environment != environment() or _manifest_hash(directory) != record.model_hash:
        return None
    if [r.path for r in record.sources] != compiler_sources() or siblings(record.read) != record.siblings:
        return None
    checked = {}
    for key in ("read", "sources"):
        now = []
        for r in getattr(record, key):
            current = r.current()
            if current is None or current.sha256 != r.sha256:
                return None
            now.append(current)
        checked[key] = tuple(now)
    return replace(record, **checked)


def _fresh(description: Path, out_root: Path) -> tuple[Path, InputRecord] | None:
    """A fresh system under ``out_root`` built from ``description``, and its record (brought up to date)."""
    description = Path(description).resolve()
    for path in sorted(Path(out_root).glob(f"*/{RECORD}")):
        record = InputRecord.from_json(path)
        if record is None or record.description != str(description):
            continue
        checked = _check(record, path.parent)
        if checked is not None:
            if checked != record:  # files touched but not changed, or no longer racy: keep the check cheap
                with contextlib.suppress(OSError):
                    checked.to_json(path)
            return path.parent, checked
    return None


def fresh_system(description: Path, out_root: Path) -> Path | None:
    """The folder of a generated system built from ``description`` and fresh (the module doc), or None.

    Parameters
    ----------
    description : Path
        The TOML description.
    out_root : Path
        Folder of generated systems.

    Returns
    -------
    Path or None
    """
    found = _fresh(description, out_root)
    return None if found is None else found[0]


def memo(description: Path, out_root: Path, name: str, compute: Callable[[object], str]) -> str:
    """``compute(description as read)``, memoised in the record of a fresh system built from it.

    Parameters
    ----------
    description : Path
        The TOML description.
    out_root : Path
        Folder of generated systems.
    name : str
        The product's name in the record.
    compute : callable
        Spacecraft -> str; must depend on nothing but the description and ``csisynth.modelgen``
        (what the record covers).

    Returns
    -------
    str
        The stored product when a fresh system has it, else computed from the description read
        anew and stored: in the record of a fresh system built from the files just read, or in a
        new record of a system that has none but is up to date by its model hash.
    """
    found = _fresh(description, out_root)
    if found is not None and name in found[1].products:
        return found[1].products[name]
    sources = _compiler_records()
    craft, read = load_description(description)
    value = compute(craft)
    if found is not None:
        directory, record = found
        if [(r.path, r.sha256) for r in read] == [(r.path, r.sha256) for r in record.read]:
            with contextlib.suppress(OSError):
                replace(record, products={**record.products, name: value}).to_json(directory / RECORD)
    else:  # a system built without a record (codegen.generate called directly) gets one if it is up to date
        from csisynth.modelgen.compiler import codegen  # noqa: PLC0415  (the slow path only)

        directory = Path(out_root).resolve() / craft.name
        _record(directory, description, codegen.fingerprint(craft), read, sources, {name: value})
    return value


# ------------------------------------------------------------------------------------------ building


def generate(description: Path, out_root: Path, *, force: bool = False, log: Callable[[str], None] = print) -> Path:
    """Compile ``description`` into ``out_root/<name>/`` (:func:`csisynth.modelgen.compiler.codegen.generate`)
    unless a fresh system is there, and record its inputs.

    Parameters
    ----------
    description : Path
        The TOML description.
    out_root : Path
        Folder of generated systems.
    force : bool
        Regenerate even when up to date.
    log : callable
        ``log(message)`` for progress messages.

    Returns
    -------
    Path
        The system's folder.
    """
    out_root = Path(out_root).resolve()
    if not force and (directory := fresh_system(description, out_root)):
        log(f"{directory.name}: up to date ({directory})")
        return directory
    # the compiler (the equations, CasADi code generation) loads only when the system is not fresh
    from csisynth.modelgen.compiler import codegen  # noqa: PLC0415

    sources = _compiler_records()
    craft, read = load_description(description)
    directory = codegen.generate(craft, out_root, force=force, log=log)
    _record(directory, description, codegen.fingerprint(craft), read, sources)
    return directory


def _compiler_records() -> tuple[FileRecord, ...]:
    """The records of the compiler's sources, taken before the description is read and compiled."""
    return tuple(r for p in compiler_sources() if (r := FileRecord.of(p)) is not None)


def _record(
    directory: Path,
    description: Path,
    model_hash: str,
    read: tuple[FileRecord, ...],
    sources: tuple[FileRecord, ...],
    products: dict[str, str] | None = None,
) -> None:
    """Write the record of the system in ``directory`` if it was built from ``model_hash`` (not when
    it is missing, stale, or another process rebuilt it meanwhile from other inputs)."""
    if _manifest_hash(directory) != model_hash:
        return
    record = InputRecord(
        model_hash=model_hash,
        description=str(Path(description).resolve()),
        environment=environment(),
        read=read,
        sources=sources,
        siblings=siblings(read),
        products=products or {},
    )
    with contextlib.suppress(OSError):
        record.to_json(directory / RECORD)
