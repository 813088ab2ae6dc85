"""Linear analysis at an operating point: linearisation, frequency response, the interaction table."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from csisynth.analysis import environment as env
from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import jitter as jitter_metrics
from csisynth.analysis import linear, trajectory_sensitivity
from csisynth.analysis import margins as stability
from csisynth.analysis import tune as tuning
from csisynth.analysis.linear import InteractionTable, OperatingPoint
from csisynth.analysis.margins import Margins
from csisynth.api import models
from csisynth.api.models import Overrides
from csisynth.lazy import lazy_module
from csisynth.modelgen.contract import physical
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.description import spec
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.results import Result, read_result
from csisynth.runtime.scenario import OPERATING_POINT, override_value, parse_overrides, refuse_sections

control = lazy_module("control")  # python-control: scipy.signal and pyplot, 3 s of imports

__all__ = [
    "FrequencyResponse",
    "frequency_response",
    "interaction_table",
    "linearize",
    "operating_point",
    "tune_frequency",
]


def _result(result: str | Path | Result) -> Result:
    return result if isinstance(result, Result) else read_result(result)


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
    op = replace(
        op,
        x=plant.states.vector(values["initial"], op.x),
        u=plant.inputs.vector(values["inputs"], op.u),
        p=plant.parameters.vector(values["parameters"], op.p),
    )
    physical.check_parameters(plant.parameters, op.p)
    return op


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


# the most frequencies of a response: UARS's bode at 1e5 took 12 s and 445 MB (measured, /usr/bin/time), the
# memory growing with n (the modal sum holds n x the modes)
MAX_FREQUENCIES = 100_000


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
        Log-spaced frequencies over the band, 2 <= n <= `MAX_FREQUENCIES`.
    omega : array_like, optional
        Angular frequencies, rad/s, instead of the band.
    delay : float
        A transport delay, s (an exact factor exp(-jω delay)), finite and >= 0.
    overrides, result, time
        The operating point (`operating_point`); default nominal.

    Returns
    -------
    FrequencyResponse
    """
    if omega is None:
        if not (0 < fmin < fmax < math.inf):
            raise UsageError(f"--fmin {fmin:g} --fmax {fmax:g}: need 0 < --fmin < --fmax, finite (Hz)")
        if not 2 <= n <= MAX_FREQUENCIES:
            raise UsageError(f"--n {n}: need 2 <= --n <= {MAX_FREQUENCIES}")
        omega = 2 * np.pi * np.logspace(np.log10(fmin), np.log10(fmax), n)
    omega = np.asarray(omega, float)
    if not (0 <= delay < math.inf):
        why = "a negative one is not causal" if delay < 0 else "a number of seconds"
        raise UsageError(f"--delay {delay:g}: a transport delay is finite and >= 0 s ({why})")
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


def margins(
    plant: Plant,
    loops: str | Iterable[str] | None = None,
    *,
    overrides: Overrides = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
    band: tuple[float, float] | None = None,
    sensors: bool = False,
) -> Margins:
    """Stability margins of the sampled closed loop, broken at each actuator (a held block output that
    drives the plant) or each sensor (a plant output a sampled block reads) one loop at a time and at
    all of them together.

    Parameters
    ----------
    plant : Plant
    loops : str or list of str, optional
        Where to break: held block outputs are actuators (``acs.output`` or ``acs.output[1]``), plant
        outputs read by sampled blocks sensors (``bus.rate_error`` or ``bus.rate_error[0]``); default
        every block output acting in a closed loop.
    sensors : bool, optional
        Also break at every sensor in a closed loop (without ``loops``: at the sensors only).
    overrides, result, time
        The operating point (`operating_point`); default nominal.
    band : (float, float), optional
        (lower, upper) Hz, upper inf for the Nyquist frequency: margins and peaks inside it only, the
        nearly undamped modes in the loops outside it named as excluded and left out of the spectral
        radius (`csisynth.analysis.margins`); default the whole band.

    Returns
    -------
    Margins
        Gain margins (factor) and phase margin (deg) with their frequencies (rad/s), disk margins,
        the peaks of |S| and |T|, and the closed-loop spectral radius; ``format()`` tabulates them.
    """
    op = operating_point(plant, overrides, result, time, "margins")
    return stability.margins(plant, op, _labels(loops), _band(band), at_sensors=sensors)


def _band(band: tuple[float, float] | None) -> tuple[float, float] | None:
    """A band in Hz as rad/s (None stays None)."""
    return None if band is None else (2 * math.pi * float(band[0]), 2 * math.pi * float(band[1]))


@dataclass(frozen=True)
class FrequencyTuning:
    """A frequency-domain tuning and its check: the IPOPT result (``tuning``: objective = the sampled
    loop's jitter under the environment), the margins before and after, and with a scenario the same
    metric of the signal simulated in the time domain before and after (signal units)."""

    signal: str
    metric: str
    tuning: ft.FrequencyTuneResult
    margins_initial: Margins
    margins_tuned: Margins
    scenario: str | None = None
    time_initial: float | None = None
    time_tuned: float | None = None
    start: np.ndarray | None = None  # the whole parameter vector at the start
    quantisation: tuple[env.QuantisationNoise, ...] = ()  # the quantisers' noise in the objective

    @property
    def sets(self) -> list[str]:
        """The tuned values as ``--set`` options."""
        return [f"{lab}={v:.10g}" for lab, v in zip(self.tuning.labels, self.tuning.tuned)]

    def toml(self, plant: Plant) -> str:
        """The tuned parameters as TOML keys to put in the description (the whole parameter: a block's
        matrix by rows of its output, stored by columns; a mode logic's ``mode_gain`` as the matrices of
        the modes tuned, in its ``[block.mode_gain]`` table)."""
        lines = []
        modes = {b.name: b.modes for b in plant.blocks}
        for name in dict.fromkeys(lab.partition("[")[0] for lab in self.tuning.labels):
            owner, _, key = name.rpartition(".")
            sl = plant.parameters.index(name)
            values = self.tuned_vector(plant)[sl] if isinstance(sl, slice) else [self.tuned_vector(plant)[sl]]
            out = plant.discrete.index(f"{owner}.output") if f"{owner}.output" in plant.discrete else 0
            rows = out.stop - out.start if isinstance(out, slice) else 1
            if key == "mode_gain" and modes.get(owner) and isinstance(sl, slice):
                stacked = np.reshape(values, (len(modes[owner]) * rows, -1), order="F")
                tuned = [plant.parameters.scalar_index(lab) - sl.start for lab in self.tuning.labels]
                for m in sorted({(i % stacked.shape[0]) // rows for i in tuned if 0 <= i < len(values)}):
                    text = ", ".join(
                        "[" + ", ".join(f"{v:.10g}" for v in row) + "]" for row in stacked[m * rows : (m + 1) * rows]
                    )
                    lines.append(f"{modes[owner][m]} = [{text}]   # in [block.mode_gain] of the table named {owner!r}")
                continue
            if len(values) == 1:
                text = f"{values[0]:.10g}"
            elif rows > 1 and len(values) % rows == 0:
                matrix = np.reshape(values, (rows, -1), order="F")
                text = "[" + ", ".join("[" + ", ".join(f"{v:.10g}" for v in row) + "]" for row in matrix) + "]"
            else:
                text = "[" + ", ".join(f"{v:.10g}" for v in values) + "]"
            lines.append(f"{key} = {text}   # in the table named {owner!r}")
        return "\n".join(lines)

    def tuned_vector(self, plant: Plant) -> np.ndarray:
        """The whole parameter vector with the tuned values."""
        p = plant.parameters.nominal() if self.start is None else self.start.copy()
        for lab, v in zip(self.tuning.labels, self.tuning.tuned):
            p[plant.parameters.scalar_index(lab)] = v
        return p

    def format(self, plant: Plant) -> str:
        t = self.tuning
        lines = [t.format().replace("objective", f"{self.metric} rms of {self.signal} (sampled loop, environment)", 1)]
        if note := linear.surrogate_note(plant, {q.input.partition(".")[0]: q.describe() for q in self.quantisation}):
            lines.append(note)
        if self.scenario is not None:
            lines.append(
                f"time domain, scenario {self.scenario}: {self.metric} of {self.signal} {self.time_initial:.6g} -> "
                f"{self.time_tuned:.6g}"
            )
        lines += ["margins before:", self.margins_initial.format(), "margins after:", self.margins_tuned.format()]
        lines.append("tuned values: " + " ".join(f"--set {s}" for s in self.sets))
        lines += ["TOML:", self.toml(plant)]
        return "\n".join(lines)


def description_environment(model: str | Path | None = None) -> env.Environment:
    """The disturbance environment declared in a description's ``[[environment]]`` tables.

    Parameters
    ----------
    model : str or Path, optional
        The description; default the embedded UARS.

    Returns
    -------
    Environment
        Its PSDs (input unit²/Hz against Hz) and harmonic lines (Hz, zero-to-peak); empty if it declares none.
    """
    return env.from_description(spec.load_environment(models.description_path(model)))


def _override_list(overrides: Overrides) -> list[str]:
    """Overrides as ``KEY=VALUE`` strings (from strings or a mapping)."""
    if overrides is None:
        return []
    if isinstance(overrides, dict):
        return [f"{k}={v}" for k, v in overrides.items()]
    return [overrides] if isinstance(overrides, str) else list(overrides)


def _requirement(r) -> ft.Requirement:
    return r if isinstance(r, ft.Requirement) else ft.parse_requirement(r)


def _time_metric(plant, scenario, signal, metric, window, ts, duration, overrides, model, values) -> float:
    """``metric`` of ``signal`` simulated on ``scenario`` with the parameters ``values`` ({label: value})."""
    sets = [*(overrides or []), *(f"{k}={v:.17g}" for k, v in values.items())]
    sc = models.scenario(scenario, model, sets, duration)
    field = jitter_metrics.report_metric(metric)
    x0, u, p = trajectory_sensitivity.scenario_start(plant, sc, field, window, ts)
    row = trajectory_sensitivity.signal_row(plant, signal, x0, plant.discrete.nominal(), u, p)
    run = models.simulate(plant, sc)
    return float(getattr(jitter_metrics.report(run.time, run.y @ row, window, ts), field))


def tune_frequency(
    plant: Plant,
    signal: str,
    bounds: Iterable[str] | dict,
    environment: env.Environment,
    *,
    metric: str = "rpe",
    window: float = 2.0,
    ts: float | None = None,
    requirements: Iterable[str | ft.Requirement] = (),
    overrides: Overrides = None,
    max_iter: int = 60,
    scenario: str | None = None,
    duration: float | None = None,
    model: str | Path | None = None,
    operating_points: Iterable[Overrides] = (),
    robust: str = "worst",
    band: tuple[float, float] | None = None,
    result: str | Path | Result | None = None,
    time: float | None = None,
    quantisation: bool = False,
) -> FrequencyTuning:
    """Tune parameters (block gains, ...) to minimise a jitter metric of the sampled closed loop under a
    disturbance environment, subject to margin requirements: IPOPT on exact gradients
    (`csisynth.analysis.frequency_tuning`); then, with a scenario, the check in the time domain.

    Parameters
    ----------
    plant : Plant
        A single-rate sampled loop (the margin gradients need it).
    signal : str
        A scalar output (``<instrument>.los_angle[i]``, rad, or an output component).
    bounds : iterable of str or mapping
        ``LABEL=LOWER:UPPER`` strings or ``{label: (lower, upper)}`` (parameter units).
    environment : Environment
        Disturbance PSDs and harmonic lines at plant inputs (`csisynth.analysis.environment`).
    metric : str
        ``ape``, ``mpe``, ``rpe``, ``stability`` or ``pde`` (the RMS of that error index).
    window, ts : float
        Window Δt and stability time Ts, s.
    requirements : iterable of str or Requirement
        ``QUANTITY@LOOP>=BOUND`` / ``<=``: disk_margin, gain_margin, phase_margin (>=), peak_sensitivity,
        peak_complementary, spectral_radius (<=); LOOP a scalar actuator (``acs.output[1]``) or sensor
        (``bus.rate_error[1]``), as in `margins`. Without a spectral_radius one, the closed loop's
        spectral radius is kept at most halfway from its start to 1 (the tuned loop stays stable).
    overrides : iterable of str or mapping, optional
        The operating point (`operating_point`), and the scenario's overrides for the check.
    max_iter : int
        IPOPT iterations.
    scenario : str, optional
        Simulate it before and after (``duration`` s, default the scenario's) and report ``metric``.
    model : str or Path, optional
        The description whose scenarios ``scenario`` names.
    operating_points : iterable of overrides, optional
        Operating points to be robust over, each as ``overrides`` on top of ``overrides`` (e.g.
        ``["initial.sad.angle[0]=1.5708"]``); default the one of ``overrides``.
    robust : str
        Over several points: minimise the ``"worst"`` objective or the ``"mean"``; the requirements hold
        at every point.
    band : (float, float), optional
        (lower, upper) Hz: the requirements' and the reported margins' band (`margins`).
    result, time : optional
        Linearise at the state of a simulation result at ``time`` s (`operating_point`), every operating
        point's overrides on top of it; default the nominal state.
    quantisation : bool
        True: add the quantisers' quantisation noise (white, q²/12 at their rate: `environment` module doc)
        to the environment. False (default): the environment as given, without it unless it has it
        (`Environment.with_quantisation`).

    Returns
    -------
    FrequencyTuning
        ``format(plant)`` prints the result, the margins, the ``--set`` options and a TOML fragment.
    """
    items = bounds.items() if isinstance(bounds, dict) else bounds
    parsed = [
        tuning.parse_bound(b) if isinstance(b, str) else tuning.parse_bound(f"{b[0]}={b[1][0]!r}:{b[1][1]!r}")
        for b in items
    ]
    try:
        weight = jitter_metrics.weight_of(metric, window, ts)
    except ValueError as exc:
        raise UsageError(f"--metric {metric}: {exc}") from None
    reqs = [_requirement(r) for r in requirements]
    if result is not None:
        result = _result(result)  # read once for every point
    op = operating_point(plant, overrides, result, time, "tune --domain frequency")
    extra = [list(_override_list(overrides)) + list(_override_list(o)) for o in operating_points]
    points = [operating_point(plant, o, result, time, "tune --domain frequency") for o in extra] or [op]
    radii = []
    loops = sorted({r.loop for r in reqs}) or None
    for k, point in enumerate(points):
        start = stability.margins(plant, point, loops, _band(band), together=False)  # its stability only
        radii.append(start.loop_spectral_radius)
        if not start.stable:
            where = f" (operating point {k}: {' '.join(extra[k])})" if extra else ""
            raise PlantError(
                f"the starting point is unstable{where}: spectral radius {start.loop_spectral_radius:.6g} of the "
                "modes in the loops (>= 1); stabilise it before tuning"
            )
    if not any(r.quantity == "spectral_radius" for r in reqs):
        # stay stable: the dominant mode in the loops at most halfway from the start to the unit circle
        reqs.append(ft.Requirement(start.loops[0].loop, "spectral_radius", (1.0 + max(radii)) / 2))
    if quantisation:
        environment = environment.with_quantisation(plant, op)
        if not environment.quantisation:
            raise UsageError(
                f"--quantisation: {plant.manifest.system} has no sampled quantiser (a quantiser block with a period "
                "> 0), so there is no quantisation noise to add"
            )
    term = ft.EnvironmentTerm(signal, environment, weight)
    ft.sampled_jitter(plant, op, signal, environment, weight)  # names and the environment's inputs, checked once
    bounds = [(b.label, b.lower, b.upper) for b in parsed]
    result = ft.tune(plant, op, bounds, [term], reqs, max_iter, points, robust, _band(band))
    tuned = replace(op, p=op.p.copy())
    for lab, v in zip(result.labels, result.tuned):
        tuned.p[plant.parameters.scalar_index(lab)] = v
    loops = sorted({r.loop for r in reqs}) or None
    after = stability.margins(plant, tuned, loops, _band(band))
    before = stability.margins(plant, op, loops, _band(band))
    times = (None, None)
    if scenario is not None:
        times = tuple(
            _time_metric(
                plant, scenario, signal, metric, window, ts, duration, overrides, model, dict(zip(result.labels, v))
            )
            for v in (result.initial, result.tuned)
        )
    return FrequencyTuning(signal, metric, result, before, after, scenario, *times, op.p, environment.quantisation)
