"""Gradient-based tuning of controller gains (or any parameters) against a jitter metric.

The objective is one time-domain metric of one signal over a scenario run (`csisynth.analysis.jitter.report`:
``rpe_rms``, ``peak_to_peak``, ...); its gradient with respect to the tuned parameters comes from
the forward sensitivities of the run (`csisynth.analysis.trajectory_sensitivity`: etd's own derivatives
where the run takes etd, the default), so each iteration costs one simulation with its sensitivity
equations. L-BFGS-B (SciPy) works on the parameters scaled by their initial magnitudes and on the
objective scaled by its initial value, within the given bounds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import optimize

from csisynth.analysis import trajectory_sensitivity as sens
from csisynth.modelgen.contract import physical
from csisynth.modelgen.contract.errors import UsageError
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.run import IntegratorSettings


@dataclass(frozen=True)
class Bound:
    """A tuned parameter and its range (parameter units)."""

    label: str
    lower: float
    upper: float


def parse_bound(text: str) -> Bound:
    """``LABEL=LOWER:UPPER`` (parameter units), LOWER < UPPER."""
    label, sep, rng = text.partition("=")
    lo, sep2, hi = rng.partition(":")
    try:
        bound = Bound(label.strip(), float(lo), float(hi))
    except ValueError:
        bound = None
    if not (sep and sep2 and bound) or not bound.lower < bound.upper:
        raise UsageError(f"--tune {text!r}: expected LABEL=LOWER:UPPER with LOWER < UPPER")
    return bound


def check_max_iter(max_iter) -> None:
    """Raise `UsageError` unless ``max_iter`` (the optimiser's iterations, both tuners') is a whole number >= 1."""
    if isinstance(max_iter, bool) or not isinstance(max_iter, int) or max_iter < 1:
        raise UsageError(f"--max-iter {max_iter}: expected at least 1 iteration")


@dataclass(frozen=True)
class TuneResult:
    labels: list[str]
    initial: np.ndarray
    tuned: np.ndarray
    objective_initial: float  # signal units
    objective_tuned: float
    gradient: np.ndarray  # d(objective)/d(parameter) at the tuned values
    iterations: int
    evaluations: int
    converged: bool
    message: str

    def format(self, metric: str, signal: str) -> str:
        lines = [
            f"{metric} of {signal}: {self.objective_initial:.6g} -> {self.objective_tuned:.6g} "
            f"({self.evaluations} runs, {self.iterations} iterations; {self.message})",
            f"{'parameter':32s} {'initial':>14} {'tuned':>14} {'d(metric)/dp':>14}",
        ]
        lines += [
            f"{lab:32s} {a:14.6g} {b:14.6g} {g:14.4g}"
            for lab, a, b, g in zip(self.labels, self.initial, self.tuned, self.gradient)
        ]
        return "\n".join(lines)


def tune(
    plant: Plant,
    bounds: list[Bound],
    signal: str,
    metric: str,
    duration: float,
    window: float = 2.0,
    ts: float | None = None,
    x0=None,
    u=None,
    p=None,
    settings: IntegratorSettings = IntegratorSettings(),
    max_iter: int = 30,
    tol: float = 1e-8,
    progress=None,
) -> TuneResult:
    """Minimise ``metric`` of ``signal`` over a ``duration`` s run from (x0, u, p) over the bounded
    parameters; ``progress(objective)`` is called after every run."""
    if not bounds:
        raise PlantError("give at least one parameter to tune")
    check_max_iter(max_iter)
    p = plant.parameters.nominal() if p is None else np.asarray(p, float)
    cols = [plant.parameters.scalar_index(b.label) for b in bounds]
    twice = next((b.label for i, b in enumerate(bounds) if cols[i] in cols[:i]), None)
    if twice is not None:
        raise PlantError(f"{twice}: given twice (one parameter, one bound)")
    for b in bounds:
        physical.check_tuned_range(plant.parameters, b.label, b.lower, b.upper)
    lo, hi = np.array([b.lower for b in bounds]), np.array([b.upper for b in bounds])
    p0 = p[cols].copy()
    for b, v in zip(bounds, p0):
        if not b.lower <= v <= b.upper:
            raise PlantError(f"{b.label} = {v:g} is outside its bounds [{b.lower:g}, {b.upper:g}]")
    # the optimiser works on p / scale: the initial magnitude, else the range (1 for an unbounded zero)
    scale = np.where(p0 != 0, np.abs(p0), np.where(np.isfinite(hi - lo), np.maximum(hi - lo, 1e-300), 1.0))
    stepper = sens.differentiable_loop(plant, settings)
    labels = [b.label for b in bounds]
    cache: dict[bytes, tuple[float, np.ndarray]] = {}

    def evaluate(v: np.ndarray) -> tuple[float, np.ndarray]:
        key = v.tobytes()
        if key not in cache:
            pv = p.copy()
            pv[cols] = v * scale
            run = sens.signal_sensitivity(plant, signal, labels, duration, x0=x0, u=u, p=pv, stepper=stepper)
            cache[key] = sens.metric_gradient(run.time, run.y, run.dy, metric, window, ts)
            if progress is not None:
                progress(cache[key][0])
        return cache[key]

    f0, g0 = evaluate(p0 / scale)
    if f0 == 0:
        raise PlantError(f"{metric} of {signal} is zero at the initial values: nothing to tune")
    if not np.any(g0):
        raise PlantError(
            f"{metric} of {signal} does not depend on {', '.join(labels)} here (zero gradient; is the block enabled?)"
        )

    def objective(v):
        f, g = evaluate(v)
        return f / f0, g * scale / f0

    res = optimize.minimize(
        objective,
        p0 / scale,
        jac=True,
        method="L-BFGS-B",
        bounds=list(zip(lo / scale, hi / scale)),
        options={"maxiter": max_iter, "ftol": tol, "gtol": tol},
    )
    f, g = evaluate(res.x)
    return TuneResult(
        labels, p0, res.x * scale, f0, f, g, int(res.nit), len(cache), bool(res.success), str(res.message)
    )
