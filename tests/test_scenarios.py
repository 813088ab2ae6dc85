"""Every named UARS scenario runs, and its stable signals are there with their units."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model
from csisynth.modelgen.equations.orbit import sun_direction
from csisynth.runtime.results import read_result
from csisynth.runtime.run import Stepper
from csisynth.runtime.scenario import load_scenarios
from csisynth.runtime.session import run_scenario
from csisynth.study.validation import mode_names

SCENARIOS = load_scenarios(default_model().with_name("uars.scenarios.toml"))
STABLE = {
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
    "mls.los": "1",
    "haloe.los": "1",
}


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


ARCMIN = np.pi / 180 / 60


def test_haloe_acquires_scans_and_tracks_the_sun_at_sunrise(uars_plant, uars_result):
    """The sunrise sequence of haloe-sunrise (ACS on): pre-point, acquire at the geometric
    sunrise, scan the solar disk, track 12 arcmin above its centre, stow."""

    res = read_result(uars_result("haloe-sunrise"))
    t, mode = res.time, np.round(res.signals["haloe_control.mode"]).astype(int)
    modes = mode_names(uars_plant.blocks, "haloe_control")
    entered = np.flatnonzero(np.diff(mode)) + 1
    assert [modes[m] for m in mode[entered]] == [
        "rise_prepoint",
        "rise_acquire",
        "rise_scan_up",
        "rise_scan_down",
        "rise_scan_back",
        "rise_track",
        "rise_stow",
    ]
    # acquisition at the first 0.128 s instant after the shadow depth crosses zero (sunrise)
    sunrise = t[np.flatnonzero(res.signals["orbit.shadow"] < 0)[0]]
    assert sunrise <= t[entered[1]] < sunrise + 0.128 + 1e-9
    # the sensors' sun vector is the inertial sun seen along the head's line of sight (two frame paths)
    epoch = spec.load(default_model()).orbit.epoch_jd
    sun_i = np.array([np.ravel(sun_direction(epoch + tk / 86400.0)) for tk in t[::50]])
    np.testing.assert_allclose(
        np.sum(res.signals["haloe.los"][::50] * sun_i, axis=1), res.signals["haloe.sun"][::50, 0], atol=1e-12
    )
    sun = res.signals["haloe.sun"]
    # solar-scan calibration: the boresight crosses the whole disk (radius 16 arcmin)
    scan = np.isin(mode, [modes.index(m) for m in ("rise_scan_up", "rise_scan_down", "rise_scan_back")])
    offset = -sun[scan, 2] / ARCMIN  # sun elevation below (+) / above (-) the boresight
    assert offset.min() < -16 and offset.max() > 16
    # fine tracking, after 5 s of settling: published pointing needs 1 arcmin in elevation and
    # 1.6 arcmin in azimuth about the track point (sun centre 12 arcmin below the boresight)
    track = (mode == modes.index("rise_track")) & (t > t[entered[5]] + 5.0)
    assert np.count_nonzero(track) > 1000
    assert np.max(np.abs(-sun[track, 2] + 12 * ARCMIN)) < 1.0 * ARCMIN
    assert np.max(np.abs(sun[track, 1])) < 1.6 * ARCMIN
    # stow: the azimuth slews toward the park position facing the sunset (2.7353 rad) at the
    # stepper's top rate, 100 pulses/s of 0.9 deg / 200 (5 %: the start from rest, the drive's ring)
    stow = mode == modes.index("rise_stow")
    az, ts = res.signals["haloe.azimuth"][stow], t[stow]
    assert (az[-1] - az[0]) / (ts[-1] - ts[0]) == pytest.approx(100 * np.radians(0.9) / 200, rel=0.05)


def test_sspp_points_at_the_sun_centre_with_the_lag_of_its_loop(uars_plant, tmp_path):
    """all-payloads: the SSPP holds until the sun is 100 km above the limb, slews (1 deg/s at
    most) and then follows the sun with the lag of a type-1 loop, sun rate / gain (2 /s)."""
    run_scenario(uars_plant, SCENARIOS["all-payloads"], tmp_path / "a.h5", progress=False, log=lambda *_: None)
    res = read_result(tmp_path / "a.h5")
    t, mode = res.time, np.round(res.signals["sspp_control.mode"]).astype(int)
    start = t[np.flatnonzero(mode)[0]]
    risen = t[np.flatnonzero(res.signals["orbit.shadow"] < -1e5)[0]]
    assert risen <= start < risen + 0.128 + 1e-9
    # the elevation slew, away from the start and the end: 2.8 rad/s at the motors / 160 (the
    # harmonic drive adds a decaying ring about it, and the median leaves that out)
    off = np.arccos(np.clip(-res.signals["sspp.sun"][:, 2], -1, 1))
    slew = (t > start + 5.0) & (off > np.radians(10.0)) & (mode > 0)
    el_rate = np.abs(np.gradient(res.signals["sspp_gimbal.angle"][:, 1], t))
    assert np.median(el_rate[slew]) == pytest.approx(2.8 / 160, rel=0.02)
    settled = t > 260.0
    error = np.arccos(np.clip(-res.signals["sspp.sun"][settled, 2], -1, 1))  # boresight -z
    sun = res.signals["orbit.sun"]  # bus axes: its rate is the sun's motion the platform follows
    sun_rate = np.linalg.norm(np.diff(sun, axis=0), axis=1) / np.diff(t)
    lag = np.median(sun_rate[settled[1:]]) / 2.0
    # the bus's own attitude motion and the stepper-free drive ripple add a few per cent
    assert error.max() < 1.2 * lag and error.min() > 0.8 * lag


def _haloe_only():
    """UARS reduced to its bus, wheels, attitude control and HALOE (head, gimbal, sensors,
    logic, steppers) on the same orbit: the payload's loop without the structure, fast enough
    for an orbit under CVODES."""

    craft = spec.load(default_model())
    bus = replace(craft.bus, nodes={**craft.bus.nodes, "haloe_base": (6.16, -1.60, -1.20)})  # the IM node's position
    gimbal = replace(next(j for j in craft.joints if j.name == "haloe_gimbal"), parent="bus", parent_node="haloe_base")
    keep = {"acs", "haloe_fine_sensor", "haloe_control", "haloe_azimuth", "haloe_elevation"}
    return replace(
        craft,
        name="haloe_only",
        bus=bus,
        flexible_bodies=(),
        joints=(gimbal,),
        thrusters=(),
        disturbances=(),
        rigid_bodies=tuple(b for b in craft.rigid_bodies if b.name == "haloe_head"),
        instruments=tuple(i for i in craft.instruments if i.name == "haloe"),
        blocks=tuple(b for b in craft.blocks if b.name in keep),
        aliases=(),
    )


def test_haloe_alternates_sunrise_and_sunset_sequences_over_an_orbit(compile_plant):
    """4300 s: the sunrise sequence, the day, the sunset sequence from the terminator plane
    until the sun sets (tracking within the published needs there too), stow, night."""

    plant = compile_plant(_haloe_only())
    res = Stepper(plant, SCENARIOS["haloe-sunrise"].integrator).run(4300.0)
    t, mode = res.time, np.round(res.signal("haloe_control.mode")).astype(int)
    modes = mode_names(plant.blocks, "haloe_control")
    entered = np.flatnonzero(np.diff(mode)) + 1
    assert [modes[m] for m in mode[entered]] == modes[1:] + ["night"]
    shadow = res.signal("orbit.shadow")
    sunset = t[np.flatnonzero((shadow[:-1] <= 0) & (shadow[1:] > 0))[-1] + 1]
    assert sunset <= t[entered[modes.index("set_stow") - 1]] < sunset + 0.128 + 1e-9
    assert 3700 < sunset < 3800  # one orbit (5783 s) has 3711 s of sunlight here
    sun = res.signal("haloe.sun")
    for track in ("rise_track", "set_track"):
        i = entered[modes.index(track) - 1]
        on = (mode == modes.index(track)) & (t > t[i] + 5.0)
        assert np.max(np.abs(-sun[on, 2] + 12 * ARCMIN)) < 1.0 * ARCMIN, track
        assert np.max(np.abs(sun[on, 1])) < 1.6 * ARCMIN, track
