"""Monte Carlo of a scenario: sampled runs (see csisynth.batch.dispersion), independent, reduced to metrics.

Runs go in this process (``workers`` <= 1, for debugging) or on a local dask cluster of
one-thread worker processes; each process loads the compiled plant once, and the parameters
being varied are inputs of the generated code, so nothing is regenerated. A run that fails
(SimulationError, or a sample whose mass matrix is not positive definite) is recorded as
failed with its message; the others go on. The table (csisynth.batch.table) is written as runs
complete.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from csisynth.analysis import jitter
from csisynth.batch.dispersion import (
    Dispersion,
    draw,
    resolve_dispersion,
    run_seeds,
    scalar_index,
    scalar_target,
)
from csisynth.batch.table import TableWriter
from csisynth.modelgen.contract.errors import OutputExists
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.run import SimulationError
from csisynth.runtime.scenario import Scenario, ScenarioError
from csisynth.runtime.session import run_scenario

TABLE = "montecarlo.h5"
SIMPLE_KINDS = ("peak", "rms", "final")  # max |y|, sqrt(mean y^2), y at the end
JITTER_KINDS = tuple(m for m in jitter.REPORT_METRICS if not m.startswith("ape_"))  # ape: peak and rms above


# --------------------------------------------------------------------------- metrics


@dataclass(frozen=True)
class Metric:
    """A number per run from one scalar output: ``peak``, ``rms``, ``final``, or a jitter metric of
    `csisynth.analysis.jitter.report` over ``window`` (and ``ts``), s."""

    signal: str
    kind: str
    window: float
    ts: float | None

    @property
    def name(self) -> str:
        return f"{self.signal}:{self.kind}"

    def value(self, time: np.ndarray, y: np.ndarray) -> float:
        if self.kind == "peak":
            return float(np.max(np.abs(y)))
        if self.kind == "rms":
            return math.sqrt(float(np.mean(np.square(y))))
        if self.kind == "final":
            return float(y[-1])
        return float(getattr(jitter.report(time, y, self.window, self.ts), self.kind))


def parse_metric(text: str, window: float, ts: float | None) -> Metric:
    """``SIGNAL[:KIND]``, KIND one of SIMPLE_KINDS or JITTER_KINDS (default peak)."""
    signal, _, kind = text.rpartition(":") if ":" in text else (text, "", "peak")
    if kind not in SIMPLE_KINDS + JITTER_KINDS:
        raise ScenarioError(f"--metric {text}: unknown kind {kind!r} (known: {', '.join(SIMPLE_KINDS + JITTER_KINDS)})")
    if kind in jitter.NEEDS_TS and ts is None:
        raise ScenarioError(f"--metric {text}: {kind} needs --ts")
    return Metric(signal.strip(), kind, window, ts)


def check_metric(m: Metric, plant: Plant, scenario: Scenario) -> str:
    """The unit of ``m``; an unknown or vector signal, or windows too long for the run, are one-line errors."""
    scalar_index(plant.outputs, m.signal, f"--metric {m.name}")
    if m.kind in JITTER_KINDS:
        n = math.ceil(scenario.duration / plant.base_tick - 1e-9) * scenario.integrator.log_substeps
        time = np.arange(n + 1) * plant.base_tick / scenario.integrator.log_substeps  # the run's sample times
        try:
            m.value(time, np.zeros_like(time))
        except ValueError as exc:
            raise ScenarioError(f"--metric {m.name}: {exc}") from None
    return plant.outputs.owner(m.signal).unit


# --------------------------------------------------------------------------- runs


@dataclass(frozen=True)
class Batch:
    """What every run shares (sent to the workers): the generated system, the metrics, the run files."""

    generated: str
    model_hash: str
    metrics: tuple[Metric, ...]
    keep: str | None  # folder of the run files, None: no run files


@dataclass(frozen=True)
class RunOutcome:
    index: int
    status: str  # "completed" or "failed"
    message: str
    metrics: dict[str, float]


_PLANTS: dict[tuple[str, str], Plant] = {}  # one compiled plant per process and generated system


def _plant(directory: str, model_hash: str) -> Plant:
    if (directory, model_hash) not in _PLANTS:
        plant = Plant(directory)
        if plant.manifest.model_hash != model_hash:
            raise PlantError(f"{directory}: regenerated during the batch (model hash changed)")
        _PLANTS[directory, model_hash] = plant
    return _PLANTS[directory, model_hash]


def run_file(folder: str | Path, index: int) -> Path:
    return Path(folder) / f"run-{index:04d}.h5"


def simulate(batch: Batch, index: int, scenario: Scenario) -> RunOutcome:
    """Run ``scenario`` (one sample) and reduce it to the batch's metrics."""
    plant = _plant(batch.generated, batch.model_hash)
    try:
        out = run_file(batch.keep, index) if batch.keep else None
        traj = run_scenario(plant, scenario, out, progress=False, log=lambda *_: None)
    except (SimulationError, PlantError) as exc:
        return RunOutcome(index, "failed", str(exc), {})
    return RunOutcome(
        index, "completed", "", {m.name: m.value(traj.time, traj.signal(m.signal)) for m in batch.metrics}
    )


def outcomes(batch: Batch, scenarios: list[Scenario], workers: int) -> Iterator[RunOutcome]:
    """The outcome of every run, in completion order: in this process if ``workers`` <= 1, else on
    a local dask cluster of ``workers`` one-thread processes (started by spawning, so a calling
    script needs the ``if __name__ == "__main__":`` guard)."""
    if workers <= 1:
        for i, sc in enumerate(scenarios):
            yield simulate(batch, i, sc)
        return
    from dask.distributed import Client, LocalCluster, as_completed

    with (
        LocalCluster(
            n_workers=min(workers, len(scenarios)),
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as cluster,
        Client(cluster) as client,
    ):
        futures = [client.submit(simulate, batch, i, sc, pure=False) for i, sc in enumerate(scenarios)]
        for future in as_completed(futures):
            yield future.result()


def run_batch(
    plant: Plant,
    scenario: Scenario,
    dispersions: list[Dispersion],
    metrics: list[Metric],
    out: Path,
    *,
    runs: int,
    seed: int = 0,
    workers: int = 1,
    keep_runs: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    log=print,
) -> Path:
    """Simulate ``runs`` samples of ``scenario``; write ``out/montecarlo.h5`` as they complete (and its
    CSV copy, and ``out/run-NNNN.h5`` with ``keep_runs``). Returns the table's path."""
    if runs < 1:
        raise ScenarioError(f"--runs {runs}: need at least one run")
    if workers < 0:
        raise ScenarioError(f"--workers {workers}: need 0 or more")
    if seed < 0:
        raise ScenarioError(f"--seed {seed}: need 0 or more")
    names = [m.name for m in metrics]
    if len(set(names)) < len(names):
        raise ScenarioError(f"--metric: {sorted(n for n in names if names.count(n) > 1)[0]} given twice")
    targets = [scalar_target(d, plant, scenario) for d in dispersions]  # bus.mass = parameters.bus.mass
    for i, t in enumerate(targets):
        if t in targets[:i]:
            raise ScenarioError(
                f"--vary {dispersions[i].label}: sets the same value as --vary {dispersions[targets.index(t)].label}"
            )
    resolved = [resolve_dispersion(d, plant, scenario) for d in dispersions]
    dispersions = [d for d, _ in resolved]
    units = {d.label: unit for d, unit in resolved} | {m.name: check_metric(m, plant, scenario) for m in metrics}
    seeds = run_seeds(seed, runs)
    samples = [draw(dispersions, s) for s in seeds]
    scenarios = [scenario.with_overrides([f"{k}={v!r}" for k, v in sample.items()]) for sample in samples]
    out = Path(out).resolve()
    _clear(out, overwrite)
    attrs = {
        "model_hash": plant.manifest.model_hash,
        "scenario": scenario.name,
        "seed": seed,
        "dispersions": [{"label": d.label, "spec": d.text, "nominal": d.nominal} for d in dispersions],
        "metrics": [{"name": m.name, **dataclasses.asdict(m)} for m in metrics],
        "settings": {
            "duration": scenario.duration,
            "initial": scenario.initial,
            "inputs": scenario.inputs,
            "parameters": scenario.parameters,
            "integrator": dataclasses.asdict(scenario.integrator),
        },
    }
    batch = Batch(str(plant.directory), plant.manifest.model_hash, tuple(metrics), str(out) if keep_runs else None)
    log(
        f"{scenario.name}: {runs} runs "
        + (f"on {min(workers, runs)} dask workers" if workers > 1 else "in this process")
    )
    with (
        TableWriter(out / TABLE, seeds, samples, units, attrs) as table,
        tqdm(total=runs, unit="run", desc=scenario.name, disable=not progress) as bar,
    ):
        for outcome in outcomes(batch, scenarios, workers):
            table.record(outcome.index, outcome.status, outcome.message, outcome.metrics)
            bar.update()
    return table.path


def _clear(out: Path, overwrite: bool) -> None:
    """Refuse to mix batches in one folder; with ``overwrite``, remove the previous one."""
    previous = [p for p in (out / TABLE, (out / TABLE).with_suffix(".csv")) if p.exists()] + sorted(
        out.glob("run-*.h5")
    )
    if previous and not overwrite:
        raise OutputExists(
            f"{out} already holds a Monte Carlo batch ({previous[0].name}); use --overwrite to replace it"
        )
    for p in previous:
        p.unlink()
