"""Standard plots of a result: attitude, rates, joint angles, modal coordinates."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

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
