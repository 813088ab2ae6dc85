"""Dispersions of a Monte Carlo: parsed from ``LABEL=DIST``, resolved against a scenario, sampled per run.

DIST (SI units; the nominal is the scenario's value, else the model's):
``normal:SIGMA`` (nominal + SIGMA N(0, 1)), ``normal:SIGMA%`` (SIGMA per cent of |nominal|),
``uniform:LO:HI`` (absolute bounds), ``uniform:HALF%`` (nominal ± HALF per cent of |nominal|).
LABEL is what ``--set`` takes for a scalar parameter (``bus.mass``), initial state
(``initial.bus.rate[0]``) or input (``inputs.bus.torque[2]``).

Seeds: run i draws one number per dispersion, in the order given, from
``default_rng(seed_i)``, seed_i = ``SeedSequence(seed).spawn(runs)[i].generate_state(1, uint64)[0]``.
A spawned child depends only on (seed, i), so run i's sample is the same whatever the number of runs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from csisynth.modelgen.contract.tables import SignalTable
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.scenario import Scenario, ScenarioError


@dataclass(frozen=True)
class Dispersion:
    """The distribution of one scalar: ``normal`` (spread = (sigma,)) or ``uniform`` (spread =
    (lo, hi), or (half,) when relative); ``relative`` spreads are per cent of |nominal|."""

    label: str
    kind: str
    spread: tuple[float, ...]
    relative: bool
    text: str
    nominal: float | None = None  # set by `resolve_dispersion`

    def draw(self, rng: np.random.Generator) -> float:
        """One sample (one number from ``rng``, whatever the kind)."""
        scale = abs(self.nominal) / 100 if self.relative else 1.0
        if self.kind == "normal":
            return self.nominal + self.spread[0] * scale * rng.standard_normal()
        lo, hi = (
            (self.nominal - self.spread[0] * scale, self.nominal + self.spread[0] * scale)
            if self.relative
            else self.spread
        )
        return lo + (hi - lo) * rng.random()


def parse_dispersion(text: str) -> Dispersion:
    """``LABEL=normal:SIGMA[%]``, ``LABEL=uniform:LO:HI`` or ``LABEL=uniform:HALF%``."""
    label, sep, dist = (part.strip() for part in text.partition("="))
    kind, _, rest = dist.partition(":")
    parts = rest.split(":") if rest else []
    relative = len(parts) == 1 and parts[0].endswith("%")

    def fail(why: str) -> ScenarioError:
        return ScenarioError(f"--vary {text!r}: {why}")

    if not sep or not label:
        raise fail("expected LABEL=DIST, e.g. bus.mass=normal:2%")
    if not (len(parts) == 1 if kind == "normal" else kind == "uniform" and (len(parts) == 2 or relative)):
        raise fail("DIST must be normal:SIGMA, normal:SIGMA%, uniform:LO:HI or uniform:HALF%")
    try:
        spread = tuple(float(p.removesuffix("%") if relative else p) for p in parts)
    except ValueError:
        raise fail("spreads and bounds must be numbers") from None
    if not all(map(math.isfinite, spread)):
        raise fail("spreads and bounds must be finite")
    if relative or kind == "normal":
        if spread[0] < 0:
            raise fail("the spread must be >= 0")
    elif spread[0] > spread[1]:
        raise fail("LO must not exceed HI")
    return Dispersion(label, kind, spread, relative, text)


def _target(plant: Plant, scenario: Scenario, label: str) -> tuple[SignalTable, np.ndarray, str]:
    """The table, the scenario's vector and the key in it that an override ``label`` sets."""
    head, _, rest = label.partition(".")
    if label == "duration" or head == "integrator":
        raise ScenarioError(f"--vary {label}: only parameters, initial.<state> and inputs.<input> can be varied")
    x0, u, p = scenario.vectors(plant)
    return {
        "initial": (plant.states, x0, rest),
        "inputs": (plant.inputs, u, rest),
        "parameters": (plant.parameters, p, rest),
    }.get(head, (plant.parameters, p, label))


def scalar_index(table: SignalTable, label: str, where: str) -> int:
    """`SignalTable.scalar_index`, its errors one line starting with ``where`` (the option as given)."""
    try:
        return table.scalar_index(label)
    except PlantError as exc:
        raise ScenarioError(f"{where}: {exc}") from None


def _locate(d: Dispersion, plant: Plant, scenario: Scenario):
    """(table, scenario vector, label in the table, index) of the scalar that ``d`` sets."""
    table, vector, key = _target(plant, scenario, d.label)
    return table, vector, key, scalar_index(table, key, f"--vary {d.label}")


def scalar_target(d: Dispersion, plant: Plant, scenario: Scenario) -> tuple[str, int]:
    """The vector (its kind) and the index of the scalar that ``d`` sets."""
    table, _, _, i = _locate(d, plant, scenario)
    return table.kind, i


def resolve_dispersion(d: Dispersion, plant: Plant, scenario: Scenario) -> tuple[Dispersion, str]:
    """``d`` with its nominal value, and its unit; unknown labels are one-line errors."""
    table, vector, key, i = _locate(d, plant, scenario)
    nominal = float(vector[i])
    if d.relative and nominal == 0.0:
        raise ScenarioError(f"--vary {d.text!r}: the nominal value is 0; give an absolute spread")
    return Dispersion(d.label, d.kind, d.spread, d.relative, d.text, nominal), table.owner(key).unit


def run_seeds(seed: int, runs: int) -> np.ndarray:
    """The seed of each run (uint64); run i's depends only on ``seed`` and i."""
    return np.array(
        [child.generate_state(1, np.uint64)[0] for child in np.random.SeedSequence(seed).spawn(runs)], dtype=np.uint64
    )


def draw(dispersions: list[Dispersion], run_seed: int) -> dict[str, float]:
    """One run's sample: label -> value."""
    rng = np.random.default_rng(int(run_seed))
    return {d.label: float(d.draw(rng)) for d in dispersions}
