"""``csi`` subcommands of linear analysis: linearize, bode, jitter, sensitivity.

Wired into ``sim/cli/main.py`` by ``register(sub)``; user errors raise the classes ``cli.main`` catches.
At the nominal operating point of the model or a result's state (``--at-result R.h5 --time T``), with
``--set label=value`` for states and parameters (scenario overrides for ``sensitivity --scenario``).
"""

from __future__ import annotations

import numpy as np

from csisynth.cli.commands import add_command
from csisynth.cli.tune import METRIC_CHOICES, metric_args
from csisynth.modelgen.contract.labels import Label
from csisynth.runtime.plant import PlantError


def _plant_for(args):
    from csisynth.cli.main import _plant_for as plant_for

    return plant_for(args)[0]


def _op(plant, args):
    """The nominal operating point, or a result's state at ``--time`` (``--at-result``), then ``--set``."""
    import dataclasses

    from csisynth.analysis.linear import OperatingPoint

    if args.at_result:
        from csisynth.runtime.results import read_result

        if args.time is None:
            raise PlantError("--at-result needs --time T (s): the instant to linearise at")
        op = OperatingPoint.from_result(plant, read_result(args.at_result), args.time)
    elif args.time is not None:
        raise PlantError("--time needs --at-result RESULT.h5")
    else:
        op = OperatingPoint.nominal(plant)
    values = {"states": {}, "parameters": {}}
    for item in args.set or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise PlantError(f"--set {item!r}: expected label=value")
        try:
            number = float(value)
        except ValueError:
            raise PlantError(f"--set {item!r}: {value!r} is not a number") from None
        if key in plant.states:
            values["states"][key] = number
        elif key in plant.parameters:
            values["parameters"][key] = number
        else:
            raise PlantError(plant.parameters.unknown(key) + " (nor a state)")
    return dataclasses.replace(
        op, x=plant.states.vector(values["states"], op.x), p=plant.parameters.vector(values["parameters"], op.p)
    )


def _weight(args):
    from csisynth.analysis.jitter import Weight

    needs = {
        "ape": {},
        "mpe": {"window": args.window},
        "rpe": {"window": args.window},
        "stability": {"ts": args.ts},
        "pde": {"window": args.window, "ts": args.ts},
    }[args.metric]
    try:
        return Weight(args.metric, **needs)
    except ValueError as exc:
        raise PlantError(f"--metric {args.metric}: {exc}") from None


def cmd_linearize(args) -> int:
    from csisynth.analysis import linear

    plant = _plant_for(args)
    op = _op(plant, args)
    sys = (
        linear.sampled_closed_loop(plant, op, args.input, args.output)
        if args.sampled
        else linear.linearize(plant, op, args.input, args.output)
    )
    kind = f"sampled, dt = {sys.dt:g} s" if args.sampled else "continuous"
    print(f"{plant.name}: {kind}; {sys.nstates} states, {sys.ninputs} inputs, {sys.noutputs} outputs")
    print(linear.format_modes(linear.modes(sys, top=args.top)))
    return 0


def cmd_bode(args) -> int:
    from csisynth.analysis import linear

    plant = _plant_for(args)
    sys = linear.linearize(plant, _op(plant, args), [args.input], [args.output])
    if args.fmin <= 0 or args.fmax <= args.fmin or args.n < 2:
        raise PlantError("need 0 < --fmin < --fmax and --n >= 2")
    omega = 2 * np.pi * np.logspace(np.log10(args.fmin), np.log10(args.fmax), args.n)
    h = linear.bode(sys, args.input, args.output, omega, delay=args.delay)
    if args.csv:
        np.savetxt(
            args.csv,
            np.column_stack([omega, np.abs(h), np.angle(h)]),
            delimiter=",",
            header="omega [rad/s],magnitude [output/input],phase [rad]",
            comments="",
        )
    if args.plot:
        _plot_bode(omega, h, args)
    if not (args.csv or args.plot):
        for w, v in zip(omega, h):
            print(f"{w:14.6g} {abs(v):14.6g} {np.angle(v):10.4f}")
    return 0


def _plot_bode(omega, h, args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = omega / (2 * np.pi)
    fig, (ax_m, ax_p) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    ax_m.semilogx(f, 20 * np.log10(np.abs(h)), label=f"{args.input} -> {args.output}")
    ax_m.set_ylabel("magnitude [dB]")
    ax_p.semilogx(f, np.degrees(np.unwrap(np.angle(h))))
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [Hz]")
    if args.result:
        from scipy import signal

        from csisynth.runtime.results import read_result

        if not args.signal:
            raise PlantError("--result needs --signal (the simulated signal whose PSD to overlay)")
        res = read_result(args.result)
        y = np.asarray(res.signal(args.signal), float)
        if y.ndim != 1:
            raise PlantError(f"--signal {args.signal!r} is a vector; give one component, e.g. {args.signal}[0]")
        fw, p = signal.welch(y - y.mean(), fs=1 / np.mean(np.diff(res.time)), nperseg=min(4096, y.size))
        twin = ax_m.twinx()
        twin.semilogx(fw[1:], 10 * np.log10(p[1:]), color="C1", alpha=0.7, label=f"Welch PSD of {args.signal}")
        twin.set_ylabel("PSD [dB re 1 unit²/Hz]")
        twin.legend(loc="lower left")
    ax_m.legend(loc="upper right")
    ax_m.grid(True, which="both", alpha=0.3)
    ax_p.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(args.plot, dpi=120)
    plt.close(fig)


def cmd_jitter(args) -> int:
    from csisynth.analysis import jitter, linear

    if args.matrix:
        plant = _plant_for(args)
        table = linear.interaction_table(
            plant, _op(plant, args), args.source or None, args.instrument or None, window=args.window
        )
        print(table.format())
        if args.plot:
            linear.plot_interaction(table, args.plot)
        return 0
    if not args.result or not args.signal:
        raise PlantError("give RESULT.h5 and --signal (or --matrix for the linear interaction table)")
    from csisynth.runtime.results import read_result

    res = read_result(args.result)
    y = np.asarray(res.signal(args.signal), float)
    cols = {args.signal: y} if y.ndim == 1 else dict(zip(Label.expand(args.signal, y.shape[1]), y.T))
    try:
        reports = {k: jitter.report(res.time, v, args.window, args.ts) for k, v in cols.items()}
    except ValueError as exc:
        raise PlantError(f"{args.result}: {exc}") from None
    print(jitter.format_table(reports))
    return 0


def cmd_sensitivity(args) -> int:
    from csisynth.analysis import sensitivity
    from csisynth.cli.tune import WEIGHTED, time_domain_sensitivity

    if args.scenario:
        s = time_domain_sensitivity(args)
        print(
            f"{args.metric} of {args.signal} in scenario {args.scenario} (window {args.window:g} s), "
            "forward sensitivities"
        )
    else:
        if not (args.input and args.output):
            raise PlantError("give --input and --output (linear model), or --scenario and --signal (time domain)")
        if args.metric not in WEIGHTED:
            raise PlantError(f"--metric {args.metric} is a time-domain peak: use it with --scenario")
        plant = _plant_for(args)
        s = sensitivity.sensitivities(plant, _op(plant, args), args.input, args.output, _weight(args), args.parameter)
        print(f"{args.metric} of {args.output} under unit white noise at {args.input}, flexible modes")
    print(s.format(args.top))
    return 0


def register(subparsers) -> None:
    """Add linearize, bode, jitter and sensitivity to the ``csi`` subparsers."""

    def add(name, func, help, example):
        return add_command(subparsers, name, func, help, example)

    def model_args(p):
        p.add_argument("--model", help="TOML description (default: the embedded UARS)")
        p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
        p.add_argument(
            "--set",
            action="append",
            metavar="LABEL=VALUE",
            help="operating point: a state or parameter value (default nominal; with --scenario: a scenario override)",
        )
        p.add_argument("--at-result", metavar="RESULT.h5", help="linearise at the state of a simulation result ...")
        p.add_argument("--time", type=float, help="... at its last sample at or before this time, s")

    p = add(
        "linearize",
        cmd_linearize,
        "linearise at the nominal operating point (or a result's state) and list the modes",
        "csi linearize --sampled --output mls.los_angle",
    )
    model_args(p)
    p.add_argument("--input", action="append", help="input label (repeatable; default all)")
    p.add_argument("--output", action="append", help="output label, or <instrument>.los_angle (default all)")
    p.add_argument("--sampled", action="store_true", help="the sampled closed loop (lifted over a hyper-period)")
    p.add_argument("--top", type=int, default=3, help="participating states listed per mode (default 3)")

    p = add(
        "bode",
        cmd_bode,
        "frequency response of the linearised plant from one input to one output",
        "csi bode --input bus.torque[2] --output mls.los_angle[0] --fmax 20 --plot bode.png",
    )
    model_args(p)
    p.add_argument("--input", required=True, help="input label (or a held discrete state)")
    p.add_argument("--output", required=True, help="output label, or <instrument>.los_angle[i]")
    p.add_argument("--fmin", type=float, default=0.01, help="lowest frequency, Hz (default 0.01)")
    p.add_argument("--fmax", type=float, default=20.0, help="highest frequency, Hz (default 20)")
    p.add_argument("--n", type=int, default=2000, help="log-spaced points (default 2000)")
    p.add_argument("--delay", type=float, default=0.0, help="transport delay, s (exact e^(-jωτ))")
    p.add_argument("--plot", metavar="FILE.png", help="Bode plot (Hz, dB)")
    p.add_argument("--csv", metavar="FILE", help="omega [rad/s], magnitude, phase [rad]")
    p.add_argument("--result", metavar="R.h5", help="overlay the Welch PSD of a simulated signal")
    p.add_argument("--signal", help="the simulated signal for --result")

    p = add(
        "jitter",
        cmd_jitter,
        "jitter metrics of a simulated signal, or the linear interaction table",
        "csi jitter out/mls-scan.h5 --signal mls.los_reference --window 2",
    )
    p.add_argument("result", nargs="?", metavar="RESULT.h5", help="result file of 'csi simulate'")
    p.add_argument("--signal", help="signal label (a vector gives one column per component)")
    p.add_argument("--window", type=float, default=2.0, help="window Δt, s (default 2)")
    p.add_argument("--ts", type=float, help="stability time Ts, s (adds stability and PDE)")
    p.add_argument("--matrix", action="store_true", help="source x line-of-sight table from the linear model")
    p.add_argument("--source", action="append", help="with --matrix: a disturbance input (default: drives, wheels)")
    p.add_argument("--instrument", action="append", help="with --matrix: an instrument (default all)")
    p.add_argument("--plot", metavar="FILE.png", help="with --matrix: heat map")
    model_args(p)

    p = add(
        "sensitivity",
        cmd_sensitivity,
        "rank parameters by their effect on an instrument's jitter: RMS under "
        "white noise on the linear model (AD), or a scenario's time-domain metric (forward sensitivities)",
        "csi sensitivity --input haloe_gimbal.axis0.motor_rate --output haloe.los_angle[0] --metric rpe\n"
        "  csi sensitivity --scenario mls-scan --duration 60 --signal bus.attitude[0] --metric peak_to_peak "
        "--parameter im.damping[0] --parameter im.frequency[0]",
    )
    model_args(p)
    p.add_argument("--input", help="linear model: white-noise input (unit intensity)")
    p.add_argument("--output", help="linear model: scalar output, e.g. <instrument>.los_angle[0]")
    p.add_argument("--scenario", help="time domain: the scenario to run (--set then overrides its settings)")
    p.add_argument("--signal", help="time domain: scalar signal, an output component or <instrument>.los_angle[i]")
    p.add_argument("--duration", type=float, help="time domain: simulated time, s")
    p.add_argument(
        "--metric",
        default="rpe",
        choices=METRIC_CHOICES,
        help="error index: RMS of ape/mpe/rpe/stability/pde, or (time domain) a peak (default rpe)",
    )
    metric_args(p)
    p.add_argument(
        "--parameter", action="append", help="scalar parameter label (repeatable; linear model default: all)"
    )
    p.add_argument("--top", type=int, default=10, help="rows shown (default 10)")
