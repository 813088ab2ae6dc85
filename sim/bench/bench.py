"""`make bench`: the embedded UARS model on the mls-scan scenario, side by side.

  A    csisynth: generated C, the compiled tick loop (csisynth.runtime.run.Stepper), CVODES Adams with
       the scenario's settings
  A2   the same with fixed-step RK4, IntegratorSettings.rk_steps (checked for stability
       first: run only if h lambda lies in RK4's stability region for every eigenvalue
       lambda of the state Jacobian at the initial state)
  A3   the default, integrator.method = "auto": the exponential integrator etd
       (csisynth.runtime.exponential): one step per output substep (ETD3 multistep, ETD2RK where
       the forcing breaks), the Jacobian at the start integrated exactly, no error control; its
       tick loop is compiled C (modelgen/compiler/tickloop.c) instead of a CasADi map over ticks
  A10  CVODES Adams at reltol 1e-10, abstol 1e-12: the reference of the default's final quaternion
  B    the plain NumPy equations (csisynth.bench.numpy_model) with scipy solve_ivp DOP853, straight
       through (no block drives the plant: the scenario switches the controller off)
  C    the CasADi expressions without C codegen: the synthesised System's SX Functions
       evaluated by CasADi's virtual machine, the same CVODES tick integrator

  L    linear analysis: linearisation and the frequency response of every source -> line of
       sight channel (against python-control's frequency_response), RMS-jitter gradient
  M    the stability margins of every UARS loop (csisynth.analysis.margins: at the actuators, all together, and
       at the sensors, all together), cold and warm, and the
       process wall of `csi margins`
  T    the README's UARS tuning study (csisynth.study.tuning: 8 attitude gains, 4 array drive angles,
       IPOPT against HALOE's RPE with a disk margin at each wheel), its wall and process CPU
  MC   with --montecarlo RUNS: a Monte Carlo batch on the local 2-worker dask cluster against one
       process (csisynth.batch.throughput), in this process (the cluster's workers are its children)

  S    three orbits of mls-scan with the default as `csi simulate` runs them (run_scenario,
       outputs streamed to HDF5, only a chunk kept in memory): wall and peak RSS
  H    the closed-loop scenarios with stepper blocks, haloe-sunrise (170 s) and all-payloads
       (300 s): the default against CVODES Adams at the scenario's reltol 1e-8 (walls, the HALOE
       mode sequence and switching ticks, the validation quantity of haloe-sunrise)
  W    whole commands as a user runs them, each a fresh `csi` process (process wall, best of three, and
       that run's CPU; after one untimed run, which records the system's inputs, memoises the modes
       table and keeps the ode's structure for the run's start):
       `csi --help`, `csi modes`, `csi simulate mls-scan` (700 s, the default, HDF5 written) and,
       with the orbits, `csi simulate mls-scan --duration 17400` once (wall and the process's peak RSS)
  G    `csi generate` of UARS as a user waits for it (process wall, one run each): from clean (an empty
       output folder and object cache), then in a copy of the description after a change of one block's
       parameter (the acs period) and of the blocks' structure (acs reads one input fewer; a new
       block), each against the walls of the commit before the issue (BEFORE_GENERATE, measured on
       the machine of the issue; the bench cannot build that commit)
  E    etd with error control (integrator.etd_error_control) at reltol 1e-6 and 1e-8 on mls-scan: wall,
       steps, rejected ticks, re-linearisations, the final state against A10 (the error follows the tolerance),
       and the default's targets (wall, quaternion) as if it were the default
  D    derivatives (issue 16 item 4): `csi sensitivity --scenario all-payloads --duration 30` of the RMS RPE
       of a modal coordinate to two parameters, by the default (etd's own forward sensitivities,
       csisynth.runtime.exponential_sensitivity) against RK4's forward sensitivities (today's fast path
       before), in this process and as whole commands; the default's derivatives against central
       differences of the default run
  U    set-up of etd's step matrices for a 510-state Jacobian: UARS's (110 states) at the start of
       mls-scan and a 200-mode appendage's modal block (0.2 to 30 Hz, 0.5 % damping) coupled to the
       bus

Each variant runs in a fresh process, one after another, so that its memory figure is its
own: the growth of the peak resident set (ru_maxrss) over the run, setup excluded. A
variant whose first ticks predict more than its time budget runs the longest whole number
of ticks that fits; its figures are then compared per simulated second.

CVODES steps and right-hand-side calls come from a second, tick-by-tick pass of A (the
same integrator, its statistics read after every tick; it reproduces A's final state);
C is timed on such a pass, which adds one Python call per tick.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
from scipy.integrate import solve_ivp

from csisynth.analysis import jitter, linear, margins, sensitivity, trajectory_sensitivity
from csisynth.batch import throughput
from csisynth.bench.numpy_model import NumpyModel
from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.compiler.synthesis import synthesise
from csisynth.modelgen.description import spec
from csisynth.modelgen.embedded import default_model
from csisynth.runtime import exponential
from csisynth.runtime.plant import Plant
from csisynth.runtime.results import Result
from csisynth.runtime.run import Stepper, stepper_pulses
from csisynth.runtime.scenario import load_scenarios, named_scenario
from csisynth.runtime.session import run_scenario
from csisynth.study import tuning as tuning_study
from csisynth.study import validation

SCENARIO = "mls-scan"
ORBITS = 17400.0  # s, three orbits
PROBE_TICKS = 16  # ticks timed to predict a variant's cost
TARGET_700_A = 0.5  # s wall for 700 s of A (issue 4)
TARGET_ORBITS_A = 12.0  # s wall for three orbits of A (issue 4)
TARGET_700 = 0.3  # s wall for 700 s with the default (issue 16)
TARGET_QUATERNION = 1e-6  # the default's final quaternion against CVODES at reltol 1e-10 (issue 16)
TARGET_RATIO = 50.0  # A faster than B, per simulated second (issue 4)
TARGET_ORBITS = 6.0  # s wall for three orbits with the default (issue 16)
TARGET_ORBITS_MB = 300.0  # peak memory of three orbits streamed to HDF5 (issue 16)
TARGET_CLOSED = 20.0  # the default faster than CVODES Adams at reltol 1e-8 on haloe-sunrise, all-payloads (issue 16)
TARGET_VALIDATION = 0.005  # the default's validation quantities against CVODES's (issue 16)
TARGET_SETUP = 1.0  # s: etd's set-up for a model with a 200-mode appendage (issue 16)
CLOSED_LOOP = {"haloe-sunrise": 170.0, "all-payloads": 300.0}
# the RMS RPE of the first mode of the instrument module's flexible body: elasticities of 6.7 and 0.07, so
# that the central differences resolve 1e-6 (the line of sight mls.los_angle[0] has elasticities of 0.02 at
# most to UARS's parameters here, and central differences of the default run's metric scatter by 1e-5 there)
DERIVATIVES = ("all-payloads", 30.0, "im.eta[0]", "rpe", ("im.frequency[0]", "im.damping[0]"))
TARGET_DERIVATIVES = 10.0  # the default's derivatives faster than RK4's (issue 16)
TARGET_DERIVATIVE_ERROR = 1e-6  # relative, against central differences of the default run (issue 16)
FD_STEP = 1e-5  # relative: measured, the central differences' truncation error is 3e-8 of the derivative here
# (3e-6 at 1e-4, as h^2), their round-off 1e-7 of it at 1e-5 for the damping
TARGET_COMMANDS = {"help": 0.3, "modes": 0.5, "simulate": 1.0}  # s process wall of the whole command (issue 17)
# `csi generate` of UARS (issue 17): at most these fractions of the walls before the issue, measured
# side by side on the issue's 2-core machine, idle, for commit 6540205 (best of two, s). It had no
# object cache: any change of the description recompiled everything, so its structure change is
# taken as its parameter change (side by side under a load of 8: 204 s against 143 s from clean)
BEFORE_GENERATE = {"clean": 26.35, "parameter": 26.94, "structure": 26.94}
# the same commands' CPU (user and system, the compilers' included), measured once each under that load
# (the parameter change, a full recompile as well, taken as the structure change's)
BEFORE_GENERATE_CPU = {"clean": 43.4, "parameter": 44.0, "structure": 44.0}
TARGET_GENERATE = {"clean": 0.5, "parameter": 0.25, "structure": 0.25}
TARGET_LINEAR = 1.0  # s: linearise + 1000-point Bode of every source -> line-of-sight channel (issue)
TARGET_GRADIENT = 1.0  # s: gradient of an RMS jitter with respect to 50 parameters (issue)
TARGET_MARGINS = 1.0  # s: the stability margins of every UARS loop (issue 18)
TARGET_TUNING_STUDY = 60.0  # s: the README's UARS tuning study, >= 8 gains, 4 operating points (issue 18)
BODE_POINTS = 1000
MC_RUNS, MC_DURATION, MC_WORKERS, MC_SERIAL_RUNS = 1000, 60.0, 2, 100  # the Monte Carlo target (issue 20)
TARGET_MC_EFFICIENCY = 0.85
LABELS = {
    "A": "A   generated C, Stepper, CVODES Adams",
    "A2": "A2  generated C, Stepper, RK4 (rk_steps)",
    "A3": "A3  the default: auto -> etd, C tick loop",
    "A10": "A10 generated C, Stepper, CVODES Adams 1e-10",
    "B": "B   NumPy + solve_ivp DOP853",
    "C": "C   CasADi SX VM (no codegen), CVODES Adams",
}


def _load(directory: str | None = None, generated: str = "generated"):
    """(craft, plant, scenario, x0, u, p) of the embedded model: generated into ``generated``
    if stale, or loaded from ``directory`` if given (then it must still match the sources)."""

    model = default_model()
    craft = spec.load(model)
    plant = Plant(directory or codegen.generate(craft, generated, log=lambda *_: None))
    if plant.manifest.model_hash != codegen.fingerprint(craft):
        raise RuntimeError("the model or modelgen sources changed during the bench; run it again")
    scenario = load_scenarios(model.with_name(model.stem + ".scenarios.toml"))[SCENARIO]
    x0, u, p = scenario.vectors(plant)
    return craft, plant, scenario, x0, u, p


def _expression_plant(plant, craft):
    """The generated Plant's labels with the synthesised SX Functions in place of the library."""

    functions = {f.name(): f for f in codegen.functions(synthesise(craft))}

    class ExpressionPlant(type(plant)):
        def function(self, name):
            return functions[name]

    return ExpressionPlant(plant.directory)


def rk4_growth(eigenvalues: np.ndarray, h: float) -> tuple[float, bool]:
    """|R(h lambda)|, RK4's growth per step, at the fastest eigenvalue, and whether RK4
    diverges where the system does not (|R| above max(1, |exp(h lambda)|) anywhere)."""
    z = h * eigenvalues
    growth = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24)
    fastest = int(np.argmax(np.abs(eigenvalues)))
    return float(growth[fastest]), bool(np.any(growth > np.maximum(1.0, np.abs(np.exp(z))) * (1 + 1e-9)))


def _rk4_steps_per_tick(stepper, x0, u, p) -> int:
    """RK4 steps the Stepper's tick integrator really takes (its step calls, counted)."""
    plant = stepper.plant
    stepper.integrator(x0=x0, p=np.concatenate([[0.0], p, plant.discrete.nominal(), u]))
    return int(stepper.integrator.stats()["n_call_step"])


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # kB on Linux


def _tick_loop(integrator, plant, x, u, p, n_ticks):
    """Tick by tick from Python as in Stepper.step (outputs not evaluated), counting CVODES
    steps and right-hand-side calls. -> (x_final, steps, rhs calls)"""
    zd = plant.discrete.nominal()
    steps = rhs = 0
    for k in range(n_ticks):
        tk = k * plant.base_tick
        zd = plant.update(tk, k, x, zd, u, p)
        x = np.array(integrator(x0=x, p=np.concatenate([[tk], p, zd, u]))["xf"][:, -1]).ravel()
        stats = integrator.stats()
        steps += stats["nsteps"]
        rhs += stats["nfevals"]
    return x, steps, rhs


def _variant(directory: str, name: str, duration: float, budget: float, count: bool) -> dict:
    """Run one variant in this (fresh) process; ``count``: the counting pass of A."""

    craft, plant, scenario, x0, u, p = _load(directory)
    settings = scenario.integrator
    tick = plant.base_tick
    zd0 = plant.discrete.nominal()
    x_probe = x0 + 1e-3
    if np.any(
        plant.xdot(0.0, x_probe, plant.update(0.0, 0, x_probe, zd0, u, p), u, p) != plant.xdot(0.0, x_probe, zd0, u, p)
    ):
        raise RuntimeError(
            f"{SCENARIO}: a controller block drives the plant; the NumPy model (B) does not model blocks"
        )
    out = {"name": name, "requested": duration, "steps": None, "rhs": None, "note": ""}
    n_ticks = math.ceil(duration / tick - 1e-9)

    if name == "A2":
        lam = np.linalg.eigvals(plant.state_jacobian(0.0, x0, zd0, u, p))
        rho = float(np.max(np.abs(lam)))
        settings = replace(settings, method="rk4")
        stepper = Stepper(plant, settings)
        per_tick = _rk4_steps_per_tick(stepper, x0, u, p)
        h = tick / per_tick
        growth, unstable = rk4_growth(lam, h)
        out["per_tick"] = per_tick
        out["note"] = (
            f"{name}: rk_steps_per_tick = {settings.rk_steps_per_tick} gives {per_tick} RK4 steps per "
            f"tick (counted), h = {h * 1e3:.2f} ms; fastest eigenvalue |lambda| = {rho:.0f} rad/s "
            f"({rho / (2 * math.pi):.0f} Hz): h |lambda| = {h * rho:.2f}, RK4 growth per step there "
            f"{growth:.4g}"
        )
        if unstable:
            out["note"] += ": unstable, not run"
            return out
    if name == "A3":
        stepper = Stepper(plant, settings)  # the scenario's settings: the default, auto
        if stepper.settings.method != "etd":
            raise RuntimeError(f"{SCENARIO}: the default integrator is not etd ({stepper.note})")
        settings = stepper.settings
        t0 = time.perf_counter()
        stepper.prepare(x0, zd0, u, p)  # the step matrices for this start (kept for the timed runs)
        per_tick = settings.log_substeps * settings.etd_steps(plant)
        out["per_tick"] = per_tick
        out["note"] = (
            f"{name}: {per_tick} steps per tick (h = {tick / per_tick * 1e3:.0f} ms; one right-hand "
            f"side each, the outputs', more at the restarts of the multistep history and the steps split "
            f"at pulse ends: RHS calls counted); Jacobian and step matrices made in "
            f"{time.perf_counter() - t0:.2f} s per run start, outside the wall time as A's integrator set-up"
        )
    if name == "B":
        model = NumpyModel(craft, plant.states, plant.inputs)
        max_step = settings.cvodes_options(plant)["max_step_size"]  # a quarter of a stepper pulse

        def run(n, x):
            sol = solve_ivp(
                lambda t, y: model.xdot(t, y, u),
                (0.0, n * tick),
                x,
                method="DOP853",
                rtol=settings.reltol,
                atol=settings.abstol,
                max_step=max_step,
            )
            if not sol.success:
                raise RuntimeError(f"solve_ivp: {sol.message}")
            out["steps"], out["rhs"] = len(sol.t) - 1, sol.nfev
            return sol.y[:, -1]
    elif name == "C":
        stepper = Stepper(_expression_plant(plant, craft), replace(settings, method="adams"))

        def run(n, x):
            xf, out["steps"], out["rhs"] = _tick_loop(stepper.integrator, stepper.plant, x, u, p, n)
            return xf
    else:
        if name == "A":
            stepper = Stepper(plant, replace(settings, method="adams"))
        if name == "A10":
            stepper = Stepper(plant, replace(settings, method="adams", reltol=1e-10, abstol=1e-12))

        def run(n, x):
            return stepper.run(n * tick, x0=x, u=u, p=p).x_final

    rss0 = _peak_rss_mb()
    t0 = time.perf_counter()
    run(PROBE_TICKS, x0)
    per_tick_wall = (time.perf_counter() - t0) / PROBE_TICKS
    if per_tick_wall * n_ticks > budget:
        n_ticks = max(PROBE_TICKS, int(budget / per_tick_wall))
    calls = stepper.rhs_calls if name == "A3" else 0
    t0 = time.perf_counter()
    out["x_final"] = run(n_ticks, x0)
    out["wall"] = time.perf_counter() - t0
    out["rss"] = _peak_rss_mb() - rss0
    out["duration"] = n_ticks * tick
    if name in ("A2", "A3"):
        out["steps"] = n_ticks * out["per_tick"]
        out["rhs"] = 4 * out["steps"] if name == "A2" else stepper.rhs_calls - calls  # A3: counted
    if name == "A" and count:
        x, out["steps"], out["rhs"] = _tick_loop(stepper.integrator, plant, x0, u, p, n_ticks)
        out["note"] = f"A: the counting pass reproduced A's final state to {np.max(np.abs(x - out['x_final'])):.1e}"
    return out


def _reference(directory: str, duration: float) -> np.ndarray:
    """A's final state after ``duration`` s (untimed; for variants cut short)."""

    _, plant, scenario, x0, u, p = _load(directory)
    return Stepper(plant, replace(scenario.integrator, method="adams")).run(duration, x0=x0, u=u, p=p).x_final


def _streamed_orbits(directory: str) -> dict:
    """Three orbits of mls-scan with the default, as `csi simulate` runs them (run_scenario,
    keep=False, HDF5 in a temporary folder): wall and the growth of the peak RSS (set-up included)."""

    _, plant, scenario, _, _, _ = _load(directory)
    sc = scenario.with_overrides([f"duration={ORBITS}"])
    rss0 = _peak_rss_mb()
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        run_scenario(plant, sc, Path(folder) / "orbits.h5", progress=False, log=lambda *_: None, keep=False)
        wall = time.perf_counter() - t0
        size = (Path(folder) / "orbits.h5").stat().st_size / 1e6
    return {"wall": wall, "rss": _peak_rss_mb() - rss0, "file_mb": size}


def _closed_loop(directory: str, name: str, method: str) -> dict:
    """One closed-loop scenario with ``method`` ("auto": the default): wall of the run (the
    Stepper's set-up apart), the HALOE mode signal at the ticks, and the scenario's validation
    quantities where it has them."""

    _, plant, _, _, _, _ = _load(directory)
    sc = named_scenario(default_model(), name, duration=CLOSED_LOOP[name])
    x0, u, p = sc.vectors(plant)
    stepper = Stepper(plant, replace(sc.integrator, method=method))
    t0 = time.perf_counter()
    stepper.prepare(x0, plant.discrete.nominal(), u, p)
    setup = time.perf_counter() - t0
    t0 = time.perf_counter()
    traj = stepper.run(sc.duration, x0=x0, u=u, p=p)
    wall = time.perf_counter() - t0
    m = sc.integrator.log_substeps
    out = {"wall": wall, "setup": setup, "method": stepper.settings.method, "checks": []}
    out["modes"] = traj.signal("haloe_control.mode")[::m]
    if name in validation.CASES:
        signals = {e.label: traj.signal(e.label) for e in plant.outputs.entries}
        result = Result(traj.time, signals, {}, {})
        checks = validation.CASES[name](*validation.case_arguments(name, result, plant.blocks))
        out["checks"] = [(c.quantity, float(c.simulated)) for c in checks]
    return out


CONTROL_TOLERANCES = ((1e-6, 1e-8), (1e-8, 1e-10))  # (reltol, abstol) of the E rows


def _error_control(directory: str, duration: float, reltol: float, abstol: float) -> dict:
    """mls-scan with etd under error control at (reltol, abstol): wall (set-up apart), the
    control's statistics and the final state."""
    _, plant, scenario, x0, u, p = _load(directory)
    settings = replace(scenario.integrator, method="etd", etd_error_control=True, reltol=reltol, abstol=abstol)
    stepper = Stepper(plant, settings)
    stepper.prepare(x0, plant.discrete.nominal(), u, p)
    t0 = time.perf_counter()
    x = stepper.run(duration, x0=x0, u=u, p=p).x_final
    return {"wall": time.perf_counter() - t0, "x_final": x, "stats": stepper.etd_stats}


def _setup_412(directory: str) -> dict:
    """etd's step matrices (TickLoop.set_step) for a 510-state Jacobian: UARS's at the start of
    mls-scan and the modal block of a 200-mode appendage (frequencies 0.2 to 30 Hz, 0.5 %
    damping) coupled to the bus rates, as a new appendage adds it; with the stepper pulses of
    all-payloads' two drives. The Jacobian's own evaluation is not included."""

    _, plant, _, x0, u, p = _load(directory)
    zd = plant.discrete.nominal()
    A0 = plant.state_jacobian(0.0, x0, zd, u, p)
    n0, modes = A0.shape[0], 200
    n = n0 + 2 * modes
    rng = np.random.default_rng(0)
    w = 2 * np.pi * np.geomspace(0.2, 30.0, modes)
    A = np.zeros((n, n))
    A[:n0, :n0] = A0
    k = n0 + 2 * np.arange(modes)
    A[k, k + 1] = 1.0
    A[k + 1, k], A[k + 1, k + 1] = -(w**2), -0.01 * w
    rates = plant.states.entry("bus.rate")
    A[k + 1, rates.offset : rates.offset + 3] = rng.normal(scale=1e-2, size=(modes, 3))  # the bus drives the modes
    A[rates.offset : rates.offset + 3, k] = rng.normal(scale=1e-4, size=(3, modes))  # and feels them
    pulses = [(off, K, d, np.r_[b, np.zeros(2 * modes)]) for off, K, d, b in stepper_pulses(plant, x0, zd, u, p)]
    loop = exponential.TickLoop.__new__(exponential.TickLoop)  # the matrices alone, no library of this size
    loop.sizes, loop.base_tick = (n, zd.size, 0, 0, 0), plant.base_tick
    t0 = time.perf_counter()
    loop.set_step(A, np.zeros(zd.size, dtype=bool), 4, 1, pulses)
    return {"states": n, "setup": time.perf_counter() - t0}


def _linear(directory: str) -> dict:
    """Linear analysis, cold (a fresh process): linearise at the nominal point and the 1000-point
    frequency response of every default source to every line-of-sight component, against
    python-control's frequency_response of the same model; the gradient of an RMS jitter with respect
    to 50 parameters (modal damping and frequencies first), cold and warm."""

    plant = Plant(directory)
    op = linear.OperatingPoint.nominal(plant)
    t0 = time.perf_counter()
    sources, insts = linear.default_sources(plant), linear.instruments(plant)
    sys = linear.linearize(plant, op, sources, [f"{i}{linear.LOS_ANGLE}" for i in insts])
    omega = 2 * np.pi * np.logspace(-2, np.log10(20.0), BODE_POINTS)
    t1 = time.perf_counter()
    H = linear.frequency_response(sys, omega)
    t2 = time.perf_counter()
    H_ref = np.asarray(control.frequency_response(sys, omega).frdata).transpose(2, 0, 1)
    t3 = time.perf_counter()
    labels = [lab for lab in plant.parameters.scalar_labels() if ".damping[" in lab or ".frequency[" in lab][:50]
    args = (plant, op, sources[0], f"{insts[0]}{linear.LOS_ANGLE}[0]", jitter.Weight("rpe", window=2.0))
    t4 = time.perf_counter()
    sens = sensitivity.sensitivities(*args, labels)
    t5 = time.perf_counter()
    sensitivity.sensitivities(*args[:2], sources[1], *args[3:], labels)
    t6 = time.perf_counter()
    return {
        "linearize": t1 - t0,
        "response": t2 - t1,
        "response_ref": t3 - t2,
        "channels": H.shape[1] * H.shape[2],
        "states": sys.nstates,
        "response_diff": float(np.max(np.abs(H - H_ref)) / np.max(np.abs(H_ref))),
        "gradient_cold": t5 - t4,
        "gradient_warm": t6 - t5,
        "parameters": len(labels),
        "rms": sens.value,
    }


def _command_run(argv: list[str]) -> tuple[float, float, float]:
    """(wall s, peak RSS MB, CPU s: user and system, with its children's) of one `csi` process, its
    output discarded; a failure raises. The process may cache its modules' bytecode, as an installed
    `csi` has it (pip compiles it at the install; an editable install's first run writes it, here
    the untimed run): a PYTHONDONTWRITEBYTECODE in the bench's environment would have every timed
    run compile csisynth's modules anew (28 for `csi simulate`: 0.05 s in its profile, 20-30 ms of CPU
    in the processes' rusage on a loaded machine)."""
    csi = Path(sys.executable).with_name("csi")
    command = [str(csi)] if csi.is_file() else [sys.executable, "-m", "csisynth.cli.main"]
    env = {key: value for key, value in os.environ.items() if key != "PYTHONDONTWRITEBYTECODE"}
    t0 = time.perf_counter()
    proc = subprocess.Popen([*command, *argv], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, env=env)
    _, status, usage = os.wait4(proc.pid, 0)  # this child's own rusage, not the bench's other children
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"csi {' '.join(argv)} exited {proc.returncode}: {proc.stderr.read().decode()[-500:]}")
    proc.stderr.close()
    return wall, usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime


def _whole_commands(generated: str, orbits: bool) -> dict:
    """W: the whole commands of issue 17 (best of three after an untimed run) and, with ``orbits``,
    three orbits of mls-scan by `csi simulate` once."""
    with tempfile.TemporaryDirectory() as folder:
        out = str(Path(folder) / "run.h5")
        commands = {
            "help": ["--help"],
            "modes": ["modes", "--generated", generated],
            "simulate": ["simulate", SCENARIO, "--generated", generated, "--out", out, "--overwrite", "--quiet"],
        }
        walls, cpus = {}, {}
        for name, argv in commands.items():
            _command_run(argv)
            walls[name], _, cpus[name] = min(_command_run(argv) for _ in range(3))  # the fastest run's CPU too
        streamed = None
        if orbits:
            out = str(Path(folder) / "orbits.h5")
            argv = [
                "simulate",
                SCENARIO,
                "--generated",
                generated,
                "--duration",
                f"{ORBITS:g}",
                "--out",
                out,
                "--quiet",
            ]
            wall, rss, _ = _command_run(argv)
            streamed = {"wall": wall, "rss": rss, "file_mb": Path(out).stat().st_size / 1e6}
    return {"walls": walls, "cpus": cpus, "orbits": streamed}


def _print_whole_commands(w: dict, verdict) -> None:
    names = {"help": "`csi --help`", "modes": "`csi modes`", "simulate": f"`csi simulate {SCENARIO}` (700 s, HDF5)"}
    print("  W, whole commands (process wall, best of 3 after one untimed run; its CPU, user + system, which")
    print("     the machine's load moves less):")
    for name, wall in w["walls"].items():
        target = TARGET_COMMANDS[name]
        print(
            f"    {names[name]} in <= {target} s: {wall:.2f} s (CPU {w['cpus'][name]:.2f} s), {verdict(wall <= target)}"
        )
    if w["orbits"]:
        o = w["orbits"]
        print(
            f"    `csi simulate {SCENARIO} --duration {ORBITS:g}` (HDF5 {o['file_mb']:.0f} MB): in <= "
            f"{TARGET_ORBITS} s wall: {o['wall']:.2f} s, {verdict(o['wall'] <= TARGET_ORBITS)}; "
            f"peak RSS of the process <= {TARGET_ORBITS_MB:.0f} MB: {o['rss']:.0f} MB, "
            f"{verdict(o['rss'] <= TARGET_ORBITS_MB)}"
        )


def _changed_description(folder: Path, change: str) -> Path:
    """A copy of the embedded UARS description (with its modal files) in ``folder``, changed:
    "parameter" doubles the acs period, "structure" makes acs read the attitude only (a 3 x 3
    gain) and adds a block; "none" leaves it as it is."""
    copy = folder / change
    shutil.copytree(default_model().parent, copy)
    toml = copy / default_model().name
    text = toml.read_text()
    edits = {
        "none": [],
        "parameter": [('name = "acs"\nkind = "gain"\nperiod = 0.128', 'name = "acs"\nkind = "gain"\nperiod = 0.256')],
        "structure": [
            ('inputs = ["bus.attitude", "bus.rate_error"]', 'inputs = ["bus.attitude"]'),
            (
                "gain = [[98.4, 0.0, 0.0, 2756.0, 0.0, 0.0], [0.0, 186.6, 0.0, 0.0, 5224.0, 0.0], "
                "[0.0, 0.0, 232.9, 0.0, 0.0, 6520.0]]",
                "gain = [[98.4, 0.0, 0.0], [0.0, 186.6, 0.0], [0.0, 0.0, 232.9]]",
            ),
        ],
    }[change]
    for old, new in edits:
        if text.count(old) != 1:
            raise RuntimeError(f"G: {toml.name} no longer has {old!r} once; update the bench's edit")
        text = text.replace(old, new)
    if change == "structure":
        text += '\n[[block]]\nname = "rate_sensor"\nkind = "quantiser"\nperiod = 0.128\ninputs = ["bus.rate_error"]\n'
        text += "step = 1.0e-6\n"
    toml.write_text(text)
    return toml


def _generate_walls() -> dict:
    """G: (process wall, CPU with the compilers') of `csi generate` from clean and after one change
    (the module doc), s."""
    with tempfile.TemporaryDirectory() as folder:
        root = Path(folder)
        out = str(root / "generated")
        walls = {"clean": _command_run(["generate", "--out", out, "--quiet"])[::2]}
        original = str(_changed_description(root, "none"))
        for change in ("parameter", "structure"):
            _command_run(["generate", original, "--out", out, "--quiet"])  # the objects of the original, cached
            changed = str(_changed_description(root, change))
            walls[change] = _command_run(["generate", changed, "--out", out, "--quiet"])[::2]
    return walls


def _print_generate(walls: dict, verdict) -> None:
    names = {
        "clean": "from clean",
        "parameter": "after a block parameter change",
        "structure": "after a block-structure change",
    }
    print(
        "  G, `csi generate` of UARS (process wall; before: commit 6540205, BEFORE_GENERATE, idle; CPU with the "
        "compilers', which a loaded machine changes less, against BEFORE_GENERATE_CPU):"
    )
    for name, (wall, cpu) in walls.items():
        before, share, before_cpu = BEFORE_GENERATE[name], TARGET_GENERATE[name], BEFORE_GENERATE_CPU[name]
        print(
            f"    {names[name]} in <= {share:g} x before ({share * before:.1f} s): {wall:.2f} s against "
            f"{before:.2f} s ({wall / before:.2f}), {verdict(wall <= share * before)}; CPU {cpu:.1f} s against "
            f"{before_cpu:.1f} s ({cpu / before_cpu:.2f})"
        )


def _margins(directory: str, generated: str) -> dict:
    """Stability margins of every loop at the nominal point (`csisynth.analysis.margins`), cold (a
    fresh process: the first call builds the Jacobian functions) and warm; and the process wall of the
    whole command `csi margins --quiet` (imports and the generated code's up-to-date check included)."""
    t0 = time.perf_counter()
    plant = Plant(directory)
    op = linear.OperatingPoint.nominal(plant)
    t1 = time.perf_counter()
    maps = linear.tick_maps(plant, op)  # the closed loop's, which both kinds of break share
    loops = len(margins.margins(plant, op, maps=maps).loops)
    loops += len(margins.margins(plant, op, maps=maps, at_sensors=True).loops)
    t2 = time.perf_counter()
    maps = linear.tick_maps(plant, op)
    margins.margins(plant, op, maps=maps)
    margins.margins(plant, op, maps=maps, at_sensors=True)
    t3 = time.perf_counter()
    command = [sys.executable, "-c", "from csisynth.cli.main import main; raise SystemExit(main())"]
    subprocess.run([*command, "margins", "--generated", generated, "--quiet"], check=True, capture_output=True)
    t4 = time.perf_counter()
    return {"load": t1 - t0, "cold": t2 - t1, "warm": t3 - t2, "command": t4 - t3, "loops": loops}


def _derivatives(directory: str, method: str) -> dict:
    """D: the scenario sensitivity of DERIVATIVES with ``method`` ("auto": the default): wall and CPU of
    scenario_sensitivity (the plant's loading apart), the metric and its gradient; for the default
    also the central differences of the default run's metric (FD_STEP)."""
    _, plant, _, _, _, _ = _load(directory)
    name, duration, signal, metric, parameters = DERIVATIVES
    sc = named_scenario(default_model(), name, duration=duration)
    sc = replace(sc, integrator=replace(sc.integrator, method=method))
    t0, c0 = time.perf_counter(), time.process_time()
    s = trajectory_sensitivity.scenario_sensitivity(plant, sc, signal, list(parameters), metric)
    out = {"wall": time.perf_counter() - t0, "cpu": time.process_time() - c0}
    out |= {"value": s.value, "gradient": np.asarray(s.derivative)}
    if method == "auto":
        x0, u, p = sc.vectors(plant)
        stepper = Stepper(plant, sc.integrator)
        row = trajectory_sensitivity.signal_row(plant, signal, x0, plant.discrete.nominal(), u, p)
        field = jitter.report_metric(metric)

        def value(pv):
            traj = stepper.run(duration, x0=x0, u=u, p=pv)
            return trajectory_sensitivity.metric_gradient(
                traj.time, traj.y @ row, np.zeros((traj.time.size, 0)), field, 2.0
            )[0]

        fd = []
        for label in parameters:
            i = plant.parameters.scalar_index(label)
            h = FD_STEP * abs(p[i])
            hi, lo = p.copy(), p.copy()
            hi[i] += h
            lo[i] -= h
            fd.append((value(hi) - value(lo)) / (2 * h))
        out["fd"], out["method"] = np.array(fd), stepper.settings.method
    return out


def _print_derivatives(directory: str, generated: str, ctx, verdict) -> None:
    name, duration, signal, metric, parameters = DERIVATIVES
    default, rk4 = (_in_child(ctx, _derivatives, directory, m) for m in ("auto", "rk4"))
    ratio = rk4["wall"] / default["wall"]
    error = float(np.max(np.abs(default["gradient"] - default["fd"]) / np.abs(default["fd"])))
    print(
        f"  D `csi sensitivity --scenario {name} --duration {duration:g}`, {metric} of {signal} to "
        f"{', '.join(parameters)}: the default ({default['method']}) {default['wall']:.2f} s "
        f"(CPU {default['cpu']:.2f} s), RK4 {rk4['wall']:.2f} s (CPU {rk4['cpu']:.2f} s); "
        f">= {TARGET_DERIVATIVES:.0f}x faster: {ratio:.1f}x, {verdict(ratio >= TARGET_DERIVATIVES)}; derivatives "
        f"within {TARGET_DERIVATIVE_ERROR:g} of central differences of the default run: {error:.1e}, "
        f"{verdict(error <= TARGET_DERIVATIVE_ERROR)} (RK4's differ from them by "
        f"{float(np.max(np.abs(rk4['gradient'] / default['fd'] - 1))):.1e}: another discretisation)"
    )
    argv = ["sensitivity", "--scenario", name, "--duration", f"{duration:g}", "--signal", signal, "--metric", metric]
    argv += [a for label in parameters for a in ("--parameter", label)] + ["--generated", generated, "--quiet"]
    walls, _, cpus = zip(*(_command_run(argv + extra) for extra in ([], ["--set", "integrator.method=rk4"])))
    print(
        f"    whole commands (process wall, imports included): the default {walls[0]:.2f} s (CPU {cpus[0]:.2f} s), "
        f"RK4 {walls[1]:.2f} s (CPU {cpus[1]:.2f} s) ({walls[1] / walls[0]:.1f}x)"
    )


def _tuning_study(directory: str) -> dict:
    """The README's UARS tuning study (`csisynth.study.tuning.run`, no time-domain check), in a fresh
    process: wall and process CPU from the loaded plant to the tuned gains and their margins."""
    plant = Plant(directory)
    t0, c0 = time.perf_counter(), time.process_time()
    study = tuning_study.run(plant)
    t = study.tuning.tuning
    return {
        "wall": time.perf_counter() - t0,
        "cpu": time.process_time() - c0,
        "gains": len(t.labels),
        "points": len(tuning_study.ARRAY_ANGLES_DEG),
        "iterations": t.iterations,
        "status": t.status,
        "met": t.met,
        "before": t.objective_initial,
        "after": t.objective_tuned,
    }


def _in_child(ctx, fn, *args):
    with ctx.Pool(1) as pool:
        return pool.apply(fn, args)


def _print_table(title: str, rows: list[dict], references: dict, groups: dict, budget: float) -> None:
    a = next(r for r in rows if r["name"] == "A")
    a_rate = a["wall"] / a["duration"]
    print(title)
    print(
        f"{'variant':42s} {'sim s':>8s} {'wall s':>8s} {'wall/sim s':>10s} {'x A':>7s} {'steps':>9s} "
        f"{'RHS calls':>10s} {'peak RSS':>9s} {'|dq|':>8s} {'|dw|rad/s':>9s} {'|dmodal|':>8s}"
    )
    for r in rows:
        if "wall" not in r:
            print(f"{LABELS[r['name']]:42s} {'not run (unstable, see below)':>40s}")
            continue
        rate = r["wall"] / r["duration"]
        ref = references[r["duration"]]
        diff = {g: max(float(np.max(np.abs(r["x_final"][s] - ref[s]))) for s in sl) for g, sl in groups.items()}
        print(
            f"{LABELS[r['name']]:42s} {r['duration']:8.1f} {r['wall']:8.2f} {rate:10.2e} {rate / a_rate:7.2f} "
            f"{'-' if r['steps'] is None else r['steps']:>9} {'-' if r['rhs'] is None else r['rhs']:>10} "
            f"{r['rss']:7.1f}MB {diff['attitude']:8.1e} {diff['rate']:9.1e} {diff['modal']:8.1e}"
        )
    for r in rows:
        if r["note"]:
            print(f"  {r['note']}")
        if "wall" in r and r["duration"] < r["requested"] - 1e-9:
            print(
                f"  {r['name']}: cut to {r['duration']:.1f} s of {r['requested']:.0f} s by the {budget:.0f} s "
                f"budget; 'x A' is per simulated second; differences are against A at {r['duration']:.1f} s"
            )
    print()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m csisynth.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=700.0, help="s (default 700)")
    ap.add_argument(
        "--budget", type=float, default=90.0, help="wall seconds allowed per run before it is cut short (default 90)"
    )
    ap.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    ap.add_argument("--no-orbits", action="store_true", help="skip the three-orbit runs")
    ap.add_argument(
        "--montecarlo",
        type=int,
        default=0,
        metavar="RUNS",
        help=f"also time RUNS Monte Carlo runs of {MC_DURATION:.0f} s of {SCENARIO} on {MC_WORKERS} local dask "
        f"workers against one process (the issue: {MC_RUNS}); default: skipped",
    )
    ap.add_argument(
        "--montecarlo-serial",
        type=int,
        default=MC_SERIAL_RUNS,
        metavar="N",
        help=f"runs timed in one process, scaled to RUNS (default {MC_SERIAL_RUNS})",
    )
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    ctx = multiprocessing.get_context("spawn")
    craft, plant, scenario, _, _, _ = _load(generated=args.generated)  # generate once, in the parent
    directory = str(plant.directory)
    s, ig = plant.states, scenario.integrator
    groups = {
        "attitude": [s.index("bus.quaternion")],
        "rate": [s.index("bus.rate")],
        "modal": [s.index(f"{b.name}.{k}") for b in plant.manifest.flexible_bodies for k in ("eta", "eta_dot")],
    }
    print(
        f"csisynth bench: {craft.name} ({s.size} states, "
        f"{sum(b.modes for b in plant.manifest.flexible_bodies)} modes), scenario {SCENARIO}, "
        f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}, {os.cpu_count()} cores"
    )
    print(
        f"CVODES adams reltol {ig.reltol:g} abstol {ig.abstol:g}; DOP853 rtol {ig.reltol:g} atol "
        f"{ig.abstol:g}; controller switched off (acs.enabled = false); |dq|, |dw|, |dmodal|: max difference "
        f"of the final quaternion, body rates and modal states (eta, eta_dot) from A\n"
    )

    def run(name, duration, count=False):
        return _in_child(ctx, _variant, directory, name, duration, args.budget, count)

    short = [run("A", args.duration, count=True)] + [run(n, args.duration) for n in ("A2", "A3", "A10", "B", "C")]
    references = {short[0]["duration"]: short[0]["x_final"]}
    orbits = []
    if not args.no_orbits:
        orbits = [run("A", ORBITS)]
        # RK4 and etd over A's span, so that A is their reference even when the budget cut A short
        orbits += [dict(r, requested=ORBITS) for r in (run(n, orbits[0]["duration"]) for n in ("A2", "A3"))]
        references.setdefault(orbits[0]["duration"], orbits[0]["x_final"])
    for r in short + orbits:
        if "wall" in r and r["duration"] not in references:
            references[r["duration"]] = _in_child(ctx, _reference, directory, r["duration"])

    _print_table(f"{args.duration:.0f} s of {SCENARIO}:", short, references, groups, args.budget)
    if orbits:
        _print_table(f"three orbits ({ORBITS:.0f} s), A, RK4 and etd only:", orbits, references, groups, args.budget)

    a, b = short[0], next(r for r in short if r["name"] == "B")
    a_rate = a["wall"] / a["duration"]
    ratio = b["wall"] / b["duration"] / a_rate

    def verdict(ok):
        return "met" if ok else "NOT met"

    def projected(r, duration):
        return f" (projected from {r['duration']:.1f} s)" if r["duration"] < duration - 1e-9 else ""

    print("targets (issue):")
    print(
        f"  A: {args.duration:.0f} s in <= {TARGET_700_A} s wall: {a_rate * args.duration:.2f} s"
        f"{projected(a, args.duration)}, {verdict(a_rate * args.duration <= TARGET_700_A)}"
    )
    print(
        f"  A >= {TARGET_RATIO:.0f}x faster than NumPy (B), per simulated second: {ratio:.1f}x, "
        f"{verdict(ratio >= TARGET_RATIO)}"
    )
    if orbits:
        wall = orbits[0]["wall"] / orbits[0]["duration"] * ORBITS
        print(
            f"  A: three orbits in <= {TARGET_ORBITS_A} s wall: {wall:.1f} s{projected(orbits[0], ORBITS)}, "
            f"{verdict(wall <= TARGET_ORBITS_A)}"
        )
    a3, a10 = (next(r for r in short if r["name"] == n) for n in ("A3", "A10"))
    wall = a3["wall"] / a3["duration"] * args.duration
    print(
        f"  A3, the default: {args.duration:.0f} s in <= {TARGET_700} s wall: {wall:.2f} s"
        f"{projected(a3, args.duration)}, {verdict(wall <= TARGET_700)}"
    )
    if a10["duration"] == a3["duration"]:
        dq = float(np.max(np.abs(a3["x_final"][groups["attitude"][0]] - a10["x_final"][groups["attitude"][0]])))
        print(
            f"  A3, the default: final quaternion within {TARGET_QUATERNION:g} of CVODES at reltol 1e-10 (A10): "
            f"{dq:.1e}, {verdict(dq <= TARGET_QUATERNION)}"
        )
    else:
        print(f"  A3 against A10: A10 was cut to {a10['duration']:.1f} s by the budget, not compared")
    for reltol, abstol in CONTROL_TOLERANCES:
        e = _in_child(ctx, _error_control, directory, a10["duration"], reltol, abstol)
        st = e["stats"]
        dq = float(np.max(np.abs(e["x_final"][groups["attitude"][0]] - a10["x_final"][groups["attitude"][0]])))
        dx = float(np.max(np.abs(e["x_final"] - a10["x_final"])))
        print(
            f"  E etd with error control, reltol {reltol:g} abstol {abstol:g}, {a10['duration']:.0f} s: "
            f"{e['wall']:.2f} s wall, {st['steps']} steps ({st['rejected']} ticks rejected, {st['relinearised']} "
            f"re-linearisations, {st['shorter']} shorter, {st['longer']} longer); against A10: |dq| {dq:.1e}, "
            f"largest state difference {dx:.1e}"
        )
        wall = e["wall"] / a10["duration"] * args.duration
        print(
            f"    as a default would need: {args.duration:.0f} s in <= {TARGET_700} s wall: {wall:.2f} s, "
            f"{verdict(wall <= TARGET_700)}; quaternion within {TARGET_QUATERNION:g} of A10: "
            f"{verdict(dq <= TARGET_QUATERNION)}"
            f" ({wall / (a3['wall'] / a3['duration'] * args.duration):.1f}x the fixed-step default's wall)"
        )
    if not args.no_orbits:
        streamed = _in_child(ctx, _streamed_orbits, directory)
        print(
            f"  S, the default as `csi simulate` (HDF5 {streamed['file_mb']:.0f} MB): three orbits in <= "
            f"{TARGET_ORBITS} s wall: {streamed['wall']:.2f} s, {verdict(streamed['wall'] <= TARGET_ORBITS)}; "
            f"peak RSS growth <= {TARGET_ORBITS_MB:.0f} MB: {streamed['rss']:.0f} MB, "
            f"{verdict(streamed['rss'] <= TARGET_ORBITS_MB)}"
        )
    _print_whole_commands(_whole_commands(args.generated, not args.no_orbits), verdict)
    _print_generate(_generate_walls(), verdict)
    for name in CLOSED_LOOP:
        default, cvodes = (_in_child(ctx, _closed_loop, directory, name, m) for m in ("auto", "adams"))
        ratio = cvodes["wall"] / default["wall"]
        switches = [np.flatnonzero(np.diff(r["modes"])) for r in (default, cvodes)]
        same = np.array_equal(default["modes"], cvodes["modes"])
        print(
            f"  H {name} ({CLOSED_LOOP[name]:.0f} s): the default ({default['method']}) {default['wall']:.2f} s "
            f"(set-up {default['setup']:.2f} s apart), CVODES adams 1e-8 {cvodes['wall']:.2f} s: >= "
            f"{TARGET_CLOSED:.0f}x faster: {ratio:.1f}x, {verdict(ratio >= TARGET_CLOSED)}; HALOE mode "
            f"sequence and switching ticks ({len(switches[1])} switches) the same: {verdict(same)}"
        )
        for (quantity, got), (_, ref) in zip(default["checks"], cvodes["checks"]):
            off = abs(got / ref - 1) if ref else abs(got)
            print(
                f"    {quantity}: {got:.5g} against CVODES {ref:.5g}, within {TARGET_VALIDATION:.1%}: {off:.2%}, "
                f"{verdict(off <= TARGET_VALIDATION)}"
            )
    _print_derivatives(directory, args.generated, ctx, verdict)
    setup = _in_child(ctx, _setup_412, directory)
    print(
        f"  U: etd's step matrices for {setup['states']} states (a 200-mode appendage) in <= {TARGET_SETUP} s: "
        f"{setup['setup']:.2f} s, {verdict(setup['setup'] <= TARGET_SETUP)} (the Jacobian's evaluation apart)"
    )
    lin = _in_child(ctx, _linear, directory)
    bode = lin["linearize"] + lin["response"]
    print(f"\nlinear analysis (fresh process, nominal point; {lin['states']} states):")
    print(
        f"  linearise {lin['linearize']:.2f} s, {BODE_POINTS}-point response of {lin['channels']} source -> "
        f"line-of-sight channels {lin['response']:.2f} s; python-control frequency_response of the same "
        f"model {lin['response_ref']:.2f} s ({lin['response_ref'] / lin['response']:.1f}x; max difference "
        f"{lin['response_diff']:.1e} of the largest |H|)"
    )
    print(
        f"  RMS-jitter gradient, {lin['parameters']} parameters: {lin['gradient_cold']:.2f} s cold, "
        f"{lin['gradient_warm']:.2f} s warm (another source)"
    )
    print(
        f"  linearise + Bode of every channel in <= {TARGET_LINEAR} s: {bode:.2f} s, {verdict(bode <= TARGET_LINEAR)}"
    )
    print(
        f"  gradient for 50 parameters in <= {TARGET_GRADIENT} s: {lin['gradient_cold']:.2f} s cold, "
        f"{verdict(lin['gradient_cold'] <= TARGET_GRADIENT)}"
    )
    marg = _in_child(ctx, _margins, directory, args.generated)
    print(
        f"  M: margins of every loop ({marg['loops']}) in <= {TARGET_MARGINS} s: {marg['cold']:.2f} s cold "
        f"(plant loaded in {marg['load']:.2f} s apart), {marg['warm']:.2f} s warm, "
        f"{verdict(marg['cold'] <= TARGET_MARGINS)}; the command `csi margins` {marg['command']:.2f} s of process wall"
    )
    tun = _in_child(ctx, _tuning_study, directory)
    print(
        f"  T: the README's UARS tuning study ({tun['gains']} gains, {tun['points']} operating points) in <= "
        f"{TARGET_TUNING_STUDY:.0f} s: {tun['wall']:.1f} s wall ({tun['cpu']:.1f} s process CPU), "
        f"{verdict(tun['wall'] <= TARGET_TUNING_STUDY)}; IPOPT {tun['status']} in {tun['iterations']} iterations, "
        f"HALOE's RPE {tun['before']:.4g} -> {tun['after']:.4g} rad, requirements {'met' if tun['met'] else 'NOT met'}"
    )
    if args.montecarlo:
        mc = throughput.measure(
            plant,
            scenario.with_overrides([f"duration={MC_DURATION}"]),
            args.montecarlo,
            workers=MC_WORKERS,
            serial_runs=args.montecarlo_serial,
        )
        print(
            f"\nMonte Carlo ({mc.runs} runs of {MC_DURATION:.0f} s of {SCENARIO}, dispersions "
            f"{', '.join(throughput.DISPERSIONS)}): {MC_WORKERS} local dask workers {mc.parallel:.1f} s wall "
            f"(cluster start included), one process {mc.serial:.1f} s"
            + (f" (scaled from {mc.serial_runs} runs)" if mc.serial_runs < mc.runs else "")
        )
        print(
            f"  efficiency serial / ({MC_WORKERS} x parallel) >= {TARGET_MC_EFFICIENCY:.0%}: {mc.efficiency:.0%}, "
            f"{verdict(mc.efficiency >= TARGET_MC_EFFICIENCY)}"
        )
    print(
        f"\npeak RSS: growth of ru_maxrss over the run, setup excluded; bench wall time "
        f"{time.perf_counter() - t_start:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
