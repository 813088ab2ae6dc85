"""``csi tune``: tune parameters against a jitter metric of a scenario run (`csisynth.api.tune`)."""

from __future__ import annotations

from csisynth.analysis import environment as env
from csisynth.analysis.jitter import report_metric
from csisynth.api import linear, metrics, models
from csisynth.cli.commands import parse_band, say
from csisynth.modelgen.contract.errors import UsageError

__all__ = ["cmd_tune"]


def _frequency(args, plant) -> int:
    environment = env.Environment(tuple(env.read_psd(t) for t in args.psd), tuple(env.parse_line(t) for t in args.line))
    if not environment.inputs:
        environment = linear.description_environment(args.model)
    if not environment.inputs:
        raise UsageError(
            "--domain frequency needs a disturbance environment: --psd INPUT=FILE or --line INPUT=HZ:AMP, or "
            "[[environment]] tables in the description"
        )
    result = linear.tune_frequency(
        plant,
        args.signal,
        args.tune,
        environment,
        metric=args.metric,
        window=args.window,
        ts=args.ts,
        requirements=args.require,
        overrides=args.set,
        max_iter=100 if args.max_iter is None else args.max_iter,
        scenario=args.scenario,
        duration=args.duration,
        model=args.model,
        operating_points=[[kv for kv in at.split(",") if kv.strip()] for at in args.at],
        robust=args.robust,
        band=parse_band(args.band),
        quantisation=args.quantisation,
    )
    print(result.format(plant))
    return 0


def cmd_tune(args) -> int:
    plant = models.generate(args.model, args.generated, log=say(args))
    if args.domain == "frequency":
        return _frequency(args, plant)
    if args.require or args.psd or args.line or args.at or args.band or args.quantisation:
        raise UsageError("--require, --psd, --line, --at, --band and --quantisation need --domain frequency")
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
        max_iter=30 if args.max_iter is None else args.max_iter,
        progress=not args.quiet,
    )
    print(result.format(report_metric(args.metric), args.signal))
    print("tuned values: " + " ".join(f"--set {lab}={v:.10g}" for lab, v in zip(result.labels, result.tuned)))
    return 0
