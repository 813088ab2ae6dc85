"""A corpus of bad inputs, as a new user makes them: descriptions, modal files, scenario files, command
lines, output locations and result files.

Each case runs ``csi`` in this process (`csisynth.cli.main.main`) in a folder of its own and asserts the
contract: the exit code (2 for a user mistake, 1 for a failed run), exactly one line on stderr, the key,
option or file at fault named in it, and no file left behind (the folder and the shared workspace hold
the same files after the command as before it). The model is a small probe (a bus, a flexible boom, a
camera behind a geared drive, a wheel, a gain block), compiled once for the module.
"""

from __future__ import annotations

import logging
import re
import shutil
import textwrap
from dataclasses import dataclass, field, replace
from pathlib import Path

import h5py
import numpy as np
import pytest
from models import lumped_appendage

import csisynth as cs
from csisynth.cli.main import main
from csisynth.modelgen.contract.physical import PhysicalError
from csisynth.modelgen.description import spec
from csisynth.modelgen.structure.modal import load_npz, save_npz
from csisynth.runtime.results import ResultWriter, RunMetadata

MODEL = textwrap.dedent("""
    [spacecraft]
    name = "probe"
    base_tick = 0.128

    [bus]
    mass = 800.0
    inertia = [[500.0, 0.0, 0.0], [0.0, 600.0, 0.0], [0.0, 0.0, 700.0]]
    nodes = { boom_root = [0.0, 1.0, 0.0] }

    [[flexible_body]]
    name = "boom"
    modal_data = "boom.npz"
    damping = 0.005

    [[rigid_body]]
    name = "camera"
    mass = 20.0
    inertia = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]

    [[joint]]
    name = "boom_mount"
    parent = "bus.boom_root"
    child = "boom"

    [[joint]]
    name = "pan"
    parent = "boom.n2"
    child = "camera"
    kind = "revolute"
    axes = [[0.0, 0.0, 1.0]]
    [[joint.drive]]
    kind = "dynamic"
    gear_ratio = 50.0
    stiffness = 1000.0
    damping = 2.0
    residual_compliance = 0.0

    [[wheel]]
    name = "rw1"
    axis = [1.0, 0.0, 0.0]
    spin_inertia = 0.05

    [[block]]
    name = "damper"
    kind = "gain"
    period = 0.256
    inputs = ["bus.rate[0]"]
    drives = ["rw1.torque"]
    gain = 2.0
""")

SCENARIOS = textwrap.dedent("""
    [[scenario]]
    name = "spin"
    duration = 1.0
    [scenario.initial]
    "bus.rate" = [0.01, 0.0, 0.0]
""")

BOOM = lumped_appendage("boom", 3, 2, seed=3).modal  # modes at 0.2 .. 3 Hz


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    """The probe, its scenarios, its compiled system (generated/) and a complete result (good.h5)."""
    root = tmp_path_factory.mktemp("bad_inputs")
    write_model(root, MODEL, SCENARIOS)
    assert main(["generate", str(root / "probe.toml"), "--out", str(root / "generated"), "--quiet"]) == 0
    args = ["simulate", "spin", *probe(root), "--out", str(root / "good.h5"), "--quiet"]
    assert main(args) == 0
    return root


def write_model(folder: Path, model: str, scenarios: str = SCENARIOS) -> Path:
    save_npz(folder / "boom.npz", BOOM)
    (folder / "probe.scenarios.toml").write_text(scenarios)
    path = folder / "probe.toml"
    path.write_text(model)
    return path


def probe(ws: Path, folder: Path | None = None) -> list[str]:
    """--model and --generated of the probe (the model in ``folder``, a copy: the same compiled system)."""
    return ["--model", str((folder or ws) / "probe.toml"), "--generated", str(ws / "generated")]


def edited(old: str, new: str) -> str:
    assert old in MODEL, old
    return MODEL.replace(old, new, 1)


@dataclass(frozen=True)
class Case:
    """argv(ws, d) -> the command line, with the shared workspace ws and the case's own folder d;
    setup(ws, d) writes the case's bad files into d first."""

    id: str
    argv: object
    needle: str
    setup: object = None
    code: int = 2
    leaves: tuple[str, ...] = field(default=())  # files or folders in d the command may write (a failed batch)


def snapshot(*folders: Path) -> set[Path]:
    return {p for folder in folders for p in folder.rglob("*")}


# ---- descriptions: `csi generate` refuses them before anything is written ----------------------------------


def description(id: str, old: str, new: str, needle: str) -> Case:
    return Case(
        f"description: {id}",
        lambda ws, d: ["generate", str(d / "probe.toml"), "--out", str(d / "generated"), "--quiet"],
        needle,
        lambda ws, d: write_model(d, edited(old, new)),
    )


DESCRIPTIONS = [
    description("negative mass", "mass = 800.0", "mass = -1.0", "bus.mass: expected a positive number"),
    description("zero mass", "mass = 800.0", "mass = 0.0", "bus.mass: expected a positive number"),
    description("absurd mass", "mass = 800.0", "mass = 1e308", "bus.mass: 1e+308 kg is beyond"),
    description("mass a list", "mass = 800.0", "mass = [1.0, 2.0]", "bus.mass: expected a finite number"),
    description("mass a word", "mass = 800.0", 'mass = "heavy"', "bus.mass: expected a finite number"),
    description("mass infinite", "mass = 800.0", "mass = inf", "bus.mass: expected a finite number"),
    description(
        "inertia not positive definite",
        "[[500.0, 0.0, 0.0], [0.0, 600.0",
        "[[-500.0, 0.0, 0.0], [0.0, 600.0",
        "bus.inertia: inertia is not positive definite",
    ),
    description(
        "absurd inertia",
        "[[500.0, 0.0, 0.0], [0.0, 600.0, 0.0], [0.0, 0.0, 700.0]]",
        "[[5e12, 0.0, 0.0], [0.0, 6e12, 0.0], [0.0, 0.0, 7e12]]",
        "bus.inertia: inertia beyond 1e+12",
    ),
    description(
        "inertia not symmetric",
        "[[500.0, 0.0, 0.0], [0.0, 600.0",
        "[[500.0, 9.0, 0.0], [0.0, 600.0",
        "bus.inertia: inertia must be symmetric",
    ),
    description(
        "inertia 2x2",
        "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
        "[[1.0, 0.0], [0.0, 1.0]]",
        "rigid_body[0].inertia: expected a 3x3 matrix",
    ),
    description(
        "camera inertia violates the triangle inequality",
        "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]",
        "[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]]",
        "rigid_body[0].inertia: principal moments violate the triangle inequality",
    ),
    description("zero spin inertia", "spin_inertia = 0.05", "spin_inertia = 0.0", "wheel[0].spin_inertia"),
    description(
        "negative transverse inertia",
        "spin_inertia = 0.05",
        "spin_inertia = 0.05\ntransverse_inertia = -1.0",
        "wheel[0].transverse_inertia: expected a number >= 0",
    ),
    description("zero gear ratio", "gear_ratio = 50.0", "gear_ratio = 0.0", "joint[1].drive[0].gear_ratio"),
    description("negative stiffness", "stiffness = 1000.0", "stiffness = -1000.0", "joint[1].drive[0].stiffness"),
    description("absurd stiffness", "stiffness = 1000.0", "stiffness = 1e20", "joint[1].drive[0].stiffness"),
    description("negative drive damping", "damping = 2.0", "damping = -2.0", "joint[1].drive[0].damping"),
    description(
        "negative compliance",
        "residual_compliance = 0.0",
        "residual_compliance = -1e-6",
        "joint[1].drive[0].residual_compliance",
    ),
    description("negative block period", "period = 0.256", "period = -0.256", "block[0].period"),
    description("negative modal damping", "damping = 0.005", "damping = -0.005", "flexible_body[0].damping"),
    description(
        "one modal damping ratio negative",
        "damping = 0.005",
        "damping = [0.01, -0.01]",
        "flexible_body[0].damping[1]: expected a number >= 0",
    ),
    description(
        "no mode kept",
        "damping = 0.005",
        "damping = 0.005\nmax_frequency = 0.01",
        "flexible_body[0].max_frequency: 0.01 Hz keeps no mode of boom.npz",
    ),
    description(
        "modal data outside the folder",
        'modal_data = "boom.npz"',
        'modal_data = "../elsewhere/boom.npz"',
        "flexible_body[0].modal_data: {d.parent}/elsewhere/boom.npz is outside the description's folder",
    ),
    description("modal data missing", 'modal_data = "boom.npz"', 'modal_data = "none.npz"', "file not found"),
    description("block period not a multiple of the tick", "period = 0.256", "period = 0.3", "block[0].period: 0.3 s"),
    description("not TOML", "[bus]", "[bus", "not valid TOML"),
    description("unknown key", "spin_inertia = 0.05", "spin_inertia = 0.05\nspin = 3", "wheel[0].spin: unknown key"),
    Case(
        "description: block wired to an unknown signal (refused during synthesis)",
        lambda ws, d: ["generate", str(d / "probe.toml"), "--out", str(d / "generated" / "deep"), "--quiet"],
        "block[0].inputs: unknown signal 'bus.rates[0]'",
        lambda ws, d: write_model(d, edited('inputs = ["bus.rate[0]"]', 'inputs = ["bus.rates[0]"]')),
    ),
    Case(
        "description: missing file",
        lambda ws, d: ["generate", str(d / "nothere.toml"), "--out", str(d / "generated"), "--quiet"],
        "nothere.toml: cannot read the file",
    ),
]

# ---- modal-data files: `csi modes FILE` and a description that names them ------------------------------


def write_modal(name: str, **changes):
    def setup(ws, d):
        save_npz(d / name, replace(BOOM, **changes))

    return setup


def write_bytes(name: str, data: bytes):
    def setup(ws, d):
        (d / name).write_bytes(data)

    return setup


def truncated_npz(ws, d):
    save_npz(d / "whole.npz", BOOM)
    data = (d / "whole.npz").read_bytes()
    (d / "whole.npz").unlink()
    (d / "cut.npz").write_bytes(data[: len(data) // 2])


def modes(file: str, *extra: str):
    return lambda ws, d: ["modes", str(d / file), *extra, "--quiet"]


def modal_in_description(setup_file):
    """A description whose modal_data is the bad file boom.npz."""

    def setup(ws, d):
        write_model(d, MODEL)
        setup_file(ws, d)

    return setup


MODAL = [
    Case(
        "modal: zero-byte npz", modes("empty.npz"), "empty.npz: not a modal-data archive", write_bytes("empty.npz", b"")
    ),
    Case("modal: truncated npz", modes("cut.npz"), "cut.npz: not a modal-data archive", truncated_npz),
    Case(
        "modal: text file", modes("text.npz"), "text.npz: not a modal-data archive", write_bytes("text.npz", b"x = 1")
    ),
    Case("modal: missing npz", modes("none.npz"), "none.npz"),
    Case(
        "modal: negative mass",
        modes("neg.npz"),
        "neg.npz: mass: expected a positive",
        write_modal("neg.npz", mass=-5.0),
    ),
    Case(
        "modal: absurd mass", modes("big.npz"), "big.npz: mass: 1e+13 kg is beyond", write_modal("big.npz", mass=1e13)
    ),
    Case(
        "modal: negative frequency",
        modes("f.npz"),
        "f.npz: frequency[0]: expected a positive number",
        write_modal("f.npz", frequency=np.array([-0.5, 1.0])),
    ),
    Case(
        "modal: NaN mode shape",
        modes("nan.npz"),
        "nan.npz: node_translation: values must be finite",
        write_modal("nan.npz", node_translation=np.full_like(BOOM.node_translation, np.nan)),
    ),
    Case(
        "modal: wrong shape",
        modes("shape.npz"),
        "shape.npz: damping: expected shape",
        write_modal("shape.npz", damping=np.zeros(5)),
    ),
    Case(
        "modal: no mode kept",
        modes("ok.npz", "--max-frequency", "0.01"),
        "--max-frequency: 0.01 Hz keeps no mode",
        write_modal("ok.npz"),
    ),
    Case(
        "modal: zero-byte npz named by a description",
        lambda ws, d: ["generate", str(d / "probe.toml"), "--out", str(d / "generated"), "--quiet"],
        "flexible_body[0].modal_data: ",
        modal_in_description(write_bytes("boom.npz", b"")),
    ),
]

# ---- scenario files: `csi simulate` refuses them before the result file exists -----------------------------


def scenario_file(id: str, text: str, needle: str) -> Case:
    return Case(
        f"scenario file: {id}",
        lambda ws, d: ["simulate", "bad", *probe(ws, d), "--out", str(d / "r.h5"), "--quiet"],
        needle,
        lambda ws, d: write_model(d, MODEL, f'[[scenario]]\nname = "bad"\n{text}'),
    )


SCENARIO_FILES = [
    scenario_file(
        "negative mass", '[scenario.parameters]\n"bus.mass" = -5.0', "parameter bus.mass: expected a positive"
    ),
    scenario_file("mass a list", '[scenario.parameters]\n"bus.mass" = [1.0, 2.0]', "parameter 'bus.mass': expected 1"),
    scenario_file(
        "absurd inertia", '[scenario.parameters]\n"camera.inertia_zz" = 1e300', "parameter camera.inertia_zz: 1e+300"
    ),
    scenario_file(
        "non-physical inertia tensor",
        '[scenario.parameters]\n"bus.inertia_zz" = 5000.0',
        "bus.inertia_*: principal moments violate the triangle inequality",
    ),
    scenario_file("zero modal frequency", '[scenario.parameters]\n"boom.frequency[1]" = 0.0', "boom.frequency[1]"),
    scenario_file("negative duration", "duration = -1.0", "scenario[0].duration"),
    scenario_file("a word for a rate", '[scenario.initial]\n"bus.rate" = "fast"', "scenario[0].initial.bus.rate"),
    scenario_file("unknown method", '[scenario.integrator]\nmethod = "euler"', "scenario[0].integrator"),
    scenario_file("unknown key", "speed = 3", "scenario[0].speed: unknown key"),
    scenario_file("integrator a number", "integrator = 5", "scenario[0].integrator: expected a table of settings"),
    scenario_file("parameters a number", "parameters = 5", "scenario[0].parameters: expected a table of label"),
    scenario_file("initial a list", "initial = [1]", "scenario[0].initial: expected a table of label"),
    scenario_file(
        "a word for reltol",
        '[scenario.integrator]\nreltol = "tight"',
        "scenario[0].integrator.reltol: expected a number in (0, 1), got 'tight'",
    ),
    scenario_file(
        "two scenarios of one name",
        'duration = 1.0\n[[scenario]]\nname = "bad"',
        "scenario[1].name: 'bad' is the name of an earlier scenario too",
    ),
    Case(
        "scenario file: scenario a number",
        lambda ws, d: ["simulate", "bad", *probe(ws, d), "--out", str(d / "r.h5"), "--quiet"],
        "probe.scenarios.toml: scenario: expected [[scenario]] tables, got 5",
        lambda ws, d: write_model(d, MODEL, "scenario = 5"),
    ),
    Case(
        "scenario file: not UTF-8",
        lambda ws, d: ["simulate", "bad", *probe(ws, d), "--out", str(d / "r.h5"), "--quiet"],
        "probe.scenarios.toml: not UTF-8 text",
        lambda ws, d: (write_model(d, MODEL), (d / "probe.scenarios.toml").write_bytes(b"\xff\xfe[[scenario]]")),
    ),
    scenario_file("unknown parameter", '[scenario.parameters]\n"bus.mas" = 5.0', "unknown parameter 'bus.mas'"),
]

# ---- command lines: --set, the same checks as the description ---------------------------------------------


def simulate_set(value: str, needle: str) -> Case:
    return Case(
        f"--set {value}",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--out", str(d / "r.h5"), "--quiet", "--set", value],
        needle,
    )


COMMAND_LINES = [
    simulate_set("bus.mass=-1", "parameter bus.mass: expected a positive number"),
    simulate_set("bus.mass=0", "parameter bus.mass: expected a positive number"),
    simulate_set("bus.mass=[1,2]", "parameter 'bus.mass': expected 1 value"),
    simulate_set("bus.mass=1e308", "parameter bus.mass: 1e+308 kg is beyond"),
    simulate_set("bus.mass=heavy", "--set bus.mass: expected a number"),
    simulate_set("bus.inertia_xx=-1", "parameter bus.inertia_xx: expected a positive number"),
    simulate_set("bus.inertia_xy=2000", "parameters bus.inertia_*: inertia is not positive definite"),
    simulate_set("camera.inertia_yy=1e13", "parameter camera.inertia_yy"),
    simulate_set("rw1.spin_inertia=0", "parameter rw1.spin_inertia: expected a positive number"),
    simulate_set("rw1.transverse_inertia=-0.1", "parameter rw1.transverse_inertia: expected a number >= 0"),
    simulate_set("pan.axis0.gear_ratio=0", "parameter pan.axis0.gear_ratio: expected a positive number"),
    simulate_set("pan.axis0.stiffness=-5", "parameter pan.axis0.stiffness: expected a positive number"),
    simulate_set("pan.axis0.damping=-1", "parameter pan.axis0.damping: expected a number >= 0"),
    simulate_set("pan.axis0.residual_compliance=-1", "parameter pan.axis0.residual_compliance"),
    simulate_set("boom.frequency[0]=-1", "parameter boom.frequency[0]: expected a positive number"),
    simulate_set("boom.damping[1]=-0.2", "parameter boom.damping[1]: expected a number >= 0"),
    simulate_set("bus.mas=5", "unknown parameter 'bus.mas'"),
    simulate_set("duration=-3", "--set duration"),
    simulate_set("integrator.reltol=0", "--set integrator.reltol: expected a number in (0, 1), got 0"),
    simulate_set("integrator.abstol=-1", "--set integrator.abstol: expected a positive number"),
    simulate_set("integrator.log_substeps=1e9", "--set integrator.log_substeps: expected at least 1 and at most 1024"),
    simulate_set("integrator.log_substeps=2.5", "--set integrator.log_substeps: expected a whole number, got 2.5"),
    simulate_set(
        "integrator.chunk_ticks=0", "--set integrator.chunk_ticks: expected at least 1 and at most 262144, got 0"
    ),
    simulate_set(
        "integrator.chunk_ticks=1e12",
        "--set integrator.chunk_ticks: expected at least 1 and at most 262144, got 1000000000000.0",
    ),
    simulate_set("integrator.rk_steps_per_tick=-2", "--set integrator.rk_steps_per_tick: expected at least 0"),
    simulate_set("integrator.etd_error_control=maybe", "--set integrator.etd_error_control: expected true or false"),
    simulate_set("integrator.extra=1", "--set integrator.extra: expected a table of CVODES options, got 1"),
    simulate_set("damper.enabled=-1", "parameter damper.enabled: expected 1 (on) or 0 (off)"),
    simulate_set("damper.enabled=0.5", "parameter damper.enabled: expected 1 (on) or 0 (off)"),
    Case(
        "--duration and --set duration",
        lambda ws, d: [
            "simulate",
            "spin",
            *probe(ws),
            "--out",
            str(d / "r.h5"),
            "--quiet",
            "--set",
            "duration=2",
            "--duration",
            "3",
        ],
        "--duration 3 and --set duration: give the duration once",
    ),
    Case(
        "a CVODES option it does not know",
        lambda ws, d: [
            "simulate",
            "spin",
            *probe(ws),
            "--out",
            str(d / "r.h5"),
            "--quiet",
            "--set",
            "integrator.method=adams",
            "--set",
            'integrator.extra={"max_steps": 10}',
        ],
        "integrator.extra: CVODES refuses {{'max_steps': 10}}: Unknown option: max_steps",
    ),
    Case(
        "tune with no iteration",
        lambda ws, d: [
            *("tune", "spin", *probe(ws), "--signal", "bus.rate[0]", "--window", "0.5", "--quiet"),
            *("--tune", "damper.gain[0]=-10:10", "--max-iter", "0"),
        ],
        "--max-iter 0: expected at least 1 iteration",
    ),
    Case(
        "fmu: --rk-steps of a model-exchange FMU",
        lambda ws, d: [
            *("fmu", str(ws / "probe.toml"), "--generated", str(ws / "generated"), "--kind", "me"),
            *("--out", str(d / "x.fmu"), "--rk-steps", "4", "--quiet"),
        ],
        "--rk-steps 4: a model-exchange FMU has no steps (its importer integrates it)",
    ),
    Case(
        "sensitivity --top 0",
        lambda ws, d: [
            *("sensitivity", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.attitude[0]"),
            *("--top", "0", "--quiet"),
        ],
        "--top 0: expected at least 1",
    ),
    Case(
        "sensitivity of a stability index without --ts",
        lambda ws, d: [
            *("sensitivity", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.attitude[0]"),
            *("--metric", "stability", "--quiet"),
        ],
        "stability needs ts (the stability time Ts, s; --ts of the commands)",
    ),
    Case(
        "sensitivity --scenario with --input",
        lambda ws, d: [
            *("sensitivity", *probe(ws), "--scenario", "spin", "--signal", "bus.rate[0]", "--parameter", "bus.mass"),
            *("--input", "bus.torque[0]", "--quiet"),
        ],
        "--input: the time-domain sensitivity (--scenario) takes --signal and --set instead",
    ),
    Case(
        "jitter --matrix of a result",
        lambda ws, d: ["jitter", str(ws / "good.h5"), "--matrix", *probe(ws), "--quiet"],
        "good.h5: --matrix is the model's linear table, of no result or signal",
    ),
    Case(
        "simulate --out of another kind",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--out", str(d / "r.txt"), "--quiet"],
        "--out {d}/r.txt: the file name must end in .h5 or .hdf5",
    ),
    Case(
        "--duration 0",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--out", str(d / "r.h5"), "--quiet", "--duration", "0"],
        "--duration: duration 0.0 s is out of range",
    ),
    Case(
        "--generated a file",
        lambda ws, d: ["simulate", "spin", "--model", str(ws / "probe.toml"), "--generated", str(d / "f"), "--quiet"],
        "generated code folder {d}/f: cannot make {d}/f/probe (Not a directory)",
        lambda ws, d: (d / "f").write_text("not a folder"),
    ),
    Case(
        "tune a switch",
        lambda ws, d: [
            "tune",
            "spin",
            *probe(ws),
            "--signal",
            "bus.rate[0]",
            "--tune",
            "damper.enabled=0:1",
            "--window",
            "0.5",
            "--quiet",
        ],
        "tuned parameter damper.enabled: a switch, 1 on or 0 off: nothing to tune between them",
    ),
    Case(
        "tune a frequency down to below zero",
        lambda ws, d: [
            "tune",
            "spin",
            *probe(ws),
            "--signal",
            "bus.rate[0]",
            "--tune",
            "boom.frequency[0]=-1:5",
            "--window",
            "0.5",
            "--quiet",
        ],
        "tuned parameter boom.frequency[0], range end: expected a positive number (a frequency, Hz), got -1.0",
    ),
    simulate_set("initial.bus.rate=[1,2]", "state 'bus.rate': expected 3 values"),
    Case(
        "linearize --set bus.mass=-1",
        lambda ws, d: ["linearize", *probe(ws), "--quiet", "--set", "bus.mass=-1"],
        "parameter bus.mass: expected a positive number",
    ),
    Case(
        "bode --set pan.axis0.stiffness=0",
        lambda ws, d: [
            "bode",
            *probe(ws),
            "--quiet",
            "--input",
            "bus.torque[0]",
            "--output",
            "bus.attitude[0]",
            "--set",
            "pan.axis0.stiffness=0",
        ],
        "parameter pan.axis0.stiffness",
    ),
    *(
        Case(
            f"bode {' '.join(extra)}",
            lambda ws, d, extra=extra: [
                "bode",
                *probe(ws),
                "--quiet",
                "--input",
                "bus.torque[0]",
                "--output",
                "bus.rate[0]",
                *extra,
            ],
            needle,
        )
        for extra, needle in (
            (("--fmax", "inf"), "--fmin 0.01 --fmax inf: need 0 < --fmin < --fmax, finite (Hz)"),
            (("--fmin", "nan"), "--fmin nan --fmax 20: need 0 < --fmin < --fmax"),
            (("--n", "100000000"), "--n 100000000: need 2 <= --n <= 100000"),
            (("--n", "1"), "--n 1: need 2 <= --n"),
            (("--delay", "nan"), "--delay nan: a transport delay is finite and >= 0 s"),
            (("--delay", "inf"), "--delay inf: a transport delay is finite"),
            (("--delay", "-1"), "--delay -1: a transport delay is finite and >= 0 s (a negative one is not causal)"),
        )
    ),
    *(
        Case(
            f"bode {' '.join(a for a in extra if '/' not in a)}",
            lambda ws, d, extra=extra: [
                *("bode", *probe(ws), "--quiet", "--input", "bus.torque[0]", "--output", "bus.rate[0]"),
                *(a.format(ws=ws, d=d) for a in extra),
            ],
            needle,
        )
        for extra, needle in (
            (("--result", "{ws}/good.h5", "--signal", "bus.rate[0]"), "--result and --signal draw the signal's PSD"),
            (("--signal", "bus.rate[0]"), "--signal needs --result R.h5"),
            (
                ("--result", "{ws}/good.h5", "--signal", "bus.rate", "--plot", "{d}/b.png"),
                "--signal 'bus.rate' is a vector; give one component, e.g. bus.rate[0]",
            ),
        )
    ),
    Case(
        "montecarlo: sampled negative masses are failed runs with that reason",
        lambda ws, d: [
            "montecarlo",
            "spin",
            *probe(ws),
            "--quiet",
            "--duration",
            "0.256",
            "--runs",
            "2",
            "--workers",
            "0",
            "--vary",
            "bus.mass=uniform:-10:-5",
            "--metric",
            "bus.rate[0]:final",
            "--out",
            str(d / "mc"),
        ],
        "parameter bus.mass: expected a positive number",
        code=1,
        leaves=("mc",),
    ),
]

# ---- output locations: refused before any work --------------------------------------------------------------


def regular_file(name: str = "file"):
    def setup(ws, d):
        (d / name).write_text("a regular file")

    return setup


def result_command(command: str, *extra: str):
    return lambda ws, d: [command, str(ws / "good.h5"), *extra]


OUTPUTS = [
    Case(
        "simulate --out under a regular file",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--quiet", "--out", str(d / "file" / "r.h5")],
        "--out {d}/file/r.h5: {d}/file is a file, not a folder",
        regular_file(),
    ),
    Case(
        "simulate --out a folder",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--quiet", "--out", str(d)],
        "--out {d}: exists and is a folder, not a file",
    ),
    Case(
        "simulate --plots a file",
        lambda ws, d: ["simulate", "spin", *probe(ws), "--quiet", "--out", str(d / "r.h5"), "--plots", str(d / "file")],
        "--plots {d}/file: exists and is not a folder",
        regular_file(),
    ),
    Case(
        "simulate --plots on a virtual file system",
        lambda ws, d: [
            "simulate",
            "spin",
            *probe(ws),
            "--quiet",
            "--out",
            str(d / "r.h5"),
            "--plots",
            "/proc/csisynth/plots",
        ],
        "--plots /proc/csisynth/plots: cannot be written",
    ),
    Case(
        "generate --out under a regular file",
        lambda ws, d: ["generate", str(ws / "probe.toml"), "--out", str(d / "file" / "gen"), "--quiet"],
        "--out {d}/file/gen: {d}/file is a file",
        regular_file(),
    ),
    Case(
        "generate --out a file",
        lambda ws, d: ["generate", str(ws / "probe.toml"), "--out", str(d / "file"), "--quiet"],
        "--out {d}/file: exists and is not a folder",
        regular_file(),
    ),
    Case(
        "generate --out on a virtual file system",
        lambda ws, d: ["generate", str(ws / "probe.toml"), "--out", "/proc/csisynth/generated", "--quiet"],
        "--out /proc/csisynth/generated: cannot be written",
    ),
    Case(
        "export --out a folder",
        lambda ws, d: result_command("export", "--out", str(d))(ws, d),
        "--out {d}: exists and is a folder",
    ),
    Case(
        "export --out under a regular file",
        lambda ws, d: result_command("export", "--out", str(d / "file" / "x.csv"))(ws, d),
        "--out {d}/file/x.csv: {d}/file is a file",
        regular_file(),
    ),
    Case(
        "report --out a file",
        lambda ws, d: result_command("report", "--out", str(d / "file"))(ws, d),
        "--out {d}/file: exists and is not a folder",
        regular_file(),
    ),
    Case(
        "compare --out under a regular file",
        lambda ws, d: result_command(
            "compare", str(d / "t.csv"), "--map", "bus.rate[0]=x", "--out", str(d / "file" / "c")
        )(ws, d),
        "--out {d}/file/c: {d}/file is a file",
        regular_file(),
    ),
    Case(
        "montecarlo --out a file",
        lambda ws, d: [
            "montecarlo",
            "spin",
            *probe(ws),
            "--vary",
            "bus.mass=normal:1%",
            "--runs",
            "2",
            "--out",
            str(d / "file"),
        ],
        "--out {d}/file: exists and is not a folder",
        regular_file(),
    ),
    Case(
        "bode --plot a folder",
        lambda ws, d: ["bode", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.rate[0]", "--plot", str(d)],
        "--plot {d}: exists and is a folder, not a file",
    ),
    Case(
        "bode --csv under a regular file",
        lambda ws, d: [
            "bode",
            *probe(ws),
            "--input",
            "bus.torque[0]",
            "--output",
            "bus.rate[0]",
            "--csv",
            str(d / "file" / "b.csv"),
        ],
        "--csv {d}/file/b.csv: {d}/file is a file",
        regular_file(),
    ),
    Case(
        "bode --plot of a format matplotlib does not write",
        lambda ws, d: ["bode", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.rate[0]", "--plot", "b.txt"],
        "--plot b.txt: the file name must end in .png, .pdf or .svg",
    ),
    Case(
        "bode --csv onto a result file",
        lambda ws, d: ["bode", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.rate[0]", "--csv", "r.h5"],
        "--csv r.h5: the file name must end in .csv",
        regular_file("r.h5"),
    ),
    Case(
        "bode --csv onto an existing table",
        lambda ws, d: ["bode", *probe(ws), "--input", "bus.torque[0]", "--output", "bus.rate[0]", "--csv", "b.csv"],
        "--csv b.csv: the file exists; --overwrite replaces it",
        regular_file("b.csv"),
    ),
    Case(
        "margins --plot onto an existing plot",
        lambda ws, d: ["margins", *probe(ws), "--quiet", "--plot", "m.png"],
        "--plot m.png: the file exists; --overwrite replaces it",
        regular_file("m.png"),
    ),
    Case(
        "jitter --matrix --plot onto an existing plot",
        lambda ws, d: ["jitter", "--matrix", *probe(ws), "--quiet", "--plot", "j.svg"],
        "--plot j.svg: the file exists; --overwrite replaces it",
        regular_file("j.svg"),
    ),
    Case(
        "margins --plot on a virtual file system",
        lambda ws, d: ["margins", *probe(ws), "--plot", "/proc/csisynth/m.png"],
        "--plot /proc/csisynth/m.png: cannot be written",
    ),
    Case(
        "validate --out a file",
        lambda ws, d: ["validate", "--out", str(d / "file")],
        "--out {d}/file: exists and is not a folder",
        regular_file(),
    ),
]

# ---- result files: analyses refuse what holds no run --------------------------------------------------------


def empty_result(ws, d):
    with ResultWriter(d / "empty.h5", {"bus.rate": (3, "rad/s")}, RunMetadata("h", "spin")):
        pass


def foreign_h5(ws, d):
    with h5py.File(d / "foreign.h5", "w") as f:
        f["x"] = 1.0


RESULTS = [
    Case(
        "jitter of an empty result",
        lambda ws, d: ["jitter", str(d / "empty.h5"), "--signal", "bus.rate"],
        "empty.h5: the run committed no sample",
        empty_result,
    ),
    Case(
        "export of an empty result",
        lambda ws, d: ["export", str(d / "empty.h5"), "--quiet"],
        "empty.h5: the run committed no sample",
        empty_result,
    ),
    Case(
        "report of an empty result",
        lambda ws, d: ["report", str(d / "empty.h5"), "--quiet"],
        "empty.h5: the run committed no sample",
        empty_result,
    ),
    Case(
        "linearize at an empty result",
        lambda ws, d: ["linearize", *probe(ws), "--quiet", "--at-result", str(d / "empty.h5"), "--time", "0"],
        "empty.h5: the run committed no sample",
        empty_result,
    ),
    Case(
        "jitter of a file that is not HDF5",
        lambda ws, d: ["jitter", str(d / "text.h5"), "--signal", "bus.rate"],
        "text.h5: not a readable HDF5 file",
        write_bytes("text.h5", b"not hdf5"),
    ),
    Case(
        "jitter of a zero-byte file",
        lambda ws, d: ["jitter", str(d / "zero.h5"), "--signal", "bus.rate"],
        "zero.h5: not a readable HDF5 file",
        write_bytes("zero.h5", b""),
    ),
    Case(
        "jitter of another program's HDF5",
        lambda ws, d: ["jitter", str(d / "foreign.h5"), "--signal", "bus.rate"],
        "foreign.h5: not a csisynth result file",
        foreign_h5,
    ),
    Case(
        "jitter of a missing file",
        lambda ws, d: ["jitter", str(d / "none.h5"), "--signal", "bus.rate"],
        "none.h5: no such result file",
    ),
    Case(
        "jitter of an unknown signal",
        lambda ws, d: ["jitter", str(ws / "good.h5"), "--signal", "bus.rat"],
        "unknown signal 'bus.rat'",
    ),
    Case(
        "export of an unknown signal",
        lambda ws, d: ["export", str(ws / "good.h5"), "--signals", "bus.rat", "--out", str(d / "x.csv"), "--quiet"],
        "bus.rat",
    ),
]

CASES = DESCRIPTIONS + MODAL + SCENARIO_FILES + COMMAND_LINES + OUTPUTS + RESULTS


def test_the_corpus_is_large_enough():
    assert len(CASES) >= 60 and len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input(case: Case, workspace, tmp_path, monkeypatch, capsys):
    d = tmp_path / "case"
    d.mkdir()
    monkeypatch.chdir(d)  # default outputs (out/...) would land here
    if case.setup:
        case.setup(workspace, d)
    before = snapshot(workspace, d)
    capsys.readouterr()
    code = main([str(a) for a in case.argv(workspace, d)])
    err = capsys.readouterr().err
    assert code == case.code, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and err.endswith("\n"), err
    assert lines[0].startswith("csi: error: " if code == 2 else "csi: failed: "), err
    assert case.needle.format(d=d) in lines[0], err
    left = {p for p in snapshot(workspace, d) - before if not any(p.is_relative_to(d / x) for x in case.leaves)}
    assert not left, f"left behind: {sorted(map(str, left))}"


def test_plots_and_tables_go_into_new_folders(workspace, tmp_path, capsys):
    """A --plot or --csv in a folder that does not exist yet creates it (the check found it can be made);
    --overwrite replaces the file."""
    bode = ["bode", *probe(workspace), "--input", "bus.torque[0]", "--output", "bus.rate[0]", "--n", "5", "--quiet"]
    out = tmp_path / "new" / "deeper"
    assert main([*bode, "--csv", str(out / "b.csv"), "--plot", str(out / "b.png")]) == 0
    assert main(["margins", *probe(workspace), "--quiet", "--plot", str(tmp_path / "m" / "m.pdf")]) == 0
    assert (out / "b.png").stat().st_size > 1000 and (tmp_path / "m" / "m.pdf").stat().st_size > 1000
    (out / "b.csv").write_text("old")
    assert main([*bode, "--csv", str(out / "b.csv"), "--overwrite"]) == 0
    assert len((out / "b.csv").read_text().splitlines()) == 6  # the header and the 5 frequencies
    capsys.readouterr()


def test_a_partial_result_is_analysed_with_a_warning(workspace, tmp_path, caplog, capsys):
    """A killed run (status "running") is analysed up to its last sample, and the warning says so."""
    partial = tmp_path / "partial.h5"
    shutil.copy(workspace / "good.h5", partial)
    with h5py.File(partial, "r+") as f:
        f.attrs.modify("status", np.bytes_(b"running"))
    with caplog.at_level(logging.WARNING):
        assert main(["jitter", str(partial), "--signal", "bus.rate", "--window", "0.5"]) == 0
    assert "partial.h5: incomplete run (status 'running'): its last sample is at t = 1.024 s of 1 s" in caplog.text
    assert "csisynth.runtime.results" in {r.name for r in caplog.records}
    with caplog.at_level(logging.WARNING):
        caplog.clear()
        assert main(["jitter", str(workspace / "good.h5"), "--signal", "bus.rate", "--window", "0.5"]) == 0
    assert "incomplete" not in caplog.text  # a completed run says nothing


def test_modal_data_outside_the_folder_when_allowed(tmp_path):
    """allow_outside = true reads modal data from another folder (refused without it, in the corpus)."""
    (tmp_path / "data").mkdir()
    (tmp_path / "model").mkdir()
    save_npz(tmp_path / "data" / "boom.npz", BOOM)
    text = edited('modal_data = "boom.npz"', 'modal_data = "../data/boom.npz"\nallow_outside = true')
    (tmp_path / "model" / "probe.toml").write_text(text)
    craft = spec.load(tmp_path / "model" / "probe.toml")
    assert craft.flexible_bodies[0].modal.n_modes == load_npz(tmp_path / "data" / "boom.npz").n_modes == 2


def test_a_compiler_failure_leaves_no_lock_nor_partial_files(workspace, tmp_path, monkeypatch, capsys):
    """`generate` with a C compiler that fails (``false``): exit 1, one line, and neither the lock nor the
    partial sources, objects or folders stay."""
    monkeypatch.setenv("CC", "false")
    out = tmp_path / "deep" / "generated"
    assert main(["generate", str(workspace / "probe.toml"), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("csi: failed: ") and err.count("\n") == 1 and "false failed on" in err, err
    assert not (tmp_path / "deep").exists()


def test_a_compiler_failing_on_one_unit_is_one_line(workspace, tmp_path, monkeypatch, capsys):
    """A C compiler that builds the probe's stub but fails on one unit of the model (as gcc killed for want of
    memory on a large model would): exit 1, one line naming the unit and the compiler's error line (not gcc's
    "In function" line before it), no traceback (the finished compilation was waited on twice, a ValueError)
    and no partial files."""
    cc = tmp_path / "cc"
    cc.write_text(
        f'#!/bin/sh\ncase "$*" in *_plant.c*) ;; *) exec {shutil.which("gcc") or shutil.which("cc")} "$@";; esac\n'
        'echo "probe_plant.c: In function \'f\':" >&2\necho "probe_plant.c:1:1: error: boom" >&2\nexit 1\n'
    )
    cc.chmod(0o755)
    monkeypatch.setenv("CC", str(cc))
    out = tmp_path / "deep" / "generated"
    assert main(["generate", str(workspace / "probe.toml"), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("csi: failed: ") and err.count("\n") == 1, err
    assert "_plant.c (exit 1): probe_plant.c:1:1: error: boom" in err, err
    assert not (tmp_path / "deep").exists()


def test_the_python_api_checks_the_same(workspace, tmp_path):
    """The API's overrides go through the same physical checks as --set (and write nothing)."""
    plant = cs.load(workspace / "generated" / "probe")
    for overrides, message in (
        (["bus.mass=-1"], "parameter bus.mass: expected a positive number"),
        ({"pan.axis0.gear_ratio": 0.0}, "parameter pan.axis0.gear_ratio: expected a positive number"),
        ({"bus.inertia_xy": 2000.0}, "parameters bus.inertia_*: inertia is not positive definite"),
    ):
        sc = cs.scenario("spin", workspace / "probe.toml", overrides)
        with pytest.raises(PhysicalError, match=re.escape(message)):
            cs.simulate(plant, sc, out=tmp_path / "r.h5")
        with pytest.raises(PhysicalError, match=re.escape(message.replace("scenario 'spin': ", ""))):
            cs.linearize(plant, "bus.torque[0]", "bus.rate[0]", overrides=overrides)
    assert not list(tmp_path.iterdir())
