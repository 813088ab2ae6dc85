"""``csi generate``, ``csi scenarios``, ``csi simulate`` and ``csi validate``: compile a model, run its scenarios."""

from __future__ import annotations

from pathlib import Path

from csisynth import api
from csisynth.cli.commands import say
from csisynth.report.plots import plot_result
from csisynth.study import figures as study_figures
from csisynth.study import validation

__all__ = ["cmd_generate", "cmd_scenarios", "cmd_simulate", "cmd_validate"]


def cmd_generate(args) -> int:
    api.generate(args.model, args.out, force=args.force, log=say(args))
    return 0


def cmd_scenarios(args) -> int:
    for sc in api.scenarios(args.model).values():
        print(f"{sc.name:16s} {sc.duration:8.1f} s  {sc.description}")
    return 0


def cmd_simulate(args) -> int:
    plant = api.generate(args.model, args.generated, log=say(args))
    sc = api.scenario(args.name, args.model, args.set, args.duration)
    out = Path(args.out or f"out/{sc.name}.h5")
    api.simulate(plant, sc, out=out, overwrite=args.overwrite, progress=not args.quiet, log=say(args))
    if args.plots:
        files = plot_result(api.read_result(out), Path(args.plots))
        say(args)(f"{len(files)} plots -> {args.plots}")
    return 0


def cmd_validate(args) -> int:
    plant = api.generate(args.model, args.generated, log=say(args))
    for case, reduce in validation.CASES.items():
        out = Path(args.out) / f"{case}.h5"
        sc = api.scenario(case, args.model, duration=args.duration)
        api.simulate(plant, sc, out=out, overwrite=True, progress=not args.quiet, log=say(args))
        arguments = validation.case_arguments(case, api.read_result(out), plant.blocks)
        print(validation.format_checks(case, reduce(*arguments), out))
        files = study_figures.FIGURES[case](*arguments, Path(args.out))
        say(args)(f"{case}: {', '.join(f.name for f in files)} -> {args.out}")
    return 0
