"""``csi margins``: stability margins of the sampled closed loop, broken at its actuators.

A thin layer over `csisynth.analysis.margins.margins`; wired into the ``csi`` parser by ``register(sub)``.
The plant and the operating point come from the shared linear-analysis options (``--model``,
``--generated``, ``--set``, ``--at-result``, ``--time``) of `csisynth.cli.linear`.
"""

from __future__ import annotations

from csisynth.analysis import margins
from csisynth.cli import linear as linear_cli
from csisynth.cli.commands import add_command


def cmd_margins(args) -> int:
    plant = linear_cli._plant_for(args)
    result = margins.margins(plant, linear_cli._op(plant, args), args.loop)
    print(f"{plant.name}: sampled closed loop, hyper-period {result.dt:g} s, broken at each actuator")
    print(result.format())
    if args.plot:
        margins.plot_margins(result, args.plot, args.chart)
    return 0


def register(subparsers) -> None:
    """Add ``margins`` to the ``csi`` subparsers."""
    p = add_command(
        subparsers,
        "margins",
        cmd_margins,
        "stability margins of each control loop: gain, phase, disk margins, |S| and |T| peaks",
        "csi margins --loop acs.output --plot margins.png",
    )
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--set", action="append", metavar="LABEL=VALUE", help="operating point: a state or parameter value")
    p.add_argument("--at-result", metavar="RESULT.h5", help="linearise at the state of a simulation result ...")
    p.add_argument("--time", type=float, help="... at its last sample at or before this time, s")
    p.add_argument(
        "--loop",
        action="append",
        metavar="BLOCK.output[i]",
        help="break at this held block output (repeatable; default every block output acting in a closed loop)",
    )
    p.add_argument("--plot", metavar="FILE.png", help="Nyquist (or Nichols) chart and |S|, |T| against frequency")
    p.add_argument("--chart", choices=("nyquist", "nichols"), default="nyquist", help="with --plot (default nyquist)")
