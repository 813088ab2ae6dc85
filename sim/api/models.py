"""Models, scenarios and runs: compile or load a system, name a scenario, simulate it."""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from csisynth.modelgen.compiler import inputs
from csisynth.modelgen.embedded import default_model
from csisynth.runtime.plant import Plant
from csisynth.runtime.results import read_result
from csisynth.runtime.run import Trajectory
from csisynth.runtime.scenario import Scenario, load_scenarios, named_scenario, scenarios_file
from csisynth.runtime.session import run_scenario

__all__ = [
    "Overrides",
    "description_path",
    "generate",
    "load",
    "read_result",
    "scenario",
    "scenarios",
    "silent",
    "simulate",
]

Overrides = Iterable[str] | Mapping[str, Any] | None


def silent(*_) -> None:
    """A log that says nothing."""


def description_path(description: str | Path | None = None) -> Path:
    """The path of a spacecraft description.

    Parameters
    ----------
    description : str or Path, optional
        A TOML description; None: the embedded UARS-like observatory.

    Returns
    -------
    Path
    """
    return default_model() if description is None else Path(description)


def generate(
    description: str | Path | None = None, out: str | Path = "generated", *, force: bool = False, log=None
) -> Plant:
    """Compile a spacecraft description to C (no work when up to date) and load it.

    An up-to-date system loads from its folder without reading the description
    (:mod:`csisynth.modelgen.compiler.inputs`).

    Parameters
    ----------
    description : str or Path, optional
        The TOML description; None: the embedded UARS.
    out : str or Path
        Folder of generated systems; the system goes to ``out/<name>/``.
    force : bool
        Regenerate even when the generated code is up to date.
    log : callable, optional
        ``log(message)`` for progress messages (default: silent).

    Returns
    -------
    Plant
        The compiled system: labelled states, inputs, parameters and outputs.
    """
    return Plant(inputs.generate(description_path(description), Path(out), force=force, log=log or silent))


def load(directory: str | Path) -> Plant:
    """Load a generated system without its model sources.

    Parameters
    ----------
    directory : str or Path
        The system's folder (``generated/<name>/``, holding ``manifest.json``).

    Returns
    -------
    Plant
    """
    return Plant(directory)


# --------------------------------------------------------------------------- scenarios and runs


def scenarios(model: str | Path | None = None) -> dict[str, Scenario]:
    """The named scenarios of a model (``<model>.scenarios.toml`` beside it), by name.

    Parameters
    ----------
    model : str or Path, optional
        The TOML description; None: the embedded UARS.

    Returns
    -------
    dict of str to Scenario
    """
    return load_scenarios(scenarios_file(description_path(model)))


def scenario(
    name: str | Scenario, model: str | Path | None = None, overrides: Overrides = None, duration: float | None = None
) -> Scenario:
    """A named scenario with overrides.

    Parameters
    ----------
    name : str or Scenario
        The scenario's name (see `scenarios`), or a Scenario to apply the overrides to.
    model : str or Path, optional
        The TOML description the scenarios belong to; None: the embedded UARS.
    overrides : iterable of str or mapping, optional
        ``KEY=VALUE`` items or ``{KEY: value}`` (module doc).
    duration : float, optional
        Simulated time, s (replaces the scenario's).

    Returns
    -------
    Scenario
    """
    if isinstance(name, Scenario):
        sc = name.with_overrides(overrides)
        return sc if duration is None else sc.with_duration(duration, overrides)
    return named_scenario(description_path(model), name, overrides, duration)


_scenario = scenario  # for the functions whose argument is called scenario


def simulate(
    plant: Plant,
    scenario: str | Scenario,
    duration: float | None = None,
    out: str | Path | None = None,
    *,
    overrides: Overrides = None,
    model: str | Path | None = None,
    overwrite: bool = False,
    progress: bool = False,
    log=None,
    keep: bool = True,
    **integrator,
) -> Trajectory:
    """Run a scenario; optionally stream every output to an HDF5 result file as it goes.

    Parameters
    ----------
    plant : Plant
        The compiled system (`generate`, `load`).
    scenario : str or Scenario
        A scenario name of ``model`` or a Scenario.
    duration : float, optional
        Simulated time, s (default: the scenario's); whole base ticks up to the first at or after it.
    out : str or Path, optional
        The result file to write (read it back with `read_result`); None: no file.
    overrides : iterable of str or mapping, optional
        ``--set`` overrides (module doc).
    model : str or Path, optional
        The description whose scenarios ``scenario`` names; None: the embedded UARS.
    overwrite : bool
        Replace an existing result file.
    progress : bool
        A progress bar on stderr.
    log : callable, optional
        ``log(message)`` for the closing message (default: silent).
    keep : bool
        Keep every sample in the returned Trajectory; False (with ``out``): only the final one, so
        that memory holds one chunk of samples whatever the duration (the file has them all).
    **integrator
        Integrator settings (``method="rk4"``, ``log_substeps=2``, ``reltol=1e-9``, ...), as
        ``integrator.<setting>`` overrides.

    Returns
    -------
    Trajectory
        ``time`` (s), the outputs ``y`` (``signal(label)`` by label, SI units) and the final state.
    """
    sc = _scenario(scenario, model, overrides, duration)
    if integrator:
        sc = sc.with_overrides({f"integrator.{key}": value for key, value in integrator.items()})
    out = None if out is None else Path(out)
    return run_scenario(plant, sc, out, overwrite=overwrite, progress=progress, log=log or silent, keep=keep)
