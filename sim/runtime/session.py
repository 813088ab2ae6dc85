"""One scenario run: initial conditions, checks, the tick loop, results streamed to HDF5."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from pathlib import Path

from csisynth.runtime.plant import Plant
from csisynth.runtime.results import ResultWriter, RunMetadata
from csisynth.runtime.run import Stepper, Trajectory, tick_count
from csisynth.runtime.scenario import Scenario

PROGRESS_MIN_TICKS = 5000  # below this a run takes about a second: no bar (nor tqdm's import and monitor thread)
# rows per HDF5 chunk at most (a run's chunks are of equal length, so that the last is not mostly
# padding: mls-scan's 700 s, 21 877 samples, in six chunks of 3647 rows: 76 MB, not 85 MB in 4096-row
# chunks), and bytes of samples collected before a write: a few large writes instead of one per dataset
# and compiled chunk of ticks (measured 2.5x less CPU for three orbits of mls-scan), each in the
# background while the run goes on (the sink's worker thread; UARS: a block of one chunk, 12.7 MB),
# in bounded memory (one block beside the run's two chunk buffers)
CHUNK_ROWS = 4096
BLOCK_BYTES = 16 << 20


def run_scenario(
    plant: Plant,
    scenario: Scenario,
    out: Path | None,
    *,
    overwrite: bool = False,
    progress: bool = True,
    log=print,
    keep: bool = True,
) -> Trajectory:
    """Simulate ``scenario`` and write every plant output to ``out`` as the run goes (``out`` None:
    no file, the trajectory only).

    ``keep``: return every sample in the Trajectory; False: only the final one, so that the
    run holds one chunk of samples in memory (the file has them all). ``log`` also receives
    the one line saying why integrator "auto" fell back to CVODES, if it did."""
    x0, u, p = scenario.checked_vectors(plant)
    if out is None:
        return Stepper(plant, scenario.integrator).run(scenario.duration, x0=x0, u=u, p=p)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    signals = {e.label: (e.size, e.unit) for e in plant.outputs.entries}
    settings = {
        "duration": scenario.duration,
        "integrator": dataclasses.asdict(scenario.integrator),
        "initial": scenario.initial,
        "inputs": scenario.inputs,
        "parameters": scenario.parameters,
    }
    meta = RunMetadata(model_hash=plant.manifest.model_hash, scenario=scenario.name, settings=settings)
    n_ticks = tick_count(scenario.duration, plant.base_tick)
    samples = n_ticks * scenario.integrator.log_substeps + 1
    stepper = Stepper(plant, scenario.integrator)  # says in one line (logging) why auto falls back, if it does
    stepper.prepare(x0, plant.discrete.nominal(), u, p)  # refusals before the result file exists
    states = {"x": plant.states.scalar_labels(), "zd": plant.discrete.scalar_labels()}
    vectors = {"u": (u, plant.inputs.scalar_labels()), "p": (p, plant.parameters.scalar_labels())}
    with (
        ResultWriter(
            out,
            signals,
            meta,
            chunk_rows=math.ceil(samples / math.ceil(samples / CHUNK_ROWS)),  # a short run: one chunk
            overwrite=overwrite,
            states=states,
            vectors=vectors,
            block_bytes=BLOCK_BYTES,
        ) as writer,
        _progress_bar(n_ticks, scenario.name, progress and n_ticks >= PROGRESS_MIN_TICKS) as update,
    ):

        def sink(t, y, x, zd):
            writer.append(t, {e.label: y[:, e.slice] for e in plant.outputs.entries}, {"x": x, "zd": zd})

        traj = stepper.run(scenario.duration, x0=x0, u=u, p=p, sink=sink, progress=update, keep=keep)
    log(f"{scenario.name}: {scenario.duration:g} s simulated ({stepper.settings.method}), {samples} samples -> {out}")
    return traj


@contextlib.contextmanager
def _progress_bar(ticks: int, name: str, shown: bool):
    """``update(ticks done)`` of a tqdm bar on stderr while the block runs; None when not ``shown``,
    and tqdm is not imported (10-20 ms, and the monitor thread its first bar starts)."""
    if not shown:
        yield None
        return
    from tqdm import tqdm  # noqa: PLC0415  (only when a bar is shown)

    with tqdm(total=ticks, unit="tick", desc=name) as bar:
        yield bar.update
