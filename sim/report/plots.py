"""Standard plots of a result (attitude, rates, joint angles, modal coordinates) and a Bode plot."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402

from csisynth.analysis.linear import InteractionTable  # noqa: E402
from csisynth.modelgen.contract.outputs import make_parent  # noqa: E402
from csisynth.runtime.plant import PlantError  # noqa: E402
from csisynth.runtime.results import Result  # noqa: E402

ARCSEC = 180 / np.pi * 3600
# (signal label or suffix, display scale, display unit)
PANELS = [
    ("bus.attitude", 180 / np.pi, "deg"),
    ("bus.rate", ARCSEC, "arcsec/s"),
    (".angle", 180 / np.pi, "deg"),
    (".eta", 1.0, "m kg^0.5"),
    ("system.angular_momentum", 1.0, "N m s"),
]


def _figure(result: Result, labels: list[str], scale: float, unit: str, path: Path) -> Path:
    fig, axes = plt.subplots(len(labels), 1, figsize=(9, 2.2 * len(labels) + 0.6), sharex=True, squeeze=False)
    for ax, label in zip(axes[:, 0], labels):
        y = np.atleast_2d(result.signals[label].T).T * scale
        ax.plot(result.time, y, lw=0.8)
        ax.set_ylabel(f"{label}\n[{unit}]", fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(f"{result.metadata.get('scenario', '')}: {path.stem}", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_result(result: Result, out_dir: Path) -> list[Path]:
    """Write one PNG per panel kind into ``out_dir``; returns the files."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for key, scale, unit in PANELS:
        labels = [lab for lab in result.signals if lab == key or (key.startswith(".") and lab.endswith(key))]
        if labels:
            name = key.strip(".").replace(".", "_")
            files.append(_figure(result, labels[:6], scale, unit, out_dir / f"{name}.png"))
    return files


def plot_bode(omega, h, path, label: str, overlay=None) -> None:
    """Bode plot (Hz, dB, deg) of the response ``h`` at ``omega`` (rad/s) to a PNG; ``overlay``:
    (time in s, samples, name) of a simulated signal whose Welch PSD to draw on a second axis."""
    f = np.asarray(omega) / (2 * np.pi)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    ax_m.semilogx(f, 20 * np.log10(np.abs(h)), label=label)
    ax_m.set_ylabel("magnitude [dB]")
    ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(h))))
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    if overlay is not None:
        time, y, name = overlay
        if y.ndim != 1:
            raise PlantError(f"--signal {name!r} is a vector; give one component, e.g. {name}[0]")
        fw, p = signal.welch(y - y.mean(), fs=1 / np.mean(np.diff(time)), nperseg=min(4096, y.size))
        twin = ax_m.twinx()
        twin.semilogx(fw[1:], 10 * np.log10(p[1:]), color="C1", alpha=0.7, label=f"Welch PSD of {name}")
        twin.set_ylabel("PSD [dB re 1 unit²/Hz]")
        twin.legend(loc="lower left")
    ax_m.legend(loc="upper right")
    ax_m.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(make_parent(path), dpi=120)
    plt.close(fig)


def plot_interaction(table: InteractionTable, path: Path) -> None:
    """Heat map of log10 APE rms (arcsec) per source and LOS component, PNG."""
    val = table.ape_rms * ARCSEC
    fig, ax = plt.subplots(figsize=(1.2 * len(table.outputs) + 3, 0.45 * len(table.sources) + 2))
    im = ax.imshow(np.log10(np.maximum(val, 1e-30)), cmap="viridis", aspect="auto")
    ax.set_xticks(range(len(table.outputs)), table.outputs, rotation=45, ha="right")
    ax.set_yticks(range(len(table.sources)), table.sources)
    for i in range(val.shape[0]):
        for j in range(val.shape[1]):
            ax.text(j, i, f"{val[i, j]:.2g}", ha="center", va="center", color="w", fontsize=7)
    fig.colorbar(im, ax=ax, label="log10 APE rms [arcsec] (unit white noise)")
    ax.set_title("source -> line of sight (flexible modes)")
    fig.tight_layout()
    fig.savefig(make_parent(path), dpi=120)
    plt.close(fig)
