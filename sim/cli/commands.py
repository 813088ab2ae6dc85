"""What the ``csi`` subcommands share: the subparser with its help and example, the arguments that
recur (model, --set, --duration, signal and metric, the operating point), and the progress log.

Light on purpose: `csisynth.cli.parser` builds every parser from these without importing the
runtime; a command's module is loaded only when it runs (``target`` ``"module:function"``).
"""

from __future__ import annotations

import argparse
import math
import sys

from csisynth.modelgen.contract.errors import UsageError

__all__ = [
    "METRIC_HELP",
    "PLOT_SUFFIXES",
    "add_command",
    "band_option",
    "duration_option",
    "metric_options",
    "model_options",
    "operating_point_options",
    "output_option",
    "parse_band",
    "plot_option",
    "say",
    "set_option",
    "window_options",
]

# the choices are csisynth.analysis.jitter.METRIC_CHOICES, checked by the API (not imported here)
METRIC_HELP = "error index: the RMS of ape, mpe, rpe, stability or pde, or a peak: peak_to_peak, ape_max, rpe_peak"
# the figure formats of a plot option (matplotlib writes each by its file name's suffix)
PLOT_SUFFIXES = (".png", ".pdf", ".svg")
SET_HELP = (
    "override: <parameter>=V, initial.<state>=V, inputs.<input>=V, duration=S or integrator.<setting>=V (repeatable)"
)


def add_command(subparsers, name: str, target: str, help: str, example: str, description: str | None = None):
    """A subparser with its help, a description, an ``example:`` epilog and ``--quiet``; ``target``
    ``"module:function"`` in `csisynth.cli` runs it."""
    p = subparsers.add_parser(
        name,
        help=help,
        description=description or help,
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.set_defaults(target=target)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    return p


def output_option(
    p, flag: str, folder: bool, derive=None, suffixes: tuple[str, ...] = (), exclusive: bool = False, **kwargs
) -> None:
    """An option naming an output file (``folder`` False) or folder. `csisynth.cli.main` sets it, when not
    given, to ``derive(args)`` (a default that depends on other arguments, if any) and checks every one
    (`csisynth.modelgen.contract.outputs.check_output`) before the command starts: a file's name ends in
    one of ``suffixes`` (if any), and with ``exclusive`` an existing file is refused unless the command's
    ``--overwrite`` (added here if the command has none yet) is given."""
    p.add_argument(flag, **kwargs)
    if exclusive and p.get_default("overwrite") is None:
        p.add_argument("--overwrite", action="store_true", help="replace an existing output file")
    entry = (flag, folder, derive, suffixes, exclusive)
    p.set_defaults(outputs=(*(p.get_default("outputs") or ()), entry))


def plot_option(p, what: str) -> None:
    """--plot FILE: a figure of ``what`` (the help's words), one of `PLOT_SUFFIXES`, an existing one kept
    unless --overwrite (`output_option`)."""
    output_option(
        p,
        "--plot",
        False,
        suffixes=PLOT_SUFFIXES,
        exclusive=True,
        metavar="FILE.png",
        help=f"{what} (.png, .pdf or .svg)",
    )


def model_options(p, generated: bool = True) -> None:
    """--model (the TOML description) and --generated (the folder of generated code)."""
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    if generated:
        p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")


def set_option(p, help: str = SET_HELP) -> None:
    """--set KEY=VALUE, repeatable: one grammar for every command (csisynth.runtime.scenario)."""
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help=help)


def duration_option(p, help: str = "simulated time, s") -> None:
    p.add_argument("--duration", type=float, help=help)


def metric_options(p, metric_help: str = METRIC_HELP, ts_help: str = "stability time Ts, s (stability, pde)") -> None:
    """--metric (default rpe), --window and --ts."""
    p.add_argument("--metric", default="rpe", help=f"{metric_help} (default rpe)")
    window_options(p, ts_help)


def window_options(p, ts_help: str) -> None:
    p.add_argument("--window", type=float, default=2.0, help="window Δt, s (default 2)")
    p.add_argument("--ts", type=float, help=ts_help)


def operating_point_options(p) -> None:
    """The operating point of a linear analysis: --set, --at-result and --time (with --model, --generated)."""
    model_options(p)
    set_option(
        p,
        "operating point: initial.<state>=V, inputs.<input>=V or <parameter>=V (default nominal; "
        "with --scenario: any scenario override)",
    )
    p.add_argument("--at-result", metavar="RESULT.h5", help="linearise at the state of a simulation result ...")
    p.add_argument("--time", type=float, help="... at its last sample at or before this time, s")


def band_option(p) -> None:
    """--band LOWER:UPPER (Hz) of the stability margins."""
    p.add_argument(
        "--band",
        metavar="LOWER:UPPER",
        help="margins inside this band only, Hz (UPPER empty: to the Nyquist frequency); the nearly undamped "
        "modes in the loops outside it are named as excluded and left out of the spectral radius "
        "(e.g. 0.001: above the orbit-rate momentum dynamics)",
    )


def parse_band(text: str | None) -> tuple[float, float] | None:
    """``LOWER:UPPER`` Hz (UPPER may be empty: inf) as a pair; UsageError naming --band otherwise."""
    if text is None:
        return None
    lo, colon, hi = text.partition(":")
    try:
        band = (float(lo), float(hi) if hi.strip() else math.inf)
    except ValueError:
        band = None
    if not colon or band is None or not (math.isfinite(band[0]) and 0 <= band[0] < band[1]):
        raise UsageError(f"--band {text!r}: expected LOWER:UPPER in Hz with 0 <= LOWER < UPPER (UPPER may be empty)")
    return band


def say(args):
    """``log(message)`` to stderr, or nothing with --quiet."""
    return (lambda *_: None) if getattr(args, "quiet", False) else (lambda msg: print(msg, file=sys.stderr))
