"""``csi montecarlo``: a scenario run many times with dispersed parameters and initial states.

User errors are one line before any run starts; failed runs make it exit 1 once everything is written.
"""

from __future__ import annotations

from pathlib import Path

from csisynth.api import batch as batch_api
from csisynth.api import models
from csisynth.batch.montecarlo import TABLE
from csisynth.batch.table import format_summary
from csisynth.cli.commands import say
from csisynth.runtime.run import SimulationError

__all__ = ["cmd_montecarlo"]


def cmd_montecarlo(args) -> int:
    plant = models.generate(args.model, args.generated, log=say(args))
    out = Path(args.out or f"out/{args.name}-montecarlo")
    table = batch_api.montecarlo(
        plant,
        args.name,
        args.vary,
        args.metric or [],
        out,
        runs=args.runs,
        seed=args.seed,
        workers=args.workers,
        window=args.window,
        ts=args.ts,
        duration=args.duration,
        overrides=args.set,
        model=args.model,
        keep_runs=args.keep_runs,
        overwrite=args.overwrite,
        progress=not args.quiet,
        log=say(args),
    )
    path = out.resolve() / TABLE
    print(format_summary(table))
    say(args)(f"table -> {path} and {path.with_suffix('.csv').name}")
    failed = (table.columns["status"] == "failed").nonzero()[0]
    if failed.size:
        first = failed[0]
        raise SimulationError(
            f"{failed.size} of {args.runs} runs failed (run {first}: "
            f"{table.columns['message'][first]}); see their status in {path}"
        )
    return 0
