"""csi report: the page's content on a synthetic run with known jitter and spectra, and the page
rendered by a real browser (headless Chromium)."""

from __future__ import annotations

import json
import os
import re
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
from matplotlib.image import imread

from csisynth.analysis.jitter import ARCSEC_PER_RAD
from csisynth.cli.main import main
from csisynth.modelgen.contract.descriptors import BlockDescriptor, DriverDescriptor, FlexibleBodyDescriptor
from csisynth.modelgen.contract.errors import OutputExists
from csisynth.modelgen.contract.manifest import BuildTiming, Manifest
from csisynth.modelgen.contract.tables import SignalEntry, SignalTable
from csisynth.report.page import jitter_curve, los_angles, welch_psd
from csisynth.runtime.results import ResultFileError, ResultWriter, RunMetadata

CHROMIUM = Path("/usr/bin/chromium")
STEP = 0.1  # s
DURATION = 200.0  # s
ROLL_AMPLITUDE = 10 / ARCSEC_PER_RAD  # rad
ROLL_HZ = 0.5
LOS_TILT = 3 / ARCSEC_PER_RAD  # rad
LOS_HZ = 2.0
MODEL_HASH = "0123456789abcdef" * 4
VALIDATION = [
    {"quantity": "roll jitter 2 s [arcsec]", "flight": 20.0, "simulated": 25.0},
    {"quantity": "1st array mode [Hz]", "flight": 0.25, "simulated": 0.24},
]


def write_synthetic(path: Path, validation: list | str | None = None) -> Path:
    """A run with roll = A sin(2π·0.5 t) (rates its derivative), an instrument line of sight tilting
    by 3 arcsec at 2 Hz about x, and a scanning gimbal."""
    t = np.arange(0.0, DURATION + STEP / 2, STEP)
    w = 2 * np.pi * ROLL_HZ
    roll = ROLL_AMPLITUDE * np.sin(w * t)
    attitude = np.column_stack([roll, 0.2 * roll, np.full_like(t, 0.01)])
    rate = np.column_stack(
        [ROLL_AMPLITUDE * w * np.cos(w * t), 0.2 * ROLL_AMPLITUDE * w * np.cos(w * t), np.zeros_like(t)]
    )
    tilt = LOS_TILT * np.sin(2 * np.pi * LOS_HZ * t)
    los = np.column_stack([np.zeros_like(t), -np.sin(tilt), np.cos(tilt)])
    signals = {"bus.attitude": (3, "rad"), "bus.rate": (3, "rad/s"), "mls.los": (3, "1"), "mls_scan.angle": (1, "rad")}
    meta = RunMetadata(model_hash=MODEL_HASH, scenario="synthetic", settings={"duration": DURATION})
    with ResultWriter(path, signals, meta, chunk_rows=256) as w_:
        w_.append(
            t,
            {
                "bus.attitude": attitude,
                "bus.rate": rate,
                "mls.los": los,
                "mls_scan.angle": 0.3 * np.sin(2 * np.pi * 0.05 * t),
            },
        )
    if validation is not None:
        with h5py.File(path, "a") as f:
            f.attrs["validation"] = validation if isinstance(validation, str) else json.dumps(validation)
    return path


def write_manifest(generated: Path) -> None:
    folder = generated / "synthetic"
    folder.mkdir(parents=True)
    Manifest(
        system="synthetic",
        model_hash=MODEL_HASH,
        library="synthetic_0123456789ab.so",
        casadi_version="3.7.0",
        csisynth_version="0.1.0",
        source="synthetic.toml",
        second_order_terms=False,
        base_tick=0.128,
        states=SignalTable("state", (SignalEntry("bus.rate", 0, 3, "rad/s"),)),
        discrete_states=SignalTable("discrete state", ()),
        inputs=SignalTable("input", ()),
        parameters=SignalTable("parameter", ()),
        outputs=SignalTable("output", (SignalEntry("bus.rate", 0, 3, "rad/s"), SignalEntry("mls.los", 3, 3, "1"))),
        flexible_bodies=(FlexibleBodyDescriptor("solar_array", 2, (0.25, 1.1), (0.005, 0.005)),),
        blocks=(BlockDescriptor("acs", "pid", 0.512, 4),),
        drivers=(DriverDescriptor("mls_scan.angle[0]", "sine", (), 0.0, 0.0, 0.0),),
        c_bytes=0,
        cflags=("-O2", "-fPIC"),
        timing=BuildTiming(0.0, 0.0, 0.0),
    ).to_json(folder / "manifest.json")


def run(*argv) -> int:
    """Run a results subcommand as `csi` would (with --debug, so that its errors propagate)."""
    return main(["--debug", *map(str, argv)])


@pytest.fixture(scope="module")
def report_file(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("report")
    write_manifest(folder / "generated")
    result = write_synthetic(folder / "run.h5", VALIDATION)
    assert run("report", result, "--out", folder / "rep", "--generated", folder / "generated", "--quiet") == 0
    return folder / "rep" / "report.html"


@pytest.fixture(scope="module")
def page(report_file) -> str:
    return report_file.read_text()


def test_jitter_curve_is_the_peak_to_peak_of_a_sine():
    t = np.arange(0.0, 60.0 + STEP / 2, STEP)
    windows, pp = jitter_curve(t, ROLL_AMPLITUDE * np.sin(2 * np.pi * ROLL_HZ * t))
    assert windows[0] == pytest.approx(STEP) and windows[-1] <= 60.0
    short = windows <= 1 / (2 * ROLL_HZ)  # a window centred on a zero crossing sees 2A sin(π f w) ...
    centred = short & (np.round(windows / STEP) % 2 == 0)  # ... when its ends are samples
    bound = 2 * ROLL_AMPLITUDE * np.sin(np.pi * ROLL_HZ * windows)
    np.testing.assert_allclose(pp[centred], bound[centred], rtol=1e-9)
    assert np.all(pp[short] <= bound[short] * (1 + 1e-9)) and centred.sum() >= 3
    np.testing.assert_allclose(pp[~short], 2 * ROLL_AMPLITUDE, rtol=1e-9)


def test_welch_peak_and_power_of_a_tone():
    t = np.arange(0.0, 400.0, STEP)
    f, p = welch_psd(t, 2e-5 * np.cos(2 * np.pi * 1.25 * t))
    assert f[np.argmax(p)] == pytest.approx(1.25, abs=f[0])
    assert np.sum(p) * f[0] == pytest.approx(2e-5**2 / 2, rel=0.02)  # Parseval: the tone's mean square


def test_los_angles_recover_a_tilt_about_the_mean_boresight():
    tilt = LOS_TILT * np.sin(np.linspace(0, 20, 500))
    angles = los_angles(np.column_stack([np.zeros_like(tilt), -np.sin(tilt), np.cos(tilt)]))
    dominant = angles[:, np.argmax(np.ptp(angles, axis=0))]
    np.testing.assert_allclose(np.abs(dominant - dominant.mean()), np.abs(tilt - tilt.mean()), atol=1e-6 * LOS_TILT)
    assert np.ptp(angles, axis=0).min() < 1e-9 * LOS_TILT


def test_los_angles_components_do_not_swap_with_round_off_in_the_boresight():
    # a boresight along x whose other two components are round-off (1e-17, their order set by the
    # compiler): the components must be those of the linear analysis' los_angle[0] / [1] either way
    # (whole periods of a tilt about z: the mean's y component is round-off too)
    tilt = LOS_TILT * np.sin(2 * np.pi * 4 * np.arange(512) / 512)
    motion = np.column_stack([np.cos(tilt), np.sin(tilt), np.zeros_like(tilt)])
    angles = [los_angles(motion + np.array([0.0, a, b])) for a, b in ((2e-17, -1e-17), (-1e-17, 2e-17))]
    np.testing.assert_allclose(angles[0], angles[1], atol=1e-9 * LOS_TILT)
    np.testing.assert_allclose(angles[0][:, 0], tilt, atol=1e-9 * LOS_TILT)  # e1 = y: los_angle[0] is the tilt


def test_report_has_every_section_and_the_model_summary(page):
    for heading in (
        "Model summary",
        "Validation against flight",
        "Attitude",
        "Body rates",
        "Lines of sight",
        "Gimbal angles",
        "Jitter against window length",
        "Spectra of the body rates",
    ):
        assert f"<h2>{heading}" in page
    assert len(re.findall(r'<img [^>]*src="data:image/png;base64,', page)) == 6
    assert "solar_array" in page and "0.25, 1.1" in page  # flexible body, frequencies
    assert "acs" in page and "pid" in page and "0.128, 0.512" in page  # block and sample periods
    assert ">1.25<" in page and ">0.96<" in page  # simulated / flight


def test_report_without_validation_or_manifest_says_so_and_shows_no_table(tmp_path):
    result = write_synthetic(tmp_path / "run.h5")
    assert run("report", result, "--generated", tmp_path / "nowhere", "--quiet") == 0
    page = (tmp_path / "run-report" / "report.html").read_text()
    assert "Validation" not in page
    assert "No generated manifest with this model hash" in page


def test_report_replaces_its_page_with_overwrite_only(tmp_path):
    result = write_synthetic(tmp_path / "run.h5")
    folder = tmp_path / "run-report"
    folder.mkdir()
    (folder / "report.html").write_text("an earlier page")
    (folder / "notes.txt").write_text("the user's")
    argv = ("report", result, "--generated", tmp_path / "nowhere", "--quiet")
    with pytest.raises(OutputExists, match="run-report: holds report.html already; --overwrite replaces it$"):
        run(*argv)
    assert (folder / "report.html").read_text() == "an earlier page"
    assert run(*argv, "--overwrite") == 0
    assert (folder / "report.html").read_text().startswith("<!DOCTYPE html>")
    assert (folder / "notes.txt").read_text() == "the user's"


def test_malformed_validation_is_a_one_line_error(tmp_path):
    result = write_synthetic(tmp_path / "run.h5", validation='[{"quantity": "x", "flight": 1.0}]')
    with pytest.raises(ResultFileError, match="metadata 'validation' is not a list of") as exc:
        run("report", result, "--quiet")
    assert "\n" not in str(exc.value)


def test_missing_result_is_a_one_line_error(tmp_path):
    with pytest.raises(ResultFileError, match="no-such.h5: no such result file"):
        run("report", tmp_path / "no-such.h5")


_RECORD_WIDTHS = """<script>
window.addEventListener("load", () => {
  document.body.dataset.widths = Array.from(document.images, img => img.naturalWidth).join(",");
});
</script></body>"""


def _chromium(tmp_path: Path, *args) -> subprocess.CompletedProcess:
    return subprocess.run(
        [
            str(CHROMIUM),
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            f"--user-data-dir={tmp_path / 'profile'}",
            "--window-size=1200,3000",
            *args,
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_the_page_renders_in_a_browser(report_file, page, tmp_path):
    if not CHROMIUM.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{CHROMIUM} is missing on CI: .ci/run installs it (apt-get install -y chromium)")
        pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium); CI installs it and runs this test")
    probe = tmp_path / "probe.html"
    probe.write_text(page.replace("</body>", _RECORD_WIDTHS))
    dom = _chromium(tmp_path, "--dump-dom", probe.as_uri())
    assert dom.returncode == 0, dom.stderr[-2000:]
    widths = re.search(r'data-widths="([0-9,]*)"', dom.stdout)
    assert widths, "the probe script did not run"
    assert [int(w) > 0 for w in widths.group(1).split(",")] == [True] * 6

    shot = tmp_path / "page.png"
    out = _chromium(tmp_path, f"--screenshot={shot}", report_file.as_uri())
    assert out.returncode == 0 and shot.is_file(), out.stderr[-2000:]
    pixels = imread(shot)[..., :3]
    assert pixels.shape[:2] == (3000, 1200)
    ink = np.any(pixels < 0.9, axis=-1).mean()  # text, lines and axes: not a blank (white) page
    assert 0.01 < ink < 0.9
