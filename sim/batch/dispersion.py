"""Dispersions of a Monte Carlo: parsed from ``LABEL=DIST`` or a TOML file, resolved against a scenario, sampled.

DIST (SI units; the nominal is the scenario's value, else the model's):
``normal:SIGMA`` (nominal + SIGMA N(0, 1)), ``normal:SIGMA%`` (SIGMA per cent of |nominal|),
``uniform:LO:HI`` (absolute bounds), ``uniform:HALF%`` (nominal ± HALF per cent of |nominal|),
``truncnormal:SIGMA[%]:LO:HI`` (the normal about the nominal, cut to the absolute bounds
[LO, HI]), ``lognormal:SIGMA`` (nominal exp(SIGMA N(0, 1)): the median is the nominal, SIGMA the
standard deviation of the logarithm; the nominal must be positive).
LABEL is what ``--set`` takes for a scalar parameter (``bus.mass``), initial state
(``initial.bus.rate[0]``) or input (``inputs.bus.torque[2]``).

Sampling: every run draws a standard normal score z_j per dispersion; correlated dispersions
share a correlation matrix R of the scores (a Gaussian copula), applied as z = L n with R = L L^T
(Cholesky) and n independent scores; each value is the dispersion's quantile of Phi(z_j) (for a
normal, exactly nominal + sigma z_j). Normal dispersions so have the Pearson correlation R; the
others have the rank (Spearman) correlation (6 / pi) arcsin(R / 2) of their scores.

Seeds: run i's seed is seed_i = ``SeedSequence(seed).spawn(runs)[i].generate_state(1, uint64)[0]``.
With random sampling (the default) run i's independent scores n are
``default_rng(seed_i).standard_normal(len(dispersions))``; a spawned child depends only on (seed, i),
so run i's sample is the same whatever the number of runs, and adding a dispersion at the end
keeps the earlier ones. Latin hypercube sampling (``sampling = "latin-hypercube"`` in a
dispersion file) stratifies each of the independent scores into ``runs`` equally likely
intervals, one run in each (`scipy.stats.qmc.LatinHypercube` seeded from ``seed``): its samples
depend on (seed, runs, i), and both are part of the batch's definition.

A dispersion file (TOML)::

    sampling = "latin-hypercube"          # or "random" (the default)
    [dispersions]                         # LABEL = DIST, in this order
    "bus.mass" = "normal:2%"
    "mls.mass" = "truncnormal:5%:80:120"
    "initial.bus.rate[0]" = "uniform:-1e-5:1e-5"
    [correlation]                         # optional; dispersions not listed are independent
    labels = ["bus.mass", "mls.mass"]
    matrix = [[1.0, 0.6], [0.6, 1.0]]     # symmetric, unit diagonal, positive definite
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy import special, stats
from scipy.stats import qmc

from csisynth.modelgen.contract.tables import SignalTable
from csisynth.runtime.plant import Plant, PlantError
from csisynth.runtime.scenario import Scenario, ScenarioError

KINDS = ("normal", "uniform", "truncnormal", "lognormal")
SAMPLING = ("random", "latin-hypercube")
_SYNTAX = "DIST must be normal:SIGMA[%], uniform:LO:HI, uniform:HALF%, truncnormal:SIGMA[%]:LO:HI or lognormal:SIGMA"


@dataclass(frozen=True)
class Dispersion:
    """The distribution of one scalar: ``normal`` (spread = (sigma,)), ``uniform`` (spread = (lo, hi),
    or (half,) when relative), ``truncnormal`` (spread = (sigma, lo, hi)) or ``lognormal`` (spread =
    (sigma of the logarithm,)); ``relative``: the first spread is per cent of |nominal|."""

    label: str
    kind: str
    spread: tuple[float, ...]
    relative: bool
    text: str
    nominal: float | None = None  # set by `resolve_dispersion`

    def from_score(self, z: float) -> float:
        """The value whose probability is that of the standard normal score ``z`` (Phi(z))."""
        scale = abs(self.nominal) / 100 if self.relative else 1.0
        if self.kind == "normal":
            return self.nominal + self.spread[0] * scale * z
        if self.kind == "lognormal":
            return self.nominal * math.exp(self.spread[0] * z)
        if self.kind == "truncnormal":
            sigma, lo, hi = self.spread[0] * scale, *self.spread[1:]
            if sigma == 0.0:
                return min(max(self.nominal, lo), hi)
            a, b = (lo - self.nominal) / sigma, (hi - self.nominal) / sigma
            return float(np.clip(stats.truncnorm.ppf(special.ndtr(z), a, b, self.nominal, sigma), lo, hi))
        half = self.spread[0] * scale
        lo, hi = (self.nominal - half, self.nominal + half) if self.relative else self.spread
        return lo + (hi - lo) * float(special.ndtr(z))


def parse_dispersion(text: str, where: str = "--vary") -> Dispersion:
    """``LABEL=DIST`` (see the module), its errors one line starting with ``where``."""
    label, sep, dist = (part.strip() for part in text.partition("="))
    kind, _, rest = dist.partition(":")
    parts = rest.split(":") if rest else []
    relative = bool(parts) and parts[0].endswith("%")

    def fail(why: str) -> ScenarioError:
        return ScenarioError(f"{where} {text!r}: {why}")

    if not sep or not label:
        raise fail("expected LABEL=DIST, e.g. bus.mass=normal:2%")
    arity = {"normal": (1,), "uniform": (1,) if relative else (2,), "truncnormal": (3,), "lognormal": (1,)}
    if len(parts) not in arity.get(kind, ()) or (kind == "lognormal" and relative):
        raise fail(_SYNTAX)
    try:
        spread = tuple(float(p.removesuffix("%") if i == 0 and relative else p) for i, p in enumerate(parts))
    except ValueError:
        raise fail("spreads and bounds must be numbers") from None
    if not all(map(math.isfinite, spread)):
        raise fail("spreads and bounds must be finite")
    if kind == "uniform" and not relative:
        if spread[0] > spread[1]:
            raise fail("LO must not exceed HI")
    elif spread[0] < 0:
        raise fail("the spread must be >= 0")
    if kind == "truncnormal" and not spread[1] < spread[2]:
        raise fail("LO must be below HI")
    return Dispersion(label, kind, spread, relative, text)


@dataclass(frozen=True)
class Sampling:
    """How the scores of the dispersions are drawn: ``method`` (one of SAMPLING) and the correlation
    of some of them (``labels``, ``matrix``; the others independent)."""

    method: str = "random"
    labels: tuple[str, ...] = ()
    matrix: tuple[tuple[float, ...], ...] = field(default=())

    def correlation(self, labels: list[str]) -> np.ndarray:
        """The correlation matrix of the scores of the dispersions ``labels`` (in that order)."""
        r = np.eye(len(labels))
        where = [labels.index(label) for label in self.labels]
        r[np.ix_(where, where)] = self.matrix
        return r

    def as_dict(self) -> dict:
        return {"method": self.method, "labels": list(self.labels), "matrix": [list(row) for row in self.matrix]}


def load_dispersion_file(path: str | Path) -> tuple[list[Dispersion], Sampling]:
    """The dispersions and the sampling of a TOML dispersion file (see the module); its errors are one
    line naming the file and the field."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not TOML ({exc})") from None

    def fail(where: str, why: str) -> ScenarioError:
        return ScenarioError(f"{path}: {where}: {why}")

    unknown = sorted(set(data) - {"sampling", "dispersions", "correlation"})
    if unknown:
        raise fail(unknown[0], "unknown key (known: sampling, dispersions, correlation)")
    method = data.get("sampling", "random")
    if method not in SAMPLING:
        raise fail("sampling", f"{method!r} is not one of {', '.join(SAMPLING)}")
    table = data.get("dispersions")
    if not isinstance(table, dict) or not table:
        raise fail("dispersions", 'a table of LABEL = "DIST" entries is required')
    dispersions = []
    for label, dist in table.items():
        if not isinstance(dist, str):
            raise fail(f"dispersions.{label}", 'give the distribution as a string, e.g. "normal:2%"')
        dispersions.append(parse_dispersion(f"{label}={dist}", f"{path}: dispersions"))
    correlation = data.get("correlation", {})
    if not isinstance(correlation, dict) or set(correlation) - {"labels", "matrix"}:
        raise fail("correlation", "give labels = [...] and matrix = [[...], ...]")
    labels = correlation.get("labels", [])
    if not isinstance(labels, list) or not all(isinstance(x, str) for x in labels):
        raise fail("correlation.labels", "a list of dispersion labels")
    for label in labels:
        if label not in table:
            raise fail("correlation.labels", f"{label!r} is not in [dispersions]")
    if len(set(labels)) < len(labels):
        raise fail("correlation.labels", "a label given twice")
    try:
        matrix = np.array(correlation.get("matrix", []), dtype=float).reshape(len(labels), len(labels))
    except (TypeError, ValueError):
        raise fail(
            "correlation.matrix", f"a {len(labels)} x {len(labels)} matrix of numbers (one row per label)"
        ) from None
    if not np.isfinite(matrix).all() or (matrix != matrix.T).any() or (np.diag(matrix) != 1).any():
        raise fail("correlation.matrix", "must be finite, symmetric, with ones on the diagonal")
    if np.abs(matrix).max(initial=0) > 1 or (labels and np.linalg.eigvalsh(matrix).min() <= 1e-12):
        raise fail("correlation.matrix", "not positive definite (not a correlation matrix of independent scores)")
    return dispersions, Sampling(method, tuple(labels), tuple(tuple(row) for row in matrix.tolist()))


def batch_dispersions(path: str | Path | None, vary: Iterable[str | Dispersion]) -> tuple[list[Dispersion], Sampling]:
    """The dispersions of the file ``path`` (if any) followed by the ``--vary`` ones (independent of
    the others), and the sampling of the file."""
    dispersions, sampling = load_dispersion_file(path) if path else ([], Sampling())
    dispersions += [parse_dispersion(d) if isinstance(d, str) else d for d in vary]
    if not dispersions:
        raise ScenarioError("nothing to disperse: give --vary LABEL=DIST or --dispersions FILE")
    return dispersions, sampling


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
    if d.kind == "lognormal" and nominal <= 0.0:
        raise ScenarioError(f"--vary {d.text!r}: a log-normal needs a positive nominal value, not {nominal!r}")
    if d.kind == "truncnormal" and not d.spread[1] <= nominal <= d.spread[2]:
        raise ScenarioError(f"--vary {d.text!r}: the nominal value {nominal!r} is outside [LO, HI]")
    return replace(d, nominal=nominal), table.owner(key).unit


def run_seeds(seed: int, runs: int) -> np.ndarray:
    """The seed of each run (uint64); run i's depends only on ``seed`` and i."""
    return np.array(
        [child.generate_state(1, np.uint64)[0] for child in np.random.SeedSequence(seed).spawn(runs)], dtype=np.uint64
    )


def _factor(dispersions: list[Dispersion], sampling: Sampling) -> np.ndarray:
    """L, the Cholesky factor of the correlation of the scores (R = L L^T)."""
    return np.linalg.cholesky(sampling.correlation([d.label for d in dispersions]))


def _values(dispersions: list[Dispersion], z: np.ndarray) -> dict[str, float]:
    return {d.label: float(d.from_score(score)) for d, score in zip(dispersions, z)}


def draw(dispersions: list[Dispersion], run_seed: int, sampling: Sampling | None = None) -> dict[str, float]:
    """One run's sample by random sampling (label -> value), from its seed alone."""
    n = np.random.default_rng(int(run_seed)).standard_normal(len(dispersions))
    return _values(dispersions, _factor(dispersions, sampling or Sampling()) @ n)


def samples(dispersions: list[Dispersion], sampling: Sampling, seed: int, runs: int) -> list[dict[str, float]]:
    """Every run's sample (label -> value) of a batch with root ``seed`` (see the module)."""
    if sampling.method != "latin-hypercube":
        return [draw(dispersions, s, sampling) for s in run_seeds(seed, runs)]
    n = len(dispersions)
    hypercube = qmc.LatinHypercube(d=max(n, 1), rng=np.random.default_rng(seed)).random(runs)
    z = special.ndtri(hypercube[:, :n]) @ _factor(dispersions, sampling).T
    return [_values(dispersions, row) for row in z]
