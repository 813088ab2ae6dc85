"""The ``csi report``, ``csi compare`` and ``csi export`` commands: work on a result file.

User errors raise ResultFileError, UnknownSignalError or ComparisonError (one line each).
"""

from __future__ import annotations

import sys
from pathlib import Path

from csisynth.cli.commands import add_command
from csisynth.report.compare import ComparisonError, compare, parse_pairs, read_telemetry, write_plots
from csisynth.report.export import export_csv
from csisynth.runtime.results import read_result


def _say(args):
    return (lambda *_: None) if args.quiet else (lambda msg: print(msg, file=sys.stderr))


def _beside(result: str, suffix: str) -> Path:
    path = Path(result)
    return path.with_name(path.stem + suffix)


def cmd_report(args) -> int:
    from csisynth.report.page import write_report  # matplotlib and scipy: seconds to import

    out = write_report(args.result, args.out or _beside(args.result, "-report"), args.generated)
    _say(args)(f"report -> {out}")
    return 0


def _factors(items: list[str]) -> dict[str, float]:
    scales = {}
    for column, text in parse_pairs(items, "--scale").items():
        try:
            scales[column] = float(text)
        except ValueError:
            raise ComparisonError(f"--scale {column}={text}: {text!r} is not a number") from None
    return scales


def cmd_compare(args) -> int:
    mapping = parse_pairs(args.map, "--map")
    scales = _factors(args.scale or [])
    unmapped = sorted(set(scales) - set(mapping.values()) - {args.time_column})
    if unmapped:
        raise ComparisonError(
            f"--scale {unmapped[0]}: neither the time column nor a mapped column "
            f"(mapped: {', '.join(mapping.values())})"
        )
    result = read_result(args.result)
    telemetry = read_telemetry(args.telemetry, list(dict.fromkeys(mapping.values())), args.time_column, scales)
    comparisons = compare(result, telemetry, mapping, args.window)
    out_dir = Path(args.out or _beside(args.result, "-compare"))
    files = write_plots(comparisons, out_dir)
    text = "\n\n".join(c.table() for c in comparisons)
    (out_dir / "jitter.txt").write_text(text + "\n")
    print(text)
    _say(args)(f"{len(files)} plots and jitter.txt -> {out_dir}")
    return 0


def cmd_export(args) -> int:
    out = args.out or _beside(args.result, ".csv")
    columns = export_csv(read_result(args.result), out, args.signals)
    if str(out) != "-":
        _say(args)(f"{len(columns) - 1} columns -> {out}")
    return 0


def register(sub) -> None:
    """Add the report, compare and export subcommands to the ``csi`` subparsers."""

    def add(name, func, help, description, example):
        return add_command(sub, name, func, help, example, description)

    p = add(
        "report",
        cmd_report,
        "write an HTML page with the plots and the model summary of a run",
        "Write RESULT's report.html (one self-contained page: attitude, rates, lines of sight, gimbal "
        "angles, jitter against window length, rate spectra, model summary, validation table).",
        "csi report out/mls-scan.h5 --out out/mls-report",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    p.add_argument("--out", metavar="DIR", help="output folder (default: <result>-report beside the result)")
    p.add_argument(
        "--generated", default="generated", help="folder searched for the model's manifest (default: generated)"
    )

    p = add(
        "compare",
        cmd_compare,
        "compare flight telemetry (CSV) with a simulation",
        "Overlay telemetry columns on result signals over their common time span, with Welch spectra, "
        "and print the jitter metrics of both. Telemetry: CSV with a header row and a time column "
        "in s; values in SI unless scaled with --scale.",
        "csi compare out/mls-scan.h5 flight.csv --map bus.rate[0]=gyro_x --scale gyro_x=4.8481e-6",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    p.add_argument("telemetry", help="telemetry CSV file")
    p.add_argument(
        "--map",
        action="append",
        required=True,
        metavar="LABEL=COLUMN",
        help="pair a scalar result signal (bus.rate[0]) with a telemetry column; repeatable",
    )
    p.add_argument(
        "--scale",
        action="append",
        metavar="COLUMN=FACTOR",
        help="multiply a telemetry column (or the time column) by FACTOR to get SI units; repeatable",
    )
    p.add_argument("--time-column", default="time", help="telemetry time column, s (default: time)")
    p.add_argument("--window", type=float, default=2.0, help="jitter window, s (default: 2)")
    p.add_argument("--out", metavar="DIR", help="plots and jitter.txt (default: <result>-compare beside the result)")

    p = add(
        "export",
        cmd_export,
        "write result signals to CSV",
        "Write time and one column per scalar component, named with the unit: "
        "'time [s]', 'bus.rate[0] [rad/s]', ... (SI values).",
        "csi export out/mls-scan.h5 --signals bus.rate mls.los[2] --out rates.csv",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    p.add_argument("--signals", nargs="+", metavar="LABEL", help="signals (LABEL or LABEL[INDEX]; default: all)")
    p.add_argument("--out", metavar="FILE.csv", help="output file, '-' for stdout (default: <result>.csv beside it)")
