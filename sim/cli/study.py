"""``csi validate``: the reference study's cases simulated, checked against its flight values, its figures redrawn."""

from __future__ import annotations

from pathlib import Path

from csisynth.api import models as api
from csisynth.cli.commands import say
from csisynth.modelgen.contract.errors import OutputExists
from csisynth.study import figures as study_figures
from csisynth.study import validation

__all__ = ["cmd_validate"]


def _refuse_earlier_files(folder: Path) -> None:
    """The result files and figures of an earlier csi validate in ``folder`` are kept without --overwrite."""
    names = [name for case in validation.CASES for name in (f"{case}.h5", *study_figures.FILES[case])]
    there = [name for name in names if (folder / name).exists()]
    if there:
        more = f" and {len(there) - 1} more of its files" if len(there) > 1 else ""
        raise OutputExists(f"--out {folder}: holds {there[0]}{more} already; --overwrite replaces them")


def cmd_validate(args) -> int:
    if not args.overwrite:
        _refuse_earlier_files(Path(args.out))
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
