"""Read a flexible body's modal data from the file a description names (NPZ or NASTRAN)."""

from __future__ import annotations

from pathlib import Path

from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.structure.modal import ModalData, load_npz

NASTRAN_SUFFIXES = (".op2", ".op4", ".pch")


def load(
    path: Path,
    *,
    key: str,
    source: str,
    grids: dict[str, int],
    attachment,
    length_scale: float,
    mass_scale: float,
    nastran_files: dict | None = None,
) -> ModalData:
    """Modal data from ``path``; any problem is a :class:`ModelError` naming the file and key.

    ``nastran_files`` passes the keyword arguments ``deck``, ``matrices``, ``mass_matrix``,
    ``stiffness_matrix`` and ``attachment_grids`` of :func:`nastran.load_modal_data`; with
    ``craig_bampton`` true, ``path`` holds a Craig-Bampton model (:func:`nastran.load_craig_bampton`)."""
    suffix = path.suffix.lower()
    if suffix == ".npz":
        try:
            data = load_npz(path)
        except (KeyError, ValueError, OSError) as exc:
            raise ModelError(source, key, f"{path}: not a modal-data archive ({exc})") from None
    elif suffix in NASTRAN_SUFFIXES:
        # pyNastran takes about a second to import: only NASTRAN files load it
        from csisynth.modelgen.structure import nastran  # noqa: PLC0415

        if not grids or not attachment:
            raise ModelError(source, key, "NASTRAN modal data needs 'attachment_grid' and a [nastran_grids] table")
        options = dict(nastran_files or {})
        reader = nastran.load_craig_bampton if options.pop("craig_bampton", False) else nastran.load_modal_data
        try:
            data = reader(
                path, nodes=grids, attachment=attachment, length_scale=length_scale, mass_scale=mass_scale, **options
            )
        except nastran.NastranError as exc:
            raise ModelError(source, key, str(exc)) from None
    else:
        raise ModelError(source, key, f"unknown modal-data format {suffix!r} (expected .npz, .op2, .op4 or .pch)")
    problems = data.check_shapes()
    if problems:
        raise ModelError(source, key, f"{path}: {problems[0]}")
    return data
