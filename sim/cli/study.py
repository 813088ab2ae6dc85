"""``csi validate``: the reference study's cases simulated, checked against its flight values, its figures redrawn."""

from __future__ import annotations

from pathlib import Path

from csisynth.api import models as api
from csisynth.cli.commands import say
from csisynth.modelgen.contract.outputs import refuse_earlier_files
from csisynth.study import figures as study_figures
from csisynth.study import validation

__all__ = ["cmd_validate"]


def cmd_validate(args) -> int:
    if not args.overwrite:  # the result files and figures of an earlier csi validate
        names = [name for case in validation.CASES for name in (f"{case}.h5", *study_figures.FILES[case])]
        refuse_earlier_files(args.out, names)
    plant = api.generate(args.model, args.generated, log=say(args))
    for case, reduce in validation.CASES.items():
        out = Path(args.out) / f"{case}.h5"
        sc = api.scenario(case, args.model, duration=args.duration)
        api.simulate(plant, sc, out=out, overwrite=True, progress=not args.quiet, log=say(args), keep=False)
        arguments = validation.case_arguments(case, api.read_result(out), plant.blocks)
        print(validation.format_checks(case, reduce(*arguments), out))
        files = study_figures.FIGURES[case](*arguments, Path(args.out))
        say(args)(f"{case}: {', '.join(f.name for f in files)} -> {args.out}")
    return 0
