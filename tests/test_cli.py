"""The csi command end to end (subprocess), and what users see when they get it wrong."""

from __future__ import annotations

import os
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from models import UARS_INERTIA_ABOUT_COM

from csisynth.runtime.results import read_result

ROOT = Path(__file__).resolve().parents[1]
UARS = ROOT / "modelgen" / "data" / "uars" / "uars.toml"


def csi(*args, env=None, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", "csisynth.cli", *map(str, args)],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, **(env or {})},
        timeout=600,
    )


def test_help_shows_an_example_for_each_command():
    for command in (
        "generate",
        "modes",
        "scenarios",
        "simulate",
        "report",
        "compare",
        "export",
        "linearize",
        "bode",
        "jitter",
        "sensitivity",
        "tune",
        "montecarlo",
    ):
        out = csi(command, "--help")
        assert out.returncode == 0
        assert "example:" in out.stdout and f"csi {command}" in out.stdout


def test_bode_help_states_the_bound_on_n():
    from csisynth.api.linear import MAX_FREQUENCIES  # noqa: PLC0415  (the parser states it, not imports it)

    assert f"2 to {MAX_FREQUENCIES} " in " ".join(csi("bode", "--help").stdout.split())


def test_the_examples_of_the_linear_commands_run(tmp_path):
    """Every example in the --help of a linear command runs as printed, in a folder of its own with the
    repository's generated code (the result file jitter's example reads made first, 3 s of mls-scan)."""
    (tmp_path / "generated").symlink_to(ROOT / "generated")
    run = csi("simulate", "mls-scan", "--duration", "3", "--out", "out/mls-scan.h5", "--quiet", cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    for command in ("linearize", "margins", "bode", "jitter", "sensitivity"):
        epilog = csi(command, "--help").stdout.split("example:\n", 1)[1]
        examples = [shlex.split(e, comments=True) for e in epilog.replace(";", "\n").splitlines() if e.strip()]
        assert examples and all(e[:2] == ["csi", command] for e in examples), epilog
        for example in examples:
            out = csi(*example[1:], cwd=tmp_path)
            assert out.returncode == 0, f"{shlex.join(example)}: {out.stderr}"


def test_generate_is_a_no_op_when_up_to_date():
    first = csi("generate")
    assert first.returncode == 0, first.stderr
    second = csi("generate")
    assert second.returncode == 0 and "up to date" in second.stderr


def test_modes_lists_the_uars_bodies():
    out = csi("modes")
    assert out.returncode == 0, out.stderr
    assert "im: 13 modes" in out.stdout and "array: 20 modes" in out.stdout
    assert "0.8000" in out.stdout and "0.2500" in out.stdout


def test_modes_of_a_nastran_file():
    out = csi("modes", UARS.parent / "solar_array.pch", "--attachment", "1")
    assert out.returncode == 0, out.stderr
    assert "solar_array: 20 modes, mass 304 kg" in out.stdout
    first = next(line for line in out.stdout.splitlines() if line.startswith("   1 ")).split()
    # 7 significant digits, as an f06 prints them
    assert first[:2] == ["1", "0.2500000"] and first[5] == "0.480"  # 48 % of the array mass in z (data sheet)
    assert "shapes: solar_array.pch (punch $EIGENVECTOR, 20 modes)" in out.stdout


def test_scenarios_lists_mls_scan():
    out = csi("scenarios")
    assert out.returncode == 0 and "mls-scan" in out.stdout


def test_simulate_writes_results_and_plots(tmp_path):
    out = csi(
        "simulate",
        "mls-scan",
        "--duration",
        "8",
        "--out",
        tmp_path / "mls.h5",
        "--plots",
        tmp_path / "plots",
        "--set",
        "integrator.log_substeps=2",
        "--quiet",
    )
    assert out.returncode == 0, out.stderr
    result = read_result(tmp_path / "mls.h5")
    assert result.metadata["status"] == "completed"
    assert result.time[-1] == pytest.approx(63 * 0.128)  # whole ticks, up to the first one past 8 s
    assert result.units["bus.rate"] == "rad/s" and result.units["mls_scan.angle"] == "rad"
    stable = {
        "bus.attitude.roll": "rad",
        "bus.attitude.pitch": "rad",
        "bus.attitude.yaw": "rad",
        "bus.rate.roll": "rad/s",
        "bus.rate.pitch": "rad/s",
        "bus.rate.yaw": "rad/s",
        "mls.antenna.angle": "rad",
        "haloe.elevation": "rad",
        "haloe.azimuth": "rad",
        "sad.angle": "rad",
        **{f"{i}.los": "1" for i in ("mls", "haloe", "hrdi", "sspp", "windii", "isams", "claes")},
    }
    assert {label: result.units[label] for label in stable} == stable
    assert (result.signals["bus.rate.roll"] == result.signals["bus.rate"][:, 0]).all()
    assert abs(result.signals["mls_scan.angle"]).max() > 1e-3  # the scan moved
    assert sorted(p.name for p in (tmp_path / "plots").glob("*.png"))


def test_jitter_of_a_result_and_bode_of_the_model(tmp_path):
    run = csi("simulate", "mls-scan", "--duration", "4", "--out", tmp_path / "r.h5", "--quiet")
    assert run.returncode == 0, run.stderr
    out = csi("jitter", tmp_path / "r.h5", "--signal", "bus.attitude", "--window", "2")
    assert out.returncode == 0, out.stderr
    assert "arcsec" in out.stdout
    one = csi("jitter", tmp_path / "r.h5", "--signal", "bus.attitude[1]", "--window", "2")  # one component
    assert one.returncode == 0, one.stderr
    head, *rows = one.stdout.splitlines()
    assert head.split() == ["bus.attitude[1]"]
    # the metrics' rows are the vector's second column
    assert [r.split() for r in rows] == [r.split()[:-3] + r.split()[-2:-1] for r in out.stdout.splitlines()[1:]]
    overlay = csi(
        *("bode", "--input", "bus.torque[0]", "--output", "bus.attitude[0]", "--n", "20", "--quiet"),
        *("--result", tmp_path / "r.h5", "--signal", "bus.attitude[0]", "--plot", tmp_path / "overlay.png"),
    )
    assert overlay.returncode == 0, overlay.stderr
    assert (tmp_path / "overlay.png").stat().st_size > 1000
    bode = csi(
        "bode",
        "--input",
        "bus.torque[0]",
        "--output",
        "bus.attitude[0]",
        "--n",
        "50",
        "--fmin",
        "0.01",
        "--fmax",
        "0.02",
        "--csv",
        tmp_path / "bode.csv",
        "--quiet",
    )
    assert bode.returncode == 0, bode.stderr
    omega, mag = np.loadtxt(tmp_path / "bode.csv", delimiter=",", skiprows=1, usecols=(0, 1)).T
    # far below the first flexible mode (0.34 Hz coupled) the observatory is a free rigid body:
    # |roll/torque_x| = (J^-1)_xx / w^2 with the data sheet's inertia about the centre of mass;
    # the flexible correction is of order (f / 0.34 Hz)^2 < 3.5e-3 on this band
    J = np.array(UARS_INERTIA_ABOUT_COM)
    np.testing.assert_allclose(mag, np.linalg.inv(J)[0, 0] / omega**2, rtol=5e-3)
    at = csi(
        "linearize",
        "--at-result",
        tmp_path / "r.h5",
        "--time",
        "3",
        "--set",
        "initial.bus.rate[0]=1e-5",  # the --set of every command: a state of the operating point
        "--output",
        "mls.los_angle",
        "--quiet",
    )
    assert at.returncode == 0, at.stderr
    assert "continuous" in at.stdout and "damping" in at.stdout


def test_linearize_by_default_and_bode_of_an_output_alias():
    """The default command linearises every output, the [[output]] aliases included (their rows were
    missing from the linear outputs graph of a model with linear surrogates); an alias is the row it names."""
    out = csi("linearize", "--quiet")
    assert out.returncode == 0, out.stderr
    assert "207 outputs" in out.stdout  # UARS: 198 output components and its 9 aliases
    tables = [
        csi("bode", "--input", "mls_disturbance.torque[0]", "--output", output, "--n", "5", "--quiet")
        for output in ("bus.rate.roll", "bus.rate[0]")
    ]
    assert all(t.returncode == 0 for t in tables), [t.stderr for t in tables]
    assert tables[0].stdout == tables[1].stdout and len(tables[0].stdout.splitlines()) == 5


def test_report_interaction_table_and_linear_sensitivity(tmp_path):
    run = csi("simulate", "mls-scan", "--duration", "3", "--out", tmp_path / "r.h5", "--quiet")
    assert run.returncode == 0, run.stderr
    rep = csi("report", tmp_path / "r.h5", "--out", tmp_path / "rep", "--quiet")
    assert rep.returncode == 0, rep.stderr
    assert "<img" in (tmp_path / "rep" / "report.html").read_text()
    table = csi(
        "jitter",
        "--matrix",
        "--source",
        "mls_disturbance.torque[0]",
        "--source",
        "sad_disturbance.force[2]",
        "--instrument",
        "haloe",
        "--plot",
        tmp_path / "matrix.png",
        "--quiet",
    )
    assert table.returncode == 0, table.stderr
    assert "mls_disturbance/torque[0]" in table.stdout and "haloe/los_angle[1]" in table.stdout
    assert (tmp_path / "matrix.png").stat().st_size > 1000
    sens = csi(
        "sensitivity",
        "--input",
        "mls_disturbance.torque[0]",
        "--output",
        "haloe.los_angle[0]",
        "--parameter",
        "im.damping[0]",
        "--parameter",
        "im.frequency[0]",
        "--quiet",
    )
    assert sens.returncode == 0, sens.stderr
    assert "im.damping[0]" in sens.stdout and "im.frequency[0]" in sens.stdout


def test_existing_result_is_not_overwritten(tmp_path):
    target = tmp_path / "kept.h5"
    target.write_bytes(b"precious")
    out = csi("simulate", "mls-scan", "--duration", "1", "--out", target, "--quiet")
    assert out.returncode == 2 and target.read_bytes() == b"precious"
    assert "--overwrite" in out.stderr and out.stderr.count("\n") == 1  # the flag the command takes, one line


BAD = [
    (("simulate", "no-such-scenario"), "unknown scenario 'no-such-scenario'"),
    (("simulate", "mls-scan", "--set", "bus.mas=3000"), "unknown parameter 'bus.mas'; did you mean bus.mass"),
    (
        ("simulate", "mls-scan", "--set", "bus.mass=heavy"),
        "--set bus.mass: expected a number or a list of numbers, got 'heavy'",
    ),
    (("simulate", "mls-scan", "--set", "bus.mass"), "expected key=value"),
    (("simulate", "mls-scan", "--duration", "-5"), "duration -5.0 s is out of range"),
    (("simulate", "mls-scan", "--duration", "1e12"), "out of range"),
    (("simulate", "mls-scan", "--set", "initial.bus.rat=1"), "unknown state 'bus.rat'"),
    (("simulate", "mls-scan", "--set", "inputs.bus.torque[7]=1"), "index out of range"),
    (("simulate", "mls-scan", "--set", "integrator.method=euler"), "--set integrator.method: expected one of"),
    (("simulate", "mls-scan", "--set", "integrator.step=3"), "--set integrator.step: unknown setting"),
    (
        ("simulate", "mls-scan", "--set", "integrator.method=etd", "--set", "integrator.etd_steps_per_substep=-1"),
        "--set integrator.etd_steps_per_substep: expected at least 0, got -1",
    ),
    (
        (
            "sensitivity",
            "--quiet",
            "--scenario",
            "mls-scan",
            "--duration",
            "3",
            "--signal",
            "bus.attitude[0]",
            "--parameter",
            "bus.mass",
            "--set",
            "integrator.method=etd",
            "--set",
            "integrator.etd_error_control=true",
        ),
        "'etd' has derivatives of its fixed steps only",
    ),
    (
        ("simulate", "mls-scan", "--set", "bus.mass=-2000", "--duration", "1"),
        "parameter bus.mass: expected a positive number",
    ),
    (
        ("bode", "--quiet", "--input", "bus.torque[0]", "--output", "bus.attitude[0]", "--set", "duration=5"),
        "--set duration: bode cannot use it",
    ),
    (
        (
            "sensitivity",
            "--quiet",
            "--input",
            "bus.torque[0]",
            "--output",
            "bus.attitude[0]",
            "--set",
            "integrator.method=rk4",
        ),
        "--set integrator.method: sensitivity cannot use it",
    ),
    (("linearize", "--quiet", "--set", "bus.rate[0]=1e-4"), "(a state: set initial.bus.rate[0])"),
    (("jitter", "nothere.h5", "--signal", "bus.rate", "--set", "bus.mass=1"), "the jitter of a result takes none"),
    (
        ("sensitivity", "--quiet", "--input", "bus.torque[0]", "--output", "bus.attitude[0]", "--metric", "rms"),
        "unknown (known:",
    ),
    (
        ("bode", "--quiet", "--input", "bus.torque[0]", "--output", "bus.attitude[0]", "--fmin", "3", "--fmax", "2"),
        "0 < --fmin",
    ),
    (("generate", "nothere.toml"), "nothere.toml: cannot read the file"),
    (("modes", "nothere.toml"), "nothere.toml: cannot read the file"),
    (("scenarios", "--model", "nothere.toml"), "nothere.toml: cannot read the file (no such model description)"),
    (("modes", "modelgen/data/uars/solar_array.op2"), "--attachment: a NASTRAN file needs the grid id"),
    (("modes", "modelgen/data/uars/solar_array.op2", "--attachment", "999"), "solar_array"),
]


@pytest.mark.parametrize("args,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_user_mistakes_give_one_line_and_exit_2(args, message, tmp_path):
    out = csi(*args, "--quiet") if args[0] == "simulate" else csi(*args)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("csi: error:"), out.stderr
    assert message in lines[0]
    assert "Traceback" not in out.stderr


def _bad_model(tmp_path, edit):
    text = UARS.read_text().replace(*edit)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    for f in UARS.parent.glob("*.op*"):
        (tmp_path / f.name).symlink_to(f)
    return path


BAD_MODELS = [
    (('name = "mls_antenna"', 'name = "mls\\"; rm -rf /"'), "rigid_body[0].name: expected a name"),
    (('name = "mls_antenna"', 'name = "mls/antenna"'), "rigid_body[0].name: expected a name"),
    (('name = "mls_antenna"', 'name = "static"'), "'static' is a reserved word"),
    (('name = "hga_dish"', 'name = "mls_antenna"'), "duplicate name 'mls_antenna'"),
    (('parent = "im.mls_base"', 'parent = "im.mls_bass"'), "body 'im' has no node 'mls_bass'"),
    (("mass = 2005.0", "mass = 0.0"), "bus.mass: expected a positive number"),
    (('name = "haloe.elevation"', 'name = "sad.angle"'), "'sad.angle' names an existing output"),
    (('name = "haloe.elevation"', 'name = "haloe.elev ation"'), "output[8].name: expected a name"),
    (
        ('inputs = ["bus.attitude", "bus.rate_error"]', 'inputs = ["bus.attitude", "bus.rates"]'),
        "unknown signal 'bus.rates'",
    ),
]


@pytest.mark.parametrize("edit,message", BAD_MODELS, ids=[m for _, m in BAD_MODELS])
def test_bad_model_files_give_one_line_and_exit_2(tmp_path, edit, message):
    out = csi("generate", _bad_model(tmp_path, edit), "--out", tmp_path / "gen")
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and message in out.stderr and "bad.toml" in out.stderr


def test_missing_compiler_is_a_user_error(tmp_path):
    out = csi("generate", "--out", tmp_path / "gen", env={"CC": "no-such-cc", "PATH": str(tmp_path)})
    assert out.returncode == 2 and "no C compiler found" in out.stderr


def test_help_imports_almost_nothing():
    """csi --help builds every parser without loading a command's module (nor CasADi, NumPy)."""
    code = "import sys; from csisynth.cli.main import main\ntry: main(['--help'])\nexcept SystemExit: pass\n"
    code += "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in ('casadi', 'numpy', 'csisynth'))))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    loaded = set(out.stdout.strip().splitlines()[-1].split())
    light = {"csisynth", "csisynth.cli", "csisynth.cli.main", "csisynth.cli.parser", "csisynth.cli.commands"}
    contract = {"csisynth.modelgen.contract.errors", "csisynth.modelgen.contract.outputs"}  # os and tempfile only
    assert loaded <= light | {"csisynth.modelgen", "csisynth.modelgen.contract"} | contract
    assert "csisynth.cli.parser" in loaded, loaded


def test_debug_shows_the_traceback():
    out = csi("--debug", "generate", "nothere.toml")
    assert out.returncode != 0 and "Traceback" in out.stderr


def test_validate_keeps_an_earlier_runs_files_without_overwrite(tmp_path):
    (tmp_path / "sad-start.h5").write_text("an earlier run")
    (tmp_path / "fig5_roll.png").write_text("an earlier figure")
    out = csi("validate", "--duration", "1", "--out", tmp_path, "--quiet")
    assert out.returncode == 2
    assert out.stderr.strip().splitlines() == [
        f"csi: error: --out {tmp_path}: holds fig5_roll.png and 1 more of its files already; --overwrite replaces them"
    ]
    assert (tmp_path / "sad-start.h5").read_text() == "an earlier run"
    assert (tmp_path / "fig5_roll.png").read_text() == "an earlier figure"


def test_validate_prints_the_study_table(tmp_path):
    (tmp_path / "fig5_roll.png").write_text("an earlier figure")  # replaced: --overwrite
    out = csi("validate", "--duration", "70", "--out", tmp_path, "--quiet", "--overwrite")
    assert out.returncode == 0, out.stderr
    rows = {line[:42].strip(): line.split() for line in out.stdout.splitlines() if line.startswith("  ")}
    assert rows["antenna excursion per scan"][-1] == "1.00"  # 1.32 deg over the 28 + 2 displacements
    assert rows["forward displacements per scan"][-2:] == ["28", "1.00"]
    assert rows["return displacements per scan"][-2:] == ["2", "1.00"]
    assert "sad-start (" in out.stdout and "roll-rate rise after the drive starts" in out.stdout
    assert "pitch peak while tracking (0.3-3 Hz): HALOE never tracked" in out.stdout  # it tracks from 95.5 s
    # the study's figures, redrawn
    for fig in (
        "fig4_mls_antenna",
        "fig5_roll",
        "fig6_roll_jitter",
        "fig7_haloe_elevation",
        "fig8_pitch_spectrum",
        "fig10_sad_start",
        "fig11_sad_steady",
    ):
        assert (tmp_path / f"{fig}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig
