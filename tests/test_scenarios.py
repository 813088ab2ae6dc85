"""Every named UARS scenario runs, and its stable signals are there with their units."""

from __future__ import annotations

import numpy as np
import pytest

from modelgen.embedded import default_model
from sim.results import read_result
from sim.scenario import load_scenarios
from sim.session import run_scenario

SCENARIOS = load_scenarios(default_model().with_name("uars.scenarios.toml"))
STABLE = {"bus.attitude.roll": "rad", "bus.attitude.pitch": "rad", "bus.attitude.yaw": "rad",
          "bus.rate.roll": "rad/s", "bus.rate.pitch": "rad/s", "bus.rate.yaw": "rad/s", "mls.antenna.angle": "rad",
          "haloe.elevation": "rad", "haloe.azimuth": "rad", "sad.angle": "rad", "mls.los": "1", "haloe.los": "1"}


def test_the_scenarios_of_the_study_are_all_there():
    assert set(SCENARIOS) == {"mls-scan", "haloe-sunrise", "sad-start", "sad-steady", "all-payloads", "orbit-adjust"}


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_scenario_runs_and_logs_its_signals(uars_plant, tmp_path, name):
    sc = SCENARIOS[name].with_overrides(["duration=3"])
    run_scenario(uars_plant, sc, tmp_path / f"{name}.h5", progress=False, log=lambda *_: None)
    result = read_result(tmp_path / f"{name}.h5")
    assert {label: result.units[label] for label in STABLE} == STABLE
    assert result.metadata["scenario"] == name and result.metadata["status"] == "completed"
    assert all(np.isfinite(result.signals[label]).all() for label in STABLE)


def test_switches_do_what_they_say(uars_plant, tmp_path):
    """mls-scan has the array drive and HALOE off; sad-steady has the MLS scan stopped."""
    def run(name, duration):
        sc = SCENARIOS[name].with_overrides([f"duration={duration}"])
        run_scenario(uars_plant, sc, tmp_path / f"{name}.h5", progress=False, log=lambda *_: None)
        return read_result(tmp_path / f"{name}.h5")

    mls = run("mls-scan", 12)
    # switched off, the drives hold: their load sides only shake with the structure (1e-7 rad),
    # where running they would turn by 1.3e-2 rad (array) and 7e-3 rad (HALOE) in 12 s
    assert np.ptp(mls.signals["sad.angle"]) < 1e-6 and np.ptp(mls.signals["haloe.elevation"]) < 1e-6
    assert np.ptp(mls.signals["mls.antenna.angle"]) > 1e-4
    sad = run("sad-steady", 12)
    assert np.ptp(sad.signals["mls.antenna.angle"]) == 0.0
    # one output revolution per orbit: 200 x 1.0863e-3 rad/s at the motor in 1.8 deg pulses
    assert sad.signals["sad.angle"][-1] == pytest.approx(1.0863e-3 * sad.time[-1], rel=0.05)
