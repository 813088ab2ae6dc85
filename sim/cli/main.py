"""The ``csi`` command.

Exit codes: 0 success, 1 run failure (solver, compiler), 2 user error. A user error is
one line on stderr; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from csisynth.cli.batch import register as register_batch_commands
from csisynth.cli.commands import add_command
from csisynth.cli.linear import register as register_linear_commands
from csisynth.cli.results import register as register_result_commands
from csisynth.cli.tune import register as register_tune_commands
from csisynth.report.compare import ComparisonError
from csisynth.runtime.plant import PlantError
from csisynth.runtime.results import ResultFileError, UnknownSignalError
from csisynth.runtime.run import SimulationError
from csisynth.runtime.scenario import ScenarioError

EPILOG = """examples:
  csi generate                              compile the embedded UARS model into generated/
  csi generate my_craft.toml --out build/   compile your own spacecraft
  csi modes                                 modal table of every flexible body
  csi scenarios                             list the named scenarios
  csi validate                              the reference study's flight values vs simulation
  csi simulate mls-scan --duration 100 --out out/mls.h5 --set bus.mass=2100
  csi report out/mls.h5                     an HTML page of a run
  csi compare out/mls.h5 flight.csv --map bus.rate[0]=roll_rate
  csi export out/mls.h5 --signals bus.rate --out rates.csv
  csi montecarlo mls-scan --duration 20 --runs 8 --vary bus.mass=normal:2% --metric bus.rate[0]:rms
  csi tune all-payloads --duration 30 --signal bus.attitude[0] --tune acs.gain[9]=500:10000
"""

USER_ERRORS = (PlantError, ScenarioError, ResultFileError, UnknownSignalError, ComparisonError, FileExistsError)


def _default_model() -> Path:
    from csisynth.modelgen.embedded import default_model

    return default_model()


def _model_arg(value: str | None) -> Path:
    return Path(value) if value else _default_model()


def _load_craft(path: Path):
    from csisynth.modelgen.description import spec

    return spec.load(path)


def cmd_generate(args) -> int:
    from csisynth.modelgen.compiler import codegen

    craft = _load_craft(_model_arg(args.model))
    codegen.generate(craft, args.out, force=args.force, log=_say(args))
    return 0


def cmd_modes(args) -> int:
    from csisynth.modelgen.structure.modal_table import format_modes

    path = _model_arg(args.model)
    bodies = _load_craft(path).flexible_bodies if path.suffix.lower() == ".toml" else (_modal_file(path, args),)
    print(format_modes(bodies) if bodies else f"{path}: no flexible bodies")
    return 0


def _modal_file(path: Path, args):
    """A flexible body straight from a modal-data file (NASTRAN .op2/.op4/.pch or .npz)."""
    from csisynth.modelgen.contract.errors import ModelError
    from csisynth.modelgen.description.spec import FlexibleBody
    from csisynth.modelgen.structure import modal_io

    nastran = path.suffix.lower() in modal_io.NASTRAN_SUFFIXES
    if nastran and not args.attachment:
        raise ModelError(str(path), "--attachment", "a NASTRAN file needs the grid id it is cantilevered at")
    grids = {"attachment": args.attachment} if nastran else {}
    modal = modal_io.load(
        path,
        key="modal data",
        source=str(path),
        grids=grids,
        attachment=args.attachment,
        length_scale=1.0,
        mass_scale=1.0,
    )
    return FlexibleBody(path.stem, modal.truncated(args.max_frequency), str(path))


def _plant_for(args):
    """Generate the model if its code is missing or stale, then load it."""
    from csisynth.modelgen.compiler import codegen
    from csisynth.runtime.plant import Plant

    model = _model_arg(args.model)
    craft = _load_craft(model)
    return Plant(codegen.generate(craft, args.generated, log=_say(args))), model


def cmd_scenarios(args) -> int:
    from csisynth.runtime.scenario import load_scenarios, scenarios_file

    for sc in load_scenarios(scenarios_file(_model_arg(args.model))).values():
        print(f"{sc.name:16s} {sc.duration:8.1f} s  {sc.description}")
    return 0


def cmd_simulate(args) -> int:
    from csisynth.runtime.scenario import named_scenario
    from csisynth.runtime.session import run_scenario

    plant, model = _plant_for(args)
    sc = named_scenario(model, args.name, args.set, args.duration)
    out = Path(args.out or f"out/{sc.name}.h5")
    run_scenario(plant, sc, out, overwrite=args.overwrite, progress=not args.quiet, log=_say(args), keep=False)
    if args.plots:
        from csisynth.report.plots import plot_result
        from csisynth.runtime.results import read_result

        files = plot_result(read_result(out), Path(args.plots))
        _say(args)(f"{len(files)} plots -> {args.plots}")
    return 0


def cmd_validate(args) -> int:
    from csisynth.runtime.results import read_result
    from csisynth.runtime.scenario import named_scenario
    from csisynth.runtime.session import run_scenario
    from csisynth.study import figures as study_figures
    from csisynth.study import validation

    plant, model = _plant_for(args)
    for case, reduce in validation.CASES.items():
        sc = named_scenario(model, case, duration=args.duration)
        out = Path(args.out) / f"{case}.h5"
        run_scenario(plant, sc, out, overwrite=True, progress=not args.quiet, log=_say(args), keep=False)
        arguments = validation.case_arguments(case, read_result(out), plant.blocks)
        print(validation.format_checks(case, reduce(*arguments), out))
        files = study_figures.FIGURES[case](*arguments, Path(args.out))
        _say(args)(f"{case}: {', '.join(f.name for f in files)} -> {args.out}")
    return 0


def _say(args):
    return (lambda *_: None) if getattr(args, "quiet", False) else (lambda msg: print(msg, file=sys.stderr))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="csi",
        description="csisynth: flexible multi-payload spacecraft model compiler and jitter analysis",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)

    def add(name, func, help, example):
        return add_command(sub, name, func, help, example)

    p = add(
        "generate",
        cmd_generate,
        "generate and compile C code for a spacecraft description",
        "csi generate my_craft.toml --out generated",
    )
    p.add_argument("model", nargs="?", help="TOML description (default: the embedded UARS)")
    p.add_argument("--out", default="generated", help="output folder (default: generated)")
    p.add_argument("--force", action="store_true", help="regenerate even when up to date")

    p = add(
        "modes",
        cmd_modes,
        "print the modes of every flexible body of a model, or of one modal-data file",
        "csi modes modelgen/data/uars/solar_array.op4 --attachment 1",
    )
    p.add_argument("model", nargs="?", help="TOML description (default: the embedded UARS), or a .op2/.op4/.pch/.npz")
    p.add_argument("--attachment", type=int, help="for a NASTRAN file: the grid id it is cantilevered at")
    p.add_argument("--max-frequency", type=float, default=16.0, help="modes kept, Hz (default 16)")

    p = add("scenarios", cmd_scenarios, "list the named scenarios of a model", "csi scenarios")
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")

    p = add(
        "simulate",
        cmd_simulate,
        "run a named scenario and stream its outputs to HDF5",
        "csi simulate mls-scan --duration 100 --out out/mls.h5 --set bus.mass=3000",
    )
    p.add_argument("name", help="scenario name (see 'csi scenarios')")
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--duration", type=float, help="simulated time, s")
    p.add_argument("--out", help="result file (default: out/<scenario>.h5)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing result file")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter or setting")
    p.add_argument("--plots", metavar="DIR", help="also write the standard plots (PNG) into DIR")
    p = add(
        "validate",
        cmd_validate,
        "run the reference study's cases and compare with its flight values",
        "csi validate --out out/validate",
    )
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--out", default="out/validate", help="folder for the result files (default: out/validate)")
    p.add_argument("--duration", type=float, help="shorter runs than the study's, s (for a quick look)")

    register_linear_commands(sub)
    register_result_commands(sub)
    register_tune_commands(sub)
    register_batch_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    from csisynth.modelgen.contract.errors import CompilerNotFound, ModelError, ToolchainError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ModelError, CompilerNotFound, *USER_ERRORS) as exc:
        if args.debug:
            raise
        print(f"csi: error: {exc}", file=sys.stderr)
        return 2
    except (SimulationError, ToolchainError) as exc:
        if args.debug:
            raise
        print(f"csi: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("csi: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
