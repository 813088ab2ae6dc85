"""Jitter metrics of a run, their sensitivities to the parameters, and tuning against them."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

import numpy as np
from tqdm import tqdm

from csisynth.analysis import jitter as jitter_metrics
from csisynth.analysis import sensitivity as frequency_sensitivity
from csisynth.analysis import trajectory_sensitivity
from csisynth.analysis import tune as tuning
from csisynth.analysis.jitter import JitterReport
from csisynth.analysis.sensitivity import Sensitivity
from csisynth.analysis.tune import Bound, TuneResult
from csisynth.api import models
from csisynth.api.linear import operating_point
from csisynth.api.models import Overrides
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.contract.labels import Label
from csisynth.report.export import resolve
from csisynth.runtime.plant import Plant
from csisynth.runtime.results import Result, read_result
from csisynth.runtime.run import Trajectory, tick_count
from csisynth.runtime.scenario import Scenario

__all__ = [
    "jitter",
    "sensitivity",
    "tune",
]


def _metric(metric: str) -> str:
    """The `JitterReport` field of a metric choice; an unknown one is a one-line error."""
    if metric not in jitter_metrics.METRIC_CHOICES:
        raise UsageError(f"--metric {metric}: unknown (known: {', '.join(jitter_metrics.METRIC_CHOICES)})")
    return jitter_metrics.report_metric(metric)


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
        A signal label (a vector gives one report per component) or one component, ``label[index]``.
    window : float
        Averaging window Δt, s.
    ts : float, optional
        Stability time Ts, s (adds stability and PDE).

    Returns
    -------
    dict of str to JitterReport
        By scalar label; every metric in the signal's unit (rad for angles), which the report carries.
    """
    run = data if isinstance(data, (Result, Trajectory)) else read_result(data)
    if isinstance(run, Trajectory):
        y = np.asarray(run.signal(signal), float)
        unit = run.plant.outputs.owner(signal).unit
        columns = [y] if y.ndim == 1 else list(y.T)
        labels = [signal] if y.ndim == 1 else Label.expand(signal, y.shape[1])
        parts = [(label, unit, v) for label, v in zip(labels, columns)]
    else:
        parts = [(c.name, c.unit, c.values) for c in resolve(run, signal)]
    try:
        return {label: jitter_metrics.report(run.time, v, window, ts, unit) for label, unit, v in parts}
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
        sc = models.scenario(scenario, model, overrides, duration)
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
    return frequency_sensitivity.sensitivities(
        plant, op, input, output, weight, None if parameters is None else list(parameters)
    )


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
    sc = models.scenario(scenario, model, overrides, duration)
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
