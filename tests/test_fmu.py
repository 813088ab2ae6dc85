"""FMI 2.0 export (csi fmu): the FMUs validate, and FMPy runs them to csisynth's own results.

Co-simulation: the FMU's RK4 tick loop against csisynth's (`Stepper` with integrator rk4, the
same steps per tick, CasADi's integrator over the same generated C), 100 s of mls-scan; the
two evaluate the same formula in another order of operations, so they differ by round-off
(measured over the 100 s: 3e-16 rad on attitude and line of sight, 2e-18 rad/s on rates): 1e-9 rad
is the issue's bound. Model exchange: FMPy's CVode over the FMU against CVODES over the plant's own
ode, both at tolerances far below 1e-7 (measured 1.7e-8 on the states over 10 s).
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import zipfile
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from conftest import GENERATED
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import FMU2Model, FMU2Slave
from fmpy.util import compile_dll
from fmpy.validation import validate_fmu
from models import observatory

from csisynth.api.fmu import StaleModelError, export_fmu
from csisynth.cli.main import main
from csisynth.modelgen.compiler.codegen import OBJECT_CACHE
from csisynth.modelgen.contract.manifest import Manifest
from csisynth.modelgen.embedded import default_model
from csisynth.modelgen.fmu.variables import MAX_DESCRIPTION, FmiNameError, check_name, layout
from csisynth.modelgen.fmu.writer import write_fmu
from csisynth.runtime.results import read_result
from csisynth.runtime.run import IntegratorSettings, Stepper
from csisynth.runtime.scenario import named_scenario

ATTITUDE_TOL = 1e-9  # rad, rad/s: the bound; the two RK4 loops differ by round-off only
ME_TOL = 1e-7  # both integrators run at 1e-11 relative tolerance


@pytest.fixture(scope="module")
def cs_fmu(uars_plant, tmp_path_factory):
    return export_fmu(kind="cs", out=tmp_path_factory.mktemp("fmu") / "uars_cs.fmu", generated=GENERATED)


@pytest.fixture(scope="module")
def me_fmu(uars_plant, tmp_path_factory):
    return export_fmu(kind="me", out=tmp_path_factory.mktemp("fmu") / "uars_me.fmu", generated=GENERATED)


def _scenario_start(plant, name: str, duration: float):
    """The scenario's vectors and the FMU start values that differ from the model's."""
    sc = named_scenario(default_model(), name, duration=duration)
    x0, u, p = sc.checked_vectors(plant)
    nominal = plant.parameters.nominal()
    start = {label: float(p[i]) for i, label in enumerate(plant.parameters.scalar_labels()) if p[i] != nominal[i]}
    return sc, x0, u, p, start


def _python_rk4(plant, sc, x0, u, p, rk_steps: int):
    settings = dataclasses.replace(sc.integrator, method="rk4", rk_steps_per_tick=rk_steps, log_substeps=1)
    return Stepper(plant, settings).run(sc.duration, x0=x0, u=u, p=p)


def _columns(result, plant, signal: str) -> np.ndarray:
    names = plant.outputs.scalar_labels()[plant.outputs.index(signal)]
    return np.column_stack([result[n] for n in names])


def test_both_kinds_validate(cs_fmu, me_fmu):
    assert validate_fmu(str(cs_fmu.path)) == []
    assert validate_fmu(str(me_fmu.path)) == []
    md = read_model_description(str(cs_fmu.path))
    assert md.coSimulation.canGetAndSetFMUstate and md.modelExchange is None
    names = {v.name: v for v in md.modelVariables}
    assert names["bus.mass"].causality == "parameter" and names["bus.mass"].variability == "tunable"
    assert names["bus.torque[0]"].causality == "input" and names["bus.torque[0]"].unit == "N m"
    assert names["bus.attitude[0]"].causality == "output" and names["bus.attitude[0]"].unit == "rad"
    with zipfile.ZipFile(cs_fmu.path) as zf:
        files = set(zf.namelist())
    assert {
        "sources/buildDescription.xml",
        "sources/fmu.c",
        "sources/model_data.c",
        "binaries/linux64/uars_cs.so",
    } <= files


def test_model_structure_from_sparsity(cs_fmu, uars_plant):
    """Outputs list exactly their direct feedthrough: the angular momentum reads the wheel speeds (states
    only), and every listed dependency is an input whose column of d y / d u is structurally non-zero."""
    md = read_model_description(str(cs_fmu.path))
    f = uars_plant.output_graph
    pattern = np.array(f.jac_sparsity(0, 3), dtype=float) != 0
    inputs = uars_plant.inputs.scalar_labels()
    outputs = uars_plant.outputs.scalar_labels()
    for unknown in md.outputs:
        row = pattern[outputs.index(unknown.variable.name)]
        assert sorted(v.name for v in unknown.dependencies) == sorted(inputs[j] for j in np.flatnonzero(row))
    assert 0 < pattern.sum() < pattern.size  # a real pattern: some feedthrough, not all
    # at a communication point the block outputs are those after the update due there: the attitude
    # controller's output depends on its gains through the update, and the update on the state
    initial = {u.variable.name: {v.name for v in u.dependencies} for u in md.initialUnknowns}
    assert {"acs.gain[0]", "acs.gain[9]"} <= initial["acs.output[0]"]
    assert "acs.gain[0]" not in initial["bus.rate[0]"]


@pytest.fixture(scope="module")
def mls_scan_fmu(uars_plant, tmp_path_factory):
    """`csi fmu --scenario mls-scan --set duration=100`: the scenario's start values, stop time and steps."""
    fmu = tmp_path_factory.mktemp("fmu") / "mls.fmu"
    args = ["fmu", "--generated", str(GENERATED), "--scenario", "mls-scan", "--set", "duration=100", "--out", str(fmu)]
    assert main(args) == 0
    return fmu


def test_cs_equals_csi_simulate_on_every_output_over_100s_of_mls_scan(mls_scan_fmu, uars_plant, tmp_path, capsys):
    """The FMU of the scenario (`csi fmu --scenario mls-scan`), run by FMPy with its defaults, against
    `csi simulate mls-scan --set integrator.method=rk4` (the scenario's 4 output substeps per tick:
    the same RK4 steps per tick), every output at every communication point: the rows of whole ticks,
    the last one included. The two loops evaluate the same generated C in another order of operations
    (CasADi's integrator, ours), so they differ by round-off, grown over 782 ticks: measured at most
    1.7e-14 of the signal's scale (the attitude controller's output, a gain matrix times the attitude
    and rates), 2e-16 on the lines of sight. Bound: 1e-9 rad on angles (the issue's), and for every
    signal 1e-9 of its largest value (1e-9 in its SI unit for signals below 1): four orders of
    magnitude above the round-off, and below what other steps or a lag give (measured: RK4 with 33
    instead of 36 steps per tick, the count without the substeps, moves the attitude by 2.2e-9 rad
    and acs.output by 7e-6; the outputs one tick behind move acs.output by up to 0.054)."""
    plant, fmu = uars_plant, mls_scan_fmu
    h5 = tmp_path / "mls.h5"
    args = ["simulate", "mls-scan", "--generated", str(GENERATED), "--duration", "100", "--out", str(h5)]
    assert main([*args, "--set", "integrator.method=rk4", "--quiet"]) == 0
    capsys.readouterr()
    ref = read_result(h5)
    ticks = np.isclose(ref.time / plant.base_tick, np.round(ref.time / plant.base_tick), rtol=0, atol=1e-9)
    assert ticks.sum() == 783 and ticks[-1]  # ticks 0 .. 782 (100 s in whole ticks), the last row among them
    result = simulate_fmu(str(fmu), output_interval=plant.base_tick, output=plant.outputs.scalar_labels())
    np.testing.assert_allclose(result["time"], ref.time[ticks], rtol=0, atol=1e-9)
    moving = 0
    for e in plant.outputs.entries:
        want = np.atleast_2d(ref.signals[e.label].T).T[ticks]
        got = np.column_stack([result[n] for n in e.scalar_labels()])
        scale = max(np.abs(want).max(), 1.0)
        err = np.abs(got - want).max()
        assert err <= ATTITUDE_TOL * scale, (e.label, err, scale)
        moving += np.ptp(want, axis=0).max() > 1e3 * ATTITUDE_TOL * scale
    assert moving >= 10  # many signals move well above the bound: the comparison can fail
    # among them the attitude controller's held output (a discrete state, after the update at each point)
    acs = np.atleast_2d(ref.signals["acs.output"].T).T[ticks]
    assert np.ptp(acs, axis=0).max() > 1e3 * ATTITUDE_TOL * max(np.abs(acs).max(), 1.0)


def test_every_variable_is_described_with_its_unit(cs_fmu, me_fmu, uars_plant):
    """Every variable of both kinds carries the description of the equation or block that makes it;
    every state, plant input, output of the mechanics and parameter of the mechanics has its SI unit,
    and a block's output (and its held value, its limits and mode outputs) the unit of what it drives."""
    manifest = uars_plant.manifest
    blocks = {b.name for b in manifest.blocks}
    for fmu in (cs_fmu, me_fmu):
        md = read_model_description(str(fmu.path))
        variables = {v.name: v for v in md.modelVariables}
        assert all(v.description and len(v.description) <= 120 for v in variables.values())  # a line each
        for v in variables.values():
            label = v.name.removeprefix("der(").removeprefix("x.").removeprefix("zd.")
            owner = label.split(".")[0]
            if owner not in blocks or v.causality == "input" and not v.name.startswith("zd."):
                assert v.unit, v.name  # the mechanics (and the plant inputs): SI units throughout
        assert (variables["bus.mass"].unit, variables["bus.mass"].description) == ("kg", "bus: mass")
        assert (
            variables["im.frequency[2]"].unit == "Hz"
            and "frequency of mode 3" in variables["im.frequency[2]"].description
        )
        assert "line of sight" in variables["mls.los[0]"].description
        assert "attitude" in variables["bus.attitude[0]"].description
        assert variables["acs.output[0]"].unit == "N m"  # it drives the wheels' torques
        assert "rw_roll.torque" in variables["acs.output[0]"].description
        assert "gain" in variables["acs.gain[9]"].description
        assert variables["sspp_drive.lower"].unit  # a saturation's limits: in the unit of what it drives
    me = {v.name: v for v in read_model_description(str(me_fmu.path)).modelVariables}
    assert me["zd.acs.output[0]"].unit == "N m" and "held output" in me["zd.acs.output[0]"].description
    assert me["der(x.bus.rate[0])"].unit == "rad/s^2" and "x.bus.rate[0]" in me["der(x.bus.rate[0])"].description


def _beside_the_object_cache(plant, folder: Path) -> Path:
    """A copy of the plant's system folder in ``folder``, beside a link to the object cache it was
    compiled into: an FMU's generated units come from the cache beside the system's folder (the same
    C text and flags), not from an empty one that compiles them again."""
    (folder / OBJECT_CACHE).symlink_to(GENERATED / OBJECT_CACHE)
    return Path(shutil.copytree(plant.directory, folder / plant.name))


def test_descriptions_reach_the_xml_escaped_and_checked(compile_plant, tmp_path):
    """A description with XML's special characters reaches modelDescription.xml escaped (FMPy reads
    it back as written); one with a control character, or too long, is refused in one line. On the
    small observatory: FMPy's check of UARS's 723 variable names alone takes 7 to 20 s (an Earley parse
    of each), and the descriptions are written the same way whatever the model."""
    folder = _beside_the_object_cache(compile_plant(observatory()), tmp_path)
    mf = folder / "manifest.json"
    data = json.loads(mf.read_text())
    entry = next(e for e in data["parameters"] if e["label"] == "bus.mass")
    entry["description"] = 'bus: mass <b>&amp; "quoted"</b> \u00e9'
    mf.write_text(json.dumps(data))
    out = write_fmu(folder, "cs", tmp_path / "x.fmu", rk_steps=1, log=lambda *_: None)
    assert validate_fmu(str(out.path)) == []
    md = read_model_description(str(out.path))
    assert next(v for v in md.modelVariables if v.name == "bus.mass").description == entry["description"]
    for bad in ("bus: mass\x1b[31m", "bus: mass\nsecond line", "x" * (MAX_DESCRIPTION + 1)):
        entry["description"] = bad
        mf.write_text(json.dumps(data))
        with pytest.raises(FmiNameError) as err:
            write_fmu(folder, "cs", tmp_path / "y.fmu", rk_steps=1)
        assert "\n" not in str(err.value)
    assert not (tmp_path / "y.fmu").exists()


class _Slave:
    """An instance of the unzipped co-simulation FMU, in step mode, with named real variables."""

    def __init__(self, unzipped: str, name: str, start: dict[str, float]):
        md = read_model_description(unzipped)
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.fmu = FMU2Slave(
            guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.coSimulation.modelIdentifier, instanceName=name
        )
        self.fmu.instantiate()
        self.fmu.setupExperiment(startTime=0.0)
        self.fmu.enterInitializationMode()
        if start:
            self.set(start)
        self.fmu.exitInitializationMode()
        self.t = 0.0

    def set(self, values: dict[str, float]) -> None:
        self.fmu.setReal([self.vr[k] for k in values], list(values.values()))

    def get(self, names: list[str]) -> np.ndarray:
        return np.array(self.fmu.getReal([self.vr[n] for n in names]))

    def step(self, h: float) -> None:
        self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=h)
        self.t += h


@pytest.fixture(scope="module")
def unzipped_cs(cs_fmu, tmp_path_factory):
    return extract(str(cs_fmu.path), str(tmp_path_factory.mktemp("cs_unzipped")))


def test_two_instances_with_different_parameters(unzipped_cs, cs_fmu, uars_plant):
    """Stepped alternately in one process, each instance gives the csisynth run of its own parameters."""
    plant = uars_plant
    sc, x0, u, p, start = _scenario_start(plant, "mls-scan", 5.0)
    heavy = {**start, "bus.mass": 3000.0}
    p_heavy = p.copy()
    p_heavy[plant.parameters.scalar_index("bus.mass")] = 3000.0
    a, b = _Slave(unzipped_cs, "a", start), _Slave(unzipped_cs, "b", heavy)
    n = len(_python_rk4(plant, sc, x0, u, p, cs_fmu.rk_steps).time) - 1
    names = plant.outputs.scalar_labels()[plant.outputs.index("bus.rate")]
    for _ in range(n):
        a.step(plant.base_tick)
        b.step(plant.base_tick)
    for slave, params in ((a, p), (b, p_heavy)):
        ref = _python_rk4(plant, sc, x0, u, params, cs_fmu.rk_steps).y[-1, plant.outputs.index("bus.rate")]
        assert np.max(np.abs(slave.get(names) - ref)) <= ATTITUDE_TOL
    assert np.max(np.abs(a.get(names) - b.get(names))) > 1e2 * ATTITUDE_TOL  # the mass matters (3e-7 rad/s)
    for slave in (a, b):
        slave.fmu.terminate()
        slave.fmu.freeInstance()


def test_fmu_state_rollback_is_bit_for_bit(unzipped_cs, uars_plant):
    plant = uars_plant
    *_, start = _scenario_start(plant, "mls-scan", 5.0)
    s = _Slave(unzipped_cs, "rollback", start)
    names = plant.outputs.scalar_labels()
    for _ in range(10):
        s.step(plant.base_tick)
    state = s.fmu.getFMUstate()
    t_saved = s.t
    first = []
    for _ in range(20):
        s.step(2 * plant.base_tick)
        first.append(s.get(names))
    s.fmu.setFMUstate(state)
    s.t = t_saved
    again = []
    for _ in range(20):
        s.step(2 * plant.base_tick)
        again.append(s.get(names))
    assert np.array_equal(np.array(first), np.array(again))
    serialised = s.fmu.serializeFMUstate(state)
    s.fmu.setFMUstate(s.fmu.deSerializeFMUstate(serialised))
    s.t = t_saved
    s.step(2 * plant.base_tick)
    assert np.array_equal(s.get(names), first[0])
    s.fmu.freeFMUstate(state)
    s.fmu.reset()  # back to the start values: the first tick again
    s.fmu.setupExperiment(startTime=0.0)
    s.fmu.enterInitializationMode()
    s.set(start)
    s.fmu.exitInitializationMode()
    s.t = 0.0
    s.step(plant.base_tick)
    fresh = _Slave(unzipped_cs, "fresh", start)
    fresh.step(plant.base_tick)
    assert np.array_equal(s.get(names), fresh.get(names))


def test_errors_go_through_the_logger(unzipped_cs, uars_plant, capsys):
    """A step of no whole number of ticks, a NaN input and a mass making the mass matrix indefinite
    are refused with fmi2Error and a message, and the instance lives on."""
    plant = uars_plant
    s = _Slave(unzipped_cs, "errors", {})
    with pytest.raises(FMICallException):
        s.step(0.1)
    assert "not a whole number of base ticks" in capsys.readouterr().out
    with pytest.raises(FMICallException):
        s.set({"bus.torque[0]": float("nan")})
    assert "bus.torque[0]: not a finite value" in capsys.readouterr().out
    s.t = 0.0
    s.step(plant.base_tick)  # the refused calls changed nothing
    s.set({"bus.mass": -2005.0})
    with pytest.raises(FMICallException):
        s.step(plant.base_tick)
    assert "mass matrix not positive definite" in capsys.readouterr().out
    bad = FMU2Slave(
        guid=s.fmu.guid, unzipDirectory=unzipped_cs, modelIdentifier=s.fmu.modelIdentifier, instanceName="bad"
    )
    bad.instantiate()
    bad.setupExperiment(startTime=0.0)
    bad.enterInitializationMode()
    bad.setReal([s.vr["bus.mass"]], [-1e5])  # below minus the other bodies' mass
    with pytest.raises(FMICallException):
        bad.exitInitializationMode()
    bad.freeInstance()


def test_me_agrees_with_the_plant(me_fmu, uars_plant):
    """FMPy's CVode over the model-exchange FMU with held inputs (a torque on the bus, a held wheel
    command) against CVODES over the plant's own ode (csisynth.runtime.plant) with the same inputs."""
    plant = uars_plant
    u = plant.inputs.nominal()
    u[plant.inputs.index("bus.torque[0]")] = 1.0
    zd = plant.discrete.nominal()
    zd[plant.discrete.index("acs.output[1]")] = -1e-3
    p, x0 = plant.parameters.nominal(), plant.states.nominal()
    start = {"bus.torque[0]": 1.0, "zd.acs.output[1]": -1e-3}
    T = 10.0
    grid = np.arange(1, 11) * T / 10
    pa = np.concatenate([p, zd, u])
    x = ca.MX.sym("x", plant.states.size)
    t = ca.MX.sym("t")
    dae = {"x": x, "t": t, "ode": plant.ode(t, x, ca.MX(0, 1), pa, ca.MX(0, 1))[0]}
    # Adams with functional iteration, as the runtime's CVODES: no Jacobians of the 110 states (BDF's Newton
    # took ten times as long here) and the same states as BDF's to 6e-11 (measured), far inside ME_TOL
    adams = {"linear_multistep_method": "adams", "nonlinear_solver_iteration": "functional"}
    cvodes = ca.integrator("ref", "cvodes", dae, 0.0, grid, {"reltol": 1e-12, "abstol": 1e-14, **adams})
    X = np.array(cvodes(x0=x0)["xf"]).T
    states = [f"x.{label}" for label in plant.states.scalar_labels()]
    result = simulate_fmu(
        str(me_fmu.path),
        stop_time=T,
        output_interval=0.01,  # FMPy's CVode takes at most 500 steps per output interval
        solver="CVode",
        relative_tolerance=1e-11,
        start_values=start,
        output=states + ["bus.rate[0]"],
    )
    fmu_x = np.column_stack([result[n] for n in states])
    rows = [int(np.argmin(np.abs(result["time"] - tt))) for tt in grid]
    err = np.max(np.abs(fmu_x[rows] - X))
    assert err <= ME_TOL, err
    rate = plant.y(T, X[-1], zd, u, p)[plant.outputs.index("bus.rate[0]")]
    assert abs(result["bus.rate[0]"][rows[-1]] - rate) <= ME_TOL
    assert abs(rate) > 1e3 * ME_TOL  # the held torque turns the bus (2e-4 rad/s): the comparison can fail


def test_me_directional_derivatives_match_the_jacobian(me_fmu, uars_plant, tmp_path):
    """fmi2GetDirectionalDerivative along a state seed: of the derivatives A v (A the plant's state
    Jacobian from the same generated forward derivatives) to round-off, of the outputs the central
    differences of the plant's outputs."""

    plant = uars_plant
    unzipped = extract(str(me_fmu.path), str(tmp_path / "me"))
    md = read_model_description(unzipped)
    vr = {v.name: v.valueReference for v in md.modelVariables}
    fmu = FMU2Model(guid=md.guid, unzipDirectory=unzipped, modelIdentifier=md.modelExchange.modelIdentifier)
    fmu.instantiate()
    fmu.setupExperiment(startTime=0.0)
    fmu.enterInitializationMode()
    fmu.exitInitializationMode()
    x_names = [f"x.{label}" for label in plant.states.scalar_labels()]
    rng = np.random.default_rng(1)
    v = rng.standard_normal(len(x_names))
    d = np.array(fmu.getDirectionalDerivative([vr[f"der({n})"] for n in x_names], [vr[n] for n in x_names], list(v)))
    A = plant.state_jacobian(
        0.0, plant.states.nominal(), plant.discrete.nominal(), plant.inputs.nominal(), plant.parameters.nominal()
    )
    assert np.allclose(d, A @ v, rtol=1e-12, atol=1e-12 * np.abs(A).max())
    # of the outputs (generated forward derivative of outputs): against central differences of the
    # plant's outputs, whose error is O(eps^2) ~ 1e-12 relative and round-off 1e-16 / eps ~ 1e-10
    y_names = plant.outputs.scalar_labels()
    dy = np.array(fmu.getDirectionalDerivative([vr[n] for n in y_names], [vr[n] for n in x_names], list(v)))
    x0, zd, u, p = (t.nominal() for t in (plant.states, plant.discrete, plant.inputs, plant.parameters))
    eps = 1e-6
    fd = (plant.y(0.0, x0 + eps * v, zd, u, p) - plant.y(0.0, x0 - eps * v, zd, u, p)) / (2 * eps)
    assert np.allclose(dy, fd, rtol=1e-6, atol=1e-8 * max(1.0, np.abs(fd).max()))
    assert np.abs(dy).max() > 0
    fmu.terminate()
    fmu.freeInstance()


def test_invalid_fmi_names_are_refused():
    for bad in ("bus mass", 'a"b', "1x", "x<y>", "a..b", "a[", "a]b", "a[-1]"):
        with pytest.raises(FmiNameError):
            check_name(bad, "model.toml")
    for good in ("bus.mass", "acs.gain[9]", "x.bus.rate[0]", "_a.b_2[1,2]"):
        assert check_name(good, "model.toml") == good


def test_a_system_name_fmi_cannot_take_is_one_line(tmp_path):
    folder = tmp_path / "uars"
    shutil.copytree(GENERATED / "uars", folder)
    # the FMU's generated units come from the object cache beside the system's folder: generated/'s (the
    # same C text and flags), not an empty one that would compile all of UARS again (20 s)
    (tmp_path / OBJECT_CACHE).symlink_to(GENERATED / OBJECT_CACHE)
    data = json.loads((folder / "manifest.json").read_text())
    data["system"] = "my craft"
    (folder / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(FmiNameError, match="my craft"):
        write_fmu(folder, "cs", tmp_path / "x.fmu", rk_steps=1)
    assert not (tmp_path / "x.fmu").exists()


def test_cli_refusals_are_one_line_exit_2(tmp_path, capsys):
    """A system name FMI cannot take, an unknown scenario, a bad override: one line, exit 2, no file."""
    generated = tmp_path / "generated"
    shutil.copytree(GENERATED / "uars", generated / "uars")
    out = tmp_path / "u.fmu"
    cases = [
        (["--scenario", "no-such-scenario"], "no-such-scenario"),
        (["--set", "bus.mas=3"], "bus.mas"),
        (["--set", "integrator.method=rk5"], "rk5"),
        (["--set", "integrator.method=bdf"], "rk4"),  # the FMU would not integrate as asked
    ]
    for extra, named in cases:
        assert main(["fmu", "--generated", str(generated), "--out", str(out), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and named in err[0], err
    mf = generated / "uars" / "manifest.json"
    mf.write_text(json.dumps({**json.loads(mf.read_text()), "system": "my craft"}))
    assert main(["fmu", "--generated", str(generated), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "my craft" in err[0]
    assert not out.exists()


def test_layout_prefixes_the_states_and_held_outputs():
    manifest = Manifest.from_json(GENERATED / "uars" / "manifest.json")
    names = [v.name for v in layout(manifest, "me")]
    assert len(names) == len(set(names))
    assert "x.bus.rate[0]" in names and "der(x.bus.rate[0])" in names and "zd.acs.output[0]" in names
    assert "bus.rate[0]" in names  # the output


def test_cli_stale_generated_code_is_exit_2(uars_plant, tmp_path, capsys):
    generated = tmp_path / "generated"
    shutil.copytree(GENERATED / "uars", generated / "uars")
    mf = generated / "uars" / "manifest.json"
    data = json.loads(mf.read_text())
    data["model_hash"] = "0" * 64
    mf.write_text(json.dumps(data))
    assert main(["fmu", "--generated", str(generated), "--out", str(tmp_path / "u.fmu")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "stale" in err[0]
    with pytest.raises(StaleModelError):
        export_fmu(generated=generated, out=tmp_path / "u.fmu")
    assert main(["fmu", "--generated", str(tmp_path / "none"), "--out", str(tmp_path / "u.fmu")]) == 2
    assert not (tmp_path / "u.fmu").exists()


def test_rk_steps_are_csi_simulates_and_stated(cs_fmu, me_fmu, mls_scan_fmu, uars_plant):
    """The co-simulation FMU takes the RK4 steps per tick of csi simulate's tick loop with the same
    settings (`IntegratorSettings.rk_steps_per_base_tick`, the loop's finite elements per tick): with
    the nominal settings, and with mls-scan's 4 output substeps per tick, where they differ; its
    modelDescription states them."""
    plant = uars_plant
    assert cs_fmu.rk_steps == IntegratorSettings(method="rk4").rk_steps_per_base_tick(plant)
    sc = named_scenario(default_model(), "mls-scan")
    steps = dataclasses.replace(sc.integrator, method="rk4").rk_steps_per_base_tick(plant)
    assert steps != cs_fmu.rk_steps  # the substeps change the steps: the check can fail
    description = read_model_description(str(mls_scan_fmu)).description
    assert f"{steps} fixed RK4 steps of {plant.base_tick / steps:.12g} s" in description
    assert "start values: scenario mls-scan with --set overrides" in description
    assert "the importer integrates" in read_model_description(str(me_fmu.path)).description


def test_fmpy_compile_rebuilds_the_binary_from_sources(compile_plant, tmp_path):
    """The sources and buildDescription.xml suffice: FMPy's own gcc build of sources/ (another
    compiler configuration: -O0, no fused multiply-add) steps a small observatory as the shipped binary
    does, to round-off (1e-12 rad/s on rates of 1e-4 rad/s and more)."""
    plant = compile_plant(observatory())
    system = _beside_the_object_cache(plant, tmp_path)
    shipped = write_fmu(system, "cs", tmp_path / "obs.fmu", rk_steps=8, log=lambda *_: None)
    names = plant.outputs.scalar_labels()[plant.outputs.index("bus.rate")]
    rates = []
    for folder, rebuild in (("shipped", False), ("rebuilt", True)):
        unzipped = extract(str(shipped.path), str(tmp_path / folder))
        if rebuild:
            binary = Path(unzipped) / "binaries" / "linux64" / f"{shipped.model_identifier}.so"
            binary.unlink()
            shutil.move(compile_dll(read_model_description(unzipped), f"{unzipped}/sources"), binary)
        s = _Slave(unzipped, folder, {"bus.torque[0]": 0.5})
        for _ in range(20):
            s.step(plant.base_tick)
        rates.append(s.get(names))
        s.fmu.freeInstance()
    assert np.max(np.abs(rates[0])) > 1e-4
    assert np.max(np.abs(rates[0] - rates[1])) <= 1e-12
