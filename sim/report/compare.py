"""Flight telemetry against a simulation: overlay plots and jitter metrics side by side.

Telemetry is a CSV file with one header row and a time column (s). Each mapping pairs a
scalar result component (``bus.rate[0]``) with a telemetry column whose values are SI once
multiplied by the column's scale factor (default 1). A header may carry its unit in
brackets (``gyro_x [rad/s]``, as `csisynth.report.export` writes): a column is found by its full
header or by the name before the bracket. Both records are cut to their common time span.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import matplotlib.pyplot as plt
import numpy as np

from csisynth.analysis.jitter import format_table
from csisynth.analysis.jitter import report as jitter_report
from csisynth.modelgen.contract.errors import UserError
from csisynth.report.export import resolve
from csisynth.report.page import display_scale, welch_psd
from csisynth.runtime.results import Result, UnknownSignalError

if TYPE_CHECKING:
    from csisynth.analysis.jitter import JitterReport

# csisynth.analysis.jitter (scipy) and the plotting modules are imported where used: `csi` loads this module
# for ComparisonError, and those imports take seconds.

__all__ = [
    "ComparisonError",
    "Comparison",
    "Telemetry",
    "compare",
    "parse_pairs",
    "plot_name",
    "read_telemetry",
    "write_plots",
]

_UNIT_SUFFIX = re.compile(r"\s+\[[^\[\]]*\]$")


class ComparisonError(UserError):
    """Telemetry or options that make a comparison impossible; the message names the file, line,
    column or option."""


@dataclass(frozen=True)
class Telemetry:
    """Columns of a telemetry file, SI: time (n,) s and values by column name (n,)."""

    path: Path
    time: np.ndarray
    columns: dict[str, np.ndarray]


@dataclass(frozen=True)
class Comparison:
    """One result component against one telemetry column on their common time span (SI)."""

    signal: str
    column: str
    unit: str
    sim_time: np.ndarray
    sim: np.ndarray
    flight_time: np.ndarray
    flight: np.ndarray
    sim_jitter: JitterReport
    flight_jitter: JitterReport

    def table(self) -> str:
        """Jitter metrics, simulated and flight as columns, each row in its unit (`format_table`)."""

        title = f"{self.signal} vs {self.column} [{self.unit}]"
        return title + "\n" + format_table({"simulated": self.sim_jitter, "flight": self.flight_jitter})


def parse_pairs(items: list[str], option: str) -> dict[str, str]:
    """``KEY=VALUE`` strings as a dict, in order; a malformed item names the option."""
    pairs = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise ComparisonError(
                f"{option} {item!r}: expected {'LABEL=COLUMN' if option == '--map' else 'COLUMN=FACTOR'}"
            )
        pairs[key.strip()] = value.strip()
    return pairs


def _find(header: list[str], name: str, path: Path) -> int:
    for i, h in enumerate(header):
        if h == name:
            return i
    for i, h in enumerate(header):
        if _UNIT_SUFFIX.sub("", h) == name:
            return i
    raise ComparisonError(f"{path}: no column {name!r} (columns: {', '.join(header)})")


def read_telemetry(
    path: Path | str, names: list[str], time_column: str = "time", scales: dict[str, float] | None = None
) -> Telemetry:
    """Read the time column and the columns ``names`` of a CSV file, each times ``scales[name]``
    (finite and nonzero; negative flips a sign).

    Lines are numbered as in a text editor (the header is line 1)."""
    path = Path(path)
    scales = scales or {}
    for name, factor in scales.items():
        if not math.isfinite(factor) or factor == 0:  # inf, nan: no finite value left; 0: a flat record
            raise ComparisonError(f"--scale {name}={factor:g}: the factor must be finite and nonzero")
    if not path.is_file():
        raise ComparisonError(f"{path}: no such telemetry file")
    with path.open(newline="", encoding="utf-8-sig") as f:
        rows = [(n, row) for n, row in enumerate(csv.reader(f), start=1) if any(c.strip() for c in row)]
    if not rows:
        raise ComparisonError(f"{path}: empty telemetry file (expected a header row)")
    header = [c.strip() for c in rows[0][1]]
    wanted = [time_column, *names]
    index = [_find(header, name, path) for name in wanted]
    data = np.empty((len(rows) - 1, len(wanted)))
    for r, (line, row) in enumerate(rows[1:]):
        if len(row) != len(header):
            raise ComparisonError(f"{path} line {line}: {len(row)} cells, the header has {len(header)}")
        for c, i in enumerate(index):
            try:
                value = float(row[i])
            except ValueError:
                value = math.nan
            if not math.isfinite(value):
                raise ComparisonError(f"{path} line {line}, column {header[i]!r}: {row[i].strip()!r} is not a number")
            data[r, c] = value
    if data.shape[0] < 2:
        raise ComparisonError(f"{path}: {data.shape[0]} data rows; a comparison needs at least 2")
    t = data[:, 0] * scales.get(time_column, 1.0)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise ComparisonError(
            f"{path} line {rows[i + 1][0]}: time {t[i]:g} s does not increase (line {rows[i][0]} has {t[i - 1]:g} s)"
        )
    return Telemetry(path, t, {name: data[:, c + 1] * scales.get(name, 1.0) for c, name in enumerate(names)})


def compare(result: Result, telemetry: Telemetry, mapping: dict[str, str], window: float = 2.0) -> list[Comparison]:
    """Compare each result component ``mapping`` key with its telemetry column."""

    if not (math.isfinite(window) and window > 0):
        raise ComparisonError(f"--window {window:g}: must be > 0 s")
    pairs = []
    for ref, column in mapping.items():
        parts = resolve(result, ref)
        if len(parts) != 1:
            raise UnknownSignalError(
                f"--map {ref}={column}: {ref!r} has {len(parts)} components; "
                f"map one of them ({ref}[0] .. {ref}[{len(parts) - 1}])"
            )
        pairs.append((parts[0], column))
    ts, tf = result.time, telemetry.time
    t0, t1 = max(ts[0], tf[0]), min(ts[-1], tf[-1])
    sim_in, flight_in = (ts >= t0) & (ts <= t1), (tf >= t0) & (tf <= t1)
    if t1 <= t0 or sim_in.sum() < 2 or flight_in.sum() < 2:
        raise ComparisonError(
            f"no overlap in time: the result spans {ts[0]:g} .. {ts[-1]:g} s, "
            f"{telemetry.path.name} {tf[0]:g} .. {tf[-1]:g} s"
        )
    span = min(np.ptp(ts[sim_in]), np.ptp(tf[flight_in]))
    if window > span:
        raise ComparisonError(f"--window {window:g} s is longer than the common time span ({span:g} s)")
    out = []
    for c, column in pairs:
        sim, flight = c.values[sim_in], telemetry.columns[column][flight_in]
        out.append(
            Comparison(
                c.name,
                column,
                c.unit,
                ts[sim_in],
                sim,
                tf[flight_in],
                flight,
                jitter_report(ts[sim_in], sim, window, unit=c.unit),
                jitter_report(tf[flight_in], flight, window, unit=c.unit),
            )
        )
    return out


def plot_name(comparison: Comparison) -> str:
    """The file name of a comparison's PNG in the output folder."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", f"{comparison.signal}-vs-{comparison.column}").strip("_") + ".png"


def write_plots(comparisons: list[Comparison], out_dir: Path | str) -> list[Path]:
    """One PNG per comparison (time histories above, Welch spectra below) into ``out_dir``, named `plot_name`."""

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for c in comparisons:
        scale, shown = display_scale(c.unit, np.concatenate([c.sim, c.flight]))
        fig, (top, bottom) = plt.subplots(2, 1, figsize=(10, 7))
        top.plot(c.flight_time, c.flight * scale, lw=0.8, label=f"flight: {c.column}")
        top.plot(c.sim_time, c.sim * scale, lw=0.8, label=f"simulated: {c.signal}")
        top.set_xlabel("time [s]")
        top.set_ylabel(f"{c.signal} [{shown}]")
        for name, t, y in (("flight", c.flight_time, c.flight), ("simulated", c.sim_time, c.sim)):
            f, p = welch_psd(t, y)
            bottom.loglog(f, p * scale**2, lw=0.8, label=name)
        bottom.set_xlabel("frequency [Hz]")
        bottom.set_ylabel(f"PSD [({shown})²/Hz]")
        for ax in (top, bottom):
            ax.grid(alpha=0.3, which="both")
            ax.legend(fontsize=8)
        fig.suptitle(f"{c.signal} vs {c.column}", fontsize=10)
        fig.tight_layout()
        path = out_dir / plot_name(c)
        fig.savefig(path, dpi=100)
        plt.close(fig)
        files.append(path)
    return files
