"""``csi tune``: tune parameters against a jitter metric of a scenario run (`csisynth.api.tune`)."""

from __future__ import annotations

from csisynth.analysis.jitter import report_metric
from csisynth.api import metrics, models
from csisynth.cli.commands import say

__all__ = ["cmd_tune"]


def cmd_tune(args) -> int:
    plant = models.generate(args.model, args.generated, log=say(args))
    result = metrics.tune(
        plant,
        args.scenario,
        args.signal,
        args.tune,
        metric=args.metric,
        window=args.window,
        ts=args.ts,
        duration=args.duration,
        overrides=args.set,
        model=args.model,
        max_iter=args.max_iter,
        progress=not args.quiet,
    )
    print(result.format(report_metric(args.metric), args.signal))
    print("tuned values: " + " ".join(f"--set {lab}={v:.10g}" for lab, v in zip(result.labels, result.tuned)))
    return 0
