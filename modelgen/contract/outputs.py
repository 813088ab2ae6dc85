"""Output locations checked before any work starts: one check for every command's output option.

A command that writes a file or a folder calls `check_output` on it first, so that a location that
cannot be written is one line naming the option and the path (exit 2), not a traceback after a long
run. The check is by trial: the missing folders are created, a scratch file is created and removed in
the target folder, and every folder the check created is removed again, so nothing is left behind
(a read-only or virtual file system, or a permission, refuses the trial as it would the real write).
The command then creates the missing folders (`make_parent`) when it writes. A file of a given kind
(a plot, a CSV table) must end in one of its suffixes, and an existing file is refused unless the
command was asked to replace it (``--overwrite``).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterable
from pathlib import Path

from csisynth.modelgen.contract.errors import OutputExists, OutputUnwritable, UsageError

__all__ = ["check_output", "make_parent", "refuse_earlier_files"]


def check_output(
    path: str | Path, option: str, folder: bool = False, suffixes: tuple[str, ...] = (), overwrite: bool = True
) -> Path:
    """Raise unless ``path`` can be written as a file (``folder`` False) or a folder.

    Parameters
    ----------
    path : str or Path
        The output location as given.
    option : str
        The command-line option (or argument) that names it, for the message (``"--out"``).
    folder : bool
        True: ``path`` is a folder the command writes into; False: a file it writes.
    suffixes : tuple of str
        A file's name must end in one of these (lower case, with the dot: ``(".png", ".pdf")``);
        empty: any name.
    overwrite : bool
        False: an existing file is refused (the command's ``--overwrite`` replaces it).

    Returns
    -------
    Path
        ``path``, unchanged (nothing is left on disk by the check).

    Raises
    ------
    OutputExists
        One line naming ``option`` and ``path``: a folder where a file is meant or the other way round,
        or an existing file without ``overwrite``.
    UsageError
        One line naming ``option`` and ``path``: a file name without one of ``suffixes``.
    OutputUnwritable
        One line naming ``option`` and ``path``: a path under a regular file, or a location that cannot
        be created or written.
    """
    path = Path(path)
    where = f"{option} {path}"
    if path.is_dir() and not folder:
        raise OutputExists(f"{where}: exists and is a folder, not a file")
    if path.exists() and not path.is_dir() and folder:
        raise OutputExists(f"{where}: exists and is not a folder")
    if suffixes and not folder and path.suffix.lower() not in suffixes:
        listed = ", ".join(suffixes[:-1]) + " or " + suffixes[-1] if len(suffixes) > 1 else suffixes[0]
        raise UsageError(f"{where}: the file name must end in {listed}")
    if path.is_file() and not folder and not overwrite:
        raise OutputExists(f"{where}: the file exists; --overwrite replaces it")
    target = path if folder else path.parent
    existing = target.absolute()
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise OutputUnwritable(f"{where}: {existing} is a file, not a folder")
    created = []
    try:
        for parent in reversed([target.absolute(), *target.absolute().parents]):
            if not parent.exists():
                parent.mkdir()
                created.append(parent)
        if path.exists() and not folder and not os.access(path, os.W_OK):
            raise OutputUnwritable(f"{where}: the file is not writable")
        with tempfile.TemporaryFile(dir=target.absolute()):
            pass
    except OSError as exc:
        raise OutputUnwritable(f"{where}: cannot be written ({exc.strerror or exc})") from None
    finally:
        for folder_made in reversed(created):
            with contextlib.suppress(OSError):  # something else wrote into it meanwhile: leave it
                folder_made.rmdir()
    return path


def refuse_earlier_files(folder: str | Path, names: Iterable[str], option: str = "--out") -> None:
    """Raise `OutputExists` if ``folder`` holds any of the files ``names`` that a command writes into it.

    For a command that writes into a folder given by ``option`` and replaces its files only with
    ``--overwrite``: call it, unless ``--overwrite`` is given, before the first file is written. The
    message names the option, the folder, the first file found and how many more there are."""
    folder = Path(folder)
    there = [name for name in names if (folder / name).exists()]
    if there:
        more = f" and {len(there) - 1} more of its files" if len(there) > 1 else ""
        them = "them" if more else "it"
        raise OutputExists(f"{option} {folder}: holds {there[0]}{more} already; --overwrite replaces {them}")


def make_parent(path: str | Path) -> Path:
    """Create the missing folders above the file ``path`` (which `check_output` found can be made).

    Parameters
    ----------
    path : str or Path
        An output file.

    Returns
    -------
    Path
        ``path`` as a Path.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path
