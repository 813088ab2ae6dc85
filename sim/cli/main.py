"""The ``csi`` command: parse (`csisynth.cli.parser`), run the command's function, report errors.

Exit codes: 0 success, 1 run failure (solver, compiler: `RunFailure`), 2 user error (`UserError`,
one line on stderr); ``--debug`` shows the traceback.
"""

from __future__ import annotations

import importlib
import sys

from csisynth.cli.parser import build_parser
from csisynth.modelgen.contract.errors import RunFailure, UserError

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    module, _, function = args.target.partition(":")
    try:
        return getattr(importlib.import_module(f"csisynth.cli.{module}"), function)(args)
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


if __name__ == "__main__":
    sys.exit(main())
