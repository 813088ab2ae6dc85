"""``csi margins``: stability margins of the sampled closed loop, broken at its actuators or sensors."""

from __future__ import annotations

from csisynth.analysis import linear
from csisynth.api import linear as linear_api
from csisynth.api import models
from csisynth.cli.commands import parse_band, say

__all__ = ["cmd_margins"]


def cmd_margins(args) -> int:
    plant = models.generate(args.model, args.generated, log=say(args))
    result = linear_api.margins(
        plant,
        args.loop,
        overrides=args.set,
        result=args.at_result,
        time=args.time,
        band=parse_band(args.band),
        sensors=args.sensors,
    )
    print(f"{plant.name}: sampled closed loop, hyper-period {result.dt:g} s, broken at each loop below")
    if note := linear.surrogate_note(plant):
        print(note)
    print(result.format())
    if args.plot:
        from csisynth.report.margin_plots import plot_margins  # noqa: PLC0415  (matplotlib: --plot only)

        plot_margins(result, args.plot, args.chart)
    return 0
