"""Plots of a Monte Carlo table: per metric, the histogram and the empirical CDF of the completed runs."""

from __future__ import annotations

import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from csisynth.batch.statistics import CONFIDENCE, statistics  # noqa: E402
from csisynth.batch.table import BatchTable  # noqa: E402


def figure_name(metric: str) -> str:
    """The PNG file name of a metric (``mls.los[2]:rms`` -> ``mls.los_2_rms.png``)."""
    return re.sub(r"[^A-Za-z0-9.-]+", "_", metric).strip("_") + ".png"


def metric_figures(table: BatchTable, folder: str | Path, confidence: float = CONFIDENCE) -> list[Path]:
    """One PNG per metric in ``folder``: the histogram and the empirical CDF of its completed runs,
    with each percentile's estimate and its order-statistic bounds at ``confidence``.

    Returns
    -------
    list of Path
        The figures written, in the order of the table's metrics (a metric without completed runs has none).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name in table.metrics:
        values = np.sort(table.columns[name][table.completed])
        if not values.size:
            continue
        unit = table.units[name]
        s = statistics(values, confidence=confidence)
        fig, (hist, cdf) = plt.subplots(1, 2, figsize=(10, 3.8))
        hist.hist(values, bins="auto", color="tab:blue", alpha=0.8)
        hist.set_ylabel("runs")
        cdf.step(values, np.arange(1, values.size + 1) / values.size, where="post", color="tab:blue", lw=1)
        cdf.set_ylabel("fraction of runs <= value")
        for q, color in zip(s.percentiles, ("tab:green", "tab:orange", "tab:red")):
            for ax in (hist, cdf):
                ax.axvline(q.estimate, color=color, lw=1, label=f"p{q.level:g} {q.estimate:.4g}")
                ax.axvspan(
                    *(q.lower if np.isfinite(q.lower) else q.estimate, q.upper if np.isfinite(q.upper) else q.estimate),
                    color=color,
                    alpha=0.15,
                )
        for ax in (hist, cdf):
            ax.set_xlabel(f"{name} [{unit}]")
            ax.grid(alpha=0.3)
        cdf.legend(fontsize=7, loc="lower right", title=f"bands: {confidence:.0%} bounds", title_fontsize=7)
        fig.suptitle(f"{table.attrs['scenario']}: {name}, {values.size} completed runs", fontsize=10)
        fig.tight_layout()
        path = folder / figure_name(name)
        if path in paths:  # two names that differ only in punctuation
            path = path.with_name(f"{path.stem}-{len(paths)}.png")
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    return paths
