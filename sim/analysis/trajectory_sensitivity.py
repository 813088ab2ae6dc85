"""Time-domain sensitivities: d(signal)/d(parameters) along a simulation, and of its jitter metrics.

Where the run takes etd (the default, ``integrator.method = "auto"``, with fixed steps) its discrete
scheme is differentiated exactly by `csisynth.runtime.exponential_sensitivity` (the step matrices'
dependence on the parameters included), the derivatives of the very run a simulation gives.
Otherwise the tick loop (`csisynth.runtime.run.Stepper`, differentiable) is differentiated in forward mode: CasADi turns
each CVODES call into an integration of the state together with its forward sensitivity equations
(on the saved graphs: they need second derivatives of the ode), or differentiates the fixed RK4
steps through the generated C and its forward derivative ``fwd1_ode``; the discrete updates are
differentiated exactly (almost everywhere: a saturation or a mode switch has a kink). Chunks are
chained by their state sensitivities, so memory does not grow with the duration. The samples are
those of `csisynth.runtime.run.Stepper.run`: every logged substep, then the final state.

Metrics. Every RMS metric of `csisynth.analysis.jitter` is the root of a quadratic form Q(y) (a linear operation
on the samples, squared and averaged), so its derivative along dy is B(y, dy) / σ with the exact
polarisation B(y, d) = (Q(y + d) − Q(y − d)) / 4. The peak metrics (peak-to-peak in a window,
APE max, RPE peak) are piecewise linear in y: their derivative is the central difference along dy
with a step of 1e-7 of the signal's range, exact while the maximising samples do not change.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from csisynth.analysis import jitter
from csisynth.analysis.linear import OperatingPoint, output_rows
from csisynth.analysis.sensitivity import Sensitivity
from csisynth.modelgen.contract.errors import UsageError
from csisynth.runtime import run
from csisynth.runtime.exponential_sensitivity import EtdSensitivity, applies
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.run import IntegratorSettings, Stepper, tick_count
from csisynth.runtime.scenario import Scenario

METRICS = jitter.REPORT_METRICS
_PEAK_STEP = 1e-7  # of the signal's range: piecewise-linear metrics keep their active samples


@dataclass(frozen=True)
class SignalSensitivity:
    """A scalar signal y(t) of a run and its derivatives dy/dp_j (signal unit per parameter unit)."""

    time: np.ndarray  # (n,) s
    y: np.ndarray  # (n,)
    dy: np.ndarray  # (n, n_parameters)
    parameters: list[str]
    values: np.ndarray  # the parameters' values in the run


def signal_row(plant: Plant, label: str, x0, zd0, u, p) -> np.ndarray:
    """The output-vector weights of one scalar signal: an output component, or
    ``<instrument>.los_angle[i]`` (rad), the line of sight's component along e_i ⊥ its boresight
    at t = 0 (`csisynth.analysis.linear.output_rows`; zero at t = 0)."""

    names, rows = output_rows(plant, OperatingPoint(0.0, x0, zd0, u, p), [label])
    if len(names) != 1:
        raise PlantError(f"{label!r}: give one scalar signal (one of {', '.join(names)})")
    return rows[0]


def differentiable_loop(plant: Plant, settings: IntegratorSettings) -> Stepper | EtdSensitivity:
    """The loop whose runs :func:`signal_sensitivity` differentiates with ``settings``: etd's
    (`csisynth.runtime.exponential_sensitivity`) where they resolve to etd with fixed steps, else a
    differentiable `csisynth.runtime.run.Stepper` (CVODES or RK4; "auto" logs its one-line reason)."""
    stepper = Stepper(plant, settings, differentiable=True)
    return EtdSensitivity(plant, stepper.settings) if applies(stepper.settings) else stepper


def signal_sensitivity(
    plant: Plant,
    signal: str,
    parameters,
    duration: float,
    x0=None,
    zd0=None,
    u=None,
    p=None,
    settings: IntegratorSettings = IntegratorSettings(),
    stepper: Stepper | EtdSensitivity | None = None,
    progress=None,
) -> SignalSensitivity:
    """Simulate ``duration`` s and return ``signal`` with its forward sensitivities to ``parameters``
    (scalar parameter labels). ``stepper``: reuse a loop of :func:`differentiable_loop` of the same plant
    and settings."""
    x = plant.states.nominal() if x0 is None else np.asarray(x0, float)
    zd = plant.discrete.nominal() if zd0 is None else np.asarray(zd0, float)
    u = plant.inputs.nominal() if u is None else np.asarray(u, float)
    p = plant.parameters.nominal() if p is None else np.asarray(p, float)
    cols = [plant.parameters.scalar_index(lab) for lab in parameters]
    row = signal_row(plant, signal, x, zd, u, p)
    stepper = stepper or differentiable_loop(plant, settings)
    if isinstance(stepper, EtdSensitivity):
        times, ys, dys = stepper.run(duration, row[None, :], cols, x, zd, u, p, progress)
        return SignalSensitivity(times, ys[:, 0], dys[:, 0, :], list(parameters), p[cols])
    nf, m, h = len(cols), stepper.settings.log_substeps, plant.base_tick
    dp = np.zeros((p.size, nf))
    dp[cols, range(nf)] = 1.0
    dx, dz = np.zeros((x.size, nf)), np.zeros((zd.size, nf))
    n_ticks = tick_count(duration, h)
    times, ys, dys = [], [], []
    k0 = 0
    while k0 < n_ticks:
        n = min(stepper.settings.ticks_per_chunk, n_ticks - k0)
        loop = stepper.loop(n)
        ticks = np.arange(k0, k0 + n, dtype=float)[None, :]
        try:
            X, Z, Y, XL = loop(x, zd, ticks, u, p)
            # direction j of a forward seed or derivative occupies columns j n' .. (j + 1) n' - 1, n' the
            # width of the argument (u, p and the ticks are mapped over the n ticks: n' = n)
            dX, dZ, dY, _ = (
                np.array(a)
                for a in loop.forward(nf)(
                    x,
                    zd,
                    ticks,
                    u,
                    p,
                    X,
                    Z,
                    Y,
                    XL,
                    dx,
                    dz,
                    np.zeros((1, n * nf)),
                    np.zeros((u.size, n * nf)),
                    np.repeat(dp, n, axis=1),
                )
            )
        except RuntimeError as exc:
            raise PlantError(
                f"the sensitivity run failed in t = {k0 * h:g} .. {(k0 + n) * h:g} s: {str(exc).splitlines()[-1]}"
            ) from None
        X, Z, Y = np.array(X), np.array(Z), np.array(Y)
        times.append(run.sample_times(k0, n, m, h))
        ys.append(Y.T @ row)
        dys.append(np.einsum("i,ijk->kj", row, dY.reshape(Y.shape[0], nf, n * m)))
        x, zd = X[:, -1], Z[:, -1]
        dx, dz = dX[:, n - 1 :: n], dZ[:, n - 1 :: n]
        if progress is not None:
            progress(n)
        k0 += n
    t_end = n_ticks * h
    out = plant.output_graph
    y_end = out(t_end, x, zd, u, p)
    dy_end = np.array(out.forward(nf)(t_end, x, zd, u, p, y_end, np.zeros((1, nf)), dx, dz, np.zeros((u.size, nf)), dp))
    times.append([t_end])
    ys.append(np.array(y_end).T @ row)
    dys.append((row @ dy_end)[None, :])
    return SignalSensitivity(np.concatenate(times), np.concatenate(ys), np.vstack(dys), list(parameters), p[cols])


def sample_times(plant: Plant, settings: IntegratorSettings, duration: float) -> np.ndarray:
    """The sample times (s) of a run of ``duration`` s (as `csisynth.runtime.run.Stepper.run` logs them)."""
    n = tick_count(duration, plant.base_tick)
    return np.append(run.sample_times(0, n, settings.log_substeps, plant.base_tick), n * plant.base_tick)


def check_metric(t, metric: str, window: float, ts: float | None) -> None:
    """A one-line error, before any run, for a metric that a record at times ``t`` cannot give."""
    metric_gradient(t, np.zeros(len(t)), np.zeros((len(t), 0)), metric, window, ts)


def metric_gradient(t, y, dy, metric: str, window: float, ts: float | None = None) -> tuple[float, np.ndarray]:
    """A `csisynth.analysis.jitter.report` metric of y and its derivatives along the columns of dy (module doc)."""
    if metric not in METRICS:
        raise PlantError(f"unknown metric {metric!r} (known: {', '.join(METRICS)})")

    def value(v):
        try:
            out = getattr(jitter.report(t, v, window, ts), metric)
        except ValueError as exc:  # a window or ts the record cannot hold
            raise PlantError(f"{metric}: {exc}") from None
        if out is None:
            raise PlantError(f"metric {metric} needs --ts")
        return out

    s = value(y)
    dy = np.asarray(dy, float).reshape(len(y), -1)
    grad = np.zeros(dy.shape[1])
    for j in range(dy.shape[1]):
        d = dy[:, j]
        if not np.any(d):
            continue
        if metric.endswith("_rms"):
            scale = np.max(np.abs(y)) / np.max(np.abs(d)) if np.any(y) else 1.0  # balance the round-off
            grad[j] = (value(y + scale * d) ** 2 - value(y - scale * d) ** 2) / (4 * scale * s) if s else 0.0
        else:
            eps = _PEAK_STEP * max(np.ptp(y), np.max(np.abs(y)), 1e-300) / np.max(np.abs(d))
            grad[j] = (value(y + eps * d) - value(y - eps * d)) / (2 * eps)
    return float(s), grad


def scenario_start(plant: Plant, scenario: Scenario, metric: str, window: float, ts: float | None):
    """(x0, u, p) of ``scenario``, its mass matrix checked, and the `csisynth.analysis.jitter.report`
    ``metric`` (window Δt, Ts in s) checked against its samples: one-line errors before any run."""
    x0, u, p = scenario.checked_vectors(plant)
    check_metric(sample_times(plant, scenario.integrator, scenario.duration), metric, window, ts)
    return x0, u, p


def scenario_sensitivity(
    plant: Plant,
    scenario: Scenario,
    signal: str,
    parameters,
    metric: str = "rpe",
    window: float = 2.0,
    ts: float | None = None,
    progress=None,
) -> Sensitivity:
    """dσ/dp of a time-domain jitter metric σ of ``signal`` (a scalar output component or
    ``<instrument>.los_angle[i]``) over a run of ``scenario``, by forward sensitivities.

    ``metric``: a choice of `csisynth.analysis.jitter.METRIC_CHOICES` (``rpe`` is the RMS of the RPE,
    ``peak_to_peak`` the peak in a window); ``window`` Δt and ``ts`` Ts in s; ``parameters``: scalar
    parameter labels (one set of sensitivity equations each); ``progress(n)`` after every n ticks.
    The metric is checked against the run's samples before anything runs."""
    if not parameters:
        raise UsageError(
            "time-domain sensitivities cost one set of sensitivity equations per parameter: name them with --parameter"
        )
    if not signal:
        raise UsageError("--scenario needs --signal (the scalar signal whose jitter to differentiate)")
    field = jitter.report_metric(metric)
    x0, u, p = scenario_start(plant, scenario, field, window, ts)
    sens = signal_sensitivity(
        plant,
        signal,
        list(parameters),
        scenario.duration,
        x0=x0,
        u=u,
        p=p,
        settings=scenario.integrator,
        progress=progress,
    )
    value, grad = metric_gradient(sens.time, sens.y, sens.dy, field, window, ts)
    return Sensitivity.of(value, sens.parameters, grad, sens.values)
