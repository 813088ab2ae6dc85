"""``csi generate`` and ``csi scenarios``: compile a model, list its scenarios."""

from __future__ import annotations

from csisynth.api import models as api
from csisynth.cli.commands import say

__all__ = ["cmd_generate", "cmd_scenarios"]


def cmd_generate(args) -> int:
    api.generate(args.model, args.out, force=args.force, log=say(args))
    return 0


def cmd_scenarios(args) -> int:
    for sc in api.scenarios(args.model).values():
        print(f"{sc.name:16s} {sc.duration:8.1f} s  {sc.description}")
    return 0
