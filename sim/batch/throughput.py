"""Throughput of a Monte Carlo batch: a serial single-process batch against the local dask cluster.

Efficiency = serial time / (workers x parallel wall time), both for the same number of runs; the
parallel wall includes starting the local cluster and writing the table. The serial time is
measured on the first ``serial_runs`` runs and scaled by runs / serial_runs (a run's cost does not
depend on its index); ``serial_runs = runs`` measures it whole.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from csisynth.batch.dispersion import parse_dispersion
from csisynth.batch.montecarlo import parse_metric, run_batch
from csisynth.runtime.plant import Plant
from csisynth.runtime.scenario import Scenario

DISPERSIONS = ("bus.mass=normal:2%", "initial.bus.rate[0]=uniform:-1e-5:1e-5")  # the bench target's two
METRICS = ("mls.los[2]:rms", "bus.attitude.roll:peak_to_peak")


@dataclass(frozen=True)
class Throughput:
    """Wall times (s) of ``runs`` runs: ``serial`` in one process (scaled from ``serial_runs``),
    ``parallel`` on ``workers`` local dask workers; ``efficiency`` = serial / (workers x parallel)."""

    runs: int
    serial_runs: int
    workers: int
    serial: float
    parallel: float

    @property
    def efficiency(self) -> float:
        return self.serial / (self.workers * self.parallel)


def measure(
    plant: Plant, scenario: Scenario, runs: int, *, workers: int = 2, serial_runs: int | None = None, seed: int = 0
) -> Throughput:
    """Time ``runs`` runs of ``scenario`` with the bench's two dispersions and two metrics, serial and on
    ``workers`` local dask workers (the tables in a temporary folder, removed after)."""
    serial_runs = min(runs, serial_runs or runs)
    dispersions = [parse_dispersion(text) for text in DISPERSIONS]
    metrics = [parse_metric(text, 2.0, None) for text in METRICS]

    def timed(out: Path, n: int, w: int) -> float:
        start = time.perf_counter()
        run_batch(plant, scenario, dispersions, metrics, out, runs=n, seed=seed, workers=w, progress=False, log=_quiet)
        return time.perf_counter() - start

    with tempfile.TemporaryDirectory(prefix="csisynth-throughput-") as folder:
        serial = timed(Path(folder) / "serial", serial_runs, 1) * runs / serial_runs
        parallel = timed(Path(folder) / "parallel", runs, workers)
    return Throughput(runs, serial_runs, workers, serial, parallel)


def _quiet(*_) -> None:
    pass
