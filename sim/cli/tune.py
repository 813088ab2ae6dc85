"""``csi`` subcommands in the time domain with forward sensitivities: ``tune``, and the scenario mode
of ``sensitivity`` (`time_domain_sensitivity`).

Both run one named scenario with its sensitivity equations and work on one jitter metric of one
scalar signal; user errors raise the classes ``cli.main`` catches.
"""

from __future__ import annotations

from tqdm import tqdm

from csisynth.cli.commands import add_command
from csisynth.runtime.plant import PlantError

WEIGHTED = ("ape", "mpe", "rpe", "stability", "pde")  # RMS metrics, also in the frequency domain
PEAKS = ("peak_to_peak", "ape_max", "rpe_peak")  # time domain only
METRIC_CHOICES = WEIGHTED + PEAKS


def report_metric(metric: str) -> str:
    """The `csisynth.analysis.jitter.JitterReport` field of a --metric choice."""
    return f"{metric}_rms" if metric in WEIGHTED else metric


def _scenario_run(args):
    """(plant, scenario, x0, u, p) of ``args.scenario`` with --set and --duration; the metric is
    checked against the run's samples before anything runs."""
    from csisynth.analysis.trajectory_sensitivity import check_metric, sample_times
    from csisynth.cli.main import _plant_for
    from csisynth.runtime.scenario import named_scenario

    plant, model = _plant_for(args)
    sc = named_scenario(model, args.scenario, args.set, args.duration)
    x0, u, p = sc.checked_vectors(plant)
    check_metric(sample_times(plant, sc.integrator, sc.duration), report_metric(args.metric), args.window, args.ts)
    return plant, sc, x0, u, p


def time_domain_sensitivity(args):
    """dσ/dp of a scenario's time-domain metric, by forward sensitivities (csi sensitivity --scenario)."""
    from csisynth.analysis.sensitivity import Sensitivity
    from csisynth.analysis.trajectory_sensitivity import metric_gradient, signal_sensitivity
    from csisynth.runtime.run import tick_count

    if not args.parameter:
        raise PlantError(
            "time-domain sensitivities cost one set of sensitivity equations per parameter: name them with --parameter"
        )
    if not args.signal:
        raise PlantError("--scenario needs --signal (the scalar signal whose jitter to differentiate)")
    plant, sc, x0, u, p = _scenario_run(args)
    with tqdm(total=tick_count(sc.duration, plant.base_tick), desc=sc.name, unit="tick", disable=args.quiet) as bar:
        run = signal_sensitivity(
            plant,
            args.signal,
            args.parameter,
            sc.duration,
            x0=x0,
            u=u,
            p=p,
            settings=sc.integrator,
            progress=bar.update,
        )
    value, grad = metric_gradient(run.time, run.y, run.dy, report_metric(args.metric), args.window, args.ts)
    return Sensitivity.of(value, run.parameters, grad, run.values)


def _bound(text: str):
    from csisynth.analysis.tune import Bound

    label, sep, rng = text.partition("=")
    lo, sep2, hi = rng.partition(":")
    try:
        bound = Bound(label.strip(), float(lo), float(hi))
    except ValueError:
        bound = None
    if not (sep and sep2 and bound) or not bound.lower < bound.upper:
        raise PlantError(f"--tune {text!r}: expected LABEL=LOWER:UPPER with LOWER < UPPER")
    return bound


def cmd_tune(args) -> int:
    from csisynth.analysis.tune import tune

    bounds = [_bound(b) for b in args.tune]
    plant, sc, x0, u, p = _scenario_run(args)
    with tqdm(desc="tune", unit="run", disable=args.quiet) as bar:
        result = tune(
            plant,
            bounds,
            args.signal,
            report_metric(args.metric),
            sc.duration,
            args.window,
            args.ts,
            x0=x0,
            u=u,
            p=p,
            settings=sc.integrator,
            max_iter=args.max_iter,
            progress=lambda value: bar.update(1),
        )
    print(result.format(report_metric(args.metric), args.signal))
    print("tuned values: " + " ".join(f"--set {lab}={v:.10g}" for lab, v in zip(result.labels, result.tuned)))
    return 0


def metric_args(p) -> None:
    p.add_argument("--window", type=float, default=2.0, help="window Δt, s (default 2)")
    p.add_argument("--ts", type=float, help="stability time Ts, s (stability, pde)")


def register(subparsers) -> None:
    """Add ``tune`` to the ``csi`` subparsers."""
    p = add_command(
        subparsers,
        "tune",
        cmd_tune,
        "tune gains (any parameters) to minimise a signal's jitter in a "
        "scenario, by gradients from forward sensitivities",
        "csi tune all-payloads --duration 30 --signal bus.attitude[0] --metric rpe "
        "--tune acs.gain[9]=500:10000   # the roll rate gain",
    )
    p.add_argument("scenario", help="scenario name (see 'csi scenarios')")
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--signal", required=True, help="scalar signal: an output component or <instrument>.los_angle[i]")
    p.add_argument(
        "--metric",
        default="rpe",
        choices=METRIC_CHOICES,
        help="error index: the RMS of ape/mpe/rpe/stability/pde, or a peak (default rpe)",
    )
    metric_args(p)
    p.add_argument(
        "--tune",
        action="append",
        required=True,
        metavar="LABEL=LOWER:UPPER",
        help="a tuned scalar parameter and its range (repeatable)",
    )
    p.add_argument("--duration", type=float, help="simulated time of each run, s")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a parameter or setting")
    p.add_argument("--max-iter", type=int, default=30, help="optimiser iterations (default 30)")
