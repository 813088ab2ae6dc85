"""Result signals as CSV, one column per scalar component.

Format: one header line, then one row per sample. The first column is ``time [s]``; every
other column is a scalar component named ``label[index] [unit]`` (``bus.rate[0] [rad/s]``),
or ``label [unit]`` for a width-1 signal (``mls_scan.angle [rad]``). Values are SI, written
with the shortest text that reads back to the same float64.
"""

from __future__ import annotations

import csv
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from csisynth.modelgen.contract.errors import OutputExists
from csisynth.modelgen.contract.labels import Label, LabelError
from csisynth.runtime.results import Result, UnknownSignalError

__all__ = ["Component", "column_name", "components", "export_csv", "resolve"]


@dataclass(frozen=True)
class Component:
    """One scalar component of a result signal: ``label[index]`` (index None for width 1)."""

    label: str
    index: int | None
    unit: str
    values: np.ndarray  # (n,), SI

    @property
    def name(self) -> str:
        return str(Label(self.label, self.index))


def resolve(result: Result, ref: str) -> list[Component]:
    """The scalar components named by ``ref``: ``label`` (all of them) or ``label[index]``
    (`csisynth.runtime.results.Result.signal` checks the index)."""
    try:
        parsed = Label.parse(ref.strip())
    except LabelError as exc:
        raise UnknownSignalError(str(exc)) from None
    label = parsed.name
    data, unit = result.signal(label), result.units[label]
    if parsed.index is not None:
        return [Component(label, None if data.ndim == 1 else parsed.index, unit, result.signal(str(parsed)))]
    if data.ndim == 1:
        return [Component(label, None, unit, data)]
    return [Component(label, i, unit, data[:, i]) for i in range(data.shape[1])]


def components(result: Result, refs: list[str] | None = None) -> list[Component]:
    """Components of ``refs`` in the order given, or of every signal of the result."""
    return [c for ref in (refs or list(result.signals)) for c in resolve(result, ref)]


def column_name(component: Component) -> str:
    return f"{component.name} [{component.unit}]"


def export_csv(result: Result, out: Path | str, refs: list[str] | None = None, overwrite: bool = False) -> list[str]:
    """Write ``time`` and the components of ``refs`` (default: all signals) to ``out`` ("-": stdout).

    An existing ``out`` is replaced only with ``overwrite`` (else `OutputExists`, before any work).
    Returns the column names."""
    if str(out) != "-" and Path(out).exists() and not overwrite:
        raise OutputExists(f"--out {out}: the file exists; --overwrite replaces it")  # as check_output says
    cols = components(result, refs)
    header = ["time [s]"] + [column_name(c) for c in cols]
    table = np.column_stack([result.time] + [c.values for c in cols])
    if str(out) == "-":
        _write(sys.stdout, header, table)
    else:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        with out.open("w", newline="") as f:
            _write(f, header, table)
    return header


def _write(f, header: list[str], table: np.ndarray) -> None:
    writer = csv.writer(f, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(table.tolist())
