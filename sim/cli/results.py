"""The ``csi report``, ``csi compare`` and ``csi export`` commands: work on a result file.

User errors raise ResultFileError, UnknownSignalError, ComparisonError, OutputExists or UsageError
(one line each).
"""

from __future__ import annotations

from pathlib import Path

from csisynth.cli.commands import say
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.contract.outputs import refuse_earlier_files
from csisynth.report.compare import ComparisonError, compare, parse_pairs, plot_name, read_telemetry, write_plots
from csisynth.report.export import export_csv
from csisynth.report.page import write_report
from csisynth.runtime.results import read_result

__all__ = ["cmd_compare", "cmd_export", "cmd_report"]


def cmd_report(args) -> int:
    out = write_report(args.result, args.out, args.generated, args.overwrite)
    say(args)(f"report -> {out}")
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
    out_dir = Path(args.out)
    if not args.overwrite:
        refuse_earlier_files(out_dir, ["jitter.txt", *(plot_name(c) for c in comparisons)])
    files = write_plots(comparisons, out_dir)
    text = "\n\n".join(c.table() for c in comparisons)
    (out_dir / "jitter.txt").write_text(text + "\n")
    print(text)
    say(args)(f"{len(files)} plots and jitter.txt -> {out_dir}")
    return 0


def cmd_export(args) -> int:
    out = args.out
    if out != "-" and Path(out).exists() and Path(out).samefile(args.result):
        raise UsageError(f"--out {out}: is the result file being exported; write the CSV elsewhere")
    columns = export_csv(read_result(args.result), out, args.signals, args.overwrite)
    if str(out) != "-":
        say(args)(f"{len(columns) - 1} columns -> {out}")
    return 0
