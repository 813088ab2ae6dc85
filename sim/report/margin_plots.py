"""Charts of the stability margins (`csisynth.analysis.margins`): Nyquist or Nichols loci, |S| and |T|.

Its own module so that `csi margins` without ``--plot`` does not import matplotlib.
"""

from __future__ import annotations

import math

import numpy as np
from matplotlib.figure import Figure

from csisynth.analysis.margins import Margins
from csisynth.modelgen.contract.outputs import make_parent
from csisynth.runtime.plant import PlantError


def plot_margins(result: Margins, path, chart: str = "nyquist") -> None:
    """PNG: the characteristic loci of L per loop (``chart`` "nyquist": Re/Im with the critical point
    -1 and the unit circle; "nichols": gain in dB against phase in degrees, the critical point at
    (-180°, 0 dB)), and σ̄ of S and T per loop and at all breaks together, in dB against frequency in Hz."""
    if chart not in ("nyquist", "nichols"):
        raise PlantError(f"chart must be 'nyquist' or 'nichols', got {chart!r}")
    fig = Figure(figsize=(13, 5.5))
    ax_l, ax_s = fig.subplots(1, 2)
    f = result.omega / (2 * math.pi)
    pos = f > 0
    for k, (name, loci) in enumerate(result.loci.items()):
        color = f"C{k % 10}"
        for b, ell in enumerate(loci.T):
            ok = np.isfinite(ell)
            label = name if b == 0 else None
            if chart == "nyquist":
                for sign in (1, -1):  # negative frequencies: the conjugate locus
                    ax_l.plot(
                        ell.real[ok],
                        sign * ell.imag[ok],
                        color=color,
                        lw=1,
                        alpha=1 if sign > 0 else 0.35,
                        label=label if sign > 0 else None,
                    )
            else:
                phase = np.degrees(np.unwrap(np.angle(ell[ok])))
                phase -= 360 * np.round((phase[-1] + 180) / 360) if phase.size else 0
                ax_l.plot(phase, 20 * np.log10(np.abs(ell[ok])), color=color, lw=1, label=label)
        ax_s.semilogx(f[pos], 20 * np.log10(result.sigma_s[name][pos]), color=color, label=f"|S| {name}")
        ax_s.semilogx(f[pos], 20 * np.log10(result.sigma_t[name][pos]), color=color, ls="--", label=f"|T| {name}")
    if len(result.loci) > 1:
        ax_s.semilogx(f[pos], 20 * np.log10(result.sigma_s["all"][pos]), color="k", label="σ̄(S), all")
        ax_s.semilogx(f[pos], 20 * np.log10(result.sigma_t["all"][pos]), color="k", ls="--", label="σ̄(T), all")
    if chart == "nyquist":
        t = np.linspace(0, 2 * math.pi, 361)
        ax_l.plot(np.cos(t), np.sin(t), color="0.6", lw=0.8)
        ax_l.plot([-1], [0], "r+", ms=12)
        ax_l.set(xlim=(-3, 2), ylim=(-2.5, 2.5), xlabel="Re L", ylabel="Im L", aspect="equal")
        ax_l.set_title("Nyquist: characteristic loci of L at each break")
    else:
        ax_l.plot([-180], [0], "r+", ms=12)
        ax_l.set(xlabel="phase of L [deg]", ylabel="|L| [dB]", ylim=(-40, 40))
        ax_l.set_title("Nichols: characteristic loci of L at each break")
    ax_s.set(xlabel="frequency [Hz]", ylabel="[dB]")
    ax_s.set_title(f"sensitivity and complementary sensitivity (hyper-period {result.dt:g} s)")
    for ax in (ax_l, ax_s):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(make_parent(path), dpi=110)


def plot_tuning(before: Margins, after: Margins, jitter: dict, path, unit: str = "rad") -> None:
    """PNG of a tuning's before and after: |S| and |T| (dB) against frequency (Hz) at each loop of the
    margins ``before`` and ``after`` (the same loops and band), and the jitter figures ``jitter``
    ({case label: (before, after)}, output units, e.g. the RMS at each operating point and under each
    line), as paired bars on a log scale (``unit`` on their axis)."""
    fig = Figure(figsize=(13, 5.5))
    ax_s, ax_j = fig.subplots(1, 2)
    for k, name in enumerate(after.loci):
        color = f"C{k % 10}"
        for result, style, tag in ((before, ":", "before"), (after, "-", "after")):
            f = result.omega / (2 * math.pi)
            pos = f > 0
            ax_s.semilogx(
                f[pos], 20 * np.log10(result.sigma_s[name][pos]), color=color, ls=style, label=f"|S| {name} {tag}"
            )
        f = after.omega / (2 * math.pi)
        pos = f > 0
        ax_s.semilogx(f[pos], 20 * np.log10(after.sigma_t[name][pos]), color=color, ls="--", label=f"|T| {name} after")
        fb = before.omega / (2 * math.pi)
        ax_s.semilogx(
            fb[fb > 0],
            20 * np.log10(before.sigma_t[name][fb > 0]),
            color=color,
            ls="-.",
            lw=0.8,
            label=f"|T| {name} before",
        )
    ax_s.set(xlabel="frequency [Hz]", ylabel="[dB]", ylim=(-40, 10))
    ax_s.set_title("sensitivity S and complementary sensitivity T at each loop, before and after")
    names = list(jitter)
    x = np.arange(len(names))
    ax_j.bar(x - 0.2, [jitter[n][0] for n in names], 0.4, label="before", color="0.6")
    ax_j.bar(x + 0.2, [jitter[n][1] for n in names], 0.4, label="after", color="C0")
    ax_j.set_yscale("log")
    ax_j.set_ylabel(f"[{unit}]")
    ax_j.set_xticks(x, names, rotation=30, ha="right", fontsize=8)
    ax_j.set_title("jitter before and after")
    for ax in (ax_s, ax_j):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
