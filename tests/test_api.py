"""The Python API (``import csisynth as cs``): the example script, the one --set grammar, the errors."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from models import UARS_INERTIA_ABOUT_COM

import csisynth as cs
from csisynth.analysis.linear import OperatingPoint, linearize
from csisynth.batch.table import read_table
from csisynth.modelgen.contract.errors import (
    CompilerNotFound,
    ModelError,
    OutputExists,
    RunFailure,
    ToolchainError,
    UsageError,
    UserError,
)
from csisynth.modelgen.structure.nastran import NastranError
from csisynth.report.compare import ComparisonError
from csisynth.runtime.plant import PlantError
from csisynth.runtime.results import ResultFileError, UnknownSignalError
from csisynth.runtime.run import SimulationError
from csisynth.runtime.scenario import ScenarioError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "uars_study.py"
ARCSEC_PER_RAD = 206264.806


@pytest.fixture(scope="module")
def plant():
    return cs.generate()


def _figures(stdout: str) -> dict[str, float]:
    """The ``name = value unit`` lines of the example."""
    out = {}
    for line in stdout.splitlines():
        name, sep, rest = line.partition(" = ")
        if sep:
            out[name] = float(rest.split()[0])
    return out


def test_the_example_study_runs_and_its_figures_are_those_of_direct_calls(plant):
    done = subprocess.run([sys.executable, EXAMPLE], capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert done.returncode == 0, done.stderr
    fig = _figures(done.stdout)
    assert len(fig) == 8 and all(math.isfinite(v) for v in fig.values()), done.stdout
    # 20 s in whole 0.128-s ticks (157), the scenario's samples per tick and the final state
    m = cs.scenario("mls-scan").integrator.log_substeps
    assert fig["samples"] == 157 * m + 1 and fig["final_time"] == pytest.approx(157 * 0.128, rel=1e-9)
    # far below the first flexible mode the observatory is a free rigid body: |roll/torque_x| =
    # (J^-1)_xx / ω² with the data sheet's inertia; the flexible correction is below 1e-3 at 0.01 Hz
    omega = 2 * np.pi * 0.01
    rigid = np.linalg.inv(np.array(UARS_INERTIA_ABOUT_COM))[0, 0] / omega**2
    assert fig["bode_magnitude_at_0.01Hz"] == pytest.approx(rigid, rel=5e-3)
    assert 0.3 < fig["bode_peak_frequency"] < 0.4  # the first coupled flexible mode, 0.34 Hz
    # the same figures from direct calls (deterministic runs: equal to the printed digits)
    run = cs.simulate(plant, "mls-scan", duration=20.0)
    rpe = cs.jitter(run, "bus.attitude[0]", window=2.0)["bus.attitude[0]"].rpe_rms * ARCSEC_PER_RAD
    assert fig["roll_rpe_rms"] == pytest.approx(rpe, rel=1e-6)
    sens = cs.sensitivity(
        plant,
        input="mls_disturbance.torque[0]",
        output="haloe.los_angle[0]",
        parameters=["im.damping[0]", "im.frequency[0]"],
    )
    assert fig["haloe_rpe_rms"] == pytest.approx(sens.value * ARCSEC_PER_RAD, rel=1e-6)
    for label, elasticity, _ in sens.ranked():
        assert fig[f"elasticity[{label}]"] == pytest.approx(elasticity, rel=1e-5)


def test_the_readme_shows_the_example_script():
    """The README's Python API section is the example script (kept in sync)."""
    readme = (ROOT / "README.md").read_text()
    body = EXAMPLE.read_text().split('"""', 2)[2].strip()
    assert body in readme


def test_import_is_lazy_and_the_names_are_the_api():
    code = "import sys, csisynth; assert 'csisynth.api' not in sys.modules and 'casadi' not in sys.modules"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode == 0
    # a run needs no python-control (nor its SciPy signal and matplotlib): csi simulate starts faster
    code = "import sys, csisynth as cs; cs.simulate; assert 'control' not in sys.modules, 'control'"
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=60).returncode == 0
    for name in cs.__all__:
        assert callable(getattr(cs, name)), name
        assert getattr(cs, name).__doc__, name
    with pytest.raises(AttributeError):
        cs.no_such_function  # noqa: B018


def test_simulate_writes_the_trajectory_it_returns(plant, tmp_path):
    run = cs.simulate(plant, "mls-scan", duration=2.0, out=tmp_path / "r.h5", log_substeps=2)
    result = cs.read_result(tmp_path / "r.h5")
    np.testing.assert_array_equal(result.time, run.time)
    np.testing.assert_array_equal(result.signal("bus.rate"), run.signal("bus.rate"))
    assert result.metadata["settings"]["integrator"]["log_substeps"] == 2
    with pytest.raises(OutputExists, match="already exists"):
        cs.simulate(plant, "mls-scan", duration=2.0, out=tmp_path / "r.h5")


def test_overrides_as_strings_and_as_a_mapping_are_one_grammar(plant):
    text = cs.scenario("mls-scan", overrides=["bus.mass=2100", "initial.bus.rate[0]=1e-4", "integrator.method=rk4"])
    mapping = cs.scenario(
        "mls-scan", overrides={"bus.mass": 2100, "initial.bus.rate[0]": 1e-4, "integrator.method": "rk4"}
    )
    assert text == mapping
    assert text.parameters["bus.mass"] == 2100 and text.integrator.method == "rk4"
    # the same keys set the operating point of a linear analysis
    op = cs.operating_point(plant, {"bus.mass": 2100, "initial.bus.rate[0]": 1e-4, "inputs.bus.torque[2]": 0.5})
    assert op.p[plant.parameters.scalar_index("bus.mass")] == 2100
    assert op.x[plant.states.scalar_index("bus.rate[0]")] == 1e-4
    assert op.u[plant.inputs.scalar_index("bus.torque[2]")] == 0.5
    ref = OperatingPoint.nominal(plant, parameters={"bus.mass": 2100.0})
    sys_api = cs.linearize(plant, "bus.torque[0]", "bus.attitude[0]", overrides=["bus.mass=2100"])
    sys_ref = linearize(plant, ref, ["bus.torque[0]"], ["bus.attitude[0]"])
    np.testing.assert_array_equal(sys_api.A, sys_ref.A)
    assert sys_api.input_labels == ["bus/torque[0]"] and sys_api.output_labels == ["bus/attitude[0]"]
    assert sys_api.state_labels == [s.replace(".", "/") for s in plant.states.scalar_labels()]


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["duration=5"], "--set duration: bode cannot use it"),
        (["integrator.method=rk4"], "--set integrator.method: bode cannot use it"),
        (["bus.mas=2000"], "--set bus.mas: unknown parameter 'bus.mas'; did you mean bus.mass"),
        (["bus.rate[0]=1e-4"], "(a state: set initial.bus.rate[0])"),
        (["initial.bus.rat=1"], "--set initial.bus.rat: unknown state 'bus.rat'"),
        (["bus.mass=heavy"], "--set bus.mass: expected a number or a list of numbers"),
    ],
)
def test_linear_analyses_refuse_what_they_cannot_use_in_one_line(plant, overrides, message):
    with pytest.raises(UserError) as info:
        cs.frequency_response(plant, "bus.torque[0]", "bus.attitude[0]", n=10, overrides=overrides)
    assert message in str(info.value) and "\n" not in str(info.value)


def test_the_api_checks_before_it_runs(plant, tmp_path):
    with pytest.raises(UsageError, match="--at-result needs --time"):
        cs.linearize(plant, result=tmp_path / "r.h5")
    with pytest.raises(UsageError, match="0 < --fmin < --fmax"):
        cs.frequency_response(plant, "bus.torque[0]", "bus.attitude[0]", fmin=2.0, fmax=1.0)
    with pytest.raises(UsageError, match="time-domain peak"):
        cs.sensitivity(plant, input="bus.torque[0]", output="bus.attitude[0]", metric="peak_to_peak")
    with pytest.raises(UsageError, match="LOWER < UPPER"):
        cs.tune(plant, "mls-scan", "bus.attitude[0]", {"acs.gain[9]": (2.0, 1.0)}, duration=1.0)
    with pytest.raises(UsageError, match="nothing to record"):
        cs.montecarlo(plant, "mls-scan", ["bus.mass=normal:2%"], out=tmp_path / "mc", runs=2)


def test_montecarlo_through_the_api(plant, tmp_path):
    table = cs.montecarlo(
        plant, "mls-scan", ["bus.mass=normal:2%"], ["bus.rate[0]:rms"], tmp_path / "mc", runs=2, duration=1.0
    )
    assert table.completed.all() and table.varied == ["bus.mass"]
    assert read_table(tmp_path / "mc" / "montecarlo.h5").columns["bus.rate[0]:rms"].tolist() == pytest.approx(
        table.columns["bus.rate[0]:rms"].tolist()
    )


def test_one_error_hierarchy():
    user = (
        PlantError,
        ScenarioError,
        ResultFileError,
        UnknownSignalError,
        ComparisonError,
        ModelError,
        NastranError,
        UsageError,
        OutputExists,
        CompilerNotFound,
    )
    for cls in user:
        assert issubclass(cls, UserError) and issubclass(cls, ValueError), cls
    for cls in (SimulationError, ToolchainError):
        assert issubclass(cls, RunFailure) and not issubclass(cls, UserError), cls
    assert issubclass(OutputExists, FileExistsError) and issubclass(UnknownSignalError, KeyError)
