"""Jitter under a disturbance environment, in the frequency domain.

An environment is a set of disturbance inputs, each described by a power spectral density (a table of
frequency and value) or by harmonic lines (a frequency and an amplitude): the MLS scan's step
harmonics, the array drive's step rate, a reaction wheel's harmonics at a given speed. The inputs are
mutually uncorrelated, and lines at the same frequency add in power (independent phases).

Units at the boundary: frequencies in Hz; a PSD is one-sided, in input unit² / Hz (as a specification
table or `scipy.signal.welch` gives it), interpolated as a power law (linearly in log f, log value)
between its points and zero outside them (a point of value 0 makes its neighbouring segments linear);
a line's amplitude is zero-to-peak, in input units. Outputs in output units (rad for a line of sight).

The RMS of an error index (`csisynth.analysis.jitter.Weight`) of one output y of a linear model
(python-control StateSpace: continuous, e.g. `csisynth.analysis.linear.flexible_part`, or discrete, then
evaluated at z = exp(jω dt) and below its Nyquist frequency only):

    σ² = Σ_PSD (1/2π) ∫ G_i(ω) |H_i(jω)|² W(ω) dω  +  Σ_lines (A_k² / 2) |H_k(jω_k)|² W(ω_k)

with ω = 2π f and G_i the one-sided density. The integral is `jitter.rms_from_psd` (one-sided) of the
product on the PSD's points merged with `linear.frequency_grid` of the model's modes inside the PSD's
band (16 points per half-power bandwidth: the product is smooth between them).

Quantisation noise. The linear surrogates (`csisynth.analysis.linear`) take a quantiser as unit gain; what
that leaves out, as a pointing engineer models it, is white noise sampled at the block's period T
(`QuantisationNoise`, `quantisation_noise`): a quantiser of step q rounds to the nearest multiple, its
error, uniform in ±q/2, of variance q²/12 (input units²), white over the Nyquist band of its rate
(one-sided density q²/12 x 2T up to 1/(2T)), added at its output; under the unit gain that is the same
as at its reading (`sensed_update`'s perturbation), so the blocks that read it in the same tick see it
too. A stepper's whole steps are not modelled so (README, linear surrogates: white at its rate, its
error would be twice what the time domain shows on HALOE's elevation, whose pulses come at 1.6 a tick).
It enters the sampled closed loop (`csisynth.analysis.frequency_tuning.sampled_jitter`) as further
disturbance inputs, mutually uncorrelated and uncorrelated with the environment's. It is opt-in
(`Environment.with_quantisation`; ``quantisation=True`` of `csisynth.api.linear.tune_frequency`): the
white model needs a quantiser input that spans many steps, which HALOE's fine sensor, held within two
by its loop, does not (README, the UARS tuning study).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import cache
from pathlib import Path

import casadi as ca
import numpy as np

from csisynth.analysis import jitter, linear, margins
from csisynth.lazy import lazy_module
from csisynth.runtime.plant import Plant, PlantError

control = lazy_module("control")  # python-control: scipy.signal and pyplot, 3 s of imports


class SpectrumError(PlantError):
    """A disturbance spectrum that cannot be used: names the input, the field and the value."""


@dataclass(frozen=True)
class PSD:
    """A one-sided PSD of the disturbance ``input``: ``value`` (input unit²/Hz) at ``frequency``
    (Hz, strictly increasing, >= 0); finite, non-negative values."""

    input: str
    frequency: np.ndarray
    value: np.ndarray

    def __post_init__(self) -> None:
        f, v = np.asarray(self.frequency, float), np.asarray(self.value, float)
        where = f"PSD of {self.input!r}"
        if f.ndim != 1 or f.shape != v.shape or f.size < 2:
            raise SpectrumError(f"{where}: give at least two (frequency, value) points of equal length")
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(v))):
            raise SpectrumError(f"{where}: frequencies and values must be finite numbers")
        if f[0] < 0 or np.any(np.diff(f) <= 0):
            i = int(np.flatnonzero(np.diff(f) <= 0)[0]) + 1 if np.any(np.diff(f) <= 0) else 0
            raise SpectrumError(
                f"{where}: frequencies must be >= 0 Hz and strictly increasing (frequency[{i}] = {f[i]:g} Hz)"
            )
        if np.any(v < 0):
            i = int(np.flatnonzero(v < 0)[0])
            raise SpectrumError(f"{where}: value[{i}] = {v[i]:g} at {f[i]:g} Hz is negative (a PSD is >= 0)")
        object.__setattr__(self, "frequency", f)
        object.__setattr__(self, "value", v)

    def __call__(self, frequency) -> np.ndarray:
        """The density at ``frequency`` (Hz): power-law interpolation, 0 outside the table."""
        f = np.asarray(frequency, float)
        out = np.zeros_like(f)
        inside = (f >= self.frequency[0]) & (f <= self.frequency[-1])
        fi = f[inside]
        k = np.clip(np.searchsorted(self.frequency, fi, side="right") - 1, 0, self.frequency.size - 2)
        f0, f1, v0, v1 = self.frequency[k], self.frequency[k + 1], self.value[k], self.value[k + 1]
        t = (fi - f0) / (f1 - f0)
        linear_seg = (v0 <= 0) | (v1 <= 0) | (f0 <= 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            power = v0 * np.exp(np.log(v1 / v0) * np.log(fi / f0) / np.log(f1 / f0))
        out[inside] = np.where(linear_seg, v0 + t * (v1 - v0), power)
        return out


@dataclass(frozen=True)
class Line:
    """A harmonic line: ``amplitude`` (zero-to-peak, input units) at ``frequency`` (Hz, > 0) on ``input``."""

    input: str
    frequency: float
    amplitude: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.frequency) and self.frequency > 0):
            raise SpectrumError(f"line on {self.input!r}: frequency {self.frequency!r} Hz must be > 0")
        if not (math.isfinite(self.amplitude) and self.amplitude >= 0):
            raise SpectrumError(f"line on {self.input!r}: amplitude {self.amplitude!r} must be >= 0")


@dataclass(frozen=True)
class QuantisationNoise:
    """The quantisation of one scalar channel of a sampled quantiser as white noise (module doc), a
    disturbance input of the sampled loop named ``input`` (``<block>.quantisation[i]``): of ``variance``
    q²/12 (input units²) at its output, ``channel`` the index of its reading in ``sensed_update``'s
    perturbation (`BlockDescriptor.readings`, blocks in manifest order), ``period`` T (s), ``step`` the
    parameter label of q."""

    input: str
    channel: int
    variance: float
    period: float
    step: str

    @property
    def frequency(self) -> np.ndarray:
        """The band of the density, Hz: 0 to the Nyquist frequency 1/(2T)."""
        return np.array([0.0, 0.5 / self.period])

    def __call__(self, frequency) -> np.ndarray:
        """The one-sided density at ``frequency`` (Hz), input unit²/Hz: 2T q²/12 inside the band."""
        f = np.asarray(frequency, float)
        return np.where((f >= 0) & (f <= 0.5 / self.period), 2 * self.period * self.variance, 0.0)

    def describe(self) -> str:
        """In words, for the line the commands print about the linear surrogates."""
        return f"unit gain, its quantisation white noise of variance q²/12 = {self.variance:.3g} in the environment"


@dataclass(frozen=True)
class Environment:
    """Uncorrelated disturbance inputs: PSDs and harmonic lines at plant inputs, and the quantisation noise
    of sampled blocks (module doc)."""

    psds: tuple[PSD, ...] = ()
    lines: tuple[Line, ...] = field(default=())
    quantisation: tuple[QuantisationNoise, ...] = ()

    @property
    def inputs(self) -> list[str]:
        """The disturbance inputs at plant inputs (PSDs and lines), in order of first appearance."""
        return list(dict.fromkeys([p.input for p in self.psds] + [ln.input for ln in self.lines]))

    def with_quantisation(self, plant: Plant, op) -> Environment:
        """This environment with the quantisation noise of ``plant``'s quantisers (`quantisation_noise`; their
        steps at the operating point ``op``) in place of any it had."""
        return replace(self, quantisation=quantisation_noise(plant, op))


def quantisation_noise(plant: Plant, op) -> tuple[QuantisationNoise, ...]:
    """The quantisation noise (module doc) of every scalar channel of every sampled quantiser of ``plant``,
    its step the parameter ``<block>.step`` at ``op`` (`csisynth.analysis.linear.OperatingPoint`)."""
    out = []
    reading = 0
    for b in plant.blocks:
        if b.kind == "quantiser" and b.ticks:
            steps = plant.parameters.index(f"{b.name}.step")
            for i in range(len(b.readings)):
                k = steps if isinstance(steps, int) else steps.start + i * (steps.stop - steps.start > 1)
                q = float(op.p[k])
                label = _scalar_labels(plant)[k]
                out.append(QuantisationNoise(f"{b.name}.quantisation[{i}]", reading + i, q * q / 12, b.period, label))
        reading += len(b.readings)
    return tuple(out)


@cache
def _scalar_labels(plant: Plant) -> tuple[str, ...]:
    return tuple(plant.parameters.scalar_labels())


@dataclass(frozen=True)
class NoiseChannels:
    """How quantisation noise n (one scalar per source) enters the sampled closed loop at an operating point
    (single rate; `csisynth.analysis.linear.TickMaps`): the update's response to it, F = Fd[:, readings]
    (``sensed_update``: the quantiser's held output and the blocks that read it in the same tick), so the
    loop's state ξ = [x; zd] after the tick gains [Bdz F; F] n and an output y = Cx x + Dz zd+ gains Dz F n.
    ``dF``: per parameter of the derivatives asked, dF along it; ``dlog_variance``: per parameter,
    d ln(variance)/dp of each source (2/q along a quantiser's own step q)."""

    sources: tuple[QuantisationNoise, ...]
    F: np.ndarray
    dF: tuple[np.ndarray, ...] = ()
    dlog_variance: tuple[np.ndarray, ...] = ()

    @property
    def inputs(self) -> list[str]:
        """The sources' labels (``<block>.quantisation[i]``), one per column of F."""
        return [s.input for s in self.sources]

    def gamma(self, Bdz: np.ndarray) -> np.ndarray:
        """[Bdz F; F]: the columns of the loop's input matrix."""
        return np.vstack([Bdz @ self.F, self.F])

    def feedthrough(self, Dz: np.ndarray) -> np.ndarray:
        """Dz F of the output rows ``Dz``."""
        return Dz @ self.F

    def d_gamma(self, k: int, Bdz: np.ndarray, dBdz: np.ndarray) -> np.ndarray:
        """The derivative of `gamma` along parameter ``k`` of those asked, ``dBdz`` that of Bdz."""
        return np.vstack([dBdz @ self.F + Bdz @ self.dF[k], self.dF[k]])

    def d_feedthrough(self, k: int, Dz: np.ndarray, dDz: np.ndarray) -> np.ndarray:
        """The derivative of `feedthrough` along parameter ``k`` of those asked."""
        return dDz @ self.F + Dz @ self.dF[k]


@cache
def _reading_response(plant: Plant, readings: tuple[int, ...]) -> ca.Function:
    """(t, tick, x, zd, u, p) -> Fd[:, readings] (`margins.SensedMaps`) and its Jacobian in p (its columns
    stacked), from the graph ``sensed_update``."""
    ts, ticks, xs, zs, us, ps = linear.sx_args(plant, "t", "tick")
    fd = margins._sensed_jacobians(plant)(ts, ticks, xs, zs, us, ps)[0][:, list(readings)]
    return ca.Function("reading_response", [ts, ticks, xs, zs, us, ps], [fd, ca.jacobian(ca.vec(fd), ps)])


def noise_channels(plant: Plant, op, sources, parameters=()) -> NoiseChannels:
    """The `NoiseChannels` of the quantisation noise ``sources`` at ``op`` (each variance that of its step
    at ``op``), with the derivatives along the parameter labels ``parameters``."""
    sources = tuple(replace(s, variance=float(op.p[plant.parameters.scalar_index(s.step)]) ** 2 / 12) for s in sources)
    F = np.zeros((plant.discrete.size, len(sources)))
    cols = [plant.parameters.scalar_index(lab) for lab in parameters]
    dF = [np.zeros_like(F) for _ in cols]
    if sources:
        fn = _reading_response(plant, tuple(s.channel for s in sources))
        F, jac = (np.array(m) for m in fn(op.t, op.tick, op.x, op.zd, op.u, op.p))
        dF = [jac[:, col].reshape(F.shape, order="F") for col in cols]
    dlog = [np.array([2 / math.sqrt(12 * s.variance) if s.step == lab else 0.0 for s in sources]) for lab in parameters]
    return NoiseChannels(sources, F, tuple(dF), tuple(dlog))


def from_description(spectra) -> Environment:
    """The environment of a description's ``[[environment]]`` tables
    (`csisynth.modelgen.description.spec.Spectrum`, already checked there)."""
    psds = tuple(
        PSD(sp.input, np.array([f for f, _ in sp.psd]), np.array([v for _, v in sp.psd])) for sp in spectra if sp.psd
    )
    lines = tuple(Line(sp.input, f, a) for sp in spectra for f, a in sp.lines)
    return Environment(psds, lines)


def parse_line(text: str) -> Line:
    """``INPUT=FREQUENCY:AMPLITUDE`` (Hz, zero-to-peak input units), e.g. ``sad.axis0.motor_rate=6.9156:0.5``."""
    name, eq, rest = text.partition("=")
    f, colon, a = rest.partition(":")
    try:
        freq, amp = float(f), float(a)
    except ValueError:
        freq = amp = None
    if not (eq and colon and name.strip() and freq is not None):
        raise SpectrumError(f"--line {text!r}: expected INPUT=FREQUENCY_HZ:AMPLITUDE")
    return Line(name.strip(), freq, amp)


def read_psd(text: str) -> PSD:
    """``INPUT=FILE``: a one-sided PSD table, two columns (frequency Hz, value input unit²/Hz), comma or
    blank separated, '#' comments."""
    name, eq, path = text.partition("=")
    if not (eq and name.strip() and path.strip()):
        raise SpectrumError(f"--psd {text!r}: expected INPUT=FILE (two columns: Hz, unit²/Hz)")
    try:
        rows = [
            [float(v) for v in line.replace(",", " ").split()]
            for line in Path(path.strip()).read_text().splitlines()
            if line.split("#")[0].strip()
        ]
    except OSError as exc:
        raise SpectrumError(f"--psd {text!r}: {exc.strerror}: {path.strip()}") from None
    except ValueError:
        raise SpectrumError(f"--psd {path.strip()}: every line needs two numbers (frequency Hz, value)") from None
    if not rows or any(len(r) != 2 for r in rows):
        raise SpectrumError(f"--psd {path.strip()}: every line needs two numbers (frequency Hz, value)")
    table = np.array(rows)
    return PSD(name.strip(), table[:, 0], table[:, 1])


def _channel(sys: control.StateSpace, input: str, output: str) -> control.StateSpace:
    """The SISO channel input -> output of ``sys`` (labels with "." or "/")."""
    a, b, c, d = linear.siso_channel(sys, input, output)
    return control.ss(a, b, c, [[d]], sys.dt, inputs=["w"], outputs=["y"])


def _nyquist(sys: control.StateSpace) -> float:
    return math.pi / sys.dt if sys.isdtime(strict=True) else math.inf


def psd_rms(sys: control.StateSpace, psd: PSD, output: str, weight: jitter.Weight) -> float:
    """RMS (output units) of an error index of ``output`` under one PSD (module doc)."""
    channel = _channel(sys, psd.input, output)
    lo, hi = 2 * math.pi * psd.frequency[0], min(2 * math.pi * psd.frequency[-1], _nyquist(sys))
    if hi <= lo:
        return 0.0
    lam = np.linalg.eigvals(channel.A) if channel.nstates else np.zeros(0)
    if sys.isdtime(strict=True) and lam.size:
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = np.log(lam.astype(complex)) / sys.dt
        lam = lam[np.isfinite(lam)]
    table = 2 * math.pi * psd.frequency
    parts = [table[(table >= lo) & (table <= hi)], [lo, hi]]
    if np.any(np.abs(lam) > 0):
        grid = linear.frequency_grid(lam)
        parts.append(grid[(grid > lo) & (grid < hi)])
    omega = np.unique(np.concatenate(parts))
    omega = omega[np.concatenate([[True], np.diff(omega) > 1e-12 * omega[1:]])]  # no near-duplicates
    h = linear.frequency_response(channel, omega)[:, 0, 0]
    try:
        return jitter.rms_from_psd(omega, psd(omega / (2 * math.pi)) * np.abs(h) ** 2, weight, sides="one")
    except ValueError as exc:  # the weight's quadrature would need too many points over this band
        raise SpectrumError(f"PSD of {psd.input!r}: {exc}") from None


def line_rms(sys: control.StateSpace, line: Line, output: str, weight: jitter.Weight) -> float:
    """Exact RMS of an error index of ``output`` under one harmonic line: A |H(jω)| / √2 √W(ω)
    (0 above the Nyquist frequency of a discrete model)."""
    omega = 2 * math.pi * line.frequency
    if omega >= _nyquist(sys):
        return 0.0
    h = linear.frequency_response(_channel(sys, line.input, output), [omega])[0, 0, 0]
    return jitter.rms_of_sinusoids([line.amplitude * abs(h)], [omega], weight)


@dataclass(frozen=True)
class EnvironmentJitter:
    """The RMS of one error index of one output under an environment, and each term's share
    (``contributions``: (kind "psd" | "line", input, frequency Hz or None, RMS)); RMS in output units."""

    output: str
    weight: jitter.Weight
    rms: float
    contributions: tuple[tuple[str, str, float | None, float], ...]

    def format(self) -> str:
        w = self.weight
        head = f"{w.metric} rms of {self.output} ({self.rms:.6g})" + (f", window {w.window:g} s" if w.window else "")
        rows = []
        for kind, inp, f, r in self.contributions:
            at = "" if f is None else f"{f:10.4g} Hz"
            rows.append(f"  {kind:4} {inp:28} {at:>13} {r:12.4g}  {100 * r * r / self.rms**2:5.1f} %")
        return "\n".join([head, *rows]) if self.rms else head


def environment_jitter(
    sys: control.StateSpace, output: str, environment: Environment, weight: jitter.Weight
) -> EnvironmentJitter:
    """RMS of an error index of ``output`` of ``sys`` under ``environment`` (module doc): the root sum
    of squares of each PSD's and each line's RMS. Quantisation noise enters at blocks of the sampled loop,
    which ``sys`` does not have: an environment with it is refused (`SpectrumError`; the sampled loop's
    jitter, `csisynth.analysis.frequency_tuning.sampled_jitter`, takes it)."""
    if environment.quantisation:
        raise SpectrumError(
            "quantisation noise enters at the sampled loop's blocks: use the sampled loop's jitter (sampled_jitter)"
        )
    terms = [("psd", p.input, None, psd_rms(sys, p, output, weight)) for p in environment.psds]
    terms += [("line", ln.input, ln.frequency, line_rms(sys, ln, output, weight)) for ln in environment.lines]
    return EnvironmentJitter(output, weight, math.sqrt(sum(t[3] ** 2 for t in terms)), tuple(terms))
