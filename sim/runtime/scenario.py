"""Named scenarios: duration, initial state, inputs, parameter values and integrator settings.

A scenarios file (TOML) holds ``[[scenario]]`` tables::

    [[scenario]]
    name = "mls-scan"
    description = "..."
    duration = 700.0                 # s
    [scenario.initial]               # state label -> value (SI)
    "bus.rate" = [0.0, 0.0, 0.0]
    [scenario.inputs]                # external input label -> constant value
    [scenario.parameters]            # parameter label -> value
    [scenario.integrator]            # method (auto, etd, adams, bdf, rk4), reltol, abstol, max_step, log_substeps

Overrides (``csi ... --set KEY=VALUE``, the API's ``overrides=``) have one grammar for every command:
``duration=100`` (s), ``initial.<state>=...``, ``inputs.<input>=...``, ``parameters.<parameter>=...``
or just ``<parameter>=...`` (``bus.mass=1300``), and ``integrator.<setting>=...``. VALUE is JSON (a
number, a list of numbers, true/false for switches) or a word (``integrator.method=bdf``). A command
that cannot use a section (``duration`` for ``csi bode``) refuses the key (`refuse_sections`).
"""

from __future__ import annotations

import json
import math
import tomllib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from csisynth.modelgen.contract import physical
from csisynth.modelgen.contract.errors import UsageError, UserError
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.run import IntegratorSettings, SettingsError

__all__ = [
    "MAX_DURATION",
    "OPERATING_POINT",
    "SECTIONS",
    "Override",
    "Scenario",
    "ScenarioError",
    "load_scenarios",
    "named_scenario",
    "override_value",
    "parse_override",
    "parse_overrides",
    "refuse_sections",
    "scenarios_file",
]

MAX_DURATION = 30 * 86400.0  # s; longer runs are almost surely a unit mistake


class ScenarioError(UserError):
    """A malformed scenario file or override; the message names the file or the key."""


SECTIONS = ("duration", "initial", "inputs", "parameters", "integrator")
OPERATING_POINT = ("initial", "inputs", "parameters")  # what a linear analysis takes


@dataclass(frozen=True)
class Override:
    """One override: ``section`` (one of `SECTIONS`), ``name`` within it (a label or an integrator
    setting; empty for duration) and the value; ``key`` as given."""

    key: str
    section: str
    name: str
    value: Any


def parse_override(key: str, value: Any) -> Override:
    """The `Override` of a key (module doc) and its value (already parsed)."""
    key = key.strip()
    head, _, rest = key.partition(".")
    if key == "duration":
        return Override(key, "duration", "", value)
    if head in SECTIONS and head != "duration" and rest:
        return Override(key, head, rest, value)
    if not key:
        raise ScenarioError(f"--set {key}={value}: expected key=value")
    return Override(key, "parameters", key, value)


def parse_overrides(items: Iterable[str] | Mapping[str, Any] | None) -> list[Override]:
    """Overrides from ``KEY=VALUE`` strings (VALUE JSON, else a word) or a mapping KEY -> value."""
    if isinstance(items, Mapping):
        return [parse_override(k, v) for k, v in items.items()]
    out = []
    for item in items or ():
        key, sep, raw = str(item).partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"--set {item!r}: expected key=value")
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw.strip()  # a word, such as integrator.method=bdf
        out.append(parse_override(key, value))
    return out


def refuse_sections(overrides: Iterable[Override], allowed: Iterable[str], command: str) -> None:
    """A one-line `UsageError` naming the first override whose section ``command`` cannot use."""
    allowed = tuple(allowed)
    for o in overrides:
        if o.section not in allowed:
            takes = ", ".join("<parameter>" if s == "parameters" else f"{s}.<...>" for s in allowed)
            raise UsageError(f"--set {o.key}: {command} cannot use it (it takes {takes or 'no --set'})")


def override_value(o: Override):
    """The checked value of an initial/inputs/parameters override: a finite number or list of numbers."""
    return _numbers(_switch(o.value), f"--set {o.key}")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str = ""
    duration: float = 100.0
    initial: dict = field(default_factory=dict)
    inputs: dict = field(default_factory=dict)
    parameters: dict = field(default_factory=dict)
    integrator: IntegratorSettings = IntegratorSettings()

    def with_overrides(self, overrides: Iterable[str] | Mapping[str, Any] | None) -> Scenario:
        """Apply overrides: ``KEY=VALUE`` strings or a mapping KEY -> value (see the module docstring)."""
        s = self
        for o in parse_overrides(overrides):
            if o.section == "duration":
                s = replace(s, duration=_duration(o.value, f"--set {o.key}"))
            elif o.section == "integrator":
                table = {**_settings_dict(s.integrator), o.name: o.value}
                s = replace(s, integrator=_integrator(table, "--set "))
            else:
                s = replace(s, **{o.section: {**getattr(s, o.section), o.name: override_value(o)}})
        return s

    def with_duration(self, duration: float, overrides=None) -> Scenario:
        """The scenario with another duration (s), checked as the commands' ``--duration``; ``overrides``,
        the ones applied with it, must not set one too."""
        if any(o.section == "duration" for o in parse_overrides(overrides)):
            raise UsageError(f"--duration {duration:g} and --set duration: give the duration once")
        return replace(self, duration=_duration(duration, "--duration"))

    def vectors(self, plant: Plant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x0, u, p) for ``plant``; unknown labels, values of the wrong shape and physical parameters out
        of range (`physical.check_parameters`: a `PhysicalError`) are errors naming the scenario."""
        try:
            x0, u, p = (
                plant.states.vector(self.initial),
                plant.inputs.vector(self.inputs),
                plant.parameters.vector(self.parameters),
            )
            physical.check_parameters(plant.parameters, p)
            return x0, u, p
        except physical.PhysicalError as exc:
            raise physical.PhysicalError(f"scenario {self.name!r}: {exc.name}", exc.problem) from None
        except (PlantError, ValueError) as exc:
            raise ScenarioError(f"scenario {self.name!r}: {exc}") from None

    def checked_vectors(self, plant: Plant) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`vectors`, with the mass matrix checked positive definite at the initial state."""
        x0, u, p = self.vectors(plant)
        plant.check_mass_matrix(x0, p)
        return x0, u, p


def _switch(value):
    """true/false stand for 1/0 (switch parameters such as acs.enabled)."""
    return float(value) if isinstance(value, bool) else value


def _duration(value, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ScenarioError(f"{where}: duration must be a number of seconds, got {value!r}")
    if not 0 < value <= MAX_DURATION:
        raise ScenarioError(f"{where}: duration {value} s is out of range (0, {MAX_DURATION:.0f}]")
    return float(value)


def _numbers(value, where: str):
    arr = np.asarray(value, dtype=object)
    if arr.ndim > 1 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in np.ravel(arr)):
        raise ScenarioError(f"{where}: expected a number or a list of numbers, got {value!r}")
    if not np.all(np.isfinite(np.asarray(value, dtype=float))):
        raise ScenarioError(f"{where}: values must be finite")
    return value


def _settings_dict(settings: IntegratorSettings) -> dict:
    return {f.name: getattr(settings, f.name) for f in fields(settings)}


def _integrator(table, where: str) -> IntegratorSettings:
    """The settings of ``table``; ``where`` prefixes the setting's name in a message ("--set ", or a
    scenario's place in its file and a dot)."""
    if not isinstance(table, dict):
        raise ScenarioError(f"{where}integrator: expected a table of settings, got {table!r}")
    known = {f.name for f in fields(IntegratorSettings)}
    for key in table:
        if key not in known:
            raise ScenarioError(f"{where}integrator.{key}: unknown setting (known: {', '.join(sorted(known))})")
    try:
        return IntegratorSettings(**table)
    except SettingsError as exc:
        raise ScenarioError(f"{where}{exc}") from None


def scenarios_file(model: Path) -> Path:
    """``<model>.scenarios.toml`` beside a model description."""
    path = model.with_name(model.stem + ".scenarios.toml")
    if not model.is_file():
        raise ScenarioError(f"{model}: cannot read the file (no such model description)")
    if not path.is_file():
        raise ScenarioError(f"{model}: no scenarios file beside it (expected {path.name})")
    return path


def named_scenario(model: Path, name: str, overrides=(), duration: float | None = None) -> Scenario:
    """The scenario ``name`` of a model with ``--set`` overrides and an optional duration (s)."""
    path = scenarios_file(model)
    scenarios = load_scenarios(path)
    if name not in scenarios:
        known = f"known: {', '.join(scenarios)}" if scenarios else f"{path} has no [[scenario]] table"
        raise ScenarioError(f"unknown scenario {name!r} ({known})")
    sc = scenarios[name].with_overrides(overrides)
    return sc if duration is None else sc.with_duration(duration, overrides)


def load_scenarios(path: str | Path) -> dict[str, Scenario]:
    """All scenarios of a file, by name."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ScenarioError(f"{path}: not UTF-8 text (a TOML file is)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML ({exc})") from None
    out = {}
    allowed = {"name", "description", "duration", "initial", "inputs", "parameters", "integrator"}
    tables = data.get("scenario", [])
    if not isinstance(tables, list):
        raise ScenarioError(f"{path}: scenario: expected [[scenario]] tables, got {tables!r}")
    for i, table in enumerate(tables):
        where = f"{path}: scenario[{i}]"
        if not isinstance(table, dict) or not isinstance(table.get("name"), str):
            raise ScenarioError(f"{where}.name: missing or not a string")
        if table["name"] in out:
            raise ScenarioError(f"{where}.name: {table['name']!r} is the name of an earlier scenario too")
        unknown = set(table) - allowed
        if unknown:
            raise ScenarioError(f"{where}.{sorted(unknown)[0]}: unknown key")
        for key in ("initial", "inputs", "parameters"):
            values = table.get(key, {})
            if not isinstance(values, dict):
                raise ScenarioError(f"{where}.{key}: expected a table of label = value, got {values!r}")
            for label, value in values.items():
                values[label] = _numbers(_switch(value), f"{where}.{key}.{label}")
        out[table["name"]] = Scenario(
            name=table["name"],
            description=str(table.get("description", "")),
            duration=_duration(table.get("duration", 100.0), f"{where}.duration"),
            initial=dict(table.get("initial", {})),
            inputs=dict(table.get("inputs", {})),
            parameters=dict(table.get("parameters", {})),
            integrator=_integrator(table.get("integrator", {}), f"{where}."),
        )
    return out
