"""The csisynth Python API: what ``csi`` does, as functions for scripts and notebooks.

::

    import csisynth as cs

    plant = cs.generate()                                  # the embedded UARS, compiled once
    run = cs.simulate(plant, "mls-scan", duration=20)      # a Trajectory (out=... also writes HDF5)
    sys = cs.linearize(plant, outputs="mls.los_angle")     # a python-control StateSpace, labelled
    fr = cs.frequency_response(plant, "bus.torque[0]", "bus.attitude[0]", fmax=1.0)
    cs.jitter(run, "bus.attitude[0]", window=2.0)          # ECSS metrics, rad

Units are SI throughout (s, rad, rad/s, N m, kg); frequencies are given in Hz and returned as
angular frequency (rad/s) beside them. Every user mistake raises a subclass of
`csisynth.modelgen.contract.errors.UserError` (a ``ValueError``) with a one-line message; a solver
or compiler failure a `csisynth.modelgen.contract.errors.RunFailure`.

Overrides. ``overrides`` takes what ``csi ... --set`` takes, as ``KEY=VALUE`` strings or a mapping
``{KEY: value}``: ``bus.mass`` (a parameter; also ``parameters.bus.mass``), ``initial.<state>``,
``inputs.<input>``, ``duration`` and ``integrator.<setting>`` (`csisynth.runtime.scenario`). The
linear analyses work at an operating point and take the first three only.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import control
import numpy as np
from tqdm import tqdm

from csisynth.analysis import jitter as jitter_metrics
from csisynth.analysis import linear, trajectory_sensitivity
from csisynth.analysis import sensitivity as frequency_sensitivity
from csisynth.analysis import tune as tuning
from csisynth.analysis.jitter import JitterReport
from csisynth.analysis.linear import InteractionTable, OperatingPoint
from csisynth.analysis.sensitivity import Sensitivity
from csisynth.analysis.tune import Bound, TuneResult
from csisynth.batch import montecarlo as batch
from csisynth.batch.dispersion import Dispersion, parse_dispersion
from csisynth.batch.table import BatchTable, read_table
from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model
from csisynth.runtime.plant import Plant
from csisynth.runtime.results import Result, read_result
from csisynth.runtime.run import Trajectory, tick_count
from csisynth.runtime.scenario import (
    OPERATING_POINT,
    Scenario,
    load_scenarios,
    named_scenario,
    override_value,
    parse_overrides,
    refuse_sections,
    scenarios_file,
)
from csisynth.runtime.session import run_scenario

__all__ = [
    "FrequencyResponse",
    "description_path",
    "frequency_response",
    "generate",
    "interaction_table",
    "jitter",
    "linearize",
    "load",
    "montecarlo",
    "operating_point",
    "read_result",
    "scenario",
    "scenarios",
    "sensitivity",
    "simulate",
    "tune",
]

Overrides = Iterable[str] | Mapping[str, Any] | None


def _quiet(*_) -> None:
    pass


# --------------------------------------------------------------------------- models


def description_path(description: str | Path | None = None) -> Path:
    """The path of a spacecraft description.

    Parameters
    ----------
    description : str or Path, optional
        A TOML description; None: the embedded UARS-like observatory.

    Returns
    -------
    Path
    """
    return default_model() if description is None else Path(description)


def generate(
    description: str | Path | None = None, out: str | Path = "generated", *, force: bool = False, log=None
) -> Plant:
    """Compile a spacecraft description to C (no work when up to date) and load it.

    Parameters
    ----------
    description : str or Path, optional
        The TOML description; None: the embedded UARS.
    out : str or Path
        Folder of generated systems; the system goes to ``out/<name>/``.
    force : bool
        Regenerate even when the generated code is up to date.
    log : callable, optional
        ``log(message)`` for progress messages (default: silent).

    Returns
    -------
    Plant
        The compiled system: labelled states, inputs, parameters and outputs.
    """
    craft = spec.load(description_path(description))
    return Plant(codegen.generate(craft, out, force=force, log=log or _quiet))


def load(directory: str | Path) -> Plant:
    """Load a generated system without its model sources.

    Parameters
    ----------
    directory : str or Path
        The system's folder (``generated/<name>/``, holding ``manifest.json``).

    Returns
    -------
    Plant
    """
    return Plant(directory)


# --------------------------------------------------------------------------- scenarios and runs


def scenarios(model: str | Path | None = None) -> dict[str, Scenario]:
    """The named scenarios of a model (``<model>.scenarios.toml`` beside it), by name.

    Parameters
    ----------
    model : str or Path, optional
        The TOML description; None: the embedded UARS.

    Returns
    -------
    dict of str to Scenario
    """
    return load_scenarios(scenarios_file(description_path(model)))


def scenario(
    name: str | Scenario, model: str | Path | None = None, overrides: Overrides = None, duration: float | None = None
) -> Scenario:
    """A named scenario with overrides.

    Parameters
    ----------
    name : str or Scenario
        The scenario's name (see `scenarios`), or a Scenario to apply the overrides to.
    model : str or Path, optional
        The TOML description the scenarios belong to; None: the embedded UARS.
    overrides : iterable of str or mapping, optional
        ``KEY=VALUE`` items or ``{KEY: value}`` (module doc).
    duration : float, optional
        Simulated time, s (replaces the scenario's).

    Returns
    -------
    Scenario
    """
    if isinstance(name, Scenario):
        sc = name.with_overrides(overrides)
        return sc if duration is None else sc.with_overrides({"duration": duration})
    return named_scenario(description_path(model), name, overrides, duration)


_scenario = scenario  # for the functions whose argument is called scenario


def simulate(
    plant: Plant,
    scenario: str | Scenario,
    duration: float | None = None,
    out: str | Path | None = None,
    *,
    overrides: Overrides = None,
    model: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    log=None,
    **integrator,
) -> Trajectory:
    """Run a scenario; optionally stream every output to an HDF5 result file as it goes.

    Parameters
    ----------
    plant : Plant
        The compiled system (`generate`, `load`).
    scenario : str or Scenario
        A scenario name of ``model`` or a Scenario.
    duration : float, optional
        Simulated time, s (default: the scenario's); whole base ticks up to the first at or after it.
    out : str or Path, optional
        The result file to write (read it back with `read_result`); None: no file.
    overrides : iterable of str or mapping, optional
        ``--set`` overrides (module doc).
    model : str or Path, optional
        The description whose scenarios ``scenario`` names; None: the embedded UARS.
    overwrite : bool
        Replace an existing result file.
    progress : bool
        A progress bar on stderr.
    log : callable, optional
        ``log(message)`` for the closing message (default: silent).
    **integrator
        Integrator settings (``method="rk4"``, ``log_substeps=2``, ``reltol=1e-9``, ...), as
        ``integrator.<setting>`` overrides.

    Returns
    -------
    Trajectory
        ``time`` (s), the outputs ``y`` (``signal(label)`` by label, SI units) and the final state.
    """
    sc = _scenario(scenario, model, overrides, duration)
    if integrator:
        sc = sc.with_overrides({f"integrator.{key}": value for key, value in integrator.items()})
    out = None if out is None else Path(out)
    return run_scenario(plant, sc, out, overwrite=overwrite, progress=progress, log=log or _quiet)


def _metric(metric: str) -> str:
    """The `JitterReport` field of a metric choice; an unknown one is a one-line error."""
    if metric not in jitter_metrics.METRIC_CHOICES:
        raise UsageError(f"--metric {metric}: unknown (known: {', '.join(jitter_metrics.METRIC_CHOICES)})")
    return jitter_metrics.report_metric(metric)


def _result(result: str | Path | Result) -> Result:
    return result if isinstance(result, Result) else read_result(result)


# --------------------------------------------------------------------------- linear analysis


def operating_point(
    plant: Plant,
    overrides: Overrides = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
    command: str = "a linear analysis",
) -> OperatingPoint:
    """The operating point of a linear analysis.

    Parameters
    ----------
    plant : Plant
    overrides : iterable of str or mapping, optional
        ``initial.<state>``, ``inputs.<input>`` and parameter values (module doc); other keys are
        refused, naming ``command``.
    result : str, Path or Result, optional
        Start from the state of a simulation result (its run's inputs and parameters) ...
    time : float, optional
        ... at its last sample at or before this time, s.
    command : str
        What the point is for, in error messages.

    Returns
    -------
    OperatingPoint
        Nominal vectors (or the result's) with the overrides set.
    """
    if result is not None:
        if time is None:
            raise UsageError("--at-result needs --time T (s): the instant to linearise at")
        op = OperatingPoint.from_result(plant, _result(result), time)
    elif time is not None:
        raise UsageError("--time needs --at-result RESULT.h5")
    else:
        op = OperatingPoint.nominal(plant)
    sets = parse_overrides(overrides)
    refuse_sections(sets, OPERATING_POINT, command)
    tables = {"initial": plant.states, "inputs": plant.inputs, "parameters": plant.parameters}
    values: dict[str, dict[str, Any]] = {section: {} for section in tables}
    for o in sets:
        table = tables[o.section]
        if o.name not in table:
            state = o.section == "parameters" and o.name in plant.states
            hint = f" (a state: set initial.{o.name})" if state else ""
            raise UsageError(f"--set {o.key}: {table.unknown(o.name)}{hint}")
        values[o.section][o.name] = override_value(o)
    return replace(
        op,
        x=plant.states.vector(values["initial"], op.x),
        u=plant.inputs.vector(values["inputs"], op.u),
        p=plant.parameters.vector(values["parameters"], op.p),
    )


def _labels(labels: str | Iterable[str] | None) -> list[str] | None:
    return [labels] if isinstance(labels, str) else None if labels is None else list(labels)


def linearize(
    plant: Plant,
    inputs: str | Iterable[str] | None = None,
    outputs: str | Iterable[str] | None = None,
    *,
    sampled: bool = False,
    overrides: Overrides = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
) -> control.StateSpace:
    """Linearise the plant at an operating point (exact Jacobians by AD).

    Parameters
    ----------
    plant : Plant
    inputs : str or list of str, optional
        Input labels (``bus.torque[0]``), or held discrete states (``acs.output[1]``) of the
        continuous plant; default all. With ``sampled``: external inputs only.
    outputs : str or list of str, optional
        Output labels, or ``<instrument>.los_angle`` (two small angles, rad); default all.
    sampled : bool
        The sampled closed loop under the plant's blocks (discrete, dt = the base tick, or lifted
        over the blocks' hyper-period) instead of the continuous plant.
    overrides, result, time
        The operating point (`operating_point`); default nominal.

    Returns
    -------
    control.StateSpace
        Labelled states, inputs and outputs; python-control reserves ".", so every "." of a label is
        "/" (``bus/torque[0]``). SI units.
    """
    op = operating_point(plant, overrides, result, time, "linearize")
    build = linear.sampled_closed_loop if sampled else linear.linearize
    return build(plant, op, _labels(inputs), _labels(outputs))


@dataclass(frozen=True)
class FrequencyResponse:
    """H(jω) from one input to one output of the linearised plant: ``omega`` (rad/s), ``response``
    (complex, output unit per input unit)."""

    input: str
    output: str
    omega: np.ndarray
    response: np.ndarray

    @property
    def frequency(self) -> np.ndarray:
        """Hz."""
        return self.omega / (2 * np.pi)

    @property
    def magnitude(self) -> np.ndarray:
        """|H|, output unit per input unit."""
        return np.abs(self.response)

    @property
    def phase(self) -> np.ndarray:
        """arg H, rad (wrapped to (-π, π])."""
        return np.angle(self.response)


def frequency_response(
    plant: Plant,
    input: str,
    output: str,
    *,
    fmin: float = 0.01,
    fmax: float = 20.0,
    n: int = 2000,
    omega=None,
    delay: float = 0.0,
    overrides: Overrides = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
) -> FrequencyResponse:
    """Frequency response of the linearised continuous plant from one input to one output.

    Parameters
    ----------
    plant : Plant
    input : str
        An input label (or a held discrete state), e.g. ``bus.torque[2]``.
    output : str
        A scalar output label, or ``<instrument>.los_angle[i]``.
    fmin, fmax : float
        Band, Hz (0 < fmin < fmax).
    n : int
        Log-spaced frequencies over the band (n >= 2).
    omega : array_like, optional
        Angular frequencies, rad/s, instead of the band.
    delay : float
        A transport delay, s (an exact factor exp(-jω delay)).
    overrides, result, time
        The operating point (`operating_point`); default nominal.

    Returns
    -------
    FrequencyResponse
    """
    if omega is None:
        if not (0 < fmin < fmax) or n < 2:
            raise UsageError("need 0 < --fmin < --fmax and --n >= 2")
        omega = 2 * np.pi * np.logspace(np.log10(fmin), np.log10(fmax), n)
    omega = np.asarray(omega, float)
    op = operating_point(plant, overrides, result, time, "bode")
    sys = linear.linearize(plant, op, [input], [output])
    return FrequencyResponse(input, output, omega, linear.bode(sys, input, output, omega, delay=delay))


def interaction_table(
    plant: Plant,
    sources: Iterable[str] | None = None,
    instruments: Iterable[str] | None = None,
    window: float = 2.0,
    *,
    overrides: Overrides = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
) -> InteractionTable:
    """Which source shakes which instrument: APE and RPE rms of every line-of-sight angle under unit
    white noise at each source, flexible modes of the linearised plant (exact, Lyapunov).

    Parameters
    ----------
    plant : Plant
    sources : list of str, optional
        Disturbance inputs (default: the drives, wheels and held block outputs).
    instruments : list of str, optional
        Instruments (``<instrument>.los`` outputs; default all).
    window : float
        RPE window Δt, s.
    overrides, result, time
        The operating point (`operating_point`); default nominal.

    Returns
    -------
    InteractionTable
        RMS in rad per unit white-noise intensity (input unit² s).
    """
    op = operating_point(plant, overrides, result, time, "jitter --matrix")
    return linear.interaction_table(plant, op, _labels(sources), _labels(instruments), window=window)


# --------------------------------------------------------------------------- jitter and sensitivities


def jitter(
    data: str | Path | Result | Trajectory, signal: str, window: float = 2.0, ts: float | None = None
) -> dict[str, JitterReport]:
    """ECSS pointing-error metrics (APE, MPE, RPE, stability, PDE) and the windowed peak-to-peak of a
    simulated signal.

    Parameters
    ----------
    data : str, Path, Result or Trajectory
        A result file, a Result read back, or a Trajectory of `simulate`.
    signal : str
        A signal label; a vector gives one report per component.
    window : float
        Averaging window Δt, s.
    ts : float, optional
        Stability time Ts, s (adds stability and PDE).

    Returns
    -------
    dict of str to JitterReport
        By scalar label; every metric in the signal's unit (rad for angles).
    """
    run = data if isinstance(data, (Result, Trajectory)) else read_result(data)
    y = np.asarray(run.signal(signal), float)
    cols = {signal: y} if y.ndim == 1 else {f"{signal}[{i}]": y[:, i] for i in range(y.shape[1])}
    try:
        return {label: jitter_metrics.report(run.time, v, window, ts) for label, v in cols.items()}
    except ValueError as exc:
        where = data if isinstance(data, (str, Path)) else signal
        raise UsageError(f"{where}: {exc}") from None


def sensitivity(
    plant: Plant,
    *,
    input: str | None = None,
    output: str | None = None,
    scenario: str | Scenario | None = None,
    signal: str | None = None,
    metric: str = "rpe",
    window: float = 2.0,
    ts: float | None = None,
    parameters: Iterable[str] | None = None,
    duration: float | None = None,
    overrides: Overrides = None,
    model: str | Path | None = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
    progress: bool = False,
) -> Sensitivity:
    """Rank parameters by their effect on a jitter metric σ: dσ/dp and the elasticity (p/σ) dσ/dp.

    Frequency domain (``input`` and ``output``): σ is the RMS of an error index of ``output`` under
    unit white noise at ``input``, flexible modes of the linear model, differentiated by AD.
    Time domain (``scenario`` and ``signal``): σ is a metric of a run, by forward sensitivities
    through the whole tick loop (one set of sensitivity equations per parameter).

    Parameters
    ----------
    plant : Plant
    input, output : str, optional
        Frequency domain: the white-noise input (unit intensity, input unit² s) and a scalar output
        (``<instrument>.los_angle[0]``).
    scenario : str or Scenario, optional
        Time domain: the scenario to run (with ``duration``, ``overrides``, ``model``).
    signal : str, optional
        Time domain: a scalar signal (an output component or ``<instrument>.los_angle[i]``).
    metric : str
        ``ape``, ``mpe``, ``rpe``, ``stability``, ``pde`` (RMS), or in the time domain a peak:
        ``peak_to_peak``, ``ape_max``, ``rpe_peak``.
    window, ts : float
        Window Δt and stability time Ts, s.
    parameters : list of str, optional
        Scalar parameter labels (frequency domain default: all; time domain: required).
    duration : float, optional
        Time domain: simulated time, s.
    overrides : iterable of str or mapping, optional
        Time domain: scenario overrides; frequency domain: the operating point (`operating_point`).
    model : str or Path, optional
        Time domain: the description whose scenarios ``scenario`` names.
    result, time
        Frequency domain: linearise at a result's state (`operating_point`).
    progress : bool
        Time domain: a progress bar on stderr.

    Returns
    -------
    Sensitivity
        ``value`` σ (signal units), ``labels``, ``derivative`` (σ units per parameter unit),
        ``elasticity``; ``ranked()`` and ``format()``.
    """
    _metric(metric)
    if scenario is not None:
        sc = _scenario(scenario, model, overrides, duration)
        total = tick_count(sc.duration, plant.base_tick)
        with tqdm(total=total, desc=sc.name, unit="tick", disable=not progress) as bar:
            return trajectory_sensitivity.scenario_sensitivity(
                plant, sc, signal, parameters or [], metric, window, ts, progress=bar.update
            )
    if not (input and output):
        raise UsageError("give --input and --output (linear model), or --scenario and --signal (time domain)")
    if metric not in jitter_metrics.WEIGHTED:
        raise UsageError(f"--metric {metric} is a time-domain peak: use it with --scenario")
    op = operating_point(plant, overrides, result, time, "sensitivity")
    try:
        weight = jitter_metrics.weight_of(metric, window, ts)
    except ValueError as exc:
        raise UsageError(f"--metric {metric}: {exc}") from None
    return frequency_sensitivity.sensitivities(plant, op, input, output, weight, _labels(parameters))


def _bound(bound: str | Bound | tuple) -> Bound:
    if isinstance(bound, Bound):
        return bound
    if isinstance(bound, str):
        return tuning.parse_bound(bound)
    label, (lower, upper) = bound
    return tuning.parse_bound(f"{label}={lower!r}:{upper!r}")


def tune(
    plant: Plant,
    scenario: str | Scenario,
    signal: str,
    bounds: Iterable[str | Bound] | Mapping[str, tuple[float, float]],
    *,
    metric: str = "rpe",
    window: float = 2.0,
    ts: float | None = None,
    duration: float | None = None,
    overrides: Overrides = None,
    model: str | Path | None = None,
    max_iter: int = 30,
    progress: bool = False,
) -> TuneResult:
    """Tune parameters (controller gains, ...) to minimise a jitter metric of a signal in a scenario,
    with L-BFGS-B on gradients from forward sensitivities.

    Parameters
    ----------
    plant : Plant
    scenario : str or Scenario
        The scenario each evaluation runs (with ``duration``, ``overrides``, ``model``).
    signal : str
        A scalar signal (an output component or ``<instrument>.los_angle[i]``).
    bounds : iterable or mapping
        The tuned scalar parameters and their ranges (parameter units): ``LABEL=LOWER:UPPER``
        strings, `Bound` objects, or ``{label: (lower, upper)}``.
    metric : str
        As in `sensitivity` (default ``rpe``, the RMS of the RPE).
    window, ts : float
        Window Δt and stability time Ts, s.
    duration : float, optional
        Simulated time of each run, s.
    overrides : iterable of str or mapping, optional
        Scenario overrides (module doc).
    model : str or Path, optional
        The description whose scenarios ``scenario`` names.
    max_iter : int
        Optimiser iterations.
    progress : bool
        A progress bar (one step per run) on stderr.

    Returns
    -------
    TuneResult
        Initial and tuned values, the objective before and after (signal units), the gradient.
    """
    items = bounds.items() if isinstance(bounds, Mapping) else bounds
    parsed = [_bound(b) for b in items]
    sc = _scenario(scenario, model, overrides, duration)
    field = _metric(metric)
    x0, u, p = trajectory_sensitivity.scenario_start(plant, sc, field, window, ts)
    with tqdm(desc="tune", unit="run", disable=not progress) as bar:
        return tuning.tune(
            plant,
            parsed,
            signal,
            field,
            sc.duration,
            window,
            ts,
            x0=x0,
            u=u,
            p=p,
            settings=sc.integrator,
            max_iter=max_iter,
            progress=lambda value: bar.update(1),
        )


# --------------------------------------------------------------------------- Monte Carlo


def montecarlo(
    plant: Plant,
    scenario: str | Scenario,
    vary: Iterable[str | Dispersion],
    metrics: Iterable[str] = (),
    out: str | Path = "out/montecarlo",
    *,
    runs: int = 100,
    seed: int = 0,
    workers: int = 1,
    window: float = 2.0,
    ts: float | None = None,
    duration: float | None = None,
    overrides: Overrides = None,
    model: str | Path | None = None,
    keep_runs: bool = False,
    overwrite: bool = False,
    progress: bool = False,
    log=None,
) -> BatchTable:
    """Run a scenario many times with dispersed parameters, initial states or inputs, and reduce each
    run to metrics (a local dask cluster with ``workers`` > 1: call it under
    ``if __name__ == "__main__":`` in a script).

    Parameters
    ----------
    plant : Plant
    scenario : str or Scenario
        The scenario (with ``duration``, ``overrides``, ``model``).
    vary : iterable of str or Dispersion
        ``LABEL=DIST``: LABEL a scalar parameter (``bus.mass``), ``initial.<state>`` or
        ``inputs.<input>``; DIST ``normal:SIGMA``, ``normal:SIGMA%``, ``uniform:LO:HI`` or
        ``uniform:HALF%`` (SI units, per cent of |nominal|).
    metrics : iterable of str
        ``SIGNAL[:KIND]``: KIND ``peak`` (default), ``rms``, ``final`` or a jitter metric over
        ``window`` (``rpe_rms``, ``peak_to_peak``, ...; ``stability_rms``, ``pde_rms`` need ``ts``).
    out : str or Path
        Folder of ``montecarlo.h5`` (and its CSV copy, and ``run-NNNN.h5`` with ``keep_runs``).
    runs, seed : int
        Number of runs and root seed (run i's sample depends only on seed and i).
    workers : int
        Dask worker processes; 0 or 1: every run in this process.
    window, ts : float
        Jitter window and stability time, s.
    keep_runs, overwrite, progress : bool
        Write every run's result file; replace a previous batch in ``out``; a progress bar.
    log : callable, optional
        ``log(message)`` for progress messages (default: silent).

    Returns
    -------
    BatchTable
        One row per run: seed, status ("completed", "failed"), sampled values, metrics.
    """
    dispersions = [parse_dispersion(d) if isinstance(d, str) else d for d in vary]
    parsed = [batch.parse_metric(m, window, ts) for m in metrics]
    if not parsed and not keep_runs:
        raise UsageError("nothing to record: give --metric SIGNAL[:KIND] or --keep-runs")
    sc = _scenario(scenario, model, overrides, duration)
    path = batch.run_batch(
        plant,
        sc,
        dispersions,
        parsed,
        Path(out),
        runs=runs,
        seed=seed,
        workers=workers,
        keep_runs=keep_runs,
        overwrite=overwrite,
        progress=progress,
        log=log or _quiet,
    )
    return read_table(path)
