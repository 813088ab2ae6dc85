"""Modal data of a flexible body from NASTRAN files (through pyNastran), and writers.

File layout (what a SOL 103 run with OUTPUT4 / OUTPUT2 / punch requests provides):

* OP4 (ASCII, double precision), matrices by name:
    MGG, KGG  (6g x 6g) free-free g-set mass and stiffness, the attachment grid included,
              rows ordered by ascending grid id, components T1 T2 T3 R1 R2 R3;
    GRIDS     (g x 4)   grid id and x, y, z in the basic frame (the g-set order);
    PHG, LAMA optional  mode shapes (6g x n, cantilevered at the attachment) and
              eigenvalues omega^2 (n x 1, rad^2/s^2). Without them the modes are computed.
* OP2: real eigenvectors (SOL 103 OUGV1 / BOPHIG, with their eigenvalues) read by pyNastran;
* punch (.pch): real eigenvectors in the 80-column card format;
  for OP2 and punch the matrices come from a companion OP4 (default: same stem, ``.op4``).

Displacements and coordinates are taken in the basic frame (CP = CD = 0). The body frame of
the result is the basic frame translated to the attachment grid. Units: the files may use any
consistent length and mass units with seconds; ``length_scale`` (m per file length unit) and
``mass_scale`` (kg per file mass unit) convert them to SI. Shapes are re-normalised to unit
generalised mass with the SI mass matrix, so MASS or MAX normalisation in the file both work.

Every problem is a :class:`NastranError`, one line naming the file and what is wrong.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import scipy.linalg
import scipy.sparse

from csisynth.modelgen.contract.errors import UserError
from csisynth.modelgen.structure import fe as structure
from csisynth.modelgen.structure.fe import FEModel, Modes
from csisynth.modelgen.structure.modal import ModalData

MASS, STIFFNESS, GRIDS, SHAPES, EIGENVALUES = "MGG", "KGG", "GRIDS", "PHG", "LAMA"
_SUFFIXES = (".op2", ".op4", ".pch")
# ASCII OP4 and punch fields hold two-digit exponents; smaller magnitudes are written as zero.
_TINY = 1e-99


class NastranError(UserError):
    """A NASTRAN file cannot give modal data; the message names the file and the problem."""


# --- reading ----------------------------------------------------------------------------


def load_modal_data(
    path,
    nodes: dict[str, int],
    attachment: int,
    *,
    length_scale: float = 1.0,
    mass_scale: float = 1.0,
    matrices=None,
    damping_ratio: float = 0.005,
    max_frequency_hz: float | None = None,
    second_order: bool = True,
) -> ModalData:
    """Modal data of the body in ``path`` (.op4, .op2 or .pch), cantilevered at grid ``attachment``.

    nodes            output node name -> grid id (the attachment may be one of them;
                     otherwise it is added under the name ``attachment``)
    matrices         OP4 with MGG, KGG, GRIDS for an OP2 or punch file (default: same stem, .op4)
    damping_ratio    modal damping ratio given to every mode
    max_frequency_hz keep the modes at or below this frequency (all when None)
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in _SUFFIXES:
        raise NastranError(f"{path}: unknown extension {path.suffix!r}; expected .op2, .op4 or .pch")
    if not path.is_file():
        raise NastranError(f"{path}: file not found")
    op4_path = path if suffix == ".op4" else Path(matrices) if matrices is not None else path.with_suffix(".op4")
    if not op4_path.is_file():
        raise NastranError(f"{path}: needs MGG, KGG and GRIDS from an OP4 file; {op4_path} not found")
    op4 = _read_op4(op4_path)
    model = _fe_model(op4_path, op4, nodes, attachment, length_scale, mass_scale)
    if suffix == ".op4" and SHAPES not in op4:
        try:
            modes = structure.cantilever_modes(model, max_frequency_hz)
        except ValueError as exc:
            raise NastranError(f"{op4_path}: {exc}") from None
    else:
        reader = {".op4": _op4_modes, ".op2": _op2_modes, ".pch": _punch_modes}[suffix]
        grid_ids, eigenvalues, shapes = reader(path, op4)
        modes = _modes_in_model(path, model, grid_ids, eigenvalues, shapes, length_scale, max_frequency_hz)
    return structure.modal_data(model, modes, damping_ratio, second_order=second_order)


def _read_op4(path: Path) -> dict[str, np.ndarray]:
    """All matrices of an OP4 file as dense float arrays."""
    from pyNastran.op4.op4 import read_op4

    try:
        raw = read_op4(str(path), precision="double", debug=False)
    except Exception as exc:  # pyNastran raises many types on a malformed file
        raise NastranError(f"{path}: not a readable OP4 file ({_one_line(exc)})") from None
    out = {}
    for name, matrix in raw.items():
        data = matrix.data
        out[name.strip()] = np.asarray(data.toarray() if scipy.sparse.issparse(data) else data, dtype=float)
    return out


def _one_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"


def _require(path: Path, matrices: dict, name: str) -> np.ndarray:
    if name not in matrices:
        raise NastranError(f"{path}: matrix {name} missing (found: {', '.join(sorted(matrices)) or 'none'})")
    return matrices[name]


def _dof_scale(n_grids: int, length_scale: float) -> np.ndarray:
    """Per-DOF factor from file units to SI displacements: length for T1-T3, 1 for R1-R3."""
    return np.tile([length_scale] * 3 + [1.0] * 3, n_grids)


def _fe_model(
    path: Path, matrices: dict, nodes: dict[str, int], attachment: int, length_scale: float, mass_scale: float
) -> FEModel:
    """FEModel in SI from MGG, KGG, GRIDS, after checking sizes, ids, symmetry and definiteness."""
    grids = _require(path, matrices, GRIDS)
    if grids.ndim != 2 or grids.shape[1] != 4:
        raise NastranError(f"{path}: GRIDS is {grids.shape[0]} x {grids.shape[1]}; expected g x 4 (id, x, y, z)")
    grid_ids = np.rint(grids[:, 0]).astype(int)
    if np.any(np.diff(grid_ids) <= 0) or np.any(grid_ids <= 0):
        raise NastranError(f"{path}: GRIDS ids must be positive and strictly ascending (g-set order)")
    n = 6 * grid_ids.size
    names = {name: int(g) for name, g in nodes.items()}
    if attachment not in names.values():
        names = {"attachment": int(attachment), **names}
    attachment_name = next(name for name, g in names.items() if g == attachment)
    known = set(grid_ids.tolist())
    for name, g in names.items():
        if g not in known:
            raise NastranError(
                f"{path}: node {name!r} grid {g} is not in GRIDS ({grid_ids.size} grids, {grid_ids[0]}..{grid_ids[-1]})"
            )
    # Energy is invariant: q_SI = D q_file with D = diag(length for translations, 1 for rotations),
    # and energy scales by mass * length^2, so A_SI = mass * length^2 * D^-1 A_file D^-1.
    inverse = 1.0 / _dof_scale(grid_ids.size, length_scale)
    energy = mass_scale * length_scale**2
    checked = {}
    for name in (MASS, STIFFNESS):
        a = _require(path, matrices, name)
        if a.shape != (n, n):
            raise NastranError(
                f"{path}: {name} is {a.shape[0]} x {a.shape[1]}; expected {n} x {n} "
                f"(6 DOF x {grid_ids.size} grids in GRIDS)"
            )
        asymmetry = np.max(np.abs(a - a.T))
        if asymmetry > 1e-10 * np.max(np.abs(a)):  # far above rounding in a double-precision file
            raise NastranError(f"{path}: {name} is not symmetric (max |A - A^T| = {asymmetry:.3g})")
        checked[name] = energy * inverse[:, None] * a * inverse[None, :]
    model = FEModel(
        grid_ids=grid_ids,
        coordinates=grids[:, 1:4] * length_scale,
        mass=checked[MASS],
        stiffness=checked[STIFFNESS],
        node_names=names,
        attachment=attachment_name,
        units_note=(
            f"SI from {path.name} (length x {length_scale:g} m, mass x {mass_scale:g} kg); "
            f"frame: basic, origin at grid {attachment}"
        ),
    )
    _check_definite(path, model)
    return model


def _check_definite(path: Path, model: FEModel) -> None:
    free = model.free_dofs
    for name, a in ((MASS, model.mass), (STIFFNESS, model.stiffness)):
        try:
            scipy.linalg.cholesky(a[np.ix_(free, free)])
        except np.linalg.LinAlgError:
            raise NastranError(
                f"{path}: {name} with grid {model.attachment_grid} clamped is not positive "
                f"definite (massless DOF, mechanism or wrong attachment grid)"
            ) from None
    # A free-free stiffness has the rigid-body motions about any point as null space; a residual
    # above 1e-8 of |K| |r| (rounding is ~1e-16) means constrained DOF or coordinates in another frame.
    R = structure.rigid_body_modes(model)
    scale = np.max(np.abs(model.stiffness)) * max(1.0, np.max(np.abs(model.positions)))
    residual = np.max(np.abs(model.stiffness @ R))
    if residual > 1e-8 * scale:
        raise NastranError(
            f"{path}: {STIFFNESS} does not vanish on the rigid-body motions of the GRIDS "
            f"coordinates (|K R| = {residual:.3g}); expected a free-free KGG in the basic frame"
        )


def _modes_in_model(
    path: Path,
    model: FEModel,
    grid_ids: np.ndarray,
    eigenvalues: np.ndarray,
    shapes: np.ndarray,
    length_scale: float,
    max_frequency_hz: float | None,
) -> Modes:
    """Place per-grid shapes (m, 6, n) on the model's rows, convert to SI and mass-normalise."""
    if np.any(eigenvalues <= 0.0):
        raise NastranError(
            f"{path}: eigenvalue {eigenvalues.min():.6g} is not positive; expected "
            f"cantilevered modes without rigid-body modes"
        )
    rows = np.zeros((model.mass.shape[0], eigenvalues.size))
    present = set()
    for g, shape in zip(grid_ids, shapes):
        try:
            i = model.index(int(g))
        except ValueError:
            raise NastranError(f"{path}: eigenvector grid {g} is not in GRIDS of the matrices") from None
        rows[6 * i : 6 * i + 6] = shape
        present.add(int(g))
    missing = set(model.grid_ids.tolist()) - present - {model.attachment_grid}
    if missing:
        raise NastranError(f"{path}: eigenvectors lack grids {sorted(missing)[:5]} of the model")
    rows *= _dof_scale(model.grid_ids.size, length_scale)[:, None]
    keep = (
        np.ones(eigenvalues.size, bool)
        if max_frequency_hz is None
        else (np.sqrt(eigenvalues) / (2 * np.pi) <= max_frequency_hz)
    )
    order = np.argsort(eigenvalues[keep])
    return Modes(
        frequency_hz=np.sqrt(eigenvalues[keep][order]) / (2.0 * np.pi),
        shapes=structure.mass_normalised(model.mass, rows[:, keep][:, order]),
    )


def _op4_modes(path: Path, matrices: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    shapes = matrices[SHAPES]
    eigenvalues = _require(path, matrices, EIGENVALUES).ravel()
    grid_ids = np.rint(matrices[GRIDS][:, 0]).astype(int)
    if shapes.shape != (6 * grid_ids.size, eigenvalues.size):
        raise NastranError(
            f"{path}: {SHAPES} is {shapes.shape[0]} x {shapes.shape[1]}; expected "
            f"{6 * grid_ids.size} x {eigenvalues.size} (g-set rows x {EIGENVALUES} entries)"
        )
    return grid_ids, eigenvalues, shapes.reshape(grid_ids.size, 6, -1)


def _quiet_log():
    from cpylog import SimpleLogger

    return SimpleLogger(level="error")


def _op2_modes(path: Path, _matrices: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    from pyNastran.op2.op2 import read_op2

    try:
        op2 = read_op2(str(path), log=_quiet_log(), debug=None, build_dataframe=False)
    except Exception as exc:  # pyNastran raises many types on a malformed file
        raise NastranError(f"{path}: not a readable OP2 file ({_one_line(exc)})") from None
    tables = op2.eigenvectors
    if not tables:
        raise NastranError(f"{path}: no real eigenvectors (SOL 103 OUGV1/BOPHIG table)")
    if len(tables) > 1:
        raise NastranError(f"{path}: eigenvectors of several subcases {sorted(tables)}; expected one")
    table = next(iter(tables.values()))
    if np.any(table.node_gridtype[:, 1] != 1):
        raise NastranError(f"{path}: eigenvectors contain scalar or extra points; only GRIDs are supported")
    shapes = np.asarray(table.data, dtype=float).transpose(1, 2, 0)  # (grids, 6, modes)
    return table.node_gridtype[:, 0].astype(int), np.asarray(table.eigns, dtype=float), shapes


# Punch (.pch) eigenvector format, 80-column card images (MSC/NX Nastran DISP(PUNCH) in SOL 103):
#   $EIGENVALUE =  3.9478418E+01  MODE =     1                                    7
#         1001       G      6.937150E-03      5.348116E-05      9.216487E-02       8
#   -CONT-                  0.000000E+00      0.000000E+00      0.000000E+00       9
# columns 1-10 grid id, 11-18 point type, 19-36 / 37-54 / 55-72 T1 T2 T3 (R1 R2 R3 on the
# -CONT- line), 73-80 line number. pyNastran 1.4 reads punch bulk data (DMIG) but not punch
# results, so this reader and :func:`write_punch` are ours.
_EIGENVALUE_LINE = re.compile(r"\$EIGENVALUE\s*=\s*(\S+)\s+MODE\s*=\s*(\d+)")
_FIELDS = (slice(18, 36), slice(36, 54), slice(54, 72))


def _punch_float(text: str, path: Path, line_no: int) -> float:
    try:
        return float(text.replace("D", "E"))
    except ValueError:
        raise NastranError(f"{path}: line {line_no}: {text.strip()!r} is not a number") from None


def _punch_modes(path: Path, _matrices: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Eigenvalues and per-grid shapes of every $EIGENVECTOR block of a punch file."""
    modes: list[tuple[float, dict[int, list[float]]]] = []
    kind = ""
    current: dict[int, list[float]] | None = None
    grid = 0
    with open(path, errors="replace") as f:
        for line_no, line in enumerate(f, 1):
            card = line.rstrip("\n").ljust(72)[:72]
            if card.startswith("$"):
                match = _EIGENVALUE_LINE.match(card)
                if match and kind == "$EIGENVECTOR":
                    current = {}
                    modes.append((_punch_float(match.group(1), path, line_no), current))
                elif card.startswith("$COMPLEX"):
                    raise NastranError(f"{path}: line {line_no}: complex output; expected real eigenvectors")
                elif not card.startswith(("$TITLE", "$SUBTITLE", "$LABEL", "$REAL", "$SUBCASE", "$EIGENVALUE")):
                    kind, current = card.split("=")[0].strip(), None
                continue
            if current is None:
                continue
            values = [_punch_float(card[s], path, line_no) for s in _FIELDS]
            if card.startswith("-CONT-"):
                if grid not in current or len(current[grid]) != 3:
                    raise NastranError(f"{path}: line {line_no}: -CONT- without a grid line before it")
                current[grid].extend(values)
                continue
            point_type = card[10:18].strip()
            if point_type != "G":
                raise NastranError(f"{path}: line {line_no}: point type {point_type!r}; only GRIDs (G) are supported")
            grid = int(card[0:10])
            current[grid] = values
    if not modes:
        raise NastranError(f"{path}: no $EIGENVECTOR blocks with $EIGENVALUE lines")
    grid_ids = np.array(sorted(modes[0][1]), dtype=int)
    shapes = np.zeros((grid_ids.size, 6, len(modes)))
    for k, (_, vectors) in enumerate(modes):
        if sorted(vectors) != grid_ids.tolist() or any(len(v) != 6 for v in vectors.values()):
            raise NastranError(f"{path}: mode {k + 1} does not list the same grids with 6 components as mode 1")
        shapes[:, :, k] = [vectors[g] for g in grid_ids]
    return grid_ids, np.array([lam for lam, _ in modes]), shapes


# --- writing ----------------------------------------------------------------------------


def _flushed(a: np.ndarray) -> np.ndarray:
    return np.where(np.abs(a) < _TINY, 0.0, a)


def write_op4(path, model: FEModel, modes: Modes | None = None) -> None:
    """ASCII double-precision OP4 with MGG, KGG (sparse), GRIDS and, given modes, PHG and LAMA; SI units.

    pyNastran 1.4 writes binary OP4 only for dense matrices and that writer is broken, so the
    file is ASCII; sparse columns keep M and K small.
    """
    from pyNastran.op4.op4 import write_op4 as pynastran_write_op4

    matrices = {
        MASS: (6, scipy.sparse.coo_matrix(_flushed(model.mass))),
        STIFFNESS: (6, scipy.sparse.coo_matrix(_flushed(model.stiffness))),
        GRIDS: (2, np.column_stack([model.grid_ids.astype(float), _flushed(model.coordinates)])),
    }
    if modes is not None:
        matrices[SHAPES] = (2, _flushed(modes.shapes))
        matrices[EIGENVALUES] = (2, modes.eigenvalues[:, None])
    pynastran_write_op4(str(path), matrices, name_order=list(matrices), precision="double", is_binary=False)


def _grid_table(model: FEModel, modes: Modes) -> np.ndarray:
    """Shapes per grid (modes, grids, 6)."""
    return modes.shapes.reshape(model.grid_ids.size, 6, -1).transpose(2, 0, 1)


def write_op2(path, model: FEModel, modes: Modes) -> None:
    """OP2 with the real eigenvectors (OUGV1, SOL 103) and their eigenvalues, via pyNastran.

    pyNastran writes OP2 results in single precision (32-bit words), so shapes and eigenvalues
    carry about 7 significant digits; M and K go in the companion OP4 (:func:`write_op4`).
    """
    from pyNastran.op2.op2 import OP2
    from pyNastran.op2.tables.oug.oug_eigenvectors import RealEigenvectorArray

    node_gridtype = np.column_stack([model.grid_ids, np.ones_like(model.grid_ids)]).astype("int32")
    modes_numbers = np.arange(1, modes.frequency_hz.size + 1, dtype="int32")
    table = RealEigenvectorArray.add_modal_case(
        "OUGV1",
        node_gridtype,
        _grid_table(model, modes).astype("float32"),
        1,
        modes_numbers,
        modes.eigenvalues,
        modes.frequency_hz,
        is_sort1=True,
    )
    table.table_code = table.data_code["table_code"] = 7  # 7 = eigenvector (1 would be displacement)
    op2 = OP2(log=_quiet_log(), debug=None)
    op2.set_mode("msc")
    op2.eigenvectors[1] = table
    op2.write_op2(str(path), nastran_format="msc")


def _card(text: str, line_no: int) -> str:
    return f"{text:<72.72}{line_no:8d}\n"


def _punch_value(v: float) -> str:
    """18-column field with 11 significant digits (NASTRAN itself writes 7)."""
    return f" {0.0 if abs(v) < _TINY else v:17.10E}"


def write_punch(path, model: FEModel, modes: Modes, title: str = "csisynth") -> None:
    """Punch file of the real eigenvectors in the SOL 103 DISP(PUNCH) card format (SI units)."""
    lines = []
    for k, (eigenvalue, table) in enumerate(zip(modes.eigenvalues, _grid_table(model, modes))):
        header = [
            f"$TITLE   = {title}",
            "$SUBTITLE=",
            "$LABEL   =",
            "$EIGENVECTOR",
            "$REAL OUTPUT",
            "$SUBCASE ID =           1",
            f"$EIGENVALUE = {eigenvalue:.15E}  MODE = {k + 1:5d}",
        ]
        lines += header
        for grid_id, values in zip(model.grid_ids, table):
            lines.append(f"{grid_id:10d}{'G':>8}" + "".join(_punch_value(v) for v in values[:3]))
            lines.append(f"{'-CONT-':<18}" + "".join(_punch_value(v) for v in values[3:]))
    with open(path, "w") as f:
        f.writelines(_card(text, i + 1) for i, text in enumerate(lines))
