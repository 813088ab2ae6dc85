"""csi montecarlo beyond one process: a real dask scheduler with two workers on 127.0.0.1, the model
shipped to them, and a batch killed mid-way and resumed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from dask.distributed import Client
from test_cli import ROOT, csi

from csisynth.batch import montecarlo
from csisynth.batch.dispersion import Sampling, parse_dispersion
from csisynth.batch.montecarlo import parse_metric, run_batch
from csisynth.batch.table import read_table
from csisynth.modelgen.description.spec import RigidBody, Spacecraft
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.scenario import Scenario, ScenarioError

RIGID = Spacecraft("rigid", RigidBody("bus", 500.0, (0.0, 0.0, 0.0), ((400.0, 0, 0), (0, 450.0, 0), (0, 0, 300.0))))
SPIN = Scenario("spin", duration=5.0, initial={"bus.rate": [0.01, 0.0, 0.0]}, inputs={"bus.torque": [0.2, 0.0, 0.0]})
# a negative inertia fails its run (mass matrix not positive definite): failed rows are resumed too
VARY = ["initial.bus.rate[0]=normal:0.005", "inputs.bus.torque[0]=uniform:-0.5:0.5", "bus.inertia_xx=uniform:-300:700"]
RATE = ["bus.rate[0]:final", "bus.rate[0]:peak", "bus.rate[0]:rms"]
WAIT = 120  # s, the longest wait for a process to start, a worker to join or a batch to end (2 busy cores)


@pytest.fixture(scope="module")
def rigid(compile_plant):
    return compile_plant(RIGID)


def batch(plant, out, runs, seed=0, vary=VARY, **kwargs):
    path = run_batch(
        plant,
        SPIN,
        [parse_dispersion(v) for v in vary],
        [parse_metric(m, 2.0, None) for m in RATE],
        out,
        runs=runs,
        seed=seed,
        progress=False,
        **{"log": lambda *_: None, **kwargs},
    )
    return read_table(path)


def assert_identical(a, b):
    """Every column equal to the bit (NaN of failed runs included)."""
    assert a.columns.keys() == b.columns.keys()
    for name, column in a.columns.items():
        assert column.dtype == b.columns[name].dtype and column.tobytes() == b.columns[name].tobytes(), name


# --------------------------------------------------------------------------- an existing dask cluster


def _stop(processes: list[subprocess.Popen]) -> None:
    """Stop each process in turn (SIGTERM, SIGKILL after 30 s). Sent SIGTERM together, the second of the
    two workers at times hung in its close until the 30 s were out (30.4 s of this module's teardown in a
    profile of the suite, and in a probe alone); one at a time the three ended in about 4 s."""
    for p in processes:
        p.terminate()
        try:
            p.wait(timeout=30)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=30)


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory):
    """The address of a `dask scheduler` with two one-thread `dask worker` processes (no nanny, so
    each is one process to stop by its PID), all on 127.0.0.1, each in a folder of its own."""
    root = tmp_path_factory.mktemp("dask")
    dask = Path(sys.executable).with_name("dask")
    processes = []
    with open(root / "dask.log", "w") as log:
        try:
            info = root / "scheduler.json"
            processes.append(
                subprocess.Popen(
                    [dask, "scheduler", "--host", "127.0.0.1", "--port", "0", "--no-dashboard"]
                    + ["--scheduler-file", info],
                    cwd=root,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                )
            )
            deadline = time.monotonic() + WAIT
            while not info.is_file() and time.monotonic() < deadline and processes[0].poll() is None:
                time.sleep(0.2)
            address = json.loads(info.read_text())["address"]
            for n in range(2):
                folder = root / f"worker{n}"
                folder.mkdir()
                processes.append(
                    subprocess.Popen(
                        [dask, "worker", address, "--host", "127.0.0.1", "--nthreads", "1", "--no-nanny"]
                        + ["--no-dashboard", "--local-directory", folder],
                        cwd=folder,
                        stdout=log,
                        stderr=subprocess.STDOUT,
                    )
                )
            with Client(address, timeout=WAIT) as client:
                client.wait_for_workers(2, timeout=WAIT)
            yield address
        finally:
            _stop(processes[::-1])


def test_a_batch_on_an_existing_scheduler_is_the_local_batch(rigid, scheduler, tmp_path):
    remote = batch(rigid, tmp_path / "remote", runs=12, seed=3, scheduler=scheduler)
    local = batch(rigid, tmp_path / "local", runs=12, seed=3)
    assert (local.columns["status"] == "failed").any() and (local.columns["status"] == "completed").sum() > 6
    assert_identical(remote, local)
    with Client(scheduler, timeout=WAIT) as client:
        loaded = client.run(montecarlo.loaded_plants)
    # both workers ran (12 tasks of one run each, see task_size), each from the copy shipped into its own
    # local directory, not from the generated folder of this process
    assert len(loaded) == 2
    for worker in loaded.values():
        folder = Path(worker[rigid.manifest.model_hash])
        assert folder.parent.name == "csisynth-models" and folder.name == rigid.manifest.model_hash
        assert folder != rigid.directory and not list(folder.glob("*.c")), folder  # compiled artefacts only


def test_the_environment_names_the_scheduler(rigid, scheduler, tmp_path, monkeypatch):
    monkeypatch.setenv("CSI_DASK_SCHEDULER", scheduler)
    said = []
    remote = batch(rigid, tmp_path / "remote", runs=3, log=said.append)
    assert said == [f"spin: 3 runs on dask at {scheduler}"]
    assert_identical(remote, batch(rigid, tmp_path / "local", runs=3, scheduler=None, workers=1))


def test_a_worker_that_cannot_load_the_library_stops_the_batch_in_one_line(rigid, scheduler, tmp_path):
    """A library that does not load stands for one built for another platform."""
    copy = Path(shutil.copytree(rigid.directory, tmp_path / "other"))
    manifest = json.loads((copy / "manifest.json").read_text())
    manifest["model_hash"] = manifest["model_hash"][:-4] + "beef"  # another hash: not the folder shipped before
    (copy / "manifest.json").write_text(json.dumps(manifest))
    plant = Plant(copy)
    (copy / manifest["library"]).write_bytes(b"\x7fELF not a library")
    with pytest.raises(PlantError) as exc:
        batch(plant, tmp_path / "mc", runs=2, scheduler=scheduler)
    message = str(exc.value)
    assert "\n" not in message and message.startswith("dask worker tcp://127.0.0.1:"), message
    assert "cannot load the compiled model rigid" in message
    assert not (tmp_path / "mc").exists()


def test_an_unreachable_scheduler_is_one_line(tmp_path):
    out = csi(
        "montecarlo", "mls-scan", "--duration", 1, "--runs", 2, "--vary", "bus.mass=normal:1",
        "--metric", "bus.rate.roll", "--out", tmp_path / "mc", "--scheduler", "tcp://127.0.0.1:1", "--quiet",
        env={"CSI_DASK_SCHEDULER": ""},
    )  # fmt: skip
    assert out.returncode == 2, out.stderr
    assert out.stderr.count("\n") == 1 and "--scheduler tcp://127.0.0.1:1: cannot connect" in out.stderr, out.stderr


# --------------------------------------------------------------------------- resume


def test_a_killed_batch_resumes_to_the_uninterrupted_table(rigid, tmp_path):
    """The batch SIGKILLs its own process after recording 5 of 12 runs; --resume runs the rest."""
    script = textwrap.dedent(f"""
        import os, signal, sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_batch_cluster import batch
        from csisynth.batch.table import TableWriter
        from csisynth.runtime.plant import Plant
        record, done = TableWriter.record, []
        def record_then_die(self, *args):
            record(self, *args)
            done.append(args[0])
            if len(done) == 5:
                os.kill(os.getpid(), signal.SIGKILL)
        TableWriter.record = record_then_die
        batch(Plant({str(rigid.directory)!r}), {str(tmp_path / "mc")!r}, runs=12, seed=7, keep_runs=True)
    """)
    killed = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=WAIT * 3)
    assert killed.returncode == -9, killed.stderr
    partial = read_table(tmp_path / "mc" / "montecarlo.h5")
    assert (partial.columns["status"] != "pending").sum() == 5 and not (tmp_path / "mc" / "montecarlo.csv").exists()
    assert (partial.columns["status"] == "failed").any()  # failed runs are not completed: run again
    left = (partial.columns["status"] != "completed").sum()
    said = []
    resumed = batch(rigid, tmp_path / "mc", runs=12, seed=7, keep_runs=True, resume=True, log=said.append)
    assert said == [f"spin: {left} of 12 runs left in this process"]
    whole = batch(rigid, tmp_path / "whole", runs=12, seed=7, keep_runs=True)
    assert_identical(resumed, whole)
    assert (tmp_path / "mc" / "montecarlo.csv").read_bytes() == (tmp_path / "whole" / "montecarlo.csv").read_bytes()
    assert sorted(p.name for p in (tmp_path / "mc").glob("run-*.h5")) == [
        f"run-{i:04d}.h5" for i in np.flatnonzero(whole.completed)
    ]
    # resuming a finished batch runs its failed runs again (they fail again) and changes nothing
    said.clear()
    assert_identical(
        batch(rigid, tmp_path / "mc", runs=12, seed=7, keep_runs=True, resume=True, log=said.append), whole
    )
    assert said == [f"spin: {(whole.columns['status'] == 'failed').sum()} of 12 runs left in this process"]


@pytest.mark.parametrize(
    "change,message",
    [
        ({"seed": 8}, "(seed: 7, not 8)"),
        ({"runs": 13}, "(runs: 12, not 13)"),
        ({"vary": VARY[:2]}, "(dispersions: "),
        ({"keep_runs": True}, "(keep_runs: "),
        ({"sampling": Sampling("latin-hypercube")}, '(sampling: {"method": "random"'),
    ],
    ids=["seed", "runs", "dispersions", "keep_runs", "sampling"],
)
def test_resuming_another_batch_is_refused_in_one_line(rigid, tmp_path, change, message):
    first = batch(rigid, tmp_path, runs=12, seed=7)
    with pytest.raises(ScenarioError) as exc:
        batch(rigid, tmp_path, **{"runs": 12, "seed": 7, **change, "resume": True})
    assert (
        "\n" not in str(exc.value) and str(exc.value).startswith(f"--resume: {tmp_path}") and message in str(exc.value)
    ), exc.value
    assert_identical(read_table(tmp_path / "montecarlo.h5"), first)  # untouched
