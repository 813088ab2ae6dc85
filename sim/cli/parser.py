"""The ``csi`` command line: every subcommand's arguments, nothing run.

Each subcommand names its function as ``"module:function"`` in `csisynth.cli`; `csisynth.cli.main`
imports that module only when the command runs, so ``csi --help`` loads none of the runtime.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from csisynth.cli.commands import (
    add_command,
    band_option,
    duration_option,
    metric_options,
    model_options,
    operating_point_options,
    output_option,
    plot_option,
    set_option,
    window_options,
)

__all__ = ["build_parser"]

EPILOG = """examples:
  csi generate                              compile the embedded UARS model into generated/
  csi generate my_craft.toml --out build/   compile your own spacecraft
  csi modes                                 modal table of every flexible body
  csi scenarios                             list the named scenarios
  csi fmu --kind cs --out uars_cs.fmu       an FMI 2.0 co-simulation FMU of the system
  csi validate                              the reference study's flight values vs simulation
  csi simulate mls-scan --duration 100 --out out/mls.h5 --set bus.mass=2100
  csi report out/mls.h5                     an HTML page of a run
  csi compare out/mls.h5 flight.csv --map bus.rate[0]=roll_rate
  csi export out/mls.h5 --signals bus.rate --out rates.csv
  csi montecarlo mls-scan --duration 20 --runs 8 --vary bus.mass=normal:2% --metric bus.rate[0]:rms
  csi tune all-payloads --duration 30 --signal bus.attitude[0] --tune acs.gain[9]=500:10000
"""

MONTECARLO = """\
Run scenario NAME --runs times, each with its own sample of the --vary dispersions, on a local
dask cluster (or the existing one at --scheduler), and reduce every run to the --metric numbers.

--vary LABEL=DIST (repeatable). LABEL: what --set takes for a scalar parameter (bus.mass),
initial state (initial.bus.rate[0]) or input (inputs.bus.torque[2]). DIST, in SI units,
about the nominal (the scenario's value, else the model's):
  normal:SIGMA     nominal + SIGMA * N(0, 1)
  normal:SIGMA%    SIGMA per cent of |nominal|
  uniform:LO:HI    uniform between the absolute bounds LO and HI
  uniform:HALF%    uniform within nominal +- HALF per cent of |nominal|
  truncnormal:SIGMA[%]:LO:HI   the normal cut to the absolute bounds [LO, HI]
  lognormal:SIGMA  nominal * exp(SIGMA * N(0, 1)) (median: the nominal)

--dispersions FILE (TOML): the same distributions, correlated, optionally Latin hypercube:
  sampling = "latin-hypercube"        # or "random" (the default)
  [dispersions]
  "bus.mass" = "normal:2%"
  "initial.bus.rate[0]" = "uniform:-1e-5:1e-5"
  [correlation]                       # of the normal scores (Gaussian copula), via Cholesky
  labels = ["bus.mass", "initial.bus.rate[0]"]
  matrix = [[1.0, 0.5], [0.5, 1.0]]

--metric SIGNAL[:KIND] (repeatable), SIGNAL a scalar output or component (mls.los_reference[2]).
KIND: peak (max |y|, default), rms, final, or a jitter metric over --window (see 'csi jitter'):
peak_to_peak, mpe_rms, rpe_rms, rpe_peak, stability_rms and pde_rms (these two need --ts).

--ecss SIGNAL:INDEX (repeatable): every run stores the series of an ECSS error index of SIGNAL
(ape: e; mpe, rpe: the mean of each --window tiling the run, and e minus it; stability,
pde: the change over --ts of e and of the window mean), and the summary gives its statistical
interpretations at --level P (ECSS-E-ST-60-10C, quantiles Q_P of |x|): temporal, max over runs
of Q_P over the run's time (the worst system; per run a column SIGNAL:INDEX:temporal, with the
percentile bounds below); ensemble, max over time of Q_P over the runs (the worst time); mixed,
Q_P over all runs and times.

Run i's sample depends only on --seed and i (not on --runs or the scheduling; with Latin
hypercube sampling also on --runs). Output in --out: montecarlo.h5 (per run: seed, status,
sampled values, metrics; written as runs complete), montecarlo.csv (the same table), with
--keep-runs run-NNNN.h5 (every output of run NNNN, as 'csi simulate' writes them), with
--plots plots/<metric>.png (histogram and empirical CDF). The summary gives per metric the
mean, standard deviation, min, max and the percentiles 50, 95 and 99.73 with distribution-free
bounds at 95 % confidence (order statistics: the k-th largest of N runs bounds the p-quantile
with confidence BinomialCDF(N - k; N, p); 1109 runs bound p99.73 by their largest), and lists
the failed runs and those over a --limit with their samples. Exit 1 if any run failed.

--scheduler ADDRESS sends the compiled model to the scheduler's workers (they need csisynth
installed, not the model). --resume continues a killed or partial batch in --out: the same
command line runs only the runs not completed, and the table ends as an uninterrupted batch's."""


def _beside(result: str, suffix: str) -> str:
    """The default output beside a result file: its stem with ``suffix``."""
    path = Path(result)
    return str(path.with_name(path.stem + suffix))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="csi",
        description="csisynth: flexible multi-payload spacecraft model compiler and jitter analysis",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    sub = parser.add_subparsers(dest="command", required=True)
    _model_commands(sub)
    _linear_commands(sub)
    _result_commands(sub)
    _time_domain_commands(sub)
    return parser


def _model_commands(sub) -> None:
    p = add_command(
        sub,
        "generate",
        "model:cmd_generate",
        "generate and compile C code for a spacecraft description",
        "csi generate my_craft.toml --out generated",
    )
    p.add_argument("model", nargs="?", help="TOML description (default: the embedded UARS)")
    output_option(p, "--out", True, default="generated", help="output folder (default: generated)")
    p.add_argument("--force", action="store_true", help="regenerate even when up to date")

    p = add_command(
        sub,
        "fmu",
        "fmu:cmd_fmu",
        "write an FMI 2.0 FMU of a model's generated code (co-simulation or model exchange)",
        "csi fmu --kind cs --out uars_cs.fmu",
        "Write an FMI 2.0 FMU of the generated code ('csi generate' first). --kind cs: co-simulation, the\n"
        "whole system (plant, sampled controllers, steppers, mode logic) stepped by fmi2DoStep in whole\n"
        "base ticks with RK4 compiled in; --kind me: model exchange, the continuous plant with the\n"
        "sampled blocks' held outputs (zd.*) as inputs. Check it with fmpy.validation.validate_fmu.",
    )
    p.add_argument("model", nargs="?", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--kind", choices=("cs", "me"), default="cs", help="co-simulation or model exchange (default cs)")
    p.add_argument("--out", help="the .fmu file (default: <system>_<kind>.fmu)")
    p.add_argument(
        "--scenario",
        help="start values, default stop time and (cs) RK4 steps of this named scenario (default: the model's nominal)",
    )
    set_option(p)
    p.add_argument(
        "--rk-steps", type=int, help="RK4 steps per base tick (cs; default: csi simulate's with integrator.method=rk4)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing file")

    p = add_command(
        sub,
        "modes",
        "modes:cmd_modes",
        "print the modes of every flexible body of a model, or of one modal-data file",
        "csi modes modelgen/data/uars/solar_array.op4 --attachment 1",
    )
    p.add_argument("model", nargs="?", help="TOML description (default: the embedded UARS), or a .op2/.op4/.pch/.npz")
    p.add_argument("--attachment", type=int, help="for a NASTRAN file: the grid id it is cantilevered at")
    p.add_argument("--deck", help="for a NASTRAN file: its SOL 103 input deck (geometry, SPC set, lumped mass)")
    p.add_argument("--matrices", help="for a NASTRAN file: OP4, DMIG punch or OP2 with its MGG (and KGG)")
    p.add_argument("--max-frequency", type=float, default=16.0, help="modes kept, Hz (default 16)")
    p.add_argument(
        "--generated",
        default="generated",
        help="folder of generated code, whose up-to-date systems hold their descriptions read (default: generated)",
    )

    p = add_command(sub, "scenarios", "model:cmd_scenarios", "list the named scenarios of a model", "csi scenarios")
    model_options(p, generated=False)

    p = add_command(
        sub,
        "simulate",
        "run:cmd_simulate",
        "run a named scenario and stream its outputs to HDF5",
        "csi simulate mls-scan --duration 100 --out out/mls.h5 --set bus.mass=3000",
    )
    p.add_argument("name", help="scenario name (see 'csi scenarios')")
    model_options(p)
    duration_option(p)
    output_option(
        p,
        "--out",
        False,
        lambda a: f"out/{a.name}.h5",
        suffixes=(".h5", ".hdf5"),
        help="result file, HDF5 (default: out/<scenario>.h5)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing result file")
    set_option(p)
    output_option(p, "--plots", True, metavar="DIR", help="also write the standard plots (PNG) into DIR")

    p = add_command(
        sub,
        "validate",
        "study:cmd_validate",
        "run the reference study's cases and compare with its flight values",
        "csi validate --out out/validate",
    )
    model_options(p)
    output_option(p, "--out", True, default="out/validate", help="folder for the result files (default: out/validate)")
    p.add_argument("--overwrite", action="store_true", help="replace the result files and figures of an earlier run")
    duration_option(p, "shorter runs than the study's, s (for a quick look)")


def _linear_commands(sub) -> None:
    p = add_command(
        sub,
        "linearize",
        "linear:cmd_linearize",
        "linearise at the nominal operating point (or a result's state) and list the modes",
        "csi linearize --sampled --output mls.los_angle",
    )
    operating_point_options(p)
    p.add_argument("--input", action="append", help="input label (repeatable; default all)")
    p.add_argument("--output", action="append", help="output label, or <instrument>.los_angle (default all)")
    p.add_argument("--sampled", action="store_true", help="the sampled closed loop (lifted over a hyper-period)")
    p.add_argument("--top", type=int, default=3, help="participating states listed per mode (default 3)")

    p = add_command(
        sub,
        "margins",
        "margins:cmd_margins",
        "stability margins of each control loop: gain, phase, disk margins, |S| and |T| peaks",
        "csi margins --loop acs.output --plot margins.png; csi margins --sensors",
    )
    operating_point_options(p)
    p.add_argument(
        "--loop",
        action="append",
        metavar="LABEL",
        help="break here (repeatable): at an actuator, a held block output BLOCK.output[i] (acs.output[1]), or at "
        "a sensor, any other label: a plant output a sampled block reads (bus.rate_error[0]); default every "
        "block output acting in a closed loop",
    )
    p.add_argument(
        "--sensors",
        action="store_true",
        help="break at every sensor in a closed loop (with --loop: those and every sensor), "
        "one at a time and all together",
    )
    plot_option(p, "Nyquist (or Nichols) chart and |S|, |T| against frequency")
    p.add_argument("--chart", choices=("nyquist", "nichols"), default="nyquist", help="with --plot (default nyquist)")
    band_option(p)

    p = add_command(
        sub,
        "bode",
        "linear:cmd_bode",
        "frequency response of the linearised plant from one input to one output",
        "csi bode --input bus.torque[2] --output mls.los_angle[0] --fmax 20 --plot bode.png",
    )
    operating_point_options(p)
    p.add_argument("--input", required=True, help="input label (or a held discrete state)")
    p.add_argument("--output", required=True, help="output label, or <instrument>.los_angle[i]")
    p.add_argument("--fmin", type=float, default=0.01, help="lowest frequency, Hz (default 0.01)")
    p.add_argument("--fmax", type=float, default=20.0, help="highest frequency, Hz (default 20)")
    p.add_argument("--n", type=int, default=2000, help="log-spaced points, 2 to 100000 (default 2000)")
    p.add_argument("--delay", type=float, default=0.0, help="transport delay, s, >= 0 (exact e^(-jωτ); default 0)")
    plot_option(p, "Bode plot, Hz and dB")
    output_option(
        p,
        "--csv",
        False,
        suffixes=(".csv",),
        exclusive=True,
        metavar="FILE.csv",
        help="omega [rad/s], magnitude, phase [rad]",
    )
    p.add_argument("--result", metavar="R.h5", help="overlay the Welch PSD of a simulated signal")
    p.add_argument("--signal", help="the simulated signal for --result")

    p = add_command(
        sub,
        "jitter",
        "linear:cmd_jitter",
        "jitter metrics of a simulated signal, or the linear interaction table",
        "csi jitter out/mls-scan.h5 --signal mls.los_reference --window 2",
    )
    p.add_argument("result", nargs="?", metavar="RESULT.h5", help="result file of 'csi simulate'")
    p.add_argument("--signal", help="signal label (a vector gives one column per component)")
    window_options(p, "stability time Ts, s (adds stability and PDE)")
    p.add_argument("--matrix", action="store_true", help="source x line-of-sight table from the linear model")
    p.add_argument("--source", action="append", help="with --matrix: a disturbance input (default: drives, wheels)")
    p.add_argument("--instrument", action="append", help="with --matrix: an instrument (default all)")
    plot_option(p, "with --matrix: heat map")
    operating_point_options(p)

    p = add_command(
        sub,
        "sensitivity",
        "linear:cmd_sensitivity",
        "rank parameters by their effect on an instrument's jitter: RMS under "
        "white noise on the linear model (AD), or a scenario's time-domain metric (forward sensitivities)",
        "csi sensitivity --input hrdi_gimbal.axis0.motor_rate --output hrdi.los_angle[0] --metric rpe\n"
        "  csi sensitivity --scenario mls-scan --duration 60 --signal bus.attitude[0] --metric peak_to_peak "
        "--parameter im.damping[0] --parameter im.frequency[0]",
    )
    operating_point_options(p)
    p.add_argument("--input", help="linear model: white-noise input (unit intensity)")
    p.add_argument("--output", help="linear model: scalar output, e.g. <instrument>.los_angle[0]")
    p.add_argument("--scenario", help="time domain: the scenario to run (--set then overrides its settings)")
    p.add_argument("--signal", help="time domain: scalar signal, an output component or <instrument>.los_angle[i]")
    duration_option(p, "time domain: simulated time, s")
    metric_options(p, "error index: RMS of ape/mpe/rpe/stability/pde, or (time domain) a peak")
    p.add_argument(
        "--parameter", action="append", help="scalar parameter label (repeatable; linear model default: all)"
    )
    p.add_argument("--top", type=int, default=10, help="rows shown (default 10)")


def _result_commands(sub) -> None:
    p = add_command(
        sub,
        "report",
        "results:cmd_report",
        "write an HTML page with the plots and the model summary of a run",
        "csi report out/mls-scan.h5 --out out/mls-report",
        "Write RESULT's report.html (one self-contained page: attitude, rates, lines of sight, gimbal "
        "angles, jitter against window length, rate spectra, model summary, validation table).",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    output_option(
        p,
        "--out",
        True,
        lambda a: _beside(a.result, "-report"),
        metavar="DIR",
        help="output folder (default: <result>-report beside the result)",
    )
    p.add_argument(
        "--generated", default="generated", help="folder searched for the model's manifest (default: generated)"
    )
    p.add_argument("--overwrite", action="store_true", help="replace a report.html in the output folder")

    p = add_command(
        sub,
        "compare",
        "results:cmd_compare",
        "compare flight telemetry (CSV) with a simulation",
        "csi compare out/mls-scan.h5 flight.csv --map bus.rate[0]=gyro_x --scale gyro_x=4.8481e-6",
        "Overlay telemetry columns on result signals over their common time span, with Welch spectra, "
        "and print the jitter metrics of both. Telemetry: CSV with a header row and a time column "
        "in s; values in SI unless scaled with --scale.",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    p.add_argument("telemetry", help="telemetry CSV file")
    p.add_argument(
        "--map",
        action="append",
        required=True,
        metavar="LABEL=COLUMN",
        help="pair a scalar result signal (bus.rate[0]) with a telemetry column; repeatable",
    )
    p.add_argument(
        "--scale",
        action="append",
        metavar="COLUMN=FACTOR",
        help="multiply a telemetry column (or the time column) by FACTOR to get SI units; repeatable",
    )
    p.add_argument("--time-column", default="time", help="telemetry time column, s (default: time)")
    p.add_argument("--window", type=float, default=2.0, help="jitter window, s (default: 2)")
    output_option(
        p,
        "--out",
        True,
        lambda a: _beside(a.result, "-compare"),
        metavar="DIR",
        help="plots and jitter.txt (default: <result>-compare beside the result)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace the plots and jitter.txt of an earlier compare")

    p = add_command(
        sub,
        "export",
        "results:cmd_export",
        "write result signals to CSV",
        "csi export out/mls-scan.h5 --signals bus.rate mls.los[2] --out rates.csv",
        "Write time and one column per scalar component, named with the unit: "
        "'time [s]', 'bus.rate[0] [rad/s]', ... (SI values).",
    )
    p.add_argument("result", help="result file (HDF5) of 'csi simulate'")
    p.add_argument("--signals", nargs="+", metavar="LABEL", help="signals (LABEL or LABEL[INDEX]; default: all)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing output file (never the result)")
    output_option(
        p,
        "--out",
        False,
        lambda a: _beside(a.result, ".csv"),
        exclusive=True,
        metavar="FILE.csv",
        help="output file, '-' for stdout (default: <result>.csv beside it)",
    )


def _time_domain_commands(sub) -> None:
    p = add_command(
        sub,
        "tune",
        "tune:cmd_tune",
        "tune gains (any parameters) to minimise a signal's jitter in a "
        "scenario, by gradients from forward sensitivities",
        "csi tune all-payloads --duration 30 --signal bus.attitude[0] --metric rpe "
        "--tune acs.gain[9]=500:10000   # the roll rate gain",
    )
    p.add_argument("scenario", help="scenario name (see 'csi scenarios')")
    model_options(p)
    p.add_argument("--signal", required=True, help="scalar signal: an output component or <instrument>.los_angle[i]")
    metric_options(p)
    p.add_argument(
        "--tune",
        action="append",
        required=True,
        metavar="LABEL=LOWER:UPPER",
        help="a tuned scalar parameter and its range (repeatable)",
    )
    duration_option(p, "simulated time of each run, s")
    set_option(p)
    p.add_argument(
        "--max-iter", type=int, help="optimiser iterations (default 30 in the time domain, 100 in the frequency domain)"
    )
    p.add_argument(
        "--domain",
        choices=("time", "frequency"),
        default="time",
        help="time: the metric of scenario runs (L-BFGS-B on forward sensitivities); frequency: the metric of "
        "the sampled closed loop under --psd/--line, IPOPT on exact gradients with --require, then the "
        "scenario simulated before and after (default time)",
    )
    p.add_argument(
        "--require",
        action="append",
        default=[],
        metavar="QUANTITY@LOOP>=BOUND",
        help="--domain frequency: disk_margin@LOOP>=A, gain_margin@LOOP>=G (factor), phase_margin@LOOP>=DEG, "
        "peak_sensitivity@LOOP<=S, peak_complementary@LOOP<=T, spectral_radius@LOOP<=R (LOOP a scalar held "
        "block output or a sensor, a scalar plant output a sampled block reads, as in 'csi margins'; repeatable)",
    )
    p.add_argument(
        "--at",
        action="append",
        default=[],
        metavar="KEY=VALUE[,KEY=VALUE]",
        help="--domain frequency: an operating point to be robust over, as --set keys on top of --set "
        "(repeatable; default the --set point alone)",
    )
    p.add_argument(
        "--robust",
        choices=("worst", "mean"),
        default="worst",
        help="--domain frequency, several --at: minimise the worst or the mean objective (default worst)",
    )
    band_option(p)
    p.add_argument(
        "--psd",
        action="append",
        default=[],
        metavar="INPUT=FILE",
        help="--domain frequency: a one-sided "
        "disturbance PSD at a plant input, two columns Hz and unit²/Hz (repeatable)",
    )
    p.add_argument(
        "--line",
        action="append",
        default=[],
        metavar="INPUT=HZ:AMPLITUDE",
        help="--domain frequency: a harmonic disturbance line at a plant input, zero-to-peak (repeatable; "
        "without --psd and --line: the description's [[environment]] tables)",
    )
    p.add_argument(
        "--quantisation",
        action="store_true",
        help="--domain frequency: add the quantisers' quantisation noise (white, q²/12 at their rate, at their "
        "outputs) to the environment (default: left out, a quantiser unit gain)",
    )

    p = add_command(
        sub,
        "montecarlo",
        "batch:cmd_montecarlo",
        "run a scenario many times with dispersed parameters and initial states (dask)",
        "csi montecarlo mls-scan --duration 60 --runs 200 --vary bus.mass=normal:2% "
        "--vary initial.bus.rate[0]=uniform:-1e-5:1e-5 --metric mls.los_reference[2]:rpe_rms --out out/mc",
        MONTECARLO,
    )
    p.add_argument("name", help="scenario name (see 'csi scenarios')")
    model_options(p)
    duration_option(p, "simulated time of every run, s")
    set_option(p, "override a setting for every run (as 'csi simulate --set')")
    p.add_argument(
        "--vary",
        action="append",
        metavar="LABEL=DIST",
        help="disperse a parameter, initial state or input (see above); repeatable",
    )
    p.add_argument(
        "--dispersions",
        metavar="FILE",
        help="a TOML dispersion file: distributions, correlations, Latin hypercube sampling (see above)",
    )
    p.add_argument("--metric", action="append", metavar="SIGNAL[:KIND]", help="a number per run; repeatable")
    p.add_argument(
        "--ecss",
        action="append",
        metavar="SIGNAL:INDEX",
        help="an ECSS error index (ape, mpe, rpe, stability, pde) stored per run for its temporal, ensemble "
        "and mixed interpretations (see above); repeatable",
    )
    p.add_argument(
        "--level",
        type=float,
        default=99.73,
        help="probability level P of the ECSS interpretations, %% (default 99.73)",
    )
    p.add_argument(
        "--limit",
        action="append",
        metavar="METRIC=VALUE",
        help="list the runs whose METRIC (a --metric name) exceeds VALUE, with their samples; repeatable",
    )
    window_options(p, "stability time Ts, s (stability_rms, pde_rms)")
    p.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count(),
        help="dask worker processes (default: one per CPU); 0 or 1: all runs in this process",
    )
    output_option(
        p,
        "--out",
        True,
        lambda a: f"out/{a.name}-montecarlo",
        metavar="DIR",
        help="output folder (default: out/<scenario>-montecarlo)",
    )
    p.add_argument("--plots", action="store_true", help="a histogram and an empirical CDF per metric: DIR/plots/*.png")
    p.add_argument("--keep-runs", action="store_true", help="also write every run's outputs (run-NNNN.h5)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on an existing dask scheduler, tcp://HOST:PORT (default: $CSI_DASK_SCHEDULER, else a local cluster)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a previous batch in DIR")
    p.add_argument("--resume", action="store_true", help="continue the batch in DIR: run only its runs not completed")
