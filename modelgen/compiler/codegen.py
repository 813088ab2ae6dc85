"""C code generation: the System's named casadi.Functions -> C -> shared library + manifest.

Layout of ``generated/<system>/``: one C file ``<system>_<unit>.c`` per translation unit
(compiled in parallel), the linked ``<system>_<hash12>.so``, the serialised graphs and
``manifest.json`` (written last, with the list of C sources). The hash covers the model
(spec values and modal data), the modelgen sources and the CasADi version, so an
unchanged model costs nothing and a changed one is regenerated; a stale library is
never loaded because the Plant checks the manifest's hash against the file name.

Object cache: the C files carry no model hash (their internal symbols are prefixed by
``<system>_<unit>``), so a change that leaves a function's code as it was (an edit of the
modelgen sources elsewhere, a block that does not touch the plant's equations) gives the
same C text; each object is kept in ``<out_root>/.objcache/<sha256>.o``, keyed by the C
text, the compiler and its flags, and only the units whose text changed are compiled. The
plant's C text itself is kept in ``<out_root>/.objcache/<plant_key>.plant/`` (:func:`plant_key`:
the mechanics without the blocks, exact), so that a change of the blocks generates none of it.

Translation units (:func:`write_library`), compiled in the background as soon as each is
written (:class:`ObjectBuilder`):
  plant       plant_outputs(t, x, u, p) -> (y, xdot) and plant_ode -> xdot through its body (-O1 with
              fused multiply-adds: the tick loop's right-hand side, toolchain.HOT_CFLAGS): the
              mechanics in the plant's own states, inputs and parameters (the first of x and p)
  plant_fwd1  fwd1_plant_ode, the ode's forward derivative (the largest unit)
  plant_mass  plant_mass -> M (-O0)
  wiring      ode, fwd1_ode, outputs, mass_matrix: the blocks' outputs and the plant inputs they
              drive, around calls of the plant's functions
  update      update
The plant's C text depends on the mechanics alone, so a change of the blocks (their structure
too: inputs, new blocks, continuous block states) recompiles the wiring and the update only. The
ode shares the compiled body of the plant's outputs (their expression graphs share most
subexpressions), as the tick loop needs both at each output sample.

Generated functions (fixed names):
  ode(t, x, z[0], p=[p; zd; u], u[0]) -> (ode, alg[0], quad[0], zero[0])  CVODES signature
  fwd1_ode                             its forward derivative; casadi.external finds it and
                                       builds Jacobians from it (a dense symbolic Jacobian
                                       in all parameters would be several times the code)
  outputs(t, x, zd, u, p) -> (y, xdot) xdot beside y: the etd tick loop needs both at each
                                       output sample, and with shared subexpressions they
                                       cost about what y costs alone (UARS: 36 k operations
                                       against 35 k + 34 k apart)
  update(t, tick, x, zd, u, p) -> zd+  (all blocks, each gated by its sampling instants)
  mass_matrix(t, x, zd, u, p) -> M     (free speeds; for checks and linear analysis)
  csisynth_etd_controlled              the etd tick loop over these (tickloop.c, not generated)

The same Functions are also saved as serialised CasADi graphs (``<name>.casadi``) so that
``sim`` can differentiate them to any order (linearisation, sensitivities) without the
model sources; more graphs are saved only, never compiled: ``sensed_update(t, tick, x, zd, u, p, d)
-> (zd+, readings)``, the update with a perturbation on the sampled blocks' inputs (margins at the
sensor outputs, `sensed_update`), and for a System with quantisers or rate-commanded steppers
``linear_ode``, ``linear_outputs`` and ``linear_update``: the System under the blocks' linear
surrogates, which the linear analyses differentiate (`linear_graphs`; the sensed update has them too).
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import functools
import hashlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import time
from collections.abc import Callable
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import casadi as ca
import numpy as np

from csisynth.modelgen.compiler.synthesis import PlantPart, System, synthesise
from csisynth.modelgen.contract.descriptors import FlexibleBodyDescriptor
from csisynth.modelgen.contract.errors import CompilerNotFound, OutputUnwritable, ToolchainError
from csisynth.modelgen.contract.manifest import BuildTiming, CSource, Manifest, ManifestError
from csisynth.modelgen.contract.toolchain import (
    CFLAGS,
    COLD_CFLAGS,
    COLD_FUNCTIONS,
    HOT_CFLAGS,
    HOT_FUNCTIONS,
    TICK_LOOP_CFLAGS,
)
from csisynth.modelgen.description.spec import Spacecraft

# the etd tick loop and its forward sensitivities, fixed sources linked into every library (compiled
# with TICK_LOOP_CFLAGS)
TICK_LOOPS = (Path(__file__).with_name("tickloop.c"), Path(__file__).with_name("sensloop.c"))
# the object cache: <out_root>/.objcache/<key>.o, the most recently used CACHE_OBJECTS kept
# (UARS uses 5, about 2 MB; the test models about 150)
OBJECT_CACHE = ".objcache"
# the plant's Functions that the wired ones call (library_units)
PLANT_FUNCTIONS = ("plant_outputs", "plant_ode", "fwd1_plant_ode", "plant_mass")
CACHE_OBJECTS = 200
CACHE_PLANTS = 20  # the plants' C texts (<plant_key>.plant/: UARS 3.2 MB), by the mechanics they are of


def fingerprint(craft: Spacecraft) -> str:
    """SHA-256 of the model, the modelgen sources and the CasADi version.

    The description is hashed by its values rounded to single precision: values derived
    from the files (modes re-normalised, invariants, residual compliances) differ in their
    last bits with the BLAS threading, which must not make the same model look changed.
    A description read from a file adds the bytes of the file and of its modal-data files."""
    h = hashlib.sha256()
    _feed(h, craft, np.float32)
    description = Path(craft.source)
    if description.is_file():
        h.update(description.read_bytes())
    _feed_sources(h, craft)
    h.update(" ".join((*CFLAGS, *COLD_CFLAGS, *COLD_FUNCTIONS, *HOT_CFLAGS, *HOT_FUNCTIONS)).encode())
    return h.hexdigest()


def plant_key(craft: Spacecraft) -> str:
    """SHA-256 of what the plant's C text (:func:`plant_functions`) depends on: the description's
    values but its blocks and aliases, exact (a value that differs in its last bit gives another
    key: the plant is generated anew, never taken for another), its modal-data files, the
    modelgen sources and the CasADi version."""
    h = hashlib.sha256(b"plant")
    _feed(h, dataclasses.replace(craft, blocks=(), aliases=()), np.float64)
    _feed_sources(h, craft)
    return h.hexdigest()


def _feed(h, obj, precision) -> None:
    """Feed the values of ``obj`` (dataclasses, arrays, floats at ``precision``, containers) to ``h``."""
    if dataclasses.is_dataclass(obj):
        h.update(type(obj).__name__.encode())
        for f in dataclasses.fields(obj):
            if f.name != "source":
                h.update(f.name.encode())
                _feed(h, getattr(obj, f.name), precision)
    elif isinstance(obj, np.ndarray):
        h.update(str(obj.shape).encode())
        h.update(np.ascontiguousarray(obj, dtype=precision).tobytes())
    elif isinstance(obj, float):
        h.update(precision(obj).tobytes())
    elif isinstance(obj, dict):
        for k in sorted(obj):
            h.update(repr(k).encode())
            _feed(h, obj[k], precision)
    elif isinstance(obj, (list, tuple)):
        h.update(b"[")
        for item in obj:
            _feed(h, item, precision)
        h.update(b"]")
    else:
        h.update(repr(obj).encode())


def _feed_sources(h, craft: Spacecraft) -> None:
    """Feed the bytes of the modal-data files of a description read from a file, of the modelgen
    sources and the tick loop, and the CasADi version to ``h``."""
    if Path(craft.source).is_file():
        for fb in craft.flexible_bodies:
            data = Path(fb.source)
            for path in (data, data.with_suffix(".op4")) if data.suffix.lower() in (".op2", ".pch") else (data,):
                if path.is_file():
                    h.update(path.read_bytes())
    for src in sorted([*Path(__file__).parents[1].rglob("*.py"), *TICK_LOOPS]):
        h.update(src.read_bytes())
    h.update(ca.__version__.encode())


def functions(system: System) -> list[ca.Function]:
    """The named Functions of a System, in generation order."""
    t, x, z, u, p = system.args()
    p_int = ca.vertcat(p, z, u)
    cse = {"cse": True}
    # dense results: the tick loop (tickloop.c) reads them as plain arrays
    xdot, y, z_next = ca.densify(system.xdot), ca.densify(system.y), ca.densify(system.z_next)
    ode = ca.Function(
        "ode",
        [t, x, ca.SX(0, 1), p_int, ca.SX(0, 1)],
        [xdot, ca.SX(0, 1), ca.SX(0, 1), ca.SX(0, 1)],
        ca.dyn_in(),
        ca.dyn_out(),
        cse,
    )
    names = ["t", "x", "zd", "u", "p"]
    outputs = ca.Function("outputs", [t, x, z, u, p], [y, xdot], names, ["y", "xdot"], cse)
    update = ca.Function(
        "update", [t, system.tick, x, z, u, p], [z_next], ["t", "tick", "x", "zd", "u", "p"], ["zd_next"], cse
    )
    mass = ca.Function("mass_matrix", [t, x, z, u, p], [system.mass_matrix], names, ["M"], cse)
    return [ode, ode.forward(1), outputs, update, mass]


def sensed_update(system: System) -> ca.Function:
    """``sensed_update(t, tick, x, zd, u, p, d) -> (zd_next, readings)``: the update with ``d`` added to
    the sampled blocks' inputs, and those inputs as the blocks read them (before ``d``), both in manifest
    block order (`BlockDescriptor.inputs`). Saved as a graph only, never compiled: the margins at sensor
    outputs differentiate it."""
    t, x, z, u, p = system.args()
    return ca.Function(
        "sensed_update",
        [t, system.tick, x, z, u, p, system.reading_perturbation],
        [ca.densify(system.z_next_sensed), ca.densify(system.readings)],
        ["t", "tick", "x", "zd", "u", "p", "d"],
        ["zd_next", "readings"],
        {"cse": True},
    )


def linear_graphs(system: System) -> list[ca.Function]:
    """The System under its blocks' linear surrogates (`LinearSurrogate`), with the signatures of
    ``ode``, ``outputs`` and ``update``: ``linear_ode``, ``linear_outputs``, ``linear_update``. Saved as
    graphs only, never compiled, and only for a System with a surrogate (else the linear analyses read
    the System's own graphs)."""
    lin = system.linear
    if lin is None or not lin.blocks:
        return []
    t, x, z, u, p = system.args()
    names = ["t", "x", "zd", "u", "p"]
    cse = {"cse": True}
    xdot = ca.densify(lin.xdot)
    none = ca.SX(0, 1)
    return [
        ca.Function("linear_ode", [t, x, none, ca.vertcat(p, z, u), none], [xdot, none, none, none], cse),
        ca.Function("linear_outputs", [t, x, z, u, p], [ca.densify(lin.y), xdot], names, ["y", "xdot"], cse),
        ca.Function(
            "linear_update",
            [t, system.tick, x, z, u, p],
            [ca.densify(lin.z_next)],
            ["t", "tick", "x", "zd", "u", "p"],
            ["zd_next"],
            cse,
        ),
    ]


def find_compiler() -> str:
    cc = os.environ.get("CC", "cc")
    path = shutil.which(cc) or shutil.which("gcc")
    if not path:
        raise CompilerNotFound(f"no C compiler found (looked for {cc!r} and 'gcc'): install gcc or set CC")
    return path


def manifest_path(out_root: Path, name: str) -> Path:
    return Path(out_root) / name / "manifest.json"


def up_to_date(craft: Spacecraft, out_root: Path) -> Path | None:
    """The system directory if it already holds this model's compiled code."""
    mf = manifest_path(out_root, craft.name)
    if not mf.is_file():
        return None
    try:
        manifest = Manifest.from_json(mf)
    except ManifestError:  # of another version or damaged: generated anew
        return None
    if manifest.model_hash != fingerprint(craft) or not (mf.parent / manifest.library).is_file():
        return None
    return mf.parent


def generate(
    craft: Spacecraft, out_root: Path | str = "generated", force: bool = False, log=print, cache: Path | None = None
) -> Path:
    """Generate and compile ``craft`` into ``out_root/<name>/``; no work when up to date.

    ``cache``: the object cache folder (default ``out_root/.objcache``)."""
    out_root = Path(out_root).resolve()
    if not force and (existing := up_to_date(craft, out_root)):
        log(f"{craft.name}: up to date ({existing})")
        return existing
    cc = find_compiler()
    target = out_root / craft.name
    cache = Path(cache) if cache else out_root / OBJECT_CACHE
    made = [folder for folder in (cache, target, *target.parents) if not folder.exists()]  # deepest first
    try:
        target.mkdir(parents=True, exist_ok=True)
    except OSError as exc:  # under a file, read-only, no permission: the folder the user named
        raise OutputUnwritable(f"generated code folder {out_root}: cannot make {target} ({exc.strerror})") from None
    try:
        with open(target / ".lock", "w") as lock:
            # one generator at a time per system folder; a waiting one then finds it up to date
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not force and (existing := up_to_date(craft, out_root)):
                log(f"{craft.name}: up to date ({existing})")
                return existing
            return _generate(craft, cc, target, log, cache)
    except BaseException:  # a refused model, a compiler failure, an interrupt: nothing left behind
        _remove_failed(target, made)
        raise


def _is_build_output(path: Path) -> bool:
    """A file that `_generate` writes into the system folder."""
    return path.suffix in (".c", ".o", ".so", ".casadi") or path.name == "manifest.json"


def _remove_failed(target: Path, made: list[Path]) -> None:
    """After a failed generation: the lock, and the system folder, the object cache and the folders
    above them that this generation created, when nothing else is in them (`_generate` already
    removed its partial files)."""
    (target / ".lock").unlink(missing_ok=True)
    for folder in dict.fromkeys([target, *made]):
        with contextlib.suppress(OSError):  # not empty: someone else's files stay
            folder.rmdir()


def _generate(craft: Spacecraft, cc: str, target: Path, log, cache: Path) -> Path:
    digest = fingerprint(craft)
    t0 = time.perf_counter()
    system = synthesise(craft)  # a model it refuses leaves the previous system in place
    t_synth = time.perf_counter() - t0
    for old in target.iterdir():
        if _is_build_output(old):
            old.unlink()
    try:
        return _build(craft, system, cc, target, digest, log, t0, t_synth, cache)
    except BaseException:  # no half-written system: its partial files go
        for partial in target.iterdir():
            if _is_build_output(partial):
                partial.unlink(missing_ok=True)
        raise


def _build(
    craft: Spacecraft, system: System, cc: str, target: Path, digest: str, log, t0: float, t_synth: float, cache: Path
) -> Path:
    # the units compile in the background while the others are generated and the graphs saved
    builder = ObjectBuilder(cc, target / f"{craft.name}_{digest[:12]}.so", cache)
    try:
        plants = cache / f"{plant_key(craft)}.plant"
        sources, fns, generated = write_library(system, target, craft.name, builder.submit, plants)
        for f in [*fns, sensed_update(system), *linear_graphs(system)]:
            if not f.name().startswith("fwd"):
                f.save(str(target / f"{f.name()}.casadi"))
        t_gen = time.perf_counter() - t0 - t_synth
        lib, compiled = builder.link()
    except BaseException:
        builder.abandon()
        raise
    if generated is not None:  # kept once it has compiled (a failed build leaves nothing in the cache)
        with contextlib.suppress(OSError):  # a cache that cannot take it: the next build generates it again
            _store_plant(plants, target, *generated)
    t_cc = time.perf_counter() - t0 - t_synth - t_gen
    c_bytes = sum((target / src.file).stat().st_size for src in sources)
    timing = BuildTiming(t_synth, t_gen, t_cc)
    _manifest(craft, system, digest, lib.name, c_bytes, timing, tuple(sources)).to_json(target / "manifest.json")
    cached = len(sources) + len(TICK_LOOPS) - compiled
    log(
        f"{craft.name}: generated {c_bytes / 1e3:.0f} kB of C in {len(sources)} units ({compiled} compiled, "
        f"{cached} objects from the cache), synthesis {t_synth:.1f} s, codegen {t_gen:.1f} s, "
        f"compile {t_cc:.1f} s -> {lib}"
    )
    return target


def write_sources(fns: list[ca.Function], target: Path, prefix: str) -> list[CSource]:
    """The C sources of a library of Functions (:func:`write_units`), one unit per Function but
    ``ode``, defined in the unit of ``outputs`` through its body (:func:`xdot_through_outputs`).

    Parameters
    ----------
    fns : list of casadi.Function
        The library's Functions; ``outputs`` returns ``(y, xdot)`` and ``xdot`` is the ode's
        (the tick loop's contract, tickloop.c).
    target : Path
        The folder the files are written to.
    prefix : str
        File-name and symbol prefix.

    Returns
    -------
    list of CSource
    """
    by_name = {f.name(): f for f in fns}
    units = {name: [f] for name, f in by_name.items()}
    if "ode" in units and "outputs" in units:
        units["outputs"].append(xdot_through_outputs(by_name["ode"], by_name["outputs"]))
        del units["ode"]
    return write_units(units, target, prefix)


def write_units(
    units: dict[str, list[ca.Function]], target: Path, prefix: str, written: Callable | None = None
) -> list[CSource]:
    """Write the C sources of translation units to ``target``: one file ``<prefix>_<unit>.c``
    per unit, its internal symbols prefixed by ``<prefix>_<unit>_`` (no model hash in the text,
    so that unchanged code gives the same text and its cached object).

    Parameters
    ----------
    units : dict of str to list of casadi.Function
        The Functions each unit defines, by unit name.
    target : Path
        The folder the files are written to.
    prefix : str
        File-name and symbol prefix (the system's name).
    written : callable, optional
        ``written(path, cflags)`` for each unit as soon as its file is written
        (:meth:`ObjectBuilder.submit`).

    Returns
    -------
    list of CSource
        The units, the largest (the slowest to compile) first.
    """
    sources = []
    for unit, members in units.items():
        file = f"{prefix}_{unit}.c"
        cg = ca.CodeGenerator(file, {"with_header": False})
        for f in members:
            cg.add(f)
        cg.generate(str(target) + os.sep)
        names = tuple(f.name() for f in members)
        sources.append(CSource(file, names, _cflags(names)))
        if written is not None:
            written(target / file, sources[-1].cflags)
    sources.sort(key=lambda src: (target / src.file).stat().st_size, reverse=True)
    return sources


def _cflags(functions: tuple[str, ...]) -> tuple[str, ...]:
    """The flags of a unit defining ``functions`` (:mod:`csisynth.modelgen.contract.toolchain`): cold
    (the mass matrix), hot (the plant's outputs and ode) or the others'."""
    if all(name in COLD_FUNCTIONS for name in functions):
        return COLD_CFLAGS
    return HOT_CFLAGS if all(name in HOT_FUNCTIONS for name in functions) else CFLAGS


def xdot_through_outputs(ode: ca.Function, outputs: ca.Function) -> ca.Function:
    """``ode`` as a call of ``outputs`` that returns its xdot: in one C unit with ``outputs``,
    the two share one compiled body.

    Parameters
    ----------
    ode : casadi.Function
        Either the CVODES signature ``ode(t, x, z[0], [p; zd; u], u[0]) -> (xdot, alg[0], quad[0],
        zero[0])`` of a System, with ``outputs(t, x, zd, u, p) -> (y, xdot)``, or the plant's
        ``plant_ode(t, x, u, p) -> xdot`` with ``plant_outputs(t, x, u, p) -> (y, xdot)``: its
        names and sizes are kept.
    outputs : casadi.Function
        The outputs with the same xdot.
    """
    if outputs.sparsity_out(1) != ode.sparsity_out(0) or outputs.size_in(1) != ode.size_in(1):
        raise ValueError("outputs' xdot is not the ode's: the library cannot share their code")
    ins = [ca.MX.sym(ode.name_in(i), ode.sparsity_in(i)) for i in range(ode.n_in())]
    if ode.n_out() == 1:  # the plant's: the outputs' arguments
        return ca.Function(ode.name(), ins, [outputs(*ins)[1]], ode.name_in(), ode.name_out())
    n_zd, n_u, n_p = (outputs.size1_in(i) for i in (2, 3, 4))
    p, zd, u = ca.vertsplit(ins[3], [0, n_p, n_p + n_zd, n_p + n_zd + n_u])
    none = ca.MX(0, 1)
    xdot = outputs(ins[0], ins[1], zd, u, p)[1]
    return ca.Function(ode.name(), ins, [xdot, none, none, none], ode.name_in(), ode.name_out())


# ------------------------------------------------------------------ the plant apart from the blocks


def plant_functions(t: ca.SX, plant: PlantPart) -> list[ca.Function]:
    """The plant's Functions, in its own (t, x, u, p): ``plant_outputs -> (y, xdot)``, ``plant_ode
    -> xdot`` and its forward derivative ``fwd1_plant_ode``, ``plant_mass -> M``. Their C text
    depends on the mechanics alone, not on the blocks."""
    args, names, cse = [t, plant.x, plant.u, plant.p], ["t", "x", "u", "p"], {"cse": True}
    y, xdot = ca.densify(plant.y), ca.densify(plant.xdot)
    outputs = ca.Function("plant_outputs", args, [y, xdot], names, ["y", "xdot"], cse)
    ode = ca.Function("plant_ode", args, [xdot], names, ["xdot"], cse)
    mass = ca.Function("plant_mass", args, [plant.mass_matrix], names, ["M"], cse)
    return [outputs, ode, ode.forward(1), mass]


def wired_functions(system: System, fns: list[ca.Function], plant: dict[str, ca.Function]) -> list[ca.Function]:
    """The System's ``ode``, ``fwd1_ode``, ``outputs`` and ``mass_matrix`` as calls of the plant's
    Functions (``plant``, by name: casadi.external, resolved when the library is linked) with the
    blocks' wiring between them; ``update`` as it is (:func:`functions`).

    Parameters
    ----------
    system : System
        With its :class:`PlantPart`.
    fns : list of casadi.Function
        The System's :func:`functions` (the ode's signature, the update).
    plant : dict of str to casadi.Function
        ``plant_outputs``, ``plant_ode`` (whose forward derivative is ``fwd1_plant_ode``) and
        ``plant_mass`` of :func:`plant_functions`, loaded as externals.
    """
    part = system.plant
    n_x, n_p = part.x.shape[0], part.p.shape[0]
    sx = system.args()
    wiring = ca.Function(
        "wiring",
        sx,
        [ca.densify(part.u_value), ca.densify(part.block_y), ca.densify(part.block_xdot)],
        {"cse": True},
    )
    t, x, zd, u, p = (ca.MX.sym(n, a.sparsity()) for n, a in zip(("t", "x", "zd", "u", "p"), sx))
    u_plant, block_y, block_xdot = wiring(t, x, zd, u, p)
    x_plant, p_plant = _head(x, n_x), _head(p, n_p)
    y_plant, xdot_plant = plant["plant_outputs"](t, x_plant, u_plant, p_plant)
    y = ca.vertcat(y_plant, block_y)
    if part.alias_rows:
        y = ca.vertcat(y, y[list(part.alias_rows)])
    names = ["t", "x", "zd", "u", "p"]
    outputs = ca.Function("outputs", [t, x, zd, u, p], [y, ca.vertcat(xdot_plant, block_xdot)], names, ["y", "xdot"])
    mass = ca.Function(
        "mass_matrix", [t, x, zd, u, p], [plant["plant_mass"](t, x_plant, u_plant, p_plant)], names, ["M"]
    )
    ode_sx = fns[0]
    ins = [ca.MX.sym(ode_sx.name_in(i), ode_sx.sparsity_in(i)) for i in range(ode_sx.n_in())]
    n_zd, n_u = zd.shape[0], u.shape[0]
    pa, za, ua = ca.vertsplit(ins[3], [0, p.shape[0], p.shape[0] + n_zd, p.shape[0] + n_zd + n_u])
    u_plant, _, block_xdot = wiring(ins[0], ins[1], za, ua, pa)
    xdot = ca.vertcat(plant["plant_ode"](ins[0], _head(ins[1], n_x), u_plant, _head(pa, n_p)), block_xdot)
    none = ca.MX(0, 1)
    ode = ca.Function("ode", ins, [xdot, none, none, none], ode_sx.name_in(), ode_sx.name_out())
    update = next(f for f in fns if f.name() == "update")
    return [ode, ode.forward(1), outputs, update, mass]


def _head(v: ca.MX, n: int) -> ca.MX:
    """The first ``n`` entries of the column ``v`` (0 x 1 when ``n`` is 0)."""
    return ca.vertsplit(v, [0, n, v.shape[0]])[0] if n < v.shape[0] else v


def write_library(
    system: System, target: Path, prefix: str, written: Callable | None = None, plant_cache: Path | None = None
) -> tuple[list[CSource], list[ca.Function], tuple[list[CSource], str] | None]:
    """Write the translation units of a System's library (:func:`write_units`): the plant's
    (``plant``: its outputs and ode, ``plant_fwd1``, ``plant_mass``; their text does not depend on
    the blocks), ``wiring`` (ode, fwd1_ode, outputs, mass_matrix: the blocks' outputs and the plant
    inputs they drive around calls of the plant's) and ``update``.

    The wired Functions call the plant's through casadi.external, which reads their signatures
    and work sizes from a library: a stub (:func:`_plant_stub`) with the sizes of the plant's
    generated C stands in for the plant's code, which the final link supplies.

    Parameters
    ----------
    system : System
        With its :class:`PlantPart`.
    target : Path
        The folder the files are written to.
    prefix : str
        File-name and symbol prefix (the system's name).
    written : callable, optional
        ``written(path, cflags)`` for each unit as soon as its file is written, the plant's
        first (:meth:`ObjectBuilder.submit`).
    plant_cache : Path, optional
        The folder of this plant's C text (the object cache's ``<plant_key>.plant``): taken from
        there when it holds it (no plant code generated).

    Returns
    -------
    sources : list of CSource
        The units, the largest first.
    fns : list of casadi.Function
        The System's :func:`functions` (built after the plant's units are written, so that
        their compilation starts first).
    generated : tuple or None
        The plant's units and its stub's C when they were generated, not taken from
        ``plant_cache``: for :func:`_store_plant` once the library is built.
    """
    stored = None if plant_cache is None else _stored_plant(plant_cache, target, prefix)
    generated = None
    if stored is not None:  # the plant's C text of the same mechanics, as generated before
        sources, stub_text = stored
        for src in sources:
            if written is not None:
                written(target / src.file, src.cflags)
    else:
        plant = {f.name(): f for f in plant_functions(system.t, system.plant)}
        through = xdot_through_outputs(plant["plant_ode"], plant["plant_outputs"])
        units = {  # the slowest to compile first (UARS: 5.5, 3.2 and 0.6 s of CPU)
            "plant": [plant["plant_outputs"], through],
            "plant_fwd1": [plant["fwd1_plant_ode"]],
            "plant_mass": [plant["plant_mass"]],
        }
        sources = write_units(units, target, prefix, written)
        files = {name: target / src.file for src in sources for name in src.functions}
        sizes = {name: _work_sizes(files[name], name) for name in PLANT_FUNCTIONS}
        stub_text = _plant_stub_source([plant[name] for name in PLANT_FUNCTIONS], sizes)
        generated = (list(sources), stub_text)
    fns = functions(system)
    with tempfile.TemporaryDirectory(prefix="csisynth-stub-") as stub_dir:
        stub = _compile_stub(stub_text, Path(stub_dir))
        external = {name: ca.external(name, str(stub)) for name in ("plant_outputs", "plant_ode", "plant_mass")}
        wired = {f.name(): f for f in wired_functions(system, fns, external)}
        units = {
            "wiring": [wired[n] for n in ("outputs", "ode", "fwd1_ode", "mass_matrix")],
            "update": [wired["update"]],
        }
        sources += write_units(units, target, prefix, written)
    sources.sort(key=lambda src: (target / src.file).stat().st_size, reverse=True)
    return sources, fns, generated


PLANT_UNITS = "units.json"
STUB = "stub.c"


def _stored_plant(folder: Path, target: Path, prefix: str) -> tuple[list[CSource], str] | None:
    """The plant's units stored in ``folder`` (:func:`_store_plant`), copied to ``target``, and its
    stub's C; None when not there whole."""
    try:
        units = json.loads((folder / PLANT_UNITS).read_text())
        sources = [CSource(u["file"], tuple(u["functions"]), tuple(u["cflags"])) for u in units]
        if any(not src.file.startswith(f"{prefix}_") for src in sources):
            return None
        stub_text = (folder / STUB).read_text()
        for src in sources:
            shutil.copyfile(folder / src.file, target / src.file)
    except (OSError, ValueError, KeyError, TypeError):
        return None
    os.utime(folder)  # used now: the pruning keeps the most recently used
    return sources, stub_text


def _store_plant(folder: Path, target: Path, sources: list[CSource], stub_text: str) -> None:
    """Store the plant's units (in ``target``) and its stub's C in ``folder``, whole or not at all
    (written to a temporary folder, then renamed; a folder another process stored first is kept)."""
    tmp = folder.with_name(f"{folder.name}.{os.getpid()}.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for src in sources:
        shutil.copyfile(target / src.file, tmp / src.file)
    (tmp / STUB).write_text(stub_text)
    units = [{"file": s.file, "functions": list(s.functions), "cflags": list(s.cflags)} for s in sources]
    (tmp / PLANT_UNITS).write_text(json.dumps(units))
    try:
        os.rename(tmp, folder)
    except OSError:  # stored meanwhile by another generator
        shutil.rmtree(tmp, ignore_errors=True)


def _work_sizes(source: Path, name: str) -> tuple[int, int, int, int]:
    """(sz_arg, sz_res, sz_iw, sz_w) that the generated C ``source`` declares for ``name``
    (CasADi's ``<name>_work``: they can exceed the in-memory Function's)."""
    text = source.read_text()
    start = text.find(f" {name}_work(")
    body = text[start : text.find("}", start)] if start >= 0 else ""
    found = dict(re.findall(r"\*(sz_arg|sz_res|sz_iw|sz_w) = (\d+);", body))
    keys = ("sz_arg", "sz_res", "sz_iw", "sz_w")
    if not all(k in found for k in keys):  # another CasADi's layout of the generated C
        raise ToolchainError(
            f"cannot read the work sizes of {name} in {source.name}: CasADi {ca.__version__} writes "
            f"{name}_work in a layout this csisynth does not know (it reads CasADi 3.8's)"
        )
    return tuple(int(found[k]) for k in keys)


def _plant_stub_source(fns: list[ca.Function], sizes: dict[str, tuple[int, ...]]) -> str:
    """The C of a shared library that declares ``fns`` as CasADi's C API does (counts, names,
    sparsities, the work ``sizes`` of their generated C: what casadi.external reads) without their
    code (evaluating one fails), so that the Functions calling them can be generated before the
    plant is compiled (:func:`_compile_stub`)."""
    lines = ["typedef long long int casadi_int;", "typedef double casadi_real;"]
    for f in fns:
        n = f.name()
        for io, count, sparsity, name in (
            ("in", f.n_in(), f.sparsity_in, f.name_in),
            ("out", f.n_out(), f.sparsity_out, f.name_out),
        ):
            for i in range(count):
                lines.append(
                    f"static const casadi_int {n}_s{io}{i}[] = {{{', '.join(map(str, sparsity(i).compress()))}}};"
                )
            table = ", ".join(f"{n}_s{io}{i}" for i in range(count)) or "0"
            labels = ", ".join(f'"{name(i)}"' for i in range(count)) or "0"
            lines += [
                f"static const casadi_int* {n}_s{io}[] = {{{table}}};",
                f"static const char* {n}_l{io}[] = {{{labels}}};",
                f"casadi_int {n}_n_{io}(void) {{ return {count}; }}",
                f"const char* {n}_name_{io}(casadi_int i) {{ return i >= 0 && i < {count} ? {n}_l{io}[i] : 0; }}",
                f"const casadi_int* {n}_sparsity_{io}(casadi_int i) {{",
                f"  return i >= 0 && i < {count} ? {n}_s{io}[i] : 0;",
                "}",
            ]
        lines += [
            f"int {n}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {{",
            "  return 1;",
            "}",
            f"int {n}_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {{",
            "  *sz_arg = {}; *sz_res = {}; *sz_iw = {}; *sz_w = {}; return 0;".format(*sizes[n]),
            "}",
        ]
    return "\n".join(lines) + "\n"


def _compile_stub(text: str, folder: Path) -> Path:
    """The shared library of the stub C ``text`` (:func:`_plant_stub_source`), compiled in ``folder``."""
    folder.mkdir(parents=True, exist_ok=True)
    # a new name for every stub: the process keeps a loaded library by its path
    fd, name = tempfile.mkstemp(suffix=".c", prefix="plant_stub_", dir=folder)
    with os.fdopen(fd, "w") as out:
        out.write(text)
    src = Path(name)
    lib = src.with_suffix(".so")
    cc = find_compiler()
    proc = subprocess.run([cc, "-shared", "-fPIC", "-O0", str(src), "-o", str(lib)], capture_output=True, text=True)
    _check(cc, src, proc.returncode, proc.stderr)
    return lib


def compile_library(
    cc: str, sources: list[CSource], lib: Path, cache: Path | None = None, source_dir: Path | None = None
) -> tuple[Path, int]:
    """Compile the sources (in ``source_dir``, default ``lib``'s folder) and the tick loop to
    objects in parallel (one job per core), then link ``lib`` (:class:`ObjectBuilder`). The
    sources must define ode, update and outputs.

    Parameters
    ----------
    cc : str
        The C compiler.
    sources : list of CSource
        From :func:`write_sources`, in this order.
    lib : Path
        The shared library to write.
    cache : Path, optional
        Object cache folder: an object whose key (C text, compiler, flags) is there is
        reused, not compiled; new objects are added. None: compile everything, keep nothing.
    source_dir : Path, optional
        The folder of the sources' files.

    Returns
    -------
    lib : Path
    compiled : int
        The units compiled (the others came from the cache).
    """
    folder = lib.parent if source_dir is None else source_dir
    builder = ObjectBuilder(cc, lib, cache)
    for src in sources:
        builder.submit(folder / src.file, src.cflags)
    return builder.link()


class ObjectBuilder:
    """Objects of C units compiled in background processes (one per core) as the units are
    submitted, then linked with the tick loop into one shared library.

    Parameters
    ----------
    cc : str
        The C compiler.
    lib : Path
        The shared library to write.
    cache : Path, optional
        Object cache folder (:func:`compile_library`); None: objects beside ``lib``, removed
        after the link.
    """

    def __init__(self, cc: str, lib: Path, cache: Path | None = None):
        self.cc, self.lib, self.cache = cc, lib, cache
        self.objects: list[Path] = []
        self.compiled = 0
        self._pending: list[tuple[Path, Path, tuple[str, ...]]] = []
        self._running: list[tuple[Path, Path, Path, subprocess.Popen]] = []
        self._width = max(1, os.cpu_count() or 1)
        if cache is not None:
            cache.mkdir(parents=True, exist_ok=True)

    def submit(self, src: Path, flags: tuple[str, ...]) -> None:
        """Take the object of ``src`` from the cache or start (or queue) its compilation."""
        if self.cache is None:
            obj = self.lib.with_name(f"{self.lib.stem}_{src.stem}.o")
        else:
            obj = self.cache / f"{_object_key(self.cc, flags, src.read_bytes())}.o"
        self.objects.append(obj)
        if self.cache is None or not obj.is_file():
            self._pending.append((src, obj, flags))
            self.compiled += 1
        self._start()

    def _start(self) -> None:
        while self._pending and len(self._running) < self._width:
            src, obj, flags = self._pending.pop(0)
            tmp = obj.with_name(f"{obj.name}.{os.getpid()}.tmp")  # an object appears whole or not at all
            cmd = [self.cc, *flags, "-c", str(src), "-o", str(tmp)]
            self._running.append((src, obj, tmp, subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)))

    def _wait(self) -> None:
        """Wait for every compilation; the first failure raises ToolchainError (the others are stopped)."""
        try:
            while self._running:
                src, obj, tmp, proc = self._running.pop(0)  # done with here: abandon() never waits on it again
                _, stderr = proc.communicate()
                if proc.returncode != 0:
                    tmp.unlink(missing_ok=True)
                _check(self.cc, src, proc.returncode, stderr)
                os.replace(tmp, obj)
                self._start()
        finally:
            self.abandon()

    def link(self) -> tuple[Path, int]:
        """Compile the tick loop, wait for every object and link the library.

        Returns
        -------
        lib : Path
        compiled : int
            The units compiled (the others came from the cache).
        """
        for src in TICK_LOOPS:
            self.submit(src, TICK_LOOP_CFLAGS)
        self._wait()
        # -Bsymbolic: the tick loop calls this library's ode, update and outputs, never those of
        # another plant's library loaded earlier into the same process
        cmd = [self.cc, "-shared", "-Wl,-Bsymbolic", *map(str, self.objects), "-o", str(self.lib), "-lm"]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        _check(self.cc, self.lib, proc.returncode, proc.stderr)
        if self.cache is None:
            for obj in self.objects:
                obj.unlink()
        else:
            for obj in self.objects:
                os.utime(obj)  # used now: the pruning keeps the most recently used
            _prune(self.cache)
        return self.lib, self.compiled

    def abandon(self) -> None:
        """Stop the compilations still running or queued, their partial objects removed."""
        self._pending.clear()
        for _, _, tmp, proc in self._running:
            proc.kill()
            proc.communicate()
            tmp.unlink(missing_ok=True)
        self._running.clear()


@functools.cache
def _compiler_identity(cc: str) -> bytes:
    """The compiler's resolved path and version line: part of every object's cache key."""
    proc = subprocess.run([cc, "--version"], capture_output=True, text=True)
    return f"{os.path.realpath(cc)}\n{proc.stdout.partition(chr(10))[0]}".encode()


def _object_key(cc: str, flags: tuple[str, ...], text: bytes) -> str:
    """SHA-256 (hex) of what an object depends on: the compiler, its flags, the C text."""
    h = hashlib.sha256(_compiler_identity(cc))
    h.update(" ".join(flags).encode())
    h.update(b"\0")
    h.update(text)
    return h.hexdigest()


def _prune(cache: Path) -> None:
    """Keep the :data:`CACHE_OBJECTS` most recently used objects and :data:`CACHE_PLANTS` plants'
    C texts of the cache."""
    objects = sorted(cache.glob("*.o"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in objects[CACHE_OBJECTS:]:
        old.unlink(missing_ok=True)
    plants = sorted(cache.glob("*.plant"), key=lambda p: p.stat().st_mtime, reverse=True)
    for old in plants[CACHE_PLANTS:]:
        shutil.rmtree(old, ignore_errors=True)


# gcc's lines that only place the diagnostics after them ("x.c: In function 'f':")
_DIAGNOSTIC_CONTEXT = re.compile(r": In [a-z ]*function |: At top level:|^In file included from |^\s+from ")


def _check(cc: str, what: Path, returncode: int, stderr: str) -> None:
    """Raise ToolchainError for a failed compiler or linker run, quoting its first line that is not
    only the place of the diagnostics after it."""
    if returncode != 0:
        lines = stderr.strip().splitlines() or ["(no output)"]
        first = next((line for line in lines if not _DIAGNOSTIC_CONTEXT.search(line)), lines[0])
        raise ToolchainError(f"{cc} failed on {what} (exit {returncode}): {first}")


def _manifest(
    craft: Spacecraft,
    system: System,
    digest: str,
    lib: str,
    c_bytes: int,
    timing: BuildTiming,
    sources: tuple[CSource, ...],
) -> Manifest:
    try:
        pkg_version = version("csisynth")
    except PackageNotFoundError:
        pkg_version = "0+unknown"
    return Manifest(
        system=system.name,
        model_hash=digest,
        library=lib,
        casadi_version=ca.__version__,
        csisynth_version=pkg_version,
        source=craft.source,
        second_order_terms=craft.second_order_terms,
        base_tick=system.base_tick,
        states=system.x.describe(),
        discrete_states=system.z.describe(),
        inputs=system.u.describe(),
        parameters=system.p.describe(),
        outputs=system.output_table(),
        flexible_bodies=tuple(
            FlexibleBodyDescriptor(
                fb.name, fb.modal.n_modes, tuple(fb.modal.frequency.tolist()), tuple(fb.modal.damping.tolist())
            )
            for fb in craft.flexible_bodies
        ),
        # the synthesis's block records, typed
        blocks=tuple(system.blocks),
        drivers=tuple(system.drivers),
        c_bytes=c_bytes,
        cflags=CFLAGS,
        timing=timing,
        sources=sources,
    )
