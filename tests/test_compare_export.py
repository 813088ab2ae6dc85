"""csi compare, csi export and csi jitter on a synthetic run, and the one-line errors of bad input to
compare, export and report."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from test_report import ROLL_AMPLITUDE, ROLL_HZ, run, write_synthetic

from csisynth.analysis.jitter import ARCSEC_PER_RAD, peak_to_peak
from csisynth.modelgen.contract.errors import OutputExists, UsageError
from csisynth.report.compare import ComparisonError
from csisynth.runtime.results import ResultFileError, UnknownSignalError, read_result

ROOT = Path(__file__).resolve().parents[1]
DEG = np.pi / 180


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("run") / "run.h5")


def write_csv(path: Path, header: list[str], rows) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    return path


def flight_csv(path: Path, t0: float = 50.0, t1: float = 150.0, gain: float = 2.0) -> Path:
    """Gyro telemetry in deg/s at 20 Hz: the simulated roll rate times ``gain``, plus a status column."""
    t = np.arange(t0, t1, 0.05)
    w = 2 * np.pi * ROLL_HZ
    gyro = gain * ROLL_AMPLITUDE * w * np.cos(w * t) / DEG
    return write_csv(path, ["time", "gyro_x", "status"], [[f"{a:.3f}", f"{g:.9e}", "ok"] for a, g in zip(t, gyro)])


def test_export_writes_every_component_with_units(result, tmp_path):
    assert run("export", result, "--out", tmp_path / "all.csv", "--quiet") == 0
    with (tmp_path / "all.csv").open() as f:
        rows = list(csv.reader(f))
    assert rows[0][:5] == [
        "time [s]",
        "bus.attitude[0] [rad]",
        "bus.attitude[1] [rad]",
        "bus.attitude[2] [rad]",
        "bus.rate[0] [rad/s]",
    ]
    assert rows[0][-1] == "mls_scan.angle [rad]" and len(rows[0]) == 1 + 3 + 3 + 3 + 1
    data = np.array(rows[1:], dtype=float)
    r = read_result(result)
    np.testing.assert_array_equal(data[:, 0], r.time)  # exact: shortest round-trip text
    np.testing.assert_array_equal(data[:, 1:4], r.signals["bus.attitude"])
    np.testing.assert_array_equal(data[:, -1], r.signals["mls_scan.angle"])


def test_export_selected_components_to_stdout(result, capsys):
    assert run("export", result, "--signals", "bus.rate[2]", "mls_scan.angle", "--out", "-") == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "time [s],bus.rate[2] [rad/s],mls_scan.angle [rad]"
    assert len(lines) == 1 + read_result(result).time.size


def test_export_to_a_pipe_whose_reader_leaves_ends_without_a_traceback(result):
    """csi export --out - | head -1: a BrokenPipeError traceback before."""
    cmd = [sys.executable, "-m", "csisynth.cli", "export", str(result), "--out", "-"]
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT) as proc:
        assert proc.stdout.readline().startswith(b"time [s],")
        proc.stdout.close()  # the reader leaves after one line, the rest unread
        err = proc.stderr.read()
    assert proc.returncode == 141 and err == b"", err


def test_export_replaces_a_file_with_overwrite_only_and_never_the_result(result, tmp_path):
    out = write_csv(tmp_path / "rates.csv", ["mine"], [[1]])
    with pytest.raises(OutputExists, match="--out .*rates.csv: the file exists; --overwrite replaces it"):
        run("export", result, "--signals", "bus.rate", "--out", out, "--quiet")
    assert out.read_text() == "mine\n1\n"
    assert run("export", result, "--signals", "bus.rate", "--out", out, "--overwrite", "--quiet") == 0
    assert out.read_text().startswith("time [s],bus.rate[0] [rad/s]")
    alias = tmp_path / "alias.h5"
    alias.symlink_to(result)
    for target in (result, alias):
        with pytest.raises(UsageError, match="is the result file being exported; write the CSV elsewhere"):
            run("export", result, "--out", target, "--overwrite", "--quiet")
    assert read_result(result).time.size > 2  # still the HDF5 result


def test_compare_scaled_telemetry_on_the_common_span(result, tmp_path, capsys):
    telemetry = flight_csv(tmp_path / "flight.csv")
    out = tmp_path / "cmp"
    assert (
        run(
            "compare",
            result,
            telemetry,
            "--map",
            "bus.rate[0]=gyro_x",
            "--scale",
            f"gyro_x={DEG!r}",
            "--out",
            out,
            "--quiet",
        )
        == 0
    )
    text = capsys.readouterr().out
    assert text == (out / "jitter.txt").read_text()
    assert text.startswith("bus.rate[0] vs gyro_x [rad/s]\n")
    header, *rows = text.splitlines()[1:]
    assert header.split() == ["simulated", "flight"]
    table = {" ".join(line.split()[:-2]): [None if v == "-" else float(v) for v in line.split()[-2:]] for line in rows}
    assert table["window [s]"] == [2.0, 2.0]
    sim_pp, flight_pp = table["peak-to-peak in window [arcsec/s]"]
    amplitude = ROLL_AMPLITUDE * 2 * np.pi * ROLL_HZ * ARCSEC_PER_RAD  # arcsec/s
    assert sim_pp == pytest.approx(2 * amplitude, rel=1e-3)  # a 2 s window spans a period
    assert flight_pp == pytest.approx(2 * sim_pp, rel=1e-3)
    assert [p.name for p in out.glob("*.png")] == ["bus.rate_0_-vs-gyro_x.png"]


def test_compare_keeps_an_earlier_comparison_without_overwrite(result, tmp_path):
    out = tmp_path / "cmp"
    out.mkdir()
    (out / "jitter.txt").write_text("an earlier table")
    argv = ("compare", result, flight_csv(tmp_path / "flight.csv"), *MAP, "--out", out, "--quiet")
    with pytest.raises(OutputExists, match="cmp: holds jitter.txt already; --overwrite replaces it$"):
        run(*argv)
    assert (out / "jitter.txt").read_text() == "an earlier table" and not list(out.glob("*.png"))
    assert run(*argv, "--overwrite") == 0
    assert (out / "jitter.txt").read_text().startswith("bus.rate[0] vs gyro_x")
    with pytest.raises(OutputExists, match="cmp: holds jitter.txt and 1 more of its files already; --overwrite"):
        run(*argv)  # the plot it wrote counts as well


def test_compare_an_export_of_the_run_with_itself(result, tmp_path, capsys):
    exported = tmp_path / "sim.csv"
    run("export", result, "--signals", "bus.attitude", "--out", exported, "--quiet")
    assert (
        run(
            "compare",
            result,
            exported,
            "--map",
            "bus.attitude[0]=bus.attitude[0]",
            "--window",
            "0.4",
            "--out",
            tmp_path / "cmp",
            "--quiet",
        )
        == 0
    )
    rows = capsys.readouterr().out.splitlines()[2:]
    pp = next(line for line in rows if line.startswith("peak-to-peak")).split()[-2:]
    assert pp[0] == pp[1]
    r = read_result(result)
    assert float(pp[0]) == pytest.approx(
        peak_to_peak(r.time, r.signals["bus.attitude"][:, 0], 0.4) * ARCSEC_PER_RAD, rel=1e-3
    )


def test_jitter_of_one_component_in_its_units_unit(result, capsys):
    """csi jitter takes LABEL[INDEX] as csi export does; rows in arcsec/s for a rate, in the
    signal's own unit ("1" for a direction cosine) otherwise, never arcsec for a non-angle."""
    r = read_result(result)
    expected = {
        "bus.rate[0]": ("arcsec/s", ARCSEC_PER_RAD * peak_to_peak(r.time, r.signals["bus.rate"][:, 0], 2.0)),
        "mls.los[1]": ("1", peak_to_peak(r.time, r.signals["mls.los"][:, 1], 2.0)),
    }
    for signal, (unit, pp) in expected.items():
        assert run("jitter", result, "--signal", signal, "--window", "2") == 0
        header, *rows = capsys.readouterr().out.splitlines()
        assert header.split() == [signal]
        assert rows[2].split()[:-1] == ["peak-to-peak", "in", "window", f"[{unit}]"]
        assert float(rows[2].split()[-1]) == pytest.approx(pp, rel=1e-3)  # the table's 4 digits
        assert all(line.split()[-2] in ("[s]", f"[{unit}]") for line in rows)


def _bad_files(tmp: Path) -> None:
    flight_csv(tmp / "flight.csv")
    write_csv(tmp / "backwards.csv", ["time", "gyro_x"], [[0.0, 1e-6], [0.1, 1e-6], [0.1, 2e-6], [0.3, 1e-6]])
    write_csv(tmp / "text.csv", ["time", "gyro_x"], [[0.0, 1e-6], [0.1, "n/a"], [0.2, 1e-6]])
    write_csv(tmp / "ragged.csv", ["time", "gyro_x"], [[0.0, 1e-6], [0.1]])
    write_csv(tmp / "later.csv", ["time", "gyro_x"], [[300.0, 1e-6], [300.1, 1e-6], [300.2, 1e-6]])


MAP = ("--map", "bus.rate[0]=gyro_x")
BAD = [
    (("report", "missing.h5"), ResultFileError, "missing.h5: no such result file"),
    (("report", "{run}", "--out", "flight.csv"), FileExistsError, "--out flight.csv: exists and is not a folder"),
    (
        ("export", "{run}", "--signals", "bus.rat"),
        UnknownSignalError,
        "unknown signal 'bus.rat'; did you mean bus.rate",
    ),
    (
        ("export", "{run}", "--signals", "bus.rate[3]"),
        UnknownSignalError,
        "'bus.rate[3]': index out of range (signal 'bus.rate' has 3 components, 0..2)",
    ),
    (("export", "{run}", "--signals", "mls_scan.angle[1]"), UnknownSignalError, "is a scalar; drop the index"),
    (("export", "{run}", "--signals", "bus.rate[-1]"), UnknownSignalError, "expected LABEL or LABEL[INDEX]"),
    (("compare", "{run}", "nowhere.csv", *MAP), ComparisonError, "nowhere.csv: no such telemetry file"),
    (
        ("compare", "{run}", "flight.csv", "--map", "bus.rate[0]=gyro_q"),
        ComparisonError,
        "flight.csv: no column 'gyro_q' (columns: time, gyro_x, status)",
    ),
    (("compare", "{run}", "flight.csv", *MAP, "--time-column", "t"), ComparisonError, "no column 't'"),
    (
        ("compare", "{run}", "backwards.csv", *MAP),
        ComparisonError,
        "backwards.csv line 4: time 0.1 s does not increase (line 3 has 0.1 s)",
    ),
    (
        ("compare", "{run}", "text.csv", *MAP),
        ComparisonError,
        "text.csv line 3, column 'gyro_x': 'n/a' is not a number",
    ),
    (("compare", "{run}", "ragged.csv", *MAP), ComparisonError, "ragged.csv line 3: 1 cells, the header has 2"),
    (
        ("compare", "{run}", "flight.csv", "--map", "bus.rte[0]=gyro_x"),
        UnknownSignalError,
        "unknown signal 'bus.rte'; did you mean bus.rate",
    ),
    (
        ("compare", "{run}", "flight.csv", "--map", "bus.rate=gyro_x"),
        UnknownSignalError,
        "'bus.rate' has 3 components; map one of them (bus.rate[0] .. bus.rate[2])",
    ),
    (
        ("compare", "{run}", "later.csv", *MAP),
        ComparisonError,
        "no overlap in time: the result spans 0 .. 200 s, later.csv 300 .. 300.2 s",
    ),
    (
        ("compare", "{run}", "flight.csv", "--map", "bus.rate[0]"),
        ComparisonError,
        "--map 'bus.rate[0]': expected LABEL=COLUMN",
    ),
    (
        ("compare", "{run}", "flight.csv", *MAP, "--scale", "gyro_x=deg"),
        ComparisonError,
        "--scale gyro_x=deg: 'deg' is not a number",
    ),
    *(
        (
            ("compare", "{run}", "flight.csv", *MAP, "--scale", f"gyro_x={factor}"),
            ComparisonError,
            f"--scale gyro_x={factor}: the factor must be finite and nonzero",
        )
        for factor in ("inf", "nan", "-inf", "0")
    ),
    (
        ("compare", "{run}", "flight.csv", *MAP, "--scale", "time=0"),
        ComparisonError,
        "--scale time=0: the factor must be finite and nonzero",
    ),
    (
        ("compare", "{run}", "flight.csv", *MAP, "--scale", "gyro_y=2"),
        ComparisonError,
        "--scale gyro_y: neither the time column nor a mapped column (mapped: gyro_x)",
    ),
    (
        ("compare", "{run}", "flight.csv", *MAP, "--window", "500"),
        ComparisonError,
        "--window 500 s is longer than the common time span (99.9 s)",
    ),
    (("compare", "{run}", "flight.csv", *MAP, "--window", "0"), ComparisonError, "--window 0: must be > 0 s"),
]


@pytest.mark.parametrize("argv, error, message", BAD, ids=[f"{a[0]}-{m[:40]}" for a, _, m in BAD])
def test_bad_input_is_one_line_naming_the_problem(result, tmp_path, monkeypatch, argv, error, message):
    _bad_files(tmp_path)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(error) as exc:
        run(*(a.format(run=result) for a in argv), "--quiet")
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_csi_main_runs_the_results_commands(result, tmp_path):
    """Through `csisynth.cli.main.main`: success, and a user error as one line with exit code 2."""
    flight_csv(tmp_path / "flight.csv")

    def csi(*argv):
        code = f"import sys; from csisynth.cli.main import main; sys.exit(main({[str(a) for a in argv]!r}))"
        return subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            cwd=ROOT,
            env={**os.environ, "PYTHONPATH": str(ROOT)},
            timeout=120,
        )

    ok = csi("export", result, "--signals", "bus.rate", "--out", tmp_path / "rates.csv")
    assert ok.returncode == 0, ok.stderr
    assert ok.stderr.strip() == f"3 columns -> {tmp_path / 'rates.csv'}"
    bad = csi("compare", result, tmp_path / "flight.csv", "--map", "bus.rate[0]=gyro_q")
    assert bad.returncode == 2
    assert bad.stderr.strip().splitlines() == [
        f"csi: error: {tmp_path / 'flight.csv'}: no column 'gyro_q' (columns: time, gyro_x, status)"
    ]
