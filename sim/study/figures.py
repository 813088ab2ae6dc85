"""The reference study's figures, redrawn from the validation runs (``csi validate``).

One PNG per figure of the study's results section, named after it: MLS antenna position
(Fig. 4), roll attitude and rate (Fig. 5), 2-s roll jitter (Fig. 6), HALOE elevation
(Fig. 7), pitch spectrum while HALOE tracks (Fig. 8), roll rate as the array drive starts
(Fig. 10) and with the drive as the only disturbance (Fig. 11). Display units as in the
study (deg, arcsec, arcsec/s, Hz).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from csisynth.analysis import jitter  # noqa: E402
from csisynth.modelgen.contract.descriptors import BlockDescriptor  # noqa: E402
from csisynth.runtime.results import Result  # noqa: E402
from csisynth.study.validation import ARCSEC, DEG, rate_psd, tracking_samples  # noqa: E402

# the files each case's figures are written to, in the order its function returns them
FILES = {
    "mls-scan": ("fig4_mls_antenna.png", "fig5_roll.png", "fig6_roll_jitter.png"),
    "haloe-sunrise": ("fig7_haloe_elevation.png", "fig8_pitch_spectrum.png"),
    "sad-start": ("fig10_sad_start.png",),
    "sad-steady": ("fig11_sad_steady.png",),
}


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _time_plot(path: Path, title: str, t: np.ndarray, panels: list[tuple[np.ndarray, str]]) -> Path:
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.6 * len(panels) + 0.5), sharex=True, squeeze=False)
    for ax, (y, label) in zip(axes[:, 0], panels):
        ax.plot(t, y, lw=0.8)
        ax.set_ylabel(label, fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def mls_scan(result: Result, out: Path) -> list[Path]:
    t = result.time
    roll = result.signal("bus.attitude.roll")
    centres, pp = jitter.windowed_peak_to_peak_about_trend(t, roll, 2.0)
    antenna, roll_file, jitter_file = FILES["mls-scan"]
    return [
        _time_plot(
            out / antenna,
            "Fig. 4: MLS antenna position",
            t,
            [(result.signal("mls.antenna.angle") * DEG, "antenna angle [deg]")],
        ),
        _time_plot(
            out / roll_file,
            "Fig. 5: roll response to the MLS scan (ACS off)",
            t,
            [
                ((roll - roll[0]) * ARCSEC, "roll attitude [arcsec]"),
                (result.signal("bus.rate.roll") * ARCSEC, "roll rate [arcsec/s]"),
            ],
        ),
        _time_plot(
            out / jitter_file,
            "Fig. 6: 2-s roll jitter (peak to peak about each window's trend)",
            centres,
            [(pp * ARCSEC, "jitter [arcsec]")],
        ),
    ]


def haloe_sunrise(result: Result, blocks: Sequence[BlockDescriptor], out: Path) -> list[Path]:
    t = result.time
    elevation, spectrum = FILES["haloe-sunrise"]
    files = [
        _time_plot(
            out / elevation,
            "Fig. 7: HALOE elevation, sunrise sequence",
            t,
            [(result.signal("haloe.elevation") * DEG, "elevation [deg]")],
        )
    ]
    tracking = tracking_samples(result, blocks)
    fig, ax = plt.subplots(figsize=(9, 3.6))
    if np.count_nonzero(tracking) > 16:
        ax.semilogy(*rate_psd(t[tracking], result.signal("bus.rate.pitch")[tracking] * ARCSEC), lw=0.8)
        for f_zeps in (0.8, 0.9):
            ax.axvline(f_zeps, color="0.5", ls=":", lw=0.8)
    ax.set_xlim(0, 5)
    ax.set_xlabel("frequency [Hz] (dotted: ZEPS boom 0.8, 0.9 Hz)")
    ax.set_ylabel("pitch rate PSD [(arcsec/s)^2/Hz]", fontsize=9)
    ax.grid(alpha=0.3)
    fig.suptitle("Fig. 8: pitch rate while HALOE tracks the sun", fontsize=10)
    return files + [_save(fig, out / spectrum)]


def _roll_rate_figure(case: str, title: str):
    """The figure of an array-drive case: the roll rate over the run."""

    def figure(result: Result, out: Path) -> list[Path]:
        return [
            _time_plot(
                out / FILES[case][0],
                title,
                result.time,
                [(result.signal("bus.rate.roll") * ARCSEC, "roll rate [arcsec/s]")],
            )
        ]

    return figure


sad_start = _roll_rate_figure("sad-start", "Fig. 10: roll rate as the solar-array drive starts")
sad_steady = _roll_rate_figure("sad-steady", "Fig. 11: roll rate, the array drive the only disturbance")


FIGURES = {"mls-scan": mls_scan, "haloe-sunrise": haloe_sunrise, "sad-start": sad_start, "sad-steady": sad_steady}
