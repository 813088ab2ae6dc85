"""The ``csi`` command: parse (`csisynth.cli.parser`), run the command's function, report errors.

Exit codes: 0 success, 1 run failure (solver, compiler: `RunFailure`), 2 user error (`UserError`,
one line on stderr), 130 interrupted, 141 stdout's reader gone; ``--debug`` shows the traceback.
"""

from __future__ import annotations

import gc
import importlib
import os
import sys

from csisynth.cli.parser import build_parser
from csisynth.modelgen.contract.errors import RunFailure, UserError
from csisynth.modelgen.contract.outputs import check_output

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    """Run ``csi`` with ``argv`` (None: the process's arguments, as the console command runs it).

    Parameters
    ----------
    argv : list of str, optional
        The arguments after ``csi``.

    Returns
    -------
    int
        The exit code (the module doc).
    """
    args = build_parser().parse_args(argv)
    module, _, function = args.target.partition(":")
    try:
        _check_outputs(args)
        return _imported(f"csisynth.cli.{module}", function, freeze=argv is None)(args)
    except UserError as exc:  # before RunFailure: a missing compiler is both
        if args.debug:
            raise
        print(f"csi: error: {exc}", file=sys.stderr)
        return 2
    except RunFailure as exc:
        if args.debug:
            raise
        print(f"csi: failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("csi: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout left (csi export --out - | head): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # nor at the exit's flush
        return 141  # as the shell reports a command its pipe's reader left (128 + SIGPIPE)


def _imported(module: str, function: str, freeze: bool):
    """``module.function``, imported with the cyclic garbage collector paused: importing the runtime
    (NumPy, SciPy, CasADi, h5py) makes some 10^5 objects, none of them garbage, and the collections
    they set off took 0.04-0.06 s of a 1-s `csi simulate` (8 full passes of the second generation).
    With ``freeze`` (the console command, whose process is the command's alone) the objects that exist
    then are frozen (:func:`gc.freeze`): the collector passes over them no more. A caller's own process
    (``main(argv)`` from Python, the tests) keeps its collector as it was."""
    if module in sys.modules:
        return getattr(sys.modules[module], function)
    enabled = gc.isenabled()
    gc.disable()
    try:
        return getattr(importlib.import_module(module), function)
    finally:
        if enabled:
            if freeze:
                gc.freeze()
            gc.enable()


def _check_outputs(args) -> None:
    """Fill in the derived defaults of the command's output options and check every output location
    (one line naming the option and the path: `csisynth.cli.commands.output_option`) before the command
    does any work; '-' is stdout."""
    for flag, folder, derive, suffixes, exclusive in getattr(args, "outputs", ()):
        dest = flag.lstrip("-").replace("-", "_")
        if getattr(args, dest) is None and derive is not None:
            setattr(args, dest, derive(args))
        value = getattr(args, dest)
        if value is not None and value != "-":
            check_output(value, flag, folder, suffixes, overwrite=not exclusive or args.overwrite)


if __name__ == "__main__":
    sys.exit(main())
