"""The ``csi montecarlo`` command: a scenario run many times with dispersed parameters and initial states.

User errors raise ScenarioError (one line, before any run starts); failed runs make it exit 1
once everything is written.
"""

from __future__ import annotations

import os
from pathlib import Path

from csisynth.cli.commands import add_command
from csisynth.runtime.run import SimulationError
from csisynth.runtime.scenario import ScenarioError

DESCRIPTION = """\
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


def cmd_montecarlo(args) -> int:
    from csisynth.batch import montecarlo
    from csisynth.batch.dispersion import batch_dispersions
    from csisynth.batch.plots import metric_figures
    from csisynth.batch.table import format_summary, parse_limits, read_table
    from csisynth.cli.main import _plant_for, _say
    from csisynth.runtime.scenario import named_scenario

    dispersions, sampling = batch_dispersions(args.dispersions, args.vary or [])
    metrics = [montecarlo.parse_metric(text, args.window, args.ts) for text in args.metric or []]
    if not metrics and not args.keep_runs:
        raise ScenarioError("nothing to record: give --metric SIGNAL[:KIND] or --keep-runs")
    limits = parse_limits(args.limit or [], [m.name for m in metrics])
    say = _say(args)
    plant, model = _plant_for(args)
    scenario = named_scenario(model, args.name, args.set, args.duration)
    out = Path(args.out or f"out/{scenario.name}-montecarlo")
    path = montecarlo.run_batch(
        plant,
        scenario,
        dispersions,
        metrics,
        out,
        runs=args.runs,
        seed=args.seed,
        sampling=sampling,
        workers=args.workers,
        scheduler=args.scheduler,
        keep_runs=args.keep_runs,
        overwrite=args.overwrite,
        resume=args.resume,
        progress=not args.quiet,
        log=say,
    )
    table = read_table(path)
    print(format_summary(table, limits=limits))
    say(f"table -> {path} and {path.with_suffix('.csv').name}")
    if args.plots:
        figures = metric_figures(table, out / "plots")
        say(f"plots -> {out / 'plots'} ({len(figures)} PNG)")
    failed = (table.columns["status"] == "failed").nonzero()[0]
    if failed.size:
        first = failed[0]
        raise SimulationError(
            f"{failed.size} of {args.runs} runs failed (run {first}: "
            f"{table.columns['message'][first]}); see their status in {path}"
        )
    return 0


def register(subparsers) -> None:
    """Add the montecarlo subcommand to the ``csi`` subparsers."""
    p = add_command(
        subparsers,
        "montecarlo",
        cmd_montecarlo,
        "run a scenario many times with dispersed parameters and initial states (dask)",
        "csi montecarlo mls-scan --duration 60 --runs 200 --vary bus.mass=normal:2% "
        "--vary initial.bus.rate[0]=uniform:-1e-5:1e-5 --metric mls.los_reference[2]:rpe_rms --out out/mc",
        DESCRIPTION,
    )
    p.add_argument("name", help="scenario name (see 'csi scenarios')")
    p.add_argument("--model", help="TOML description (default: the embedded UARS)")
    p.add_argument("--generated", default="generated", help="folder of generated code (default: generated)")
    p.add_argument("--duration", type=float, help="simulated time of every run, s")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a setting for every run")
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
        "--limit",
        action="append",
        metavar="METRIC=VALUE",
        help="list the runs whose METRIC (a --metric name) exceeds VALUE, with their samples; repeatable",
    )
    p.add_argument("--window", type=float, default=2.0, help="jitter window, s (default 2)")
    p.add_argument("--ts", type=float, help="stability time Ts, s (stability_rms, pde_rms)")
    p.add_argument("--runs", type=int, default=100, help="number of runs (default 100)")
    p.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count(),
        help="dask worker processes (default: one per CPU); 0 or 1: all runs in this process",
    )
    p.add_argument("--out", metavar="DIR", help="output folder (default: out/<scenario>-montecarlo)")
    p.add_argument("--plots", action="store_true", help="a histogram and an empirical CDF per metric: DIR/plots/*.png")
    p.add_argument("--keep-runs", action="store_true", help="also write every run's outputs (run-NNNN.h5)")
    p.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on an existing dask scheduler, tcp://HOST:PORT (default: $CSI_DASK_SCHEDULER, else a local cluster)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace a previous batch in DIR")
    p.add_argument("--resume", action="store_true", help="continue the batch in DIR: run only its runs not completed")
