"""FMI 2.0 export: an FMU of a compiled system for other simulators (`export_fmu`)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from csisynth.api.models import Overrides, description_path, silent
from csisynth.modelgen.compiler import codegen
from csisynth.modelgen.contract.errors import PlantError, UsageError
from csisynth.modelgen.contract.manifest import Manifest
from csisynth.modelgen.description import spec
from csisynth.modelgen.fmu.variables import check_description
from csisynth.modelgen.fmu.writer import DEFAULT_STOP_TICKS, Experiment, FmuBuild, write_fmu
from csisynth.runtime.plant import Plant
from csisynth.runtime.scenario import Scenario, named_scenario, parse_overrides, scenarios_file

__all__ = ["StaleModelError", "export_fmu"]


class StaleModelError(PlantError):
    """The generated code in the folder is not that of the model (or there is none)."""


def _generated_system(description: Path, generated: Path) -> Path:
    """The folder of the model's generated code, refused if missing or of another model version."""
    craft = spec.load(description)
    directory = generated / craft.name
    mf = codegen.manifest_path(generated, craft.name)
    if not mf.is_file():
        raise StaleModelError(f"{directory}: no generated code of {description}; run 'csi generate' first")
    if Manifest.from_json(mf).model_hash != codegen.fingerprint(craft):
        raise StaleModelError(
            f"{directory}: generated code is stale for {description} (model hash differs); run 'csi generate'"
        )
    return directory


def export_fmu(
    model: str | Path | None = None,
    kind: str = "cs",
    out: str | Path | None = None,
    *,
    scenario: str | None = None,
    overrides: Overrides = None,
    generated: str | Path = "generated",
    rk_steps: int | None = None,
    overwrite: bool = False,
    log=None,
) -> FmuBuild:
    """Write an FMI 2.0 FMU of a model's generated code (``csi generate`` first).

    Parameters
    ----------
    model : str or Path, optional
        The TOML description; None: the embedded UARS.
    kind : str
        "cs": co-simulation, the whole system (plant, sampled controllers, steppers, mode
        logic) advanced by ``fmi2DoStep`` in whole base ticks with RK4 compiled in; "me": model
        exchange, the continuous plant with the sampled blocks' held outputs as inputs.
    out : str or Path, optional
        The .fmu file (default ``<system>_<kind>.fmu``).
    scenario : str, optional
        A named scenario of the model: its initial state, inputs and parameters become the
        start values, its duration the default experiment, its integrator settings the
        co-simulation FMU's RK4 steps; None: the model's nominal values, 100 base ticks.
    overrides : iterable of str or mapping, optional
        ``--set`` items on top (``bus.mass=2100``, ``integrator.rk_steps_per_tick=16``,
        ``duration=100``; `csisynth.runtime.scenario`).
    generated : str or Path
        Folder of generated systems.
    rk_steps : int, optional
        RK4 steps per base tick (co-simulation); default: the steps per tick of ``csi simulate``
        with the scenario's settings and ``integrator.method=rk4``
        (`csisynth.runtime.run.IntegratorSettings.rk_steps_per_base_tick`: its steps per output
        substep times its ``log_substeps``).
    overwrite : bool
        Replace an existing file.
    log : callable, optional
        ``log(message)`` for progress (default silent).

    Returns
    -------
    FmuBuild
        The file, its model identifier and GUID, the number of variables, the RK4 steps.

    Raises
    ------
    StaleModelError
        No generated code for the model, or generated from another version of it.
    ScenarioError, UsageError
        An unknown scenario or a bad override (an integrator method other than rk4).
    FmiNameError
        A name of the model that FMI cannot take.
    """
    generated = Path(generated).resolve()
    description = description_path(model)
    directory = _generated_system(description, generated)
    plant = Plant(directory)
    if kind == "me" and rk_steps is not None:
        raise UsageError(f"--rk-steps {rk_steps}: a model-exchange FMU has no steps (its importer integrates it)")
    for o in parse_overrides(overrides):
        if o.section == "integrator" and o.name == "method" and o.value != "rk4":
            raise UsageError(
                f"--set {o.key}={o.value}: an FMU integrates with rk4 (co-simulation) or not at all (model exchange)"
            )
    if scenario is None:
        sc = Scenario("nominal", duration=DEFAULT_STOP_TICKS * plant.base_tick).with_overrides(overrides)
        what = "the model's nominal values"
    else:
        sc = named_scenario(description, scenario, overrides)
        what = f"scenario {check_description(sc.name, str(scenarios_file(description)))}"
    if overrides:
        what += " with --set overrides"
    x0, u, p = sc.checked_vectors(plant)
    settings = replace(sc.integrator, method="rk4")
    steps = rk_steps if rk_steps is not None else settings.rk_steps_per_base_tick(plant)
    target = Path(out) if out is not None else Path(f"{plant.name}_{kind}.fmu")
    experiment = Experiment(what, x0, u, p, sc.duration)
    return write_fmu(
        directory, kind, target, rk_steps=steps, experiment=experiment, overwrite=overwrite, log=log or silent
    )
