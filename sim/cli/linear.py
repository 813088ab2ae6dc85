"""``csi linearize``, ``csi bode``, ``csi jitter`` and ``csi sensitivity``: linear analysis at an
operating point (nominal, or a result's state with ``--at-result R.h5 --time T``; ``--set`` as for
every command, the operating point's keys only), jitter metrics of a result, sensitivities."""

from __future__ import annotations

import numpy as np

from csisynth.analysis import jitter, linear
from csisynth.api import linear as linear_api
from csisynth.api import metrics, models
from csisynth.cli.commands import say
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.contract.outputs import make_parent

__all__ = ["cmd_bode", "cmd_jitter", "cmd_linearize", "cmd_sensitivity"]


def _point(args) -> dict:
    """The operating point's arguments of the API."""
    return {"overrides": args.set, "result": args.at_result, "time": args.time}


def _plant(args):
    return models.generate(args.model, args.generated, log=say(args))


def cmd_linearize(args) -> int:
    _top(args)
    plant = _plant(args)
    sys = linear_api.linearize(plant, args.input, args.output, sampled=args.sampled, **_point(args))
    kind = f"sampled, dt = {sys.dt:g} s" if args.sampled else "continuous"
    print(f"{plant.name}: {kind}; {sys.nstates} states, {sys.ninputs} inputs, {sys.noutputs} outputs")
    if note := linear.surrogate_note(plant):
        print(note)
    print(linear.format_modes(linear.modes(sys, top=args.top)))
    return 0


def cmd_bode(args) -> int:
    if args.result and not args.signal:
        raise UsageError("--result needs --signal (the simulated signal whose PSD to overlay on --plot)")
    if args.signal and not args.result:
        raise UsageError("--signal needs --result R.h5 (the simulation holding it)")
    if args.result and not args.plot:
        raise UsageError("--result and --signal draw the signal's PSD on the Bode plot: give --plot FILE.png too")
    overlay = None
    if args.result:  # read before the work: a missing file or signal is refused first
        res = models.read_result(args.result)
        overlay = (res.time, np.asarray(res.signal(args.signal), float), args.signal)
        if overlay[1].ndim != 1:
            raise UsageError(f"--signal {args.signal!r} is a vector; give one component, e.g. {args.signal}[0]")
    plant = _plant(args)
    fr = linear_api.frequency_response(
        plant, args.input, args.output, fmin=args.fmin, fmax=args.fmax, n=args.n, delay=args.delay, **_point(args)
    )
    if note := linear.surrogate_note(plant):
        say(args)(note)  # beside the table (stdout holds the numbers only)
    if args.csv:
        np.savetxt(
            make_parent(args.csv),
            np.column_stack([fr.omega, fr.magnitude, fr.phase]),
            delimiter=",",
            header="omega [rad/s],magnitude [output/input],phase [rad]",
            comments="",
        )
    if args.plot:
        from csisynth.report.plots import plot_bode  # noqa: PLC0415  (matplotlib, scipy.signal: --plot only)

        plot_bode(fr.omega, fr.response, args.plot, f"{args.input} -> {args.output}", overlay)
    if not (args.csv or args.plot):
        for w, m, ph in zip(fr.omega, fr.magnitude, fr.phase):
            print(f"{w:14.6g} {m:14.6g} {ph:10.4f}")
    return 0


def cmd_jitter(args) -> int:
    if args.matrix and (args.result or args.signal):
        raise UsageError(f"{args.result or '--signal'}: --matrix is the model's linear table, of no result or signal")
    if args.matrix:
        plant = _plant(args)
        table = linear_api.interaction_table(plant, args.source, args.instrument, args.window, **_point(args))
        print(table.format())
        if note := linear.surrogate_note(plant):
            print(note)
        if args.plot:
            from csisynth.report.plots import plot_interaction  # noqa: PLC0415  (--plot only)

            plot_interaction(table, args.plot)
        return 0
    if not args.result or not args.signal:
        raise UsageError("give RESULT.h5 and --signal (or --matrix for the linear interaction table)")
    if args.set or args.at_result:
        raise UsageError(f"--{'set' if args.set else 'at-result'}: the jitter of a result takes none (only --matrix)")
    print(jitter.format_table(metrics.jitter(args.result, args.signal, args.window, args.ts)))
    return 0


def _top(args) -> None:
    if args.top < 1:
        raise UsageError(f"--top {args.top}: expected at least 1")


def cmd_sensitivity(args) -> int:
    _top(args)
    if args.scenario:
        given = [flag for flag, value in (("--input", args.input), ("--output", args.output)) if value]
        given += ["--at-result"] if args.at_result else []
        if given:
            raise UsageError(f"{given[0]}: the time-domain sensitivity (--scenario) takes --signal and --set instead")
        s = metrics.sensitivity(
            _plant(args),
            scenario=args.scenario,
            signal=args.signal,
            metric=args.metric,
            window=args.window,
            ts=args.ts,
            parameters=args.parameter,
            duration=args.duration,
            overrides=args.set,
            model=args.model,
            progress=not args.quiet,
        )
        print(
            f"{args.metric} of {args.signal} in scenario {args.scenario} (window {args.window:g} s), "
            "forward sensitivities"
        )
    else:
        s = metrics.sensitivity(
            _plant(args),
            input=args.input,
            output=args.output,
            metric=args.metric,
            window=args.window,
            ts=args.ts,
            parameters=args.parameter,
            **_point(args),
        )
        print(f"{args.metric} of {args.output} under unit white noise at {args.input}, flexible modes")
    print(s.format(args.top))
    return 0
