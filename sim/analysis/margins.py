"""Stability margins of the sampled multirate closed loop, broken at its actuators or its sensors.

The loop. `csisynth.analysis.linear.tick_maps` gives the closed loop tick by tick, state ξ = [x; zd]
before the updates of a tick. An actuator is a held block output ``<block>.output[i]`` (a discrete
state) that drives the plant (a non-zero column of the ZOH input matrix). Breaking the loop there: the
plant sees a = r + d, r the command the block computed, d a perturbation at the block's rate (held over
the block's period, as the command is). Over one hyper-period of L base ticks (h s), an actuator of a
block firing every n ticks has M = L / n samples; stacking them, the lifted map d -> r is a discrete
system H(z) (dt = L h) with the other loops closed. At the break, the input sensitivity is
S = I + H, the complementary sensitivity T = I - S = -H and the loop transfer L = S⁻¹ - I (a = S d).
Evaluated on the unit circle z = exp(jωLh), 0 <= ω <= π/(Lh).

A sensor is a plant output that sampled blocks read (``bus.rate[0]``; `BlockDescriptor.readings` in the
manifest); any label but a held block output names one (`loop_breaks`). Breaking the loop there: the
blocks read y + d, y the plant output as they read it, d a perturbation at their instants (all readers
of a sensor fire at one rate), added through the generated graph ``sensed_update`` (the update with a
perturbation on every reading, and the readings: `SensedMaps`, exact AD, no finite differences). The
lifted map d -> y is H(z) as for an actuator, the output sensitivity S = I + H (y + d = S d), T = -H,
L = S⁻¹ - I; everything below applies to either kind of break, and to any mix of them. For a SISO loop
the loop transfers at the sensor and at the actuator are the same product of plant and controller in
the other order: the same margins. For a MIMO loop they differ (the input and the output loop transfer).

Loop at a time (one actuator, the other loops closed). For M = 1 (the actuator's block is the slowest
of the loop: every single-rate loop) L(z) is the classical scalar loop transfer; for M > 1 the loop is
periodic and the M x M lifted L(z) with the perturbation repeated at every sample (g I_M) is analysed
through its characteristic loci (the eigenvalues of L(e^jθ)), which is exact for a gain g, a phase
e^jφ and a disk perturbation repeated over the hyper-period. A locus ℓ crossing the real axis at ℓ < 0
gives the gain margin g = -1/ℓ (upper: g > 1, lower: 0 < g < 1); crossing |ℓ| = 1 gives the phase
margin 180° + arg ℓ. Crossings are bracketed on a frequency grid and solved (Brent) on the locus; the
band edge ω = π/(Lh), where a real loop's ℓ is real without its imaginary part changing sign, is a
crossing too (for L(z) = a/(z - 1): ℓ = -a/2 there, the gain margin 2/a; python-control's `margin`
misses it).

Disk margin (Seiler, Packard and Gahinet 2020, balanced: skew σ = 0). The largest α such that the loop
stays stable for every complex gain f = (1 + δ/2)/(1 - δ/2), |δ| < α, at the actuator:
α = 1 / max_ω μ(S - I/2). Loop at a time μ is the spectral radius (the perturbation δ I_M is a repeated
scalar: μ = ρ, exact); at all actuators together (independent δ_k per actuator) μ is bounded above by
min_D σ̄(D (S - I/2) D⁻¹), D = diag(d_k I_{M_k}) > 0 (log σ̄ is convex in log d): the margin returned
is a guaranteed lower bound, exact for up to three single-sample actuators. The disk gives the
simultaneous gain range [(1 - α/2)/(1 + α/2), (1 + α/2)/(1 - α/2)] and phase ±2 atan(α/2).

Peaks: max_ω σ̄(S) and σ̄(T) per loop (|S|, |T| for M = 1) and at all actuators together.
Spectral radius: of the lifted closed loop (the monodromy matrix), and of its modes the actuators excite
and the commands see (module `_Response`: the modes on or outside the circle count if any Markov parameter
through them is above round-off): the rigid modes that no loop acts on
(the quaternion norm, the orbit, a free gimbal, a held mode state) sit on the unit circle without
making the loops unstable. Margins of a loop with a visible mode on or outside the unit circle are
reported, but flagged unstable: a margin measures the distance to instability from a stable loop.

Nearly undamped modes in the loops. A closed-loop mode that the actuators excite and the commands see
but that the loops barely damp (damping ratio below 1e-3) puts the loci close to -1 near its frequency:
a small gain or phase change on a loop moves it across the unit circle, and the margins found there are
that mode's, not the crossover's (a sign of the phase margin there only tells on which side of -1 the
locus passes; its magnitude is the phase change that destabilises). `Margins.format` names such modes
(frequency, damping, the states that carry them) and marks the margins at their frequencies. On the UARS
at the nominal point this is the wheel momentum's precession at the orbit rate (rw_roll and rw_yaw
speeds, ζ ≈ 6e-5): with no momentum management the inertial momentum the wheels hold turns in the
Earth-pointing body at the orbit rate, neutrally stable; its tiny damping (time constant ~1e7 s, of
either sign depending on the instant linearised at) comes from freezing the orbit's time-varying
gravity gradient, so the roll and yaw margins at 0.00017 Hz are those of this mode, not of the PD loops.

A frequency band. ``band`` (lower, upper) restricts the margins to the loop's band, as a control engineer
states them: the crossings, the disk margins and the peaks are sought inside it only, and the nearly
undamped modes in the loops outside it are *excluded*: named in ``Margins.excluded_modes`` (and by
`Margins.format`, with |z| and whether they grow), left out of ``loop_spectral_radius`` and ``stable``.
Only nearly undamped oscillations are ever excluded: a real or well-damped mode outside the band still
counts in the spectral radius. It is the user's statement that those modes belong to another loop: on a
real observatory the orbit-rate momentum dynamics above are held by magnetic momentum unloading, a loop
a thousand times slower than the attitude loops and designed apart from them; the model has none.
"""

from __future__ import annotations

import cmath
import math
from dataclasses import dataclass
from functools import cache, lru_cache

import casadi as ca
import numpy as np
from scipy import linalg, optimize

from csisynth.analysis import linear
from csisynth.lazy import lazy_module
from csisynth.modelgen.contract.labels import Label
from csisynth.runtime.plant import Plant, PlantError

control = lazy_module("control")  # python-control: scipy.signal and pyplot, 3 s of imports

_MAX_CONDITION = 1e8  # of the lifted loop's eigenvectors, beyond which the modal sum gives way to solves
_VISIBLE = 1e-9  # Hankel products, relative to their scale, below which modes are outside the loops
_EDGE = 1 - 1e-9  # |z| from which a mode counts as on the unit circle (free motion, held states)
_REAL = 1e-9  # |Im ℓ| / |ℓ| below which a locus at the band edge is on the real axis
_SLOWEST = 1e-7  # |s| dt of the slowest mode that shapes the grid (slower ones are DC: θ = 0 is on it)
_PER_BANDWIDTH = 6  # grid points per half-power bandwidth of each mode; maxima are refined after
_LIGHT = 1e-3  # damping ratio below which an oscillating mode in the loops is nearly undamped (module doc)
_NEAR = 0.05  # relative distance in frequency at which a margin is that of a nearly undamped mode
_SEEN = 1e-2  # peak |term| of a mode in S = I + H on the unit circle from which the loops see it
_trtrs = linalg.lapack.ztrtrs  # complex upper triangular solve, without solve_triangular's checks (2x faster)


@dataclass(frozen=True)
class LoopMargins:
    """Margins of one break (frequencies in rad/s; gain margins as factors, phases in degrees).

    ``gain_margin`` > 1 (inf if no locus crosses the negative real axis between -1 and 0),
    ``lower_gain_margin`` < 1 (0 if none), ``phase_margin`` the one of least magnitude (inf if no
    locus crosses the unit circle), ``disk_margin`` the balanced α (module doc)."""

    loop: str
    samples: int  # M: samples of this break per hyper-period
    gain_margin: float
    gain_margin_frequency: float
    lower_gain_margin: float
    lower_gain_margin_frequency: float
    phase_margin: float
    phase_margin_frequency: float
    disk_margin: float
    disk_margin_frequency: float
    peak_sensitivity: float
    peak_sensitivity_frequency: float
    peak_complementary: float
    peak_complementary_frequency: float

    @property
    def disk_gain_margin_db(self) -> float:
        """The disk's gain range as ± dB: 20 log10((1 + α/2)/(1 - α/2)) (inf for α >= 2)."""
        return disk_gain_db(self.disk_margin)

    @property
    def disk_phase_margin_deg(self) -> float:
        """The disk's phase range, ± degrees: 2 atan(α/2)."""
        return disk_phase_deg(self.disk_margin)


def disk_gain_db(alpha: float) -> float:
    """± dB of the balanced disk of size α: 20 log10((1 + α/2)/(1 - α/2)), inf for α >= 2."""
    return math.inf if alpha >= 2 else 20 * math.log10((1 + alpha / 2) / (1 - alpha / 2))


def disk_phase_deg(alpha: float) -> float:
    """± degrees of the balanced disk of size α: 2 atan(α/2)."""
    return math.degrees(2 * math.atan(alpha / 2))


@dataclass(frozen=True)
class LoopMode:
    """A closed-loop mode in the loops: s = ln(z) / dt with ``frequency`` |Im s| (rad/s), ``rate`` Re s
    (1/s), ``damping`` ratio -Re s / |s|; ``states`` the states of the largest components of its
    eigenvector (plant states, then block states)."""

    frequency: float
    rate: float
    damping: float
    states: tuple[str, ...]
    eigenvalue: complex = 0j  # z = exp(s dt) of the lifted loop (Im z > 0)

    @property
    def time_constant(self) -> float:
        """s: -1 / Re s (inf on or outside the unit circle)."""
        return -1.0 / self.rate if self.rate < 0 else math.inf

    def describe(self) -> str:
        """Frequency (Hz), damping, |z| and its time constant (decaying) or e-folding time (growing)."""
        life = (
            f"decays with time constant {-1.0 / self.rate:.3g} s"
            if self.rate < 0
            else f"grows with e-folding time {1.0 / self.rate:.3g} s"
            if self.rate > 0
            else "neither grows nor decays"
        )
        return (
            f"{self.frequency / (2 * math.pi):.4g} Hz: damping ratio {self.damping:.2g}, "
            f"|z| = {abs(self.eigenvalue):.10f}, {life}, carried by {', '.join(self.states)}"
        )

    def near(self, omega: float) -> bool:
        """Whether ``omega`` (rad/s) is within `_NEAR` of this mode's frequency."""
        return math.isfinite(omega) and abs(omega - self.frequency) <= _NEAR * self.frequency


@dataclass(frozen=True)
class Margins:
    """Margins of every break and of all breaks together, with what the plots draw.

    ``omega`` (rad/s) is the grid; ``loci[name]`` (n_omega, M) the characteristic loci of L per loop;
    ``sigma_s[name]``, ``sigma_t[name]`` (n_omega,) σ̄ of S and T per loop and (name "all") at all
    breaks together; ``light_modes`` the nearly undamped modes in the loops (module doc), least
    damped first, inside ``band``; ``excluded_modes`` those outside it (module doc: "A frequency band")."""

    loops: tuple[LoopMargins, ...]
    dt: float  # s: the hyper-period L h
    multi_loop_disk_margin: float
    multi_loop_disk_margin_frequency: float
    peak_sensitivity: float
    peak_complementary: float
    spectral_radius: float
    loop_spectral_radius: float
    omega: np.ndarray
    loci: dict
    sigma_s: dict
    sigma_t: dict
    light_modes: tuple[LoopMode, ...] = ()
    band: tuple[float, float] | None = None  # rad/s: the margins' band (None: 0 to the Nyquist frequency)
    excluded_modes: tuple[LoopMode, ...] = ()

    def light_mode_at(self, omega: float) -> LoopMode | None:
        """The nearly undamped mode in the loops whose frequency ``omega`` (rad/s) is at, if any."""
        return next((m for m in self.light_modes if m.near(omega)), None)

    @property
    def stable(self) -> bool:
        """Every mode the loops see strictly inside the unit circle (but the ``excluded_modes``)."""
        return self.loop_spectral_radius < 1.0

    def loop(self, name: str) -> LoopMargins:
        for m in self.loops:
            if m.loop == name:
                return m
        raise PlantError(f"no loop {name!r} (loops: {', '.join(m.loop for m in self.loops)})")

    def format(self) -> str:
        """A table: one row per loop, frequencies in Hz."""

        def hz(w: float) -> str:
            return f"{w / (2 * math.pi):9.4g}" if math.isfinite(w) else f"{'-':>9}"

        def db(g: float) -> str:
            return f"{20 * math.log10(g):8.2f}" if 0 < g < math.inf else f"{'inf' if g else '-inf':>8}"

        head = (
            f"{'loop':24} {'GM [dB]':>8}  {'at [Hz]':>9} {'GM- [dB]':>8}  {'at [Hz]':>9} {'PM [deg]':>8}  "
            f"{'at [Hz]':>9} {'disk α':>7}  {'±dB':>6} {'±deg':>6} {'|S|max':>7} {'|T|max':>7}"
        )

        def mark(w: float) -> str:
            return "* " if self.light_mode_at(w) else "  "

        rows = [
            f"{m.loop:24} {db(m.gain_margin)}{mark(m.gain_margin_frequency)}{hz(m.gain_margin_frequency)} "
            f"{db(m.lower_gain_margin)}{mark(m.lower_gain_margin_frequency)}{hz(m.lower_gain_margin_frequency)} "
            f"{m.phase_margin:8.2f}{mark(m.phase_margin_frequency)}{hz(m.phase_margin_frequency)} "
            f"{m.disk_margin:7.3f}{mark(m.disk_margin_frequency)}{m.disk_gain_margin_db:6.2f} "
            f"{m.disk_phase_margin_deg:6.1f} {m.peak_sensitivity:7.3f} {m.peak_complementary:7.3f}"
            for m in self.loops
        ]
        alpha = self.multi_loop_disk_margin
        kinds = {"actuator" if _is_actuator(m.loop) else "sensor" for m in self.loops}
        together = f"all {len(self.loops)} {kinds.pop() + 's' if len(kinds) == 1 else 'breaks'} together"
        if self.band is not None:
            lo, hi = (w / (2 * math.pi) for w in self.band)
            head = f"margins over the band {lo:.4g} to {hi:.4g} Hz\n{head}"
        tail = [
            f"{together}: disk α >= {alpha:.4g} (±{disk_gain_db(alpha):.2f} dB, "
            f"±{disk_phase_deg(alpha):.1f} deg) at {hz(self.multi_loop_disk_margin_frequency).strip()} Hz"
            f"{mark(self.multi_loop_disk_margin_frequency).strip()}; "
            f"σ̄(S) max {self.peak_sensitivity:.4g}, σ̄(T) max {self.peak_complementary:.4g}",
            f"closed-loop spectral radius {self.spectral_radius:.8f} (all modes), "
            f"{self.loop_spectral_radius:.8f} (modes in the loops"
            + (", but the excluded" if self.excluded_modes else "")
            + "): "
            + ("stable" if self.stable else "UNSTABLE: the margins are not distances to instability"),
        ]
        tail += [
            f"EXCLUDED (nearly undamped, outside the band; in no margin or spectral radius above): mode in the "
            f"loops at {k.describe()}"
            for k in self.excluded_modes
        ]
        for k in self.light_modes:
            marked = any(
                k.near(w)
                for m in self.loops
                for w in (
                    m.gain_margin_frequency,
                    m.lower_gain_margin_frequency,
                    m.phase_margin_frequency,
                    m.disk_margin_frequency,
                )
            )
            tail.append(
                f"{'* ' if marked else ''}nearly undamped mode in the loops at {k.describe()}"
                + (
                    "; the margins marked * are at its frequency: they measure how far a gain or phase change "
                    "moves this mode across the unit circle, not the loop's crossover (a phase margin's sign "
                    "there tells only on which side of -1 the locus passes)"
                    if marked
                    else ""
                )
            )
        return "\n".join([head, *rows, *tail])


# --------------------------------------------------------------------------- frequency response


@dataclass(frozen=True)
class _Part:
    """C (zI - T)⁻¹ B of one diagonal block of the split: modal sums, or triangular solves on its
    complex Schur form when its eigenvectors are ill-conditioned (a defective block)."""

    T: np.ndarray
    B: np.ndarray
    C: np.ndarray
    lam: np.ndarray
    cv: np.ndarray | None  # C V
    vb: np.ndarray | None  # V⁻¹ B
    residues: np.ndarray | None  # (n, m, m): the residue (C v_k)(w_k B) of each mode
    # without eigenvectors: (R, C Q, Qᴴ B) of the complex Schur form T = Q R Qᴴ, R upper triangular
    schur: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    @classmethod
    def of(cls, T, B, C, eig=None) -> _Part:
        """``eig``: (λ, V, cond V) of ``T`` if known (`_eigen`)."""
        lam, V, condition = _eigen(T) if eig is None else eig
        if T.shape[0] and condition < _MAX_CONDITION:
            cv, vb = C @ V, np.linalg.solve(V, B)
            return cls(T, B, C, lam, cv, vb, cv.T[:, :, None] * vb[:, None, :])
        R, Q = linalg.schur(T, output="complex")
        return cls(T, B, C, lam, None, None, None, (R, C @ Q, Q.conj().T @ B))

    def channels(self, sl: slice) -> _Part:
        if self.cv is None:
            R, CQ, QB = self.schur
            return _Part(self.T, self.B[:, sl], self.C[sl], self.lam, None, None, None, (R, CQ[sl], QB[:, sl]))
        return _Part(self.T, self.B[:, sl], self.C[sl], self.lam, self.cv[sl], self.vb[:, sl], self.residues[:, sl, sl])

    def blocks(self, z: np.ndarray, slices) -> list[np.ndarray]:
        """The diagonal blocks (channels ``sl`` to channels ``sl``, one per slice) of C (zI - T)⁻¹ B at each
        z: what the loop-at-a-time margins need, without the cross terms between loops."""
        p, m = self.C.shape[0], self.B.shape[1]
        shapes = [(len(range(p)[sl]), len(range(m)[sl])) for sl in slices]
        if self.T.shape[0] == 0:
            return [np.zeros((z.size, *shape), complex) for shape in shapes]
        if self.residues is not None:  # Σ_k residue_k / (z - λ_k): one matrix product over the grid
            n = self.lam.size
            gathered = np.concatenate([self.residues[:, sl, sl].reshape(n, -1) for sl in slices], axis=1)
            H = (1.0 / (z[:, None] - self.lam)) @ gathered
            ends = np.cumsum([0, *(a * b for a, b in shapes)])
            return [H[:, ends[k] : ends[k + 1]].reshape(z.size, *shape) for k, shape in enumerate(shapes)]
        # a defective block: (zI - R) is triangular, so X = (zI - R)⁻¹ Qᴴ B is a back substitution, O(n² m) a
        # point against an LU's O(n³); over a grid row by row for every z at once (UARS's 29-state block at
        # 7261 points: 29 ms, against 122 ms for a triangular solve at each point)
        R, CQ, QB = self.schur
        n = R.shape[0]
        if z.size < n:  # a few points: LAPACK's solve at each (`at`)
            H = np.stack([self.at(zk) for zk in z])
            return [H[:, sl, sl] for sl in slices]
        # the grid: row i of (zI - R) X = Qᴴ B, (z - R_ii) X_i = (Qᴴ B)_i + Σ_{j>i} R_ij X_j, every z at once
        X = np.empty((n, z.size, m), complex)
        flat = X.reshape(n, z.size * m)
        for i in range(n - 1, -1, -1):
            X[i] = (QB[i] + (R[i, i + 1 :] @ flat[i + 1 :]).reshape(z.size, m)) / (z - R[i, i])[:, None]
        return [np.einsum("pi,izm->zpm", CQ[sl], X[:, :, sl]) for sl in slices]

    def at(self, z: complex) -> np.ndarray:
        """(p, m): C (zI - T)⁻¹ B at one z, what a root or maximum search asks for (`blocks` at one point
        costs 5 times more); NaN on a pole of a defective block."""
        p, m, n = self.C.shape[0], self.B.shape[1], self.T.shape[0]
        if n == 0:
            return np.zeros((p, m), complex)
        if self.residues is not None:
            return ((1.0 / (z - self.lam)) @ self.residues.reshape(n, p * m)).reshape(p, m)
        R, CQ, QB = self.schur
        x, info = _trtrs(z * np.eye(n) - R, QB)  # LAPACK's triangular solve, 6 us for 29 states
        return CQ @ x if info == 0 else np.full((p, m), complex(math.nan, math.nan))  # info > 0: z = R_ii

    def visible(self, scale: float) -> bool:
        """Whether the inputs reach the outputs through this block: some Markov parameter C T^i B
        (i < n) above _VISIBLE of ``scale`` ‖T^i‖ (``scale``: ‖C‖ ‖B‖ of the whole system; a transfer
        that is zero leaves round-off only)."""
        k, power = self.B, np.eye(self.T.shape[0])
        for _ in range(self.T.shape[0]):
            if np.linalg.norm(self.C @ k) > _VISIBLE * scale * max(1.0, np.linalg.norm(power, 2)):
                return True
            k, power = self.T @ k, self.T @ power
        return False


@dataclass(frozen=True)
class _Response:
    """H(z) = C (zI - A)⁻¹ B + D of a discrete system, split by an ordered real Schur form of the
    balanced A into the strictly stable modes (|z| < 1 - 1e-9) and the rest (on or outside the circle,
    possibly defective: free rigid-body motion, held states), decoupled by a Sylvester equation as
    `linear.SchurSplit`; a part of the rest that the inputs do not reach at the outputs is left out.
    The sensitivity is S = I + H, or S = (I + L)⁻¹ if ``loop`` ((A, B, C, D) is then the loop L)."""

    D: np.ndarray
    dt: float
    loop: bool
    stable: _Part
    rest: _Part  # empty when invisible
    lam: np.ndarray  # every eigenvalue of A
    rest_visible: bool

    @classmethod
    def of(cls, A, B, C, D, dt: float, loop: bool) -> _Response:
        modes = _stable_modes(_ByValue(A))
        B, C = B / modes.d[:, None], C * modes.d
        stable, rest = _parts(modes.T, modes.U, modes.X, B, C, modes.eig)
        visible = rest.visible(np.linalg.norm(C) * np.linalg.norm(B))
        lam = np.concatenate([stable.lam, rest.lam])  # every eigenvalue of A
        if not visible:
            rest = _Part.of(np.zeros((0, 0)), np.zeros((0, B.shape[1])), np.zeros((C.shape[0], 0)))
        return cls(D, dt, loop, stable, rest, lam, visible)

    def channels(self, sl: slice) -> _Response:
        """The same system restricted to the inputs and outputs ``sl`` (no new decomposition)."""
        return _Response(
            self.D[sl, sl],
            self.dt,
            self.loop,
            self.stable.channels(sl),
            self.rest.channels(sl),
            self.lam,
            self.rest_visible,
        )

    def __call__(self, theta) -> np.ndarray:
        """(n_theta, m, m) sensitivity at z = exp(jθ)."""
        return self.blocks(theta, [slice(None)])[0]

    def at(self, theta: float) -> np.ndarray:
        """(m, m) sensitivity at z = exp(jθ), one θ (`_Part.at`)."""
        z = cmath.exp(1j * theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            H = self.stable.at(z) + self.D
            if self.rest.T.shape[0]:
                H += self.rest.at(z)
        eye = np.eye(H.shape[0])
        if self.loop:
            return np.linalg.inv(eye + H) if np.all(np.isfinite(H)) else np.zeros_like(H)  # a pole of L: S = 0
        return eye + H

    def blocks(self, theta, slices) -> list[np.ndarray]:
        """The diagonal blocks of the sensitivity at z = exp(jθ), (n_theta, m_k, m_k) for the channels of
        each slice: each the sensitivity of `channels` (slice), from one evaluation of the modes."""
        z = np.exp(1j * np.atleast_1d(np.asarray(theta, float)))
        out = []
        with np.errstate(divide="ignore", invalid="ignore"):
            parts = [self.stable.blocks(z, slices)]
            if self.rest.T.shape[0]:
                parts.append(self.rest.blocks(z, slices))
            for k, sl in enumerate(slices):
                H = sum(part[k] for part in parts) + self.D[sl, sl]
                eye = np.eye(H.shape[1])
                if self.loop:
                    S = np.linalg.inv(eye + np.where(np.isfinite(H), H, 0.0))
                    S[~np.all(np.isfinite(H), axis=(1, 2))] = 0.0  # a pole of L on the circle: S = 0 there
                    out.append(S)
                else:
                    out.append(eye + H)
        return out

    def visible_radius(self, excluded=()) -> float:
        """Spectral radius of the modes in the loops: the strictly stable ones, and the others if the
        inputs reach the outputs through them; but the ``excluded`` eigenvalues (and their conjugates;
        if the rest holds some, whether the inputs reach the outputs through its other modes decides)."""
        excluded = np.asarray(list(excluded), complex)

        def kept(z) -> bool:
            return not np.any(np.abs(excluded - z) <= 1e-9 * max(1.0, abs(z))) and not np.any(
                np.abs(np.conj(excluded) - z) <= 1e-9 * max(1.0, abs(z))
            )

        lam = [z for z in self.stable.lam if kept(z)]
        if self.rest_visible:
            if all(kept(z) for z in self.rest.lam):
                lam += list(self.rest.lam)
            else:
                other, _ = _split(self.rest.T, self.rest.B, self.rest.C, kept)
                if other.T.shape[0] and other.visible(np.linalg.norm(self.rest.C) * np.linalg.norm(self.rest.B)):
                    lam += list(other.lam)
        return float(np.max(np.abs(np.asarray(lam)), initial=0.0))


def _split(A: np.ndarray, B: np.ndarray, C: np.ndarray, first) -> tuple[_Part, _Part]:
    """C (zI - A)⁻¹ B as the sum of two decoupled parts: the eigenvalues z with ``first(z)`` and the
    others, by an ordered real Schur form and a Sylvester equation (`linear.SchurSplit`)."""
    T, U, X = _ordered_schur(A, first)
    return _parts(T, U, X, B, C)


def _ordered_schur(A: np.ndarray, first) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(T, U, X): A = U T Uᵀ, real Schur form with the eigenvalues z with ``first(z)`` first (ns of them),
    X (ns, n - ns) solving T11 X - X T22 = T12, which decouples the two diagonal blocks."""
    T, U, ns = linalg.schur(A, output="real", sort=lambda re, im: bool(first(complex(re, im))))
    X = (
        linalg.solve_sylvester(T[:ns, :ns], -T[ns:, ns:], T[:ns, ns:])
        if 0 < ns < T.shape[0]
        else np.zeros((ns, T.shape[0] - ns))
    )
    return T, U, X


def _eigen(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(λ, V, cond V) of ``T`` (cond inf for an empty T)."""
    lam, V = np.linalg.eig(T)
    return lam, V, float(np.linalg.cond(V)) if T.shape[0] else math.inf


def _parts(T, U, X, B, C, eig=(None, None)) -> tuple[_Part, _Part]:
    """The two decoupled parts of C (zI - U T Uᵀ)⁻¹ B (`_ordered_schur`); ``eig``: (λ, V, cond V) of each
    diagonal block if known."""
    ns = X.shape[0]
    bt, ct = U.T @ B, C @ U  # Q = U [[I, -X], [0, I]]: Q⁻¹ B, C Q
    return _Part.of(T[:ns, :ns], bt[:ns] + X @ bt[ns:], ct[:, :ns], eig[0]), _Part.of(
        T[ns:, ns:], bt[ns:], ct[:, ns:] - ct[:, :ns] @ X, eig[1]
    )


class _ByValue:
    """An array as a cache key, hashed and compared by its values."""

    def __init__(self, a: np.ndarray) -> None:
        self.a = a
        self._hash = hash((a.shape, (a + 0.0).tobytes()))  # + 0.0: -0.0 and 0.0 hash alike (they are equal)

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other) -> bool:
        return isinstance(other, _ByValue) and self.a.shape == other.a.shape and np.array_equal(self.a, other.a)


@dataclass(frozen=True)
class _StableModes:
    """A balanced (D⁻¹ A D, D = diag(d)) and split by `_ordered_schur` into its strictly stable modes and
    the rest, with (λ, V, cond V) of both diagonal blocks (`_eigen`): what `_Response.of` needs of A whatever
    B and C."""

    d: np.ndarray
    T: np.ndarray
    U: np.ndarray
    X: np.ndarray
    eig: tuple[tuple[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray, float]]


@lru_cache(maxsize=2)
def _stable_modes(A: _ByValue) -> _StableModes:
    """`_StableModes` of the lifted closed loop ``A``, kept for the last two: the breaks at the actuators and
    at the sensors of one loop have the same A (the monodromy matrix), and `margins` at both decomposes it
    once."""
    _, (d, _) = linalg.matrix_balance(A.a, permute=False, separate=True)
    T, U, X = _ordered_schur(A.a * (1 / d)[:, None] * d, lambda z: abs(z) < _EDGE)
    ns = X.shape[0]
    return _StableModes(d, T, U, X, (_eigen(T[:ns, :ns]), _eigen(T[ns:, ns:])))


def _light_modes(
    sens: _Response, A: np.ndarray, names: list[str], every: bool = False
) -> tuple[tuple[LoopMode, ...], tuple[LoopMode, ...]]:
    """The nearly undamped modes in the loops (damping ratio < `_LIGHT`, module doc), least damped first:
    of the strictly stable part those whose term in S peaks on the unit circle above `_SEEN` (residue
    ‖C v‖ ‖w B‖ over 1 - |z|; all of them if the eigenvectors are ill-conditioned), and the pairs of the
    rest the inputs reach the outputs through; each named by the largest components of its eigenvector of
    ``A`` (states ``names``). Returns them and, if ``every``, the same with every strictly stable mode
    (whatever its term: every mode the spectral radius counts), else ()."""
    part = sens.stable
    lam = part.lam
    seen = np.ones(lam.size, bool)
    if part.cv is not None:
        residue = np.linalg.norm(part.cv, axis=0) * np.linalg.norm(part.vb, axis=1)
        seen = residue > _SEEN * (1 - np.abs(lam))
    if not every:
        lam, seen = lam[seen], seen[seen]
    if sens.rest_visible:
        rest = sens.rest
        scale = np.linalg.norm(rest.C) * np.linalg.norm(rest.B)

        def reached(z: complex) -> bool:
            """Whether the inputs reach the outputs through the pair z, z̄ of the rest (split off)."""
            pair, _ = _split(rest.T, rest.B, rest.C, lambda w: min(abs(w - z), abs(w - np.conj(z))) <= 1e-12)
            return bool(pair.T.shape[0]) and pair.visible(scale)

        pairs = [z for z in rest.lam if z.imag > 0 and reached(z)]
        lam, seen = np.concatenate([lam, pairs]), np.concatenate([seen, np.ones(len(pairs), bool)])
    modes, flags = [], []
    for z, flag in zip(lam, seen):
        if z.imag <= 0:  # oscillations, once a pair; a real z is a decay or, at z = 1, free motion
            continue
        s = np.log(complex(z)) / sens.dt
        damping = -s.real / abs(s) if abs(s) > 0 else 0.0
        if damping >= _LIGHT:
            continue
        # inverse iteration next to the eigenvalue (exactly at it the LU may be singular): its eigenvector
        v = np.ones(A.shape[0], complex)
        lu = linalg.lu_factor(A - (z + 1e-12 * max(1.0, abs(z))) * np.eye(A.shape[0]))
        for _ in range(2):
            v = linalg.lu_solve(lu, v / np.linalg.norm(v))
        top = np.argsort(-np.abs(v))[:3]
        states = tuple(names[i] for i in top if abs(v[i]) > 0.1 * abs(v[top[0]]))
        modes.append(LoopMode(abs(s.imag), s.real, damping, states, complex(z)))
        flags.append(bool(flag))
    order = sorted(range(len(modes)), key=lambda i: modes[i].damping)
    return tuple(modes[i] for i in order if flags[i]), tuple(modes[i] for i in order) if every else ()


def _grid(sens: _Response) -> np.ndarray:
    """θ = ω dt on [0, π]: `linear.frequency_grid` of the modes s = ln(z)/dt, with the band edge π and
    θ = 0 unless the response has a pole there (an integrator in the loop: z = 1)."""
    lam, dt = sens.lam, sens.dt
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.log(lam.astype(complex)) / dt
    s = s[np.isfinite(s) & (np.abs(s) * dt > _SLOWEST)]
    if s.size == 0:
        s = np.array([1j * math.pi / dt])
    theta = linear.frequency_grid(s, per_bandwidth=_PER_BANDWIDTH, above=10.0) * dt
    theta = theta[(theta > 0) & (theta < math.pi)]
    if theta.size < 200:  # a smooth loop with far-off modes: keep a floor of resolution across the band
        theta = np.union1d(theta, np.geomspace(1e-4, math.pi, 200, endpoint=False))
    theta = np.append(theta, math.pi)
    try:  # a pole of a defective part at z = 1 gives NaN there
        at_dc = bool(np.all(np.isfinite(sens.at(0.0))))
    except np.linalg.LinAlgError:  # a loop transfer with I + L(1) singular: a pole of S at z = 1
        at_dc = False
    return np.insert(theta, 0, 0.0) if at_dc else theta


# --------------------------------------------------------------------------- loci and their crossings


def _eigvals(S: np.ndarray) -> np.ndarray:
    """(..., m) eigenvalues of each matrix of a stack (..., m, m); of a 1 x 1 its entry (LAPACK's call
    costs 5 us a matrix)."""
    return S[..., 0] if S.shape[-2:] == (1, 1) else np.linalg.eigvals(S)


def _eig_loci(S: np.ndarray) -> np.ndarray:
    """(n_theta, m) eigenvalues of each S(θ), ordered along θ by nearest continuation."""
    ev = _eigvals(S)
    for i in range(1, ev.shape[0]):
        if ev.shape[1] > 1:
            cost = np.abs(ev[i][None, :] - ev[i - 1][:, None])
            _, cols = optimize.linear_sum_assignment(cost)
            ev[i] = ev[i][cols]
    return ev


def _loop_eigs(s: np.ndarray) -> np.ndarray:
    """ℓ = 1/s - 1 for the eigenvalues s of S (inf where S is singular: a pole of L on the circle)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(s == 0, np.inf, 1.0 / s - 1.0)


def _tracked(sens: _Response, theta: float, near: complex) -> complex:
    """The eigenvalue ℓ of L(e^jθ) closest to ``near``."""
    ell = _loop_eigs(_eigvals(sens.at(theta)))
    return complex(ell[np.argmin(np.abs(ell - near))])


def _on_locus(sens: _Response, theta: np.ndarray, ell: np.ndarray, i: int, t: float) -> complex:
    """The locus ``ell`` (sampled on ``theta``) at θ = t inside [θ_i, θ_i+1], tracked from the chord."""
    frac = (t - theta[i]) / (theta[i + 1] - theta[i])
    return _tracked(sens, t, ell[i] + frac * (ell[i + 1] - ell[i]))


def _crossings(sens: _Response, theta: np.ndarray, loci: np.ndarray, f) -> list[tuple[float, complex]]:
    """(θ, ℓ) where f(ℓ) (real) changes sign along a locus, solved by Brent on the tracked locus."""
    out = []
    for ell in loci.T:
        ok = np.isfinite(ell)
        val = np.where(ok, f(np.where(ok, ell, 0)), np.nan)
        for i in np.flatnonzero((val[:-1] * val[1:] < 0) & ok[:-1] & ok[1:]):
            try:
                t = optimize.brentq(
                    lambda t, i=i, ell=ell: float(f(_on_locus(sens, theta, ell, i, t))),
                    theta[i],
                    theta[i + 1],
                    xtol=1e-14 * max(1.0, theta[i]),
                    rtol=1e-13,
                )
            except ValueError:  # the tracked branch jumped inside the bracket: keep the bracket's nearer end
                t = theta[i] if abs(val[i]) < abs(val[i + 1]) else theta[i + 1]
            out.append((t, _on_locus(sens, theta, ell, i, t)))
    return out


def _refined_max(f, theta: np.ndarray, values: np.ndarray) -> tuple[float, float]:
    """(max, θ at max) of a smooth f(θ) sampled as ``values``: the grid maximum, refined between its
    neighbours (bounded Brent)."""
    i = int(np.nanargmax(values))
    best, at = float(values[i]), float(theta[i])
    lo, hi = theta[max(i - 1, 0)], theta[min(i + 1, theta.size - 1)]
    if hi > lo:
        r = optimize.minimize_scalar(lambda t: -f(t), bounds=(lo, hi), method="bounded", options={"xatol": 1e-12})
        if r.success and -r.fun > best:
            best, at = float(-r.fun), float(r.x)
    return best, at


def _sigma_max(S: np.ndarray) -> np.ndarray:
    """σ̄ of each matrix of a stack: |S| of 1 x 1 ones; else the square root of the largest eigenvalue of
    SᴴS (Hermitian: half the time of an SVD each; its absolute error eps σ̄² is a relative eps in σ̄²)."""
    if S.shape[-2:] == (1, 1):
        return np.abs(S[..., 0, 0])
    gram = np.conj(np.swapaxes(S, -1, -2)) @ S
    return np.sqrt(np.maximum(np.linalg.eigvalsh(gram)[..., -1], 0.0))


def _analyse(
    name: str, sens: _Response, theta: np.ndarray, S: np.ndarray | None = None
) -> tuple[LoopMargins, np.ndarray]:
    """Margins of one break from its sensitivity on the grid θ (module doc; ``S`` = sens(θ) if known);
    also its loci of L."""
    S = sens(theta) if S is None else S
    m = S.shape[1]
    loci = _loop_eigs(_eig_loci(S))
    w = 1.0 / sens.dt  # ω = θ / dt
    gains, phases = [], []
    for t, ell in _crossings(sens, theta, loci, np.imag):
        if ell.real < 0:
            gains.append((-1.0 / ell.real, t))
    for k in (0, theta.size - 1):  # the ends of the band, where a real loop's loci are real
        for ell in loci[k]:
            if np.isfinite(ell) and ell.real < 0 and abs(ell.imag) <= _REAL * abs(ell):
                gains.append((-1.0 / ell.real, theta[k]))
    for t, ell in _crossings(sens, theta, loci, lambda v: np.abs(v) - 1.0):
        phases.append((math.degrees(np.angle(-ell)), t))
    upper = min(((g, t) for g, t in gains if g > 1), default=(math.inf, math.nan))
    lower = max(((g, t) for g, t in gains if 0 < g < 1), default=(0.0, math.nan))
    pm = min(phases, key=lambda p: abs(p[0]), default=(math.inf, math.nan))
    eye = np.eye(m)

    def rho_disk(t):
        return float(np.max(np.abs(_eigvals(sens.at(t) - eye / 2))))

    def sig(t, comp=False):
        s = sens.at(t)
        if m == 1:
            return float(abs(1.0 - s[0, 0]) if comp else abs(s[0, 0]))
        return float(np.linalg.norm(eye - s if comp else s, 2))

    mu, t_mu = _refined_max(rho_disk, theta, np.max(np.abs(_eigvals(S - eye / 2)), axis=1))
    ps, t_s = _refined_max(sig, theta, _sigma_max(S))
    pt, t_t = _refined_max(lambda t: sig(t, True), theta, _sigma_max(eye - S))
    margins = LoopMargins(
        name,
        m,
        upper[0],
        upper[1] * w,
        lower[0],
        lower[1] * w,
        pm[0],
        pm[1] * w,
        1.0 / mu if mu > 0 else math.inf,
        t_mu * w,
        ps,
        t_s * w,
        pt,
        t_t * w,
    )
    return margins, loci


# --------------------------------------------------------------------------- structured singular value


def mu_upper_bound(M: np.ndarray, blocks, start=None) -> tuple[float, np.ndarray]:
    """Upper bound on the structured singular value of ``M`` (square, complex) for a block-diagonal
    perturbation diag(δ_k I_{n_k}), δ_k complex scalars, n_k = ``blocks``: min over D = diag(d_k I_{n_k})
    of σ̄(D M D⁻¹) (log σ̄ convex in log d; exact for single scalars, up to three blocks), by BFGS on
    log d from ``start`` (d_1 = 1). Any D bounds μ: stopping at gtol 1e-7 errs on the safe side.
    Returns the bound and log d."""
    blocks = list(blocks)
    if sum(blocks) != M.shape[0]:
        raise ValueError(f"blocks {blocks} do not add up to the size {M.shape[0]}")
    if len(blocks) == 1:
        return float(np.max(np.abs(np.linalg.eigvals(M)))), np.zeros(0)
    owner = np.repeat(np.arange(len(blocks)), blocks)

    def f(x):
        """log σ̄(D M D⁻¹) and its gradient: with σ̄ u = A v, ∂ log σ̄ / ∂ log d_k = Σ_block k |u|² - |v|²."""
        d = np.exp(np.concatenate([[0.0], x]))[owner]
        U, sv, Vh = np.linalg.svd(M * d[:, None] / d[None, :])
        g = np.bincount(owner, np.abs(U[:, 0]) ** 2 - np.abs(Vh[0]) ** 2, len(blocks))
        return math.log(max(sv[0], 1e-300)), g[1:]

    x0 = np.zeros(len(blocks) - 1) if start is None else start
    r = optimize.minimize(f, x0, jac=True, method="BFGS", options={"gtol": 1e-7, "maxiter": 200})
    return float(math.exp(r.fun)), r.x


def _multi_loop_disk(sens: _Response, theta: np.ndarray, S: np.ndarray, blocks) -> tuple[float, float]:
    """(α, ω) at all breaks together: 1 / max_θ μ_ub(S - I/2), branch and bound over the grid: any D
    bounds μ at every frequency, so σ̄(D S D⁻¹) with the D of the worst point so far (recomputed only
    when that point changes) prunes the others;
    refined around the worst grid point."""
    eye = np.eye(S.shape[1])
    owner = np.repeat(np.arange(len(blocks)), blocks)
    best, at, x = 0.0, 0, np.zeros(len(blocks) - 1)
    todo = np.ones(theta.size, bool)
    scaled = None  # σ̄(D (S - I/2) D⁻¹) on the grid with the D of the worst point so far
    while todo.any():
        if scaled is None:
            d = np.exp(np.concatenate([[0.0], x]))[owner]
            scaled = _sigma_max((S - eye / 2) * d[:, None] / d[None, :])
        bound = np.where(todo, scaled, -np.inf)
        i = int(np.argmax(bound))
        if bound[i] <= best:
            break
        todo[i] = False
        mu, xi = mu_upper_bound(S[i] - eye / 2, blocks, x)
        if mu > best:
            best, at, x, scaled = mu, i, xi, None
    lo, hi = theta[max(at - 1, 0)], theta[min(at + 1, theta.size - 1)]
    t_best = theta[at]
    if hi > lo:
        r = optimize.minimize_scalar(
            lambda t: -mu_upper_bound(sens.at(t) - eye / 2, blocks, x)[0], bounds=(lo, hi), method="bounded"
        )
        if r.success and -r.fun > best:
            best, t_best = -r.fun, r.x
    return (1.0 / best if best > 0 else math.inf), float(t_best) / sens.dt


# --------------------------------------------------------------------------- public API


def loop_margins(loop: control.StateSpace, name: str = "loop") -> LoopMargins:
    """Margins of a discrete loop transfer L(z) (negative feedback, square; python-control
    StateSpace with dt > 0), its loci analysed as in the module doc (for MIMO L: the perturbation
    repeated at every channel)."""
    if not loop.isdtime(strict=True):
        raise PlantError("loop_margins needs a discrete loop transfer (dt > 0)")
    if loop.ninputs != loop.noutputs:
        raise PlantError(f"a loop transfer is square: {loop.noutputs} outputs, {loop.ninputs} inputs")
    sens = _Response.of(loop.A, loop.B, loop.C, loop.D, loop.dt, loop=True)
    return _analyse(name, sens, _grid(sens))[0]


@dataclass(frozen=True)
class Break:
    """A break of the loop. An actuator: the scalar held block output ``label`` (discrete-state index
    ``index``) of a block firing every ``ticks`` base ticks. A sensor: the scalar plant output ``label``,
    read by sampled blocks firing every ``ticks`` base ticks, ``readings`` the indices of its readings in
    the readings of ``sensed_update`` (`BlockDescriptor.readings`), ``index`` the one whose value the
    break returns (the first reader's, in manifest block order)."""

    label: str
    index: int
    ticks: int
    readings: tuple[int, ...] = ()

    @property
    def sensor(self) -> bool:
        """Whether the break is at a sensor output (else at an actuator)."""
        return bool(self.readings)


def actuators(plant: Plant, maps: linear.TickMaps) -> list[Break]:
    """The default breaks: every scalar ``<block>.output`` that drives the plant (non-zero column of
    the ZOH input matrix) and reads it (its update depends on the plant's state at a firing tick)."""
    out = []
    for b in plant.blocks:
        label = f"{b.name}.output"
        if label not in plant.discrete:
            continue
        for brk in breaks(plant, [label]):
            fires = [j for j in range(maps.ticks) if j % brk.ticks == 0]
            drives = np.any(maps.Bdz[:, brk.index] != 0)
            reads = any(np.any(maps.Fx[j][brk.index] != 0) for j in fires)
            if drives and reads:
                out.append(brk)
    return out


def breaks(plant: Plant, labels) -> list[Break]:
    """The breaks at ``labels`` (held block outputs, vector or scalar); PlantError for anything else."""
    ticks = {b.name: b.ticks for b in plant.blocks}
    out = []
    for label in labels:
        base = label.partition("[")[0]
        block = base.removesuffix(".output")
        if not base.endswith(".output") or block not in ticks or base not in plant.discrete:
            raise PlantError(
                f"{label!r} is not a block output (actuators are held block outputs '<block>.output[i]': "
                f"{', '.join(f'{b}.output' for b in ticks)})"
            )
        idx = plant.discrete.index(label)
        names = _scalars(plant, "discrete")
        for i in [idx] if isinstance(idx, int) else range(idx.start, idx.stop):
            out.append(Break(names[i], i, ticks[block]))
    return out


def _is_actuator(label: str) -> bool:
    """Whether ``label`` names a held block output (``<block>.output`` or ``<block>.output[i]``)."""
    return label.partition("[")[0].endswith(".output")


def loop_breaks(plant: Plant, labels) -> list[Break]:
    """The breaks at ``labels``: held block outputs ``<block>.output[i]`` are actuators (`breaks`), any
    other label a sensor (`sensor_breaks`); PlantError for a label that is neither."""
    return [b for label in labels for b in (breaks if _is_actuator(label) else sensor_breaks)(plant, [label])]


@cache
def _scalars(plant: Plant, table: str) -> tuple[str, ...]:
    """The scalar labels of the plant's ``table`` ("states", "discrete", "outputs"), expanded once (UARS's
    outputs: 3 ms a call)."""
    return tuple(getattr(plant, table).scalar_labels())


@cache
def _readers(plant: Plant) -> dict[str, list[tuple[int, str, int]]]:
    """Sensor label -> its readings (index in ``sensed_update``'s readings, block, period in base ticks),
    in manifest block order: the readings of plant outputs (not of another block's signals)."""
    blocks = {b.name for b in plant.blocks}
    out: dict[str, list[tuple[int, str, int]]] = {}
    k = 0
    for b in plant.blocks:
        for label in b.readings:
            if Label.parse(label).name.partition(".")[0] not in blocks:
                out.setdefault(_scalar_output(plant, label), []).append((k, b.name, max(b.ticks, 1)))
            k += 1
    return out


def _scalar_output(plant: Plant, label: str) -> str:
    """The output table's own label of the scalar output ``label`` (``orbit.shadow[0]`` of a size-1 signal
    is ``orbit.shadow``)."""
    idx = plant.outputs.index(label)
    return _scalars(plant, "outputs")[idx if isinstance(idx, int) else idx.start]


def sensor_breaks(plant: Plant, labels) -> list[Break]:
    """The breaks at the sensor outputs ``labels`` (plant outputs read by sampled blocks, vector or
    scalar: ``bus.rate`` or ``bus.rate[0]``); PlantError for a label that is not a plant output, one no
    sampled block reads, or one read at different rates."""
    readers = _readers(plant)
    out = []
    for label in labels:
        if label not in plant.outputs:
            raise PlantError(
                f"{label!r} is not a block output (an actuator: '<block>.output[i]') nor a plant output (a sensor: "
                f"{', '.join(readers) or 'none'})"
            )
        idx = plant.outputs.index(label)
        scalars = _scalars(plant, "outputs")
        for name in [scalars[idx]] if isinstance(idx, int) else scalars[idx]:
            if name not in readers:
                raise PlantError(
                    f"{name!r}: no sampled block reads this plant output, no loop to break there "
                    f"(sensors: {', '.join(readers) or 'none'})"
                )
            ticks = {n for _, _, n in readers[name]}
            if len(ticks) > 1:
                who = ", ".join(f"{b} every {n} ticks" for _, b, n in readers[name])
                raise PlantError(f"{name!r} is read at different rates ({who}): a break at it is not defined")
            reads = tuple(k for k, _, _ in readers[name])
            out.append(Break(name, reads[0], ticks.pop(), reads))
    return out


@dataclass(frozen=True)
class SensedMaps:
    """The sampled blocks' readings tick by tick over one hyper-period (``sensed_update``, at d = 0):
    with d a perturbation added to every reading, the update of tick j is zd+ = Fx x + Fz zd + Fd[j] d
    (`linear.TickMaps` for Fx, Fz) and the readings, as the blocks read them (after the updates of the
    blocks before them in the tick, without d), r = Rx[j] x + Rz[j] zd + Rd[j] d."""

    Fd: tuple[np.ndarray, ...]
    Rx: tuple[np.ndarray, ...]
    Rz: tuple[np.ndarray, ...]
    Rd: tuple[np.ndarray, ...]


@cache
def _sensed_jacobians(plant: Plant) -> ca.Function:
    """(t, tick, x, zd, u, p) -> (Fd, Rx, Rz, Rd) of `SensedMaps`, from the graph ``sensed_update``
    expanded as SX."""
    g = plant.graph("sensed_update")
    ts, ticks, xs, zs, us, ps = linear.sx_args(plant, "t", "tick")
    d = ca.SX.sym("d", g.size1_in(6))
    z_next, r = g(ts, ticks, xs, zs, us, ps, d)
    jac = [ca.jacobian(z_next, d), ca.jacobian(r, xs), ca.jacobian(r, zs), ca.jacobian(r, d)]
    at_zero = ca.substitute(jac, [d], [ca.SX.zeros(d.shape)])
    return ca.Function("sensed_jacobians", [ts, ticks, xs, zs, us, ps], at_zero)


def sensed_maps(plant: Plant, op: linear.OperatingPoint) -> SensedMaps:
    """The `SensedMaps` of ``plant`` at ``op``."""
    fn = _sensed_jacobians(plant)
    jac = [
        [np.array(m) for m in fn(op.t + j * plant.base_tick, op.tick + j, op.x, op.zd, op.u, op.p)]
        for j in range(linear.hyper_period(plant))
    ]
    return SensedMaps(*(tuple(m[i] for m in jac) for i in range(4)))


def sensors(plant: Plant, sensed: SensedMaps, maps: linear.TickMaps) -> list[Break]:
    """Every sensor in a closed loop: a plant output that a sampled block reads, whose reading changes
    the update at a firing tick in a way that reaches the plant (`_acts`) and depends on the plant's
    state."""
    out = []
    for brk in sensor_breaks(plant, list(_readers(plant))):
        if _acts(sensed, brk, maps):
            out.append(brk)
    return out


def _acts(sensed: SensedMaps, brk: Break, maps: linear.TickMaps) -> bool:
    """Whether the sensor break ``brk`` is in a loop: its reading depends on the plant's state and changes
    discrete states at a firing tick from which, through the updates (Fz) of the ticks after, a state
    that drives the plant (a non-zero column of Bdz) is reached (not through a mode logic whose gain on
    it is zero in its mode: a quantiser's held output read by nothing else is not a loop)."""
    fires = range(0, len(sensed.Fd), brk.ticks)
    drives = np.any(maps.Bdz != 0, axis=0)
    reached = np.zeros(drives.size, bool)
    for j in fires:
        reached |= np.any(sensed.Fd[j][:, list(brk.readings)] != 0, axis=1)
    for _ in range(drives.size):  # the states the changed ones feed, tick after tick, to a fixed point
        grown = reached | np.any(np.logical_or.reduce([f[:, reached] != 0 for f in maps.Fz]), axis=1)
        if np.array_equal(grown, reached):
            break
        reached = grown
    return bool(np.any(reached & drives)) and any(np.any(sensed.Rx[j][brk.index] != 0) for j in fires)


@dataclass(frozen=True)
class LiftedBreak:
    """H(z) = C (zI - A)⁻¹ B + D over the hyper-period ``dt`` (s), inputs and outputs ``names``
    (`lifted_break`)."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: np.ndarray
    dt: float
    names: tuple[str, ...]

    def system(self) -> control.StateSpace:
        """As a python-control StateSpace."""
        return control.ss(self.A, self.B, self.C, self.D, self.dt, inputs=self.names, outputs=self.names, name="break")


def lifted_break(maps: linear.TickMaps, breaks: list[Break], sensed: SensedMaps | None = None) -> LiftedBreak:
    """H(z): perturbations d added to the commands the plant sees at the actuators (each held over its
    block's period) and to the readings at the sensors (at the readers' instants) -> the commands and the
    readings r without d, lifted over the hyper-period (module doc); inputs and outputs ``label@m``,
    m = 0..M-1 the firing of the block(s) within the hyper-period (at tick m n). ``sensed``: the
    `sensed_maps` at the same point, needed if a break is at a sensor."""
    L, nx, nz = maps.ticks, maps.Ad.shape[0], maps.Bdz.shape[1]
    n = nx + nz
    cols = [(b, m) for b in breaks for m in range(L // b.ticks)]
    if sensed is None and any(b.sensor for b in breaks):
        raise PlantError("a break at a sensor needs the sensed maps (`sensed_maps`)")
    nd = 0 if sensed is None else sensed.Fd[0].shape[1]
    Phi, Gam = np.eye(n), np.zeros((n, len(cols)))
    C, D = np.zeros((len(cols), n)), np.zeros((len(cols), len(cols)))
    for j in range(L):
        P = np.zeros((nd, len(cols)))  # the readings' perturbation at tick j: d = P δ
        for c, (b, m) in enumerate(cols):
            if b.sensor and j == m * b.ticks:
                P[list(b.readings), c] = 1.0
        update = np.hstack([maps.Fx[j], maps.Fz[j]])
        Fd = np.zeros((nz, 0)) if sensed is None else sensed.Fd[j] @ P
        reading = None if sensed is None else np.hstack([sensed.Rx[j], sensed.Rz[j]])
        for r, (b, m) in enumerate(cols):
            if j == m * b.ticks:
                if b.sensor:
                    C[r], D[r] = reading[b.index] @ Phi, reading[b.index] @ Gam + sensed.Rd[j][b.index] @ P
                else:
                    C[r], D[r] = update[b.index] @ Phi, update[b.index] @ Gam
                    if sensed is not None:
                        D[r] += Fd[b.index]
        phi = maps.transition(j)
        Phi, Gam = phi @ Phi, phi @ Gam
        if sensed is not None:
            Gam += np.vstack([maps.Bdz @ Fd, Fd])
        for c, (b, m) in enumerate(cols):
            if not b.sensor and j // b.ticks == m:
                Gam[:nx, c] += maps.Bdz[:, b.index]
    names = [f"{linear.signal_name(b.label)}@{m}" for b, m in cols]
    return LiftedBreak(Phi, Gam, C, D, L * maps.h, tuple(names))


def _in_band(theta: np.ndarray, band, dt: float) -> np.ndarray:
    """The grid θ inside ``band`` ((lower, upper) rad/s, upper clipped to the Nyquist frequency), its
    edges included."""
    if band is None:
        return theta
    lo, hi = float(band[0]) * dt, min(float(band[1]) * dt, math.pi)
    if not (0 <= lo < hi):
        raise PlantError(
            f"frequency band {band[0] / (2 * math.pi):g} to {band[1] / (2 * math.pi):g} Hz: expected 0 <= lower < "
            f"upper, lower below the loop's Nyquist frequency {1 / (2 * dt):g} Hz"
        )
    return np.union1d(theta[(theta > lo) & (theta < hi)], [lo, hi])


def margins(
    plant: Plant,
    op: linear.OperatingPoint,
    loops=None,
    band=None,
    maps=None,
    together: bool = True,
    at_sensors: bool = False,
    sensed: SensedMaps | None = None,
) -> Margins:
    """Stability margins of the sampled closed loop at ``op``, broken at each break in ``loops`` (held
    block outputs, ``acs.output`` or ``acs.output[1]``, are actuators; plant outputs a sampled block
    reads, ``bus.rate[0]``, sensors: `loop_breaks`) and at all of them together (module doc);
    ``at_sensors``: also at every sensor in a closed loop (`sensors`); with neither, at every actuator
    (`actuators`). Frequencies in rad/s; ``band`` (lower, upper) rad/s: margins,
    peaks and nearly undamped modes inside it only (module doc: "A frequency band"); ``maps``: the
    `linear.tick_maps` at ``op`` if known; ``together`` False: the loop-at-a-time margins only (the
    multi-loop disk margin and the σ̄ peaks at all actuators NaN, no "all" curves: what tuning needs);
    ``sensed``: the `sensed_maps` at ``op`` if known.

    Raises PlantError for an unknown loop, a block output that does not act on the plant, a sensor
    outside the loops, an empty band, or an operating point off the hyper-period's start (multirate
    models)."""
    L = linear.hyper_period(plant)
    if L > 1 and op.tick % L:
        raise PlantError(f"linearise a multirate loop at a tick that is a multiple of its hyper-period ({L} ticks)")
    maps = linear.tick_maps(plant, op) if maps is None else maps
    cuts = [] if loops is None else loop_breaks(plant, loops)
    if sensed is None and (at_sensors or any(b.sensor for b in cuts)):
        sensed = sensed_maps(plant, op)
    if at_sensors:
        cuts += [b for b in sensors(plant, sensed, maps) if b.label not in {c.label for c in cuts}]
    elif loops is None:
        cuts = actuators(plant, maps)
    if not cuts:
        what = "sensor output" if at_sensors else "block output acts on the plant"
        raise PlantError(f"{plant.name}: no {what} in a closed loop: no loop to break")
    for b in cuts:
        if b.sensor and not _acts(sensed, b, maps):
            raise PlantError(
                f"{b.label}: its readings do not change a command to the plant or do not depend on the plant's "
                "state (read through a mode logic whose gain on it is zero in its mode): no loop to break there"
            )
        if not b.sensor and not np.any(maps.Bdz[:, b.index] != 0):
            raise PlantError(f"{b.label} does not act on the plant (it drives no plant input): no loop to break")
    H = lifted_break(maps, cuts, sensed)
    sens = _Response.of(H.A, H.B, H.C, H.D, H.dt, loop=False)
    theta = _in_band(_grid(sens), band, H.dt)
    sizes = [L // b.ticks for b in cuts]
    offsets = np.cumsum([0, *sizes])
    slices = [slice(offsets[k], offsets[k + 1]) for k in range(len(cuts))]
    results, loci = [], {}
    if together:
        S = sens(theta)
        eye = np.eye(S.shape[1])
        sigma_s, sigma_t = {"all": _sigma_max(S)}, {"all": _sigma_max(eye - S)}
        diagonal = [S[:, sl, sl] for sl in slices]
    else:  # the loop-at-a-time margins need the diagonal blocks only
        S, sigma_s, sigma_t = None, {}, {}
        diagonal = sens.blocks(theta, slices)
    for b, sl, Sk in zip(cuts, slices, diagonal):
        res, loci[b.label] = _analyse(b.label, sens.channels(sl), theta, Sk)
        results.append(res)
        sigma_s[b.label], sigma_t[b.label] = _sigma_max(Sk), _sigma_max(np.eye(Sk.shape[1]) - Sk)
    alpha, w_alpha = _multi_loop_disk(sens, theta, S, sizes) if together else (math.nan, math.nan)
    rho = float(np.max(np.abs(sens.lam), initial=0.0))
    names = _scalars(plant, "states") + _scalars(plant, "discrete")
    light, every = _light_modes(sens, H.A, names, every=band is not None)
    w_lo, w_hi = theta[0] / H.dt, theta[-1] / H.dt
    # excluded: every nearly undamped mode outside the band that the spectral radius would count, whether
    # or not its term in S is large at these breaks
    excluded = tuple(k for k in every if not w_lo <= k.frequency <= w_hi)
    return Margins(
        tuple(results),
        H.dt,
        alpha,
        w_alpha,
        float(np.max(sigma_s["all"])) if together else math.nan,
        float(np.max(sigma_t["all"])) if together else math.nan,
        rho,
        sens.visible_radius(k.eigenvalue for k in excluded),
        theta / H.dt,
        loci,
        sigma_s,
        sigma_t,
        tuple(k for k in light if not any(abs(k.eigenvalue - e.eigenvalue) <= 1e-12 for e in excluded)),
        None if band is None else (float(w_lo), float(w_hi)),
        excluded,
    )
