"""The HTML report of a run: one self-contained page (plots embedded as base64 PNG).

Sections, each present when the result has the signals: attitude (``bus.attitude``), body
rates (``bus.rate``), lines of sight (``*.los_reference`` in the Earth-pointing frame, else
``*.los``: cross-axis angles about the mean boresight),
gimbal angles (``*.angle``), jitter against window length (the study's peak-to-peak over
windows 0.1..100 s), spectra (Welch PSD of the body rates), the model summary (result
metadata and, when found, the generated manifest with the result's model hash) and a
validation table (metadata key ``validation``: a JSON list of {quantity, flight, simulated}).
"""

from __future__ import annotations

import base64
import html
import io
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal as sps  # noqa: E402

from csisynth.analysis.jitter import ARCSEC_PER_RAD, peak_to_peak  # noqa: E402
from csisynth.analysis.linear import los_basis  # noqa: E402
from csisynth.modelgen.contract.errors import OutputExists  # noqa: E402
from csisynth.modelgen.contract.labels import Label  # noqa: E402
from csisynth.modelgen.contract.manifest import Manifest, ManifestError  # noqa: E402
from csisynth.modelgen.contract.outputs import refuse_earlier_files  # noqa: E402
from csisynth.runtime.results import Result, ResultFileError, read_result  # noqa: E402

__all__ = ["display_scale", "find_manifest", "jitter_curve", "los_angles", "uniform", "welch_psd", "write_report"]

DEG_PER_RAD = 180 / np.pi
WINDOWS = np.logspace(-1, 2, 25)  # s, jitter-curve windows before snapping to the sample step
_UNIFORM_RTOL = 1e-6
_AXES = ("roll", "pitch", "yaw")

_CSS = """body{font-family:sans-serif;max-width:1100px;margin:auto;padding:1em;color:#222}
img{max-width:100%;display:block;margin:0.5em 0 1.5em}
table{border-collapse:collapse;margin:0.5em 0 1.5em}td,th{border:1px solid #bbb;padding:2px 8px;text-align:left}
td.n{text-align:right;font-variant-numeric:tabular-nums}"""


# --------------------------------------------------------------------------- signal processing


def uniform(t: np.ndarray, y: np.ndarray) -> tuple[float, np.ndarray]:
    """(step h, samples) on a uniform grid over t; linear interpolation where steps differ."""
    h = (t[-1] - t[0]) / (t.size - 1)
    if np.all(np.abs(np.diff(t) - h) <= _UNIFORM_RTOL * h):
        return h, y
    return h, np.interp(t[0] + h * np.arange(t.size), t, y)


def welch_psd(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sided Welch PSD of y (units²/Hz) at f > 0 Hz, segments of about a quarter record."""
    h, yu = uniform(t, y)
    nperseg = min(yu.size, max(16, 2 ** int(np.log2(max(yu.size / 4, 1)))))
    f, p = sps.welch(yu, fs=1 / h, nperseg=nperseg)
    return f[1:], p[1:]


def jitter_curve(t: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(windows s, largest peak-to-peak rad) over `WINDOWS` snapped to whole sample steps."""
    h = (t[-1] - t[0]) / (t.size - 1)
    steps = np.unique(np.maximum(1, np.round(WINDOWS / h)))
    windows = steps[steps * h <= t[-1] - t[0]] * h
    return windows, np.array([peak_to_peak(t, y, w) for w in windows])


def los_angles(los: np.ndarray) -> np.ndarray:
    """Cross-axis angles (n, 2) rad of unit vectors ``los`` (n, 3) about their mean direction, in the
    basis of the linear analysis' ``los_angle[0]`` / ``[1]`` (:func:`csisynth.analysis.linear.los_basis`
    of the mean)."""
    m = los.mean(axis=0)
    m /= np.linalg.norm(m)
    e = los_basis(m)
    along = los @ m
    return np.column_stack([np.arctan2(los @ e[0], along), np.arctan2(los @ e[1], along)])


def display_scale(unit: str, values: np.ndarray) -> tuple[float, str]:
    """(factor, display unit) for plots and tables: angles in arcsec below 1 deg, deg above."""
    if unit in ("rad", "rad/s"):
        small = values.size == 0 or np.nanmax(np.abs(values)) * DEG_PER_RAD < 1
        scale, name = (ARCSEC_PER_RAD, "arcsec") if small else (DEG_PER_RAD, "deg")
        return scale, name + unit[3:]
    return 1.0, unit


# --------------------------------------------------------------------------- figures


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def _history(t: np.ndarray, panels: list[tuple[str, np.ndarray, str, list[str]]]) -> str:
    """Stacked time histories; a panel is (title, values (n, k) SI, SI unit, line names)."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(11, 2.4 * len(panels) + 0.5), sharex=True, squeeze=False)
    for ax, (title, y, unit, names) in zip(axes[:, 0], panels):
        scale, shown = display_scale(unit, y)
        for column, name in zip(np.atleast_2d(y.T), names):
            ax.plot(t, column * scale, lw=0.8, label=name)
        ax.set_ylabel(f"{title}\n[{shown}]", fontsize=8)
        ax.grid(alpha=0.3)
        if len(names) > 1:
            ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time [s]")
    return _png(fig)


def _loglog(curves: list[tuple[str, np.ndarray, np.ndarray]], xlabel: str, ylabel: str) -> str:
    fig, ax = plt.subplots(figsize=(11, 5))
    for name, x, y in curves:
        ax.loglog(x, y, lw=1.0, marker="." if x.size < 40 else None, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, ncol=2)
    return _png(fig)


def _component_names(result: Result, label: str) -> list[str]:
    data = result.signals[label]
    return [label] if data.ndim == 1 else Label.expand(label, data.shape[1])


def _figures(result: Result) -> list[tuple[str, str]]:
    """(section title, base64 PNG) for each section the result has signals for."""
    t, sig = result.time, result.signals
    # in the Earth-pointing reference where the model has an orbit (inertially it turns at the orbit rate)
    los = [lab for lab in sig if lab.endswith(".los_reference")] or [lab for lab in sig if lab.endswith(".los")]
    gimbals = [lab for lab in sig if lab.endswith(".angle")]
    out = []
    if "bus.attitude" in sig:
        out.append(
            ("Attitude (3-2-1 Euler angles)", _history(t, [("bus.attitude", sig["bus.attitude"], "rad", list(_AXES))]))
        )
    if "bus.rate" in sig:
        out.append(("Body rates", _history(t, [("bus.rate", sig["bus.rate"], "rad/s", list(_AXES))])))
    if los:
        out.append(
            (
                "Lines of sight (cross-axis angles about the mean boresight)",
                _history(t, [(lab, los_angles(sig[lab]), "rad", ["los_angle[0]", "los_angle[1]"]) for lab in los]),
            )
        )
    if gimbals:
        out.append(
            ("Gimbal angles", _history(t, [(lab, sig[lab], "rad", _component_names(result, lab)) for lab in gimbals]))
        )
    if t.size > 2 and ("bus.attitude" in sig or los):
        curves = []
        if "bus.attitude" in sig:
            curves += [
                (f"bus.attitude {axis}", *jitter_curve(t, sig["bus.attitude"][:, i])) for i, axis in enumerate(_AXES)
            ]
        for lab in los:
            angles = los_angles(sig[lab])
            w, first = jitter_curve(t, angles[:, 0])
            curves.append((f"{lab} (worst axis)", w, np.maximum(first, jitter_curve(t, angles[:, 1])[1])))
        curves = [(name, w, pp * ARCSEC_PER_RAD) for name, w, pp in curves if np.any(pp > 0)]
        if curves:
            out.append(
                (
                    "Jitter against window length (largest peak-to-peak in any window)",
                    _loglog(curves, "window [s]", "peak-to-peak [arcsec]"),
                )
            )
    if t.size >= 16 and "bus.rate" in sig:
        curves = [(f"bus.rate {axis}", *welch_psd(t, sig["bus.rate"][:, i])) for i, axis in enumerate(_AXES)]
        curves = [(name, f, p * ARCSEC_PER_RAD**2) for name, f, p in curves]
        out.append(("Spectra of the body rates (Welch)", _loglog(curves, "frequency [Hz]", "PSD [(arcsec/s)²/Hz]")))
    return out


# --------------------------------------------------------------------------- tables


def find_manifest(model_hash: str, generated: Path | str = "generated") -> Manifest | None:
    """The manifest ``generated/*/manifest.json`` of the model with ``model_hash``, if any
    (manifests of another version or damaged are passed over)."""
    for path in sorted(Path(generated).glob("*/manifest.json")):
        try:
            manifest = Manifest.from_json(path)
        except ManifestError:
            continue
        if manifest.model_hash == model_hash:
            return manifest
    return None


def validation_rows(result: Result, path: Path) -> list[tuple[str, float, float]]:
    """(quantity, flight, simulated) from the metadata key ``validation``; empty when absent."""
    raw = result.metadata.get("validation")
    if raw is None:
        return []
    try:
        items = json.loads(raw) if isinstance(raw, str) else raw
        return [(str(it["quantity"]), float(it["flight"]), float(it["simulated"])) for it in items]
    except (json.JSONDecodeError, TypeError, KeyError, ValueError) as exc:
        raise ResultFileError(
            f"{path}: metadata 'validation' is not a list of "
            f"{{quantity, flight, simulated}} ({type(exc).__name__}: {exc})"
        ) from None


def _table(header: list[str], rows: list[list]) -> str:
    def cell(v):
        if isinstance(v, float):
            return f'<td class="n">{v:.6g}</td>'
        return f"<td>{html.escape(str(v))}</td>"

    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(cell(v) for v in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _summary(result: Result, manifest: Manifest | None, generated: Path) -> str:
    meta, settings = result.metadata, result.metadata.get("settings", {})
    t = result.time
    rows = [
        ["scenario", meta.get("scenario", "")],
        ["status", meta.get("status", "")],
        ["model hash", meta.get("model_hash", "")],
        ["csisynth", meta.get("csisynth_version", "")],
        ["started", meta.get("start_time", "")],
        ["seed", "-" if meta.get("seed") is None else meta["seed"]],
        ["samples", f"{t.size}, {t[0]:g} .. {t[-1]:g} s"],
        ["duration requested [s]", settings.get("duration", "")],
        ["integrator", json.dumps(settings.get("integrator", {}), sort_keys=True)],
        ["parameters set", json.dumps(settings.get("parameters", {}), sort_keys=True)],
    ]
    parts = ["<h2>Model summary</h2>", _table(["run", ""], rows)]
    if manifest is None:
        parts.append(f"<p>No generated manifest with this model hash under {html.escape(str(generated))}/.</p>")
        return "".join(parts)
    blocks = manifest.blocks
    periods = sorted({manifest.base_tick} | {b.period for b in blocks})
    parts.append(
        _table(
            ["model", ""],
            [
                ["system", manifest.system],
                ["source", manifest.source],
                ["base tick [s]", manifest.base_tick],
                ["sample periods [s]", ", ".join(f"{p:g}" for p in periods)],
                ["states / outputs", f"{manifest.states.size} / {manifest.outputs.size}"],
                ["second-order terms", manifest.second_order_terms],
            ],
        )
    )
    bodies = manifest.flexible_bodies
    if bodies:
        parts.append(
            "<h3>Flexible bodies</h3>"
            + _table(
                ["body", "modes", "frequencies [Hz]", "damping"],
                [
                    [
                        b.name,
                        b.modes,
                        ", ".join(f"{f:.4g}" for f in b.frequencies_hz),
                        ", ".join(f"{z:.3g}" for z in sorted(set(b.damping))),
                    ]
                    for b in bodies
                ],
            )
        )
    if blocks:
        parts.append(
            "<h3>Controller blocks</h3>"
            + _table(
                ["block", "kind", "period [s]", "ticks"],
                [[b.name, b.kind, b.period, b.ticks] for b in blocks],
            )
        )
    if manifest.drivers:
        parts.append(
            "<h3>Joint drivers</h3>" + _table(["drive", "kind"], [[d.label, d.kind] for d in manifest.drivers])
        )
    return "".join(parts)


def _validation(rows: list[tuple[str, float, float]]) -> str:
    if not rows:
        return ""
    body = [[q, f, s, s / f if f else "-"] for q, f, s in rows]
    return "<h2>Validation against flight</h2>" + _table(
        ["quantity", "flight", "simulated", "simulated / flight"], body
    )


# --------------------------------------------------------------------------- page


def write_report(
    result_path: Path | str, out_dir: Path | str, generated: Path | str = "generated", overwrite: bool = False
) -> Path:
    """Write ``out_dir/report.html`` for the result file; returns its path. An existing report.html
    is replaced only with ``overwrite`` (else `OutputExists`, before any work); nothing else in
    ``out_dir`` is touched."""
    result_path, out_dir, generated = Path(result_path), Path(out_dir), Path(generated)
    if out_dir.exists() and not out_dir.is_dir():
        raise OutputExists(f"--out {out_dir}: exists and is not a folder")
    if not overwrite:
        refuse_earlier_files(out_dir, ["report.html"])
    out = out_dir / "report.html"
    result = read_result(result_path)
    if result.time.size < 2:
        raise ResultFileError(f"{result_path}: {result.time.size} committed samples; a report needs at least 2")
    validation = validation_rows(result, result_path)
    title = f"{result.metadata.get('scenario', '')} — {result_path.name}"
    sections = "".join(
        f'<h2>{html.escape(name)}</h2><img alt="{html.escape(name)}" src="data:image/png;base64,{png}">'
        for name, png in _figures(result)
    )
    page = (
        f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
        f"<style>{_CSS}</style></head><body><h1>{html.escape(title)}</h1>"
        f"{_summary(result, find_manifest(result.metadata.get('model_hash', ''), generated), generated)}"
        f"{_validation(validation)}{sections}</body></html>\n"
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    out.write_text(page, encoding="utf-8")
    return out
