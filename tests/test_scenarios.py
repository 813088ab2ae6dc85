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


def test_line_of_sight_in_the_reference_frame_holds_while_the_inertial_one_turns(uars_plant, tmp_path):
    """Earth-pointing: the inertial line of sight turns about the orbit normal h at the mean motion n
    (angle n t |h x l|), the one in the reference frame only by the attitude error."""
    sc = SCENARIOS["mls-scan"].with_overrides(["duration=30"])
    run_scenario(uars_plant, sc, tmp_path / "r.h5", progress=False, log=lambda *_: None)
    res = read_result(tmp_path / "r.h5")
    for inst in ("haloe", "sspp"):  # along the velocity and the zenith; their gimbals hold in mls-scan
        los, ref = res.signals[f"{inst}.los"], res.signals[f"{inst}.los_reference"]
        assert res.units[f"{inst}.los_reference"] == "1"
        np.testing.assert_allclose(np.linalg.norm(ref, axis=1), 1.0, atol=1e-12)
        r = res.signals["orbit.position"]
        h = np.cross(r[0], r[-1])
        h /= np.linalg.norm(h)
        n = np.sqrt(3.986004418e14 / (6378137.0 + 585e3) ** 3)  # rad/s, 585 km circular (Kepler)
        turned = np.arccos(np.clip(los[-1] @ los[0], -1, 1))
        # 1 %: the attitude drift (2e-4 rad in 30 s) against n t |h x l| ~ 3e-2 rad
        assert turned == pytest.approx(n * res.time[-1] * np.linalg.norm(np.cross(h, los[0])), rel=1e-2)
        # a small rotation θ of the bus turns a line of sight by at most |θ| (+ the structure's 1e-7 rad)
        theta = np.max(np.linalg.norm(res.signals["bus.attitude"] - res.signals["bus.attitude"][0], axis=1))
        assert np.max(np.arccos(np.clip(ref @ ref[0], -1, 1))) <= 1.01 * theta + 1e-6 < 1e-2 * turned
