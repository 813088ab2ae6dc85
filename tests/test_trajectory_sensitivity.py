"""Time-domain sensitivities (forward sensitivities through the tick loop), metric gradients, tuning."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

import models
import numpy as np
import pytest
from test_linear import BLOCKS
from test_sampling import J_ROLL, _rigid_bus

from csisynth.analysis import jitter, tune
from csisynth.analysis import trajectory_sensitivity as sens
from csisynth.cli.main import main
from csisynth.modelgen.description.spec import Block
from csisynth.runtime.run import IntegratorSettings, Stepper

ROOT = Path(__file__).resolve().parents[1]
# CVODES at reltol 1e-12: with finite-difference steps of 1e-5 relative, integration noise adds
# ~1e-12 / 1e-5 = 1e-7 relative to a central difference, and its truncation error (1e-5)^2 x the
# signal's third derivative scale is below that too: a 1e-6 comparison has a margin of 10.
# RK4 (fixed steps) is differentiated exactly as a discrete map: only the truncation error remains.
SETTINGS = IntegratorSettings(reltol=1e-12, abstol=1e-14)
METHODS = {"adams": SETTINGS, "rk4": IntegratorSettings(method="rk4")}
SIGNAL = "antenna_los.los_angle[0]"
PARAMS = ["boom.damping[0]", "boom.frequency[1]", "acs.gain[0]", "damper.gain", "bus.inertia_xx"]


@pytest.fixture(scope="module", params=list(METHODS))
def case(compile_plant, request):
    """Spinning, deformed observatory under two sampled loops and a gimbal torque; its forward
    sensitivities with CVODES (graphs) and RK4 (generated C)."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=BLOCKS))
    x0 = plant.states.vector({"bus.rate": [0.01, -0.02, 0.015], "boom.eta": [0.01, 0.0, 0.0]})
    u = plant.inputs.vector({"gimbal.axis1.torque": 0.2})
    stepper = Stepper(plant, METHODS[request.param], differentiable=True)
    run = sens.signal_sensitivity(plant, SIGNAL, PARAMS, 6.0, x0=x0, u=u, stepper=stepper)

    def perturbed(label, h):
        p = plant.parameters.nominal()
        p[plant.parameters.scalar_index(label)] += h
        return sens.signal_sensitivity(plant, SIGNAL, [], 6.0, x0=x0, u=u, p=p, stepper=stepper).y

    return plant, run, perturbed


def _step(plant, label):
    return 1e-5 * abs(plant.parameters.nominal()[plant.parameters.scalar_index(label)])


def test_signal_sensitivities_equal_central_differences(case):
    plant, run, perturbed = case
    assert run.dy.shape == (run.time.size, len(PARAMS)) and np.all(np.isfinite(run.dy))
    for j, label in enumerate(PARAMS):
        h = _step(plant, label)
        fd = (perturbed(label, h) - perturbed(label, -h)) / (2 * h)
        assert np.max(np.abs(fd)) > 0, label  # the parameter does act on the signal
        # relative to the largest sensitivity of the record (entries near zero have no relative error)
        np.testing.assert_allclose(run.dy[:, j], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)), err_msg=label)


def test_substeps_chunks_and_final_sample(compile_plant):
    """Several output substeps per tick and several chunks: the same samples as a simulation (time and
    signal, to round-off: graphs against generated C), derivatives still equal to central differences."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=BLOCKS))
    settings = IntegratorSettings(method="rk4", log_substeps=3, chunk_ticks=7)
    x0 = plant.states.vector({"bus.rate": [0.01, -0.02, 0.015], "boom.eta": [0.01, 0.0, 0.0]})
    stepper = Stepper(plant, settings, differentiable=True)
    run = sens.signal_sensitivity(plant, SIGNAL, ["boom.damping[0]"], 2.0, x0=x0, stepper=stepper)
    traj = Stepper(plant, settings).run(2.0, x0=x0)
    np.testing.assert_array_equal(run.time, traj.time)
    np.testing.assert_array_equal(run.time, sens.sample_times(plant, settings, 2.0))
    row = sens.signal_row(
        plant, SIGNAL, x0, plant.discrete.nominal(), plant.inputs.nominal(), plant.parameters.nominal()
    )
    np.testing.assert_allclose(run.y, traj.y @ row, rtol=0, atol=1e-13)
    h = _step(plant, "boom.damping[0]")
    p = plant.parameters.nominal()
    i = plant.parameters.scalar_index("boom.damping[0]")
    ys = []
    for sign in (1, -1):
        q = p.copy()
        q[i] += sign * h
        ys.append(sens.signal_sensitivity(plant, SIGNAL, [], 2.0, x0=x0, p=q, stepper=stepper).y)
    fd = (ys[0] - ys[1]) / (2 * h)
    np.testing.assert_allclose(run.dy[:, 0], fd, rtol=0, atol=1e-6 * np.max(np.abs(fd)))


@pytest.mark.parametrize("metric", sens.METRICS)
def test_metric_gradients_equal_central_differences(case, metric):
    plant, run, perturbed = case
    window, ts = 8 * plant.base_tick, 4 * plant.base_tick  # whole numbers of samples: no resampling
    value, grad = sens.metric_gradient(run.time, run.y, run.dy, metric, window, ts)
    assert value == getattr(jitter.report(run.time, run.y, window, ts), metric)
    for j, label in enumerate(PARAMS[:3]):
        h = _step(plant, label)
        up, down = (getattr(jitter.report(run.time, perturbed(label, s), window, ts), metric) for s in (h, -h))
        fd = (up - down) / (2 * h)
        assert grad[j] == pytest.approx(fd, rel=1e-6, abs=1e-11 * abs(value) / h), (metric, label)


def test_tuning_finds_the_deadbeat_rate_gain(compile_plant):
    """Rate damping sampled at h on a rigid axis: rate_{k+1} = (1 + K h / J) rate_k, so the APE of the
    sampled rate is least at the deadbeat gain K = -J/h (all later samples zero)."""
    damper = Block("damper", "gain", 0.128, ("bus.rate[0]",), ("bus.torque[0]",), {"gain": -1000.0})
    plant = compile_plant(_rigid_bus([damper]))
    h = plant.base_tick
    x0 = plant.states.vector({"bus.rate": [0.01, 0.0, 0.0]})
    res = tune.tune(
        plant,
        [tune.Bound("damper.gain", -3 * J_ROLL / h, 0.0)],
        "bus.rate[0]",
        "ape_rms",
        5.0,
        window=16 * h,
        x0=x0,
        settings=SETTINGS,
    )
    assert res.converged, res.message
    # the objective is quadratic in (1 + K h / J) about its minimum: L-BFGS-B at gtol 1e-8 lands within ~1e-6
    assert res.tuned[0] == pytest.approx(-J_ROLL / h, rel=1e-5)
    assert res.objective_tuned < 0.75 * res.objective_initial


MODEL = """
[spacecraft]
name = "damped_axis"
base_tick = 0.128
[bus]
mass = 1000.0
center_of_mass = [0.0, 0.0, 0.0]
inertia = [[400.0, 0, 0], [0, 500.0, 0], [0, 0, 600.0]]
[[block]]
name = "damper"
kind = "gain"
period = 0.128
inputs = ["bus.rate[0]"]
drives = ["bus.torque[0]"]
gain = -1000.0
"""

SCENARIOS = """
[[scenario]]
name = "kick"
duration = 5.12
[scenario.initial]
"bus.rate" = [0.01, 0.0, 0.0]
[scenario.integrator]
reltol = 1e-12
abstol = 1e-14
"""


def _csi(*args):
    return subprocess.run(
        [sys.executable, "-m", "csisynth.cli", *map(str, args)], capture_output=True, text=True, cwd=ROOT, timeout=600
    )


def test_tune_and_time_domain_sensitivity_commands(tmp_path, capsys):
    """`csi tune` as a process; `csi sensitivity` and the user errors in this process (the same main,
    without a Python start and imports of 2 to 5 s for each of seven commands)."""
    model = tmp_path / "axis.toml"
    model.write_text(textwrap.dedent(MODEL))
    (tmp_path / "axis.scenarios.toml").write_text(textwrap.dedent(SCENARIOS))
    common = ("--model", model, "--generated", tmp_path / "gen", "--quiet")
    out = _csi(
        "tune",
        "kick",
        "--signal",
        "bus.rate[0]",
        "--metric",
        "ape",
        "--window",
        "2.048",
        "--tune",
        "damper.gain=-9000:0",
        *common,
    )
    assert out.returncode == 0, out.stderr
    tuned = float(out.stdout.split("--set damper.gain=")[1].split()[0])
    assert tuned == pytest.approx(-400.0 / 0.128, rel=1e-5)  # the deadbeat gain, as above
    sensitivity = ["sensitivity", "--scenario", "kick", "--signal", "bus.rate[0]", "--metric", "peak_to_peak"]
    assert main([*sensitivity, "--parameter", "damper.gain", "--parameter", "bus.inertia_xx", *map(str, common)]) == 0
    out = capsys.readouterr()
    assert "damper.gain" in out.out and "bus.inertia_xx" in out.out, out.err
    for args, message in [
        (("tune", "kick", "--signal", "bus.rate[0]", "--tune", "damper.gain=0:-5"), "LOWER < UPPER"),
        (("tune", "kick", "--signal", "bus.rat[0]", "--tune", "damper.gain=-9000:0"), "unknown output 'bus.rat'"),
        (("tune", "kick", "--signal", "bus.rate[0]", "--tune", "damper.gain=-9:0"), "outside its bounds"),
        (("sensitivity", "--scenario", "kick", "--signal", "bus.rate[0]"), "--parameter"),
        (
            (
                "sensitivity",
                "--scenario",
                "kick",
                "--signal",
                "bus.rate[0]",
                "--parameter",
                "damper.gain",
                "--window",
                "9",
            ),
            "longer than the record",
        ),
        (
            (
                "tune",
                "kick",
                "--signal",
                "bus.rate[0]",
                "--tune",
                "damper.gain=-9000:0",
                "--tune",
                "damper.gain=-9000:0",
            ),
            "given twice",
        ),
    ]:
        assert main([*args, *map(str, common)]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1, err
