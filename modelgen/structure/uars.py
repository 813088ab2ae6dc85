"""UARS-like flexible appendages, calibrated to the NASA Langley CSI study of UARS.

Two cantilevered finite-element models (see modelgen/data/uars/DATASHEET.md for every value
and its basis):

* ``instrument_module``: the Instrument Module (IM) truss as an equivalent beam with the fixed
  instruments and the bases of the gimbaled ones as lumped masses on stiff brackets, the HGA
  mast and the 12 m zenith ZEPS lattice boom (equivalent beam); cantilevered at the MMS bus
  interface. 13 modes below 16 Hz, the ZEPS boom bending modes at 0.8 and 0.9 Hz.
* ``solar_array``: one sail of six rigid panels on a yoke, hinge lines and yoke root as short
  compliant beams; cantilevered at the array drive shaft. 20 modes below 16 Hz, lowest 0.25 Hz.

Frame (both models): UARS bus axes, +x roll (long axis, flight direction), +y pitch, +z yaw
(nadir). IM origin at the bus/IM interface; array origin at the drive shaft with the sail along
-y and the panels in the x-y plane at zero drive angle. SI units.

``python -m csisynth.modelgen.structure.uars`` rewrites the NASTRAN files in modelgen/data/uars/.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.optimize

from csisynth.modelgen.structure import nastran
from csisynth.modelgen.structure.fe import BeamSection, FEModel, FEModelBuilder, Modes, cantilever_modes
from csisynth.modelgen.structure.modal import ModalData

DATA_DIR = Path(__file__).parents[1] / "data" / "uars"
CUTOFF_HZ = 16.0  # the study kept the modes below 16 Hz
DAMPING_RATIO = 0.005  # assumed, typical of a bolted spacecraft structure
ZEPS_TARGET_HZ = (0.8, 0.9)  # boom bending with the tip along x, then along y
ARRAY_TARGET_HZ = 0.25
EXPECTED_MODES = {"instrument_module": 13, "solar_array": 20}


def _tube(ea, ei_y, ei_z, gj, mass_per_length, radius_of_gyration):
    """Equivalent section; polar inertia per length = m' r_g^2."""
    return BeamSection(ea, ei_y, ei_z, gj, mass_per_length, mass_per_length * radius_of_gyration**2)


def _box_inertia(mass, a, b, c):
    """Inertia of a uniform box with edges a, b, c along x, y, z, kg m^2."""
    return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


# --- Instrument Module ------------------------------------------------------------------

IM_LENGTH = 7.7  # m, bus interface to the forward end (observatory ~10.7 m with the 3 m MMS)
IM_SEGMENTS = 10
# Equivalent beam of the IM box truss (graphite-epoxy longerons ~10 cm^2 at ~1.8 m radius):
# 900 kg of structure, harness and blankets over 7.7 m.
IM_SPINE = _tube(ea=2.0e9, ei_y=4.0e8, ei_z=4.0e8, gj=1.6e8, mass_per_length=900.0 / IM_LENGTH, radius_of_gyration=1.5)


def _bracket(ei: float) -> BeamSection:
    """Instrument bracket: EA = 1e9 N, GJ = 2/3 EI, 8 kg/m."""
    return _tube(ea=1.0e9, ei_y=ei, ei_z=ei, gj=2.0 * ei / 3.0, mass_per_length=8.0, radius_of_gyration=0.1)


IM_BRACKET = _bracket(6.0e7)
HGA_MAST = _tube(ea=3.0e8, ei_y=2.4e5, ei_z=2.4e5, gj=1.8e5, mass_per_length=8.0, radius_of_gyration=0.07)
ZEPS_LENGTH, ZEPS_SEGMENTS = 12.0, 8
ZEPS_MASS_PER_LENGTH = 1.0  # kg/m, lattice boom with harness
ZEPS_TORSION = 1.2e4  # N m^2, lattice boom GJ
ZEPS_AXIAL = 5.0e7  # N

# Mounts: (name, spine station, position m, lumped mass kg, inertia kg m^2 about the node,
# bracket bending stiffness N m^2). The brackets stand for the truss bays and fittings between
# the spine and each instrument interface.
IM_MOUNTS = (
    ("sad_base", 1, (0.77, -2.10, 0.50), 45.0, _box_inertia(45.0, 0.5, 0.5, 0.5), 6.0e7),
    ("claes_mount", 3, (2.31, 1.10, 0.90), 1100.0, _box_inertia(1100.0, 2.4, 1.4, 1.4), 6.0e7),
    ("isams_mount", 5, (3.85, -1.30, 0.90), 190.0, _box_inertia(190.0, 1.2, 0.8, 0.8), 6.0e7),
    ("mls_base", 6, (4.62, 1.60, 0.80), 200.0, _box_inertia(200.0, 1.2, 1.0, 1.0), 3.5e6),
    ("windii_mount", 7, (5.39, -1.20, 1.30), 130.0, _box_inertia(130.0, 1.0, 0.8, 0.8), 6.0e7),
    ("haloe_base", 8, (6.16, -1.60, -1.20), 65.0, _box_inertia(65.0, 0.6, 0.5, 0.5), 6.0e7),
    ("hrdi_base", 9, (6.93, 1.40, -1.30), 160.0, _box_inertia(160.0, 1.0, 0.8, 0.8), 6.0e7),
    ("sspp_base", 10, (7.70, -0.90, -1.90), 50.0, _box_inertia(50.0, 0.6, 0.6, 0.4), 8.0e5),
)
HGA_ROOT, HGA_TIP = (7.70, 0.60, -1.00), (9.70, 0.60, -1.00)  # mast deployed forward
HGA_BASE_MASS = 20.0  # kg, mast-tip fitting + azimuth gimbal stator
ZEPS_ROOT_STATION, ZEPS_ROOT = 9, (6.93, 0.0, -2.00)
ZEPS_TIP_MASS, ZEPS_TIP_INERTIA = 10.0, _box_inertia(10.0, 0.3, 0.3, 0.3)
PEM_MASS = 40.0  # kg, other Particle Environment Monitor units, on the ZEPS root bracket


def _zeps_section(ei_x_plane: float, ei_y_plane: float) -> BeamSection:
    """Boom along -z with local y = +x: EI_z bends in the x-z plane (tip along x)."""
    return BeamSection(
        ZEPS_AXIAL, ei_y_plane, ei_x_plane, ZEPS_TORSION, ZEPS_MASS_PER_LENGTH, ZEPS_MASS_PER_LENGTH * 0.2**2
    )


def _im_model(ei_x_plane: float, ei_y_plane: float) -> FEModel:
    b = FEModelBuilder()
    spine = [
        b.node(101 + k, (IM_LENGTH * k / IM_SEGMENTS, 0.0, 0.0), "bus_interface" if k == 0 else None)
        for k in range(IM_SEGMENTS + 1)
    ]
    for a, c in zip(spine, spine[1:]):
        b.beam(a, c, IM_SPINE, orientation=(0.0, 1.0, 0.0))
    for i, (name, station, position, mass, inertia, bracket) in enumerate(IM_MOUNTS):
        grid = b.node(201 + i, position, name)
        b.beam(spine[station], grid, _bracket(bracket), orientation=(1.0, 0.0, 0.0))
        b.lumped_mass(grid, mass, inertia)
    hga_root = b.node(401, HGA_ROOT)
    hga_tip = b.node(402, HGA_TIP, "hga_base")
    b.beam(spine[-1], hga_root, IM_BRACKET, orientation=(1.0, 0.0, 0.0))
    b.beam(hga_root, hga_tip, HGA_MAST, orientation=(0.0, 0.0, 1.0))
    b.lumped_mass(hga_tip, HGA_BASE_MASS, _box_inertia(HGA_BASE_MASS, 0.3, 0.3, 0.3))
    root = b.node(301, ZEPS_ROOT)
    b.beam(spine[ZEPS_ROOT_STATION], root, IM_BRACKET, orientation=(1.0, 0.0, 0.0))
    b.lumped_mass(root, PEM_MASS, _box_inertia(PEM_MASS, 0.5, 0.5, 0.3))
    boom = [root] + [
        b.node(
            302 + k,
            np.add(ZEPS_ROOT, (0.0, 0.0, -ZEPS_LENGTH * (k + 1) / ZEPS_SEGMENTS)),
            "zeps_tip" if k == ZEPS_SEGMENTS - 1 else None,
        )
        for k in range(ZEPS_SEGMENTS)
    ]
    section = _zeps_section(ei_x_plane, ei_y_plane)
    for a, c in zip(boom, boom[1:]):
        b.beam(a, c, section, orientation=(1.0, 0.0, 0.0))
    b.lumped_mass(boom[-1], ZEPS_TIP_MASS, ZEPS_TIP_INERTIA)
    return b.build("bus_interface", units_note="SI; UARS bus frame, origin at the bus/IM interface")


def _zeps_frequencies(model: FEModel) -> np.ndarray:
    """Frequencies of the two lowest modes ordered as (tip along x, tip along y), Hz."""
    modes = cantilever_modes(model, max_frequency_hz=2.0)
    tip = modes.shapes[model.dofs(model.node_names["zeps_tip"])[:2], :2]
    along_x = int(np.argmax(np.abs(tip[0])))
    return modes.frequency_hz[[along_x, 1 - along_x]]


def build_instrument_module() -> FEModel:
    """IM + ZEPS boom with the boom's two bending stiffnesses calibrated to 0.8 / 0.9 Hz."""

    def error(log_ei):
        return np.log(_zeps_frequencies(_im_model(*np.exp(log_ei))) / ZEPS_TARGET_HZ)

    log_ei = scipy.optimize.fsolve(error, np.log([2.0e5, 2.5e5]), xtol=1e-12)
    return _im_model(*np.exp(log_ei))


# --- solar array ------------------------------------------------------------------------

PANELS = 6
PANEL_SPAN, PANEL_CHORD = 1.5, 3.0  # m, along -y and along x; 27 m^2 in all
PANEL_MASS = 30.0  # kg per panel, rigid honeycomb with cells
HINGE_LENGTH = 0.1  # m, short beam standing for a hinge line
YOKE_LENGTH = 3.0  # m, shaft to the first hinge line
YOKE_MASS = 60.0  # two struts
SPREADER_MASS = 20.0  # kg, bar across the chord at the yoke end, carries panel 1
HINGE_MASS = 5.0  # kg per hinge line: hinges, latches, harness
DRIVE_FLANGE_MASS = 15.0  # kg, shaft flange and slip-ring housing beyond the drive output

_PANEL_M = PANEL_MASS / (PANEL_SPAN - HINGE_LENGTH)
PANEL_BEAM = BeamSection(1.0e9, 4.0e6, 4.0e7, 2.0e6, _PANEL_M, _PANEL_M * PANEL_CHORD**2 / 12.0)
YOKE = _tube(
    ea=5.0e8, ei_y=3.0e6, ei_z=3.0e6, gj=2.0e6, mass_per_length=YOKE_MASS / YOKE_LENGTH, radius_of_gyration=0.08
)
# Hinge-line compliance as EI and GJ of a short beam (rotational stiffness = EI / HINGE_LENGTH).
# Local axes of the sail beams: x along -y, y along +x (chord), z along +z (panel normal):
# bending_stiffness_y bends out of plane (tip along z), bending_stiffness_z in plane (tip along x).
HINGE_OUT_OF_PLANE = 3.0e3  # N m^2
HINGE_IN_PLANE = 6.0e3
HINGE_TORSION = 3.0e3
ROOT_IN_PLANE, ROOT_TORSION = 3.0e5, 5.0e3


def _hinge(out_of_plane: float, in_plane: float, torsion: float, mass: float) -> BeamSection:
    m = mass / HINGE_LENGTH
    return BeamSection(5.0e8, out_of_plane, in_plane, torsion, m, m * 0.05**2)


def _array_model(root_out_of_plane: float) -> FEModel:
    b = FEModelBuilder()
    shaft = b.node(1, (0.0, 0.0, 0.0), "shaft")
    b.lumped_mass(shaft, DRIVE_FLANGE_MASS, _box_inertia(DRIVE_FLANGE_MASS, 0.3, 0.3, 0.3))
    orientation = (1.0, 0.0, 0.0)
    root = b.node(2, (0.0, -HINGE_LENGTH, 0.0))
    b.beam(shaft, root, _hinge(root_out_of_plane, ROOT_IN_PLANE, ROOT_TORSION, 1.0), orientation)
    yoke_end = b.node(3, (0.0, -YOKE_LENGTH, 0.0))
    b.beam(root, yoke_end, YOKE, orientation)
    b.lumped_mass(yoke_end, SPREADER_MASS, _box_inertia(SPREADER_MASS, PANEL_CHORD, 0.1, 0.1))
    outer = yoke_end
    hinge = _hinge(HINGE_OUT_OF_PLANE, HINGE_IN_PLANE, HINGE_TORSION, HINGE_MASS)
    for k in range(PANELS):
        y0 = YOKE_LENGTH + k * PANEL_SPAN
        # outer edge of panel k: the sail tip for the last panel, the sail centre after panel 3
        edge_name = "tip" if k == PANELS - 1 else "panel_centre" if k == PANELS // 2 - 1 else None
        inner = b.node(10 * (k + 1) + 1, (0.0, -(y0 + HINGE_LENGTH), 0.0))
        middle = b.node(10 * (k + 1) + 2, (0.0, -(y0 + (PANEL_SPAN + HINGE_LENGTH) / 2), 0.0))
        edge = b.node(10 * (k + 1) + 3, (0.0, -(y0 + PANEL_SPAN), 0.0), edge_name)
        b.beam(outer, inner, hinge, orientation)
        b.beam(inner, middle, PANEL_BEAM, orientation)
        b.beam(middle, edge, PANEL_BEAM, orientation)
        # chord contribution to the in-plane rotary inertia, which the beam does not carry
        b.lumped_mass(middle, 0.0, np.diag([0.0, 0.0, PANEL_MASS * PANEL_CHORD**2 / 12.0]))
        outer = edge
    return b.build("shaft", units_note="SI; UARS bus axes at zero drive angle, origin at the drive shaft")


def build_solar_array() -> FEModel:
    """Six-panel sail with the yoke-root out-of-plane stiffness calibrated to 0.25 Hz."""

    def error(log_k):
        return np.log(cantilever_modes(_array_model(np.exp(log_k)), 1.0).frequency_hz[0] / ARRAY_TARGET_HZ)

    log_k = scipy.optimize.brentq(error, np.log(1e2), np.log(1e6), xtol=1e-14)
    return _array_model(np.exp(log_k))


# --- files ------------------------------------------------------------------------------

BUILDERS = {"instrument_module": build_instrument_module, "solar_array": build_solar_array}
# Named nodes -> grid ids of the stored files (the attachment first); a test checks them
# against the builders.
GRIDS = {
    "instrument_module": {
        "bus_interface": 101,
        "sad_base": 201,
        "claes_mount": 202,
        "isams_mount": 203,
        "mls_base": 204,
        "windii_mount": 205,
        "haloe_base": 206,
        "hrdi_base": 207,
        "sspp_base": 208,
        "hga_base": 402,
        "zeps_tip": 309,
    },
    "solar_array": {"shaft": 1, "panel_centre": 33, "tip": 63},
}


def build(name: str) -> tuple[FEModel, Modes]:
    """The calibrated model ``name`` and its modes below the cutoff."""
    model = BUILDERS[name]()
    return model, cantilever_modes(model, CUTOFF_HZ)


def write_files(directory: Path = DATA_DIR) -> list[Path]:
    """Write <name>.op4 (M, K, grids, modes), .op2 and .pch for both appendages."""
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    for name in BUILDERS:
        model, modes = build(name)
        if modes.frequency_hz.size != EXPECTED_MODES[name]:
            raise RuntimeError(
                f"{name}: {modes.frequency_hz.size} modes below {CUTOFF_HZ} Hz, "
                f"expected {EXPECTED_MODES[name]}; recalibrate"
            )
        for suffix, writer in ((".op4", nastran.write_op4), (".op2", nastran.write_op2), (".pch", nastran.write_punch)):
            writer(directory / f"{name}{suffix}", model, modes)
            written.append(directory / f"{name}{suffix}")
    return written


def load_uars_appendage(name: str, suffix: str = ".op4") -> ModalData:
    """Modal data of a stored UARS appendage read through :func:`nastran.load_modal_data`."""
    nodes = GRIDS[name]
    return nastran.load_modal_data(
        DATA_DIR / f"{name}{suffix}", nodes, next(iter(nodes.values())), damping_ratio=DAMPING_RATIO
    )


if __name__ == "__main__":
    for path in write_files():
        print(path)
