"""Stability margins of the sampled loop: closed forms, python-control, and a lifted loop written here."""

from __future__ import annotations

import math

import control
import models
import numpy as np
import pytest
from conftest import GENERATED
from scipy import linalg, optimize

from csisynth.analysis import linear, margins
from csisynth.cli.main import main
from csisynth.modelgen.description.spec import Block, RigidBody, Spacecraft
from csisynth.runtime.plant import PlantError

H = 0.128  # s, the base tick
INERTIA = (40.0, 60.0, 90.0)  # kg m², principal: the three axes decouple
KP, KD = (4.0, 5.0, 9.0), (30.0, 40.0, 60.0)  # N m/rad, N m s/rad


def _pd_craft() -> Spacecraft:
    """A rigid bus, principal axes, under a sampled PD law on its body torque: u = -(kp θ + kd ω)."""
    bus = RigidBody("bus", 100.0, (0.0, 0.0, 0.0), tuple(tuple(np.diag(INERTIA)[i]) for i in range(3)))
    gain = np.hstack([-np.diag(KP), -np.diag(KD)])
    pd = Block("acs", "gain", H, ("bus.attitude", "bus.rate"), ("bus.torque",), {"gain": gain.tolist()})
    return Spacecraft("pd", bus, blocks=(pd,), base_tick=H)


def _pd_loop(axis: int) -> control.StateSpace:
    """Closed form: θ'' = u/J sampled with ZOH, the command computed at the tick from θ, ω and held:
    L(z) = [kp, kd] (zI - Φ)⁻¹ Γ, Φ = [[1, h], [0, 1]], Γ = [h²/2J, h/J]."""
    J = INERTIA[axis]
    return control.ss([[1.0, H], [0.0, 1.0]], [[H * H / (2 * J)], [H / J]], [[KP[axis], KD[axis]]], [[0.0]], H)


@pytest.fixture(scope="module")
def pd_plant(compile_plant):
    return compile_plant(_pd_craft())


def test_pd_loop_matches_closed_form_and_python_control(pd_plant):
    op = linear.OperatingPoint.nominal(pd_plant)
    got = margins.margins(pd_plant, op)
    assert [m.loop for m in got.loops] == ["acs.output[0]", "acs.output[1]", "acs.output[2]"]
    # the loops see the attitude and rate only: the quaternion norm mode (z = 1) is outside them
    assert got.stable and got.spectral_radius == pytest.approx(1.0, abs=1e-12) and got.loop_spectral_radius < 1
    for axis, m in enumerate(got.loops):
        J = INERTIA[axis]
        # closed form: the phase crossover is at the band edge z = -1, L(-1) = -kd h / (2 J)
        assert m.gain_margin == pytest.approx(2 * J / (KD[axis] * H), rel=1e-9)
        assert m.gain_margin_frequency == pytest.approx(math.pi / H, rel=1e-12)
        loop = _pd_loop(axis)
        gm, pm, _, wpm = control.margin(loop)
        # python-control on the closed-form loop: same phase margin and crossover (its root finding
        # on the polynomial and our Brent on the locus: 1e-8); its gain margin is not the band edge's
        assert m.phase_margin == pytest.approx(pm, rel=1e-8)
        assert m.phase_margin_frequency == pytest.approx(wpm, rel=1e-8)
        omega = np.linspace(1e-4, math.pi / H, 40001)
        dm, _, _ = control.disk_margins(loop, omega)
        # python-control takes the minimum on its grid (spacing 1e-3 rad/s); ours is refined between
        # grid points, so at or below it by the grid's quadratic error (~(1e-3 / 0.1)² / 2 ≈ 5e-5 at most)
        assert dm * (1 - 1e-5) <= m.disk_margin <= dm * (1 + 1e-12)
        # S = 1 / (1 + L) by hand at the peak frequencies
        z = np.exp(1j * m.peak_sensitivity_frequency * H)
        assert m.peak_sensitivity == pytest.approx(abs(1 / (1 + complex(loop(z)))), rel=1e-9)
        z = np.exp(1j * m.peak_complementary_frequency * H)
        assert m.peak_complementary == pytest.approx(abs(complex(loop(z)) / (1 + complex(loop(z)))), rel=1e-9)
        grid = np.exp(1j * omega * H)
        ell = loop(grid[::40])  # python-control's response at the points at once (the same as point by point)
        assert m.peak_sensitivity >= np.max(np.abs(1 / (1 + ell))) * (1 - 1e-12)
    # decoupled axes: μ of a diagonal S - I/2 is its largest entry, the multi-loop margin the smallest
    assert got.multi_loop_disk_margin == pytest.approx(min(m.disk_margin for m in got.loops), rel=1e-6)


def test_integrator_loop_gain_margin_at_the_band_edge():
    """DESIGN note: L(z) = a/(z - 1) crosses the real axis only at z = -1, L = -a/2: gain margin 2/a,
    where python-control's `margin` returns infinity. S = (z - 1)/(z - 1 + a): disk α = 1/|S(-1) - 1/2|."""
    a, dt = 0.5, 0.1
    m = margins.loop_margins(control.ss([[1.0]], [[1.0]], [[a]], [[0.0]], dt))
    assert m.gain_margin == pytest.approx(2 / a, rel=1e-12) and m.gain_margin_frequency == pytest.approx(math.pi / dt)
    assert math.isinf(control.margin(control.ss([[1.0]], [[1.0]], [[a]], [[0.0]], dt))[0])
    assert m.disk_margin == pytest.approx(1 / abs(2 / (2 - a) - 0.5), rel=1e-9)
    # phase crossover |a/(e^jθ - 1)| = 1: 2 sin(θ/2) = a; phase of L there -(π + θ)/2, margin (π - θ)/2
    theta = 2 * math.asin(a / 2)
    assert m.phase_margin == pytest.approx(math.degrees((math.pi - theta) / 2), rel=1e-9)
    assert m.phase_margin_frequency == pytest.approx(theta / dt, rel=1e-9)


def test_a_defective_block_by_back_substitution_over_a_grid_and_at_points():
    """`margins._Part` of a block without well-conditioned eigenvectors (a Jordan chain at z = 1, as held
    states and free motion give, turned by an orthogonal similarity): C (zI - T)⁻¹ B over a grid (back
    substitution row by row, every z at once), at single points (LAPACK's triangular solve) and by an LU
    solve of zI - T per point agree; its diagonal blocks are those of the whole; on a pole, NaN."""
    rng = np.random.default_rng(3)
    n, m = 6, 2
    T = np.eye(n) + np.diag(np.full(n - 1, 0.3), 1) + np.triu(rng.normal(size=(n, n)), 2) * 0.1
    P = np.linalg.qr(rng.normal(size=(n, n)))[0]
    B, C = rng.normal(size=(n, m)), rng.normal(size=(m, n))
    part = margins._Part.of(P @ T @ P.T, B, C)
    assert part.residues is None  # defective: no modal sums
    z = np.exp(1j * np.linspace(0.05, math.pi, 40))
    lu = np.array([C @ np.linalg.solve(zk * np.eye(n) - P @ T @ P.T, B) for zk in z])
    (grid,) = part.blocks(z, [slice(None)])
    # zI - T has a condition number up to ~1e6 here (|H| from 0.6 to 2.5e5): 1e-9 is round-off times that
    np.testing.assert_allclose(grid, lu, rtol=1e-9)
    # the same substitutions, in another order
    np.testing.assert_allclose(np.stack([part.at(zk) for zk in z]), grid, rtol=1e-13)
    first, second = part.blocks(z, [slice(0, 1), slice(1, 2)])
    np.testing.assert_allclose(first, grid[:, :1, :1], rtol=1e-14)
    np.testing.assert_allclose(second, grid[:, 1:, 1:], rtol=1e-14)
    assert np.all(np.isnan(part.at(part.schur[0][0, 0])))  # z on a diagonal entry of the Schur form


def test_structured_singular_value_bound_is_exact_for_two_and_three_scalars():
    """For diagonal complex scalars μ(M) = max over unitary diagonal Q of ρ(Q M) (exact lower bound), by
    a brute-force search over the phases; the D-scaled bound equals it for up to three blocks."""
    rng = np.random.default_rng(4)
    phases = np.linspace(0, 2 * math.pi, 721)
    for n in (2, 3):
        M = rng.normal(size=(n, n)) + 1j * rng.normal(size=(n, n))
        grids = np.meshgrid(*[phases] * (n - 1), indexing="ij")
        qs = np.stack([np.ones_like(grids[0])] + [np.exp(1j * g) for g in grids], -1).reshape(-1, n)
        lower = max(np.max(np.abs(np.linalg.eigvals(q[:, None] * M))) for q in qs[:: 1 if n == 2 else 7])
        upper = margins.mu_upper_bound(M, [1] * n)[0]
        # the brute force is a lower bound on a 0.5 deg (n = 2) / coarser (n = 3) grid of phases
        assert lower <= upper * (1 + 1e-9)
        assert upper == pytest.approx(lower, rel=1e-4 if n == 2 else 2e-3)
        assert upper < np.linalg.norm(M, 2)


# three rates: roll and pitch on the wheels every 2 ticks, yaw on the bus torque every 3, the gimbal's
# two axes damped every 3: a hyper-period of 6 ticks
MULTIRATE = (
    Block(
        "acs",
        "gain",
        2 * H,
        ("bus.attitude", "bus.rate"),
        ("rw_x.torque", "rw_y.torque"),
        {"gain": [[2.0, 0.0, 0.0, 40.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0, 40.0, 0.0]]},
    ),
    Block("yaw", "gain", 3 * H, ("bus.attitude[2]", "bus.rate[2]"), ("bus.torque[2]",), {"gain": [[-2.0, -40.0]]}),
    Block(
        "damper",
        "gain",
        3 * H,
        ("gimbal.rate",),
        ("gimbal.axis0.torque", "gimbal.axis1.torque"),
        {"gain": [[-0.5, 0.0], [0.0, -0.5]]},
    ),
)


@pytest.fixture(scope="module")
def multirate(compile_plant):
    """test_linear's observatory (flexible boom and array, a gimbaled payload, two wheels) under MULTIRATE."""
    return compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=MULTIRATE))


def _moving(plant, op, label, gains):
    """Spectral radius over the modes that move with a complex gain g on the command ``label`` (the
    plant sees g r), from the monodromy written here: Π_j [[Ad + Bdz G Fx, Bdz G Fz], [Fx, Fz]]."""
    maps = linear.tick_maps(plant, op)
    k = plant.discrete.scalar_index(label)

    def monodromy(g):
        G = np.eye(maps.Bdz.shape[1], dtype=complex)
        G[k, k] = g
        P = np.eye(maps.Ad.shape[0] + maps.Bdz.shape[1], dtype=complex)
        for j in range(maps.ticks):
            B = maps.Bdz @ G
            P = np.block([[maps.Ad + B @ maps.Fx[j], B @ maps.Fz[j]], [maps.Fx[j], maps.Fz[j]]]) @ P
        return np.linalg.eigvals(P)

    fixed = monodromy(0.37)  # modes the break does not see: the same at any gain (to round-off)
    other = monodromy(1.91)
    fixed = fixed[np.min(np.abs(fixed[:, None] - other[None, :]), axis=1) < 1e-9]
    out = []
    for g in gains:
        ev = monodromy(g)
        keep = np.ones(ev.size, bool)
        for f in fixed:  # remove one match per fixed mode
            i = np.argmin(np.where(keep, np.abs(ev - f), np.inf))
            keep[i] = False
        out.append(np.max(np.abs(ev[keep])))
    return np.array(out)


def _crossing(f, lo, hi):
    """The root of f(x) - 1 bracketed in [lo, hi] (Brent's method, to round-off)."""
    return optimize.brentq(lambda x: f(x) - 1, lo, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps)


def test_multirate_margins_match_a_lifted_loop_written_here(multirate):
    """Periods 2 and 3 ticks (hyper-period 6): each break has M = 3 or 2 samples per hyper-period. The
    gain margin is the gain on the command at which the closed loop's moving modes reach the unit circle,
    the phase margin the phase e^{jφ} of a complex gain at which they do: found here by bisection on the
    monodromy (independent of the loci and the frequency grid)."""
    op = linear.OperatingPoint.nominal(multirate)
    got = margins.margins(multirate, op)
    want = {"acs.output[0]": 3, "acs.output[1]": 3, "yaw.output": 2, "damper.output[0]": 2, "damper.output[1]": 2}
    assert {m.loop: m.samples for m in got.loops} == want
    assert got.stable
    assert got.spectral_radius == pytest.approx(np.max(np.abs(linear.sampled_closed_loop(multirate, op).poles())))
    for m in got.loops:

        def rho(g, m=m):
            return _moving(multirate, op, m.loop, [g])[0]

        assert rho(1.0) < 1
        if math.isfinite(m.gain_margin):
            g = _crossing(rho, 1.0, m.gain_margin * 1.5 if rho(m.gain_margin * 1.5) > 1 else 1e4)
            # bisection to 1e-12, Brent on the loci to 1e-13: the two agree to the loci's conditioning
            assert m.gain_margin == pytest.approx(g, rel=1e-7)
        else:
            assert np.all(_moving(multirate, op, m.loop, np.geomspace(1.01, 1e3, 30)) < 1)
        phi = _crossing(lambda p, m=m: _moving(multirate, op, m.loop, [np.exp(-1j * math.radians(p))])[0], 0.0, 180)
        phi_plus = _crossing(lambda p, m=m: _moving(multirate, op, m.loop, [np.exp(1j * math.radians(p))])[0], 0.0, 180)
        assert abs(m.phase_margin) == pytest.approx(min(phi, phi_plus), rel=1e-6)
        # the disk contains the gain and the phase margins it guarantees
        assert m.disk_gain_margin_db <= 20 * math.log10(m.gain_margin) + 1e-9
        assert m.disk_phase_margin_deg <= abs(m.phase_margin) + 1e-9
    assert got.multi_loop_disk_margin <= min(m.disk_margin for m in got.loops) * (1 + 1e-9)


def test_bad_loop_names_are_user_errors(pd_plant, multirate):
    op = linear.OperatingPoint.nominal(pd_plant)
    with pytest.raises(PlantError, match="not a block output"):
        margins.margins(pd_plant, op, ["bus.torque[0]"])
    with pytest.raises(PlantError, match="unknown|out of range"):
        margins.margins(pd_plant, op, ["acs.output[7]"])
    off = linear.OperatingPoint.nominal(multirate, t=2 * multirate.base_tick)
    with pytest.raises(PlantError, match="hyper-period"):
        margins.margins(multirate, off)


def test_uars_margins_command(uars_plant, tmp_path, capsys):
    """`csi margins` on the embedded UARS: the three wheel loops (the other blocks do not read the
    plant at the nominal point: open-loop schedules and steppers), a stable loop, a PNG."""
    png = tmp_path / "margins.png"
    assert main(["margins", "--generated", str(GENERATED), "--plot", str(png), "--chart", "nichols", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert all(f"acs.output[{i}]" in out for i in range(3)) and "stable" in out and "UNSTABLE" not in out
    assert png.stat().st_size > 10_000
    got = margins.margins(uars_plant, linear.OperatingPoint.nominal(uars_plant))
    assert [m.loop for m in got.loops] == ["acs.output[0]", "acs.output[1]", "acs.output[2]"]
    # pitch decouples from roll and yaw: its loop is near the PD design (0.05 rad/s, damping 0.7)
    pitch = got.loop("acs.output[1]")
    assert 55 < pitch.phase_margin < 75 and pitch.disk_margin > 1
    with pytest.raises(PlantError, match="no loop"):
        got.loop("acs.output[5]")
    with pytest.raises(PlantError, match="drives no plant input|not a block output"):
        margins.margins(uars_plant, linear.OperatingPoint.nominal(uars_plant), ["sspp_control.output[0]"])


def test_uars_orbit_rate_margins_are_the_wheel_momentum_mode(uars_plant):
    """The roll and yaw margins at the orbit rate (negative phase margins while the loop is stable) are
    right, and are those of a nearly undamped closed-loop mode: the wheels' momentum precessing at the
    orbit rate in the Earth-pointing body (no momentum management). Checked on the lifted closed loop's
    eigenvalues (independent of the loci and the grid): under a complex gain e^{jφ} on the command the
    mode reaches the unit circle at φ = |PM|, under a real gain g at the gain margin."""
    op = linear.OperatingPoint.nominal(uars_plant)
    got = margins.margins(uars_plant, op)
    assert got.stable
    (mode,) = got.light_modes
    orbit_rate = 1.0863e-3  # rad/s, the 585 km circular orbit's mean motion
    assert mode.frequency == pytest.approx(orbit_rate, rel=2e-3) and mode.damping < 1e-3
    assert set(mode.states) == {"rw_roll.speed", "rw_yaw.speed"}
    maps = linear.tick_maps(uars_plant, op)  # single rate: the monodromy is one tick's transition
    for label in ("acs.output[0]", "acs.output[2]"):
        m = got.loop(label)
        assert m.phase_margin < 0 and got.light_mode_at(m.phase_margin_frequency) is mode
        k = uars_plant.discrete.scalar_index(label)

        def near_orbit_rate(g, k=k):
            """The closed loop's eigenvalues z near the orbit rate with gain g on command k."""
            G = np.eye(maps.Bdz.shape[1], dtype=complex)
            G[k, k] = g
            B = maps.Bdz @ G
            z = np.linalg.eigvals(np.block([[maps.Ad + B @ maps.Fx[0], B @ maps.Fz[0]], [maps.Fx[0], maps.Fz[0]]]))
            with np.errstate(divide="ignore", invalid="ignore"):  # held states: z = 0
                s = np.log(z) / maps.h
            return z[np.abs(np.abs(s.imag) - orbit_rate) < 0.01 * orbit_rate]

        # the orbit's own mode (on the unit circle, out of the loops) does not move with the gain
        fixed = near_orbit_rate(0.37)
        fixed = fixed[np.min(np.abs(fixed[:, None] - near_orbit_rate(1.91)[None, :]), axis=1) < 1e-12]

        def radius(g, fixed=fixed, near_orbit_rate=near_orbit_rate):
            z = near_orbit_rate(g)
            moving = np.min(np.abs(z[:, None] - fixed[None, :]), axis=1) > 1e-12
            return float(np.max(np.abs(z[moving]), initial=0.0))

        phi = _crossing(lambda p: radius(np.exp(1j * math.radians(p))), 0.0, 90.0)
        # the radius leaves 1 by only ~1e-9 per degree (~1e-10 per unit of gain), so round-off of ~1e-14
        # in the eigenvalues of the 226-state transition moves the bisected crossing by ~1e-5 relative
        assert abs(m.phase_margin) == pytest.approx(phi, rel=1e-4)
        if label == "acs.output[0]":
            assert got.light_mode_at(m.gain_margin_frequency) is mode
            assert m.gain_margin == pytest.approx(_crossing(radius, 1.0, 30.0), rel=1e-4)  # as the phase
    assert "nearly undamped mode in the loops" in got.format() and "rw_roll.speed" in got.format()


def _dense_sensitivity_peaks(lifted, zz: np.ndarray) -> np.ndarray:
    """max over the points ``zz`` of |s_k(z) - 1/2| for each loop k of a lifted break, with s_k(z) =
    1 + c_k (zI - A)⁻¹ b_k + d_kk by LU solves of zI - A, written here.

    Solving at every point of a dense grid takes minutes at UARS's 226 lifted states, so the grid is first
    swept in the orthogonal Hessenberg form A = Q Hs Qᵀ (banded LU solves of zI - Hs, ten times cheaper,
    backward stable as the dense solves; measured within 3e-8 of them at the peaks), and the dense solves
    are made at the points where the sweep is within 1e-4 of its maximum. Elsewhere the sweep is lower by
    more than the two formulations differ (checked at those points: 1e-6), so the maxima are those that
    solving at every point gives."""
    n = lifted.A.shape[0]
    hess, q = linalg.hessenberg(lifted.A, calc_q=True)
    cq, qb, d = lifted.C @ q, q.T @ lifted.B, np.diag(lifted.D)
    i, j = np.indices((n, n))
    upper = i <= j + 1  # the Hessenberg band in LAPACK's banded storage, (l, u) = (1, n - 1)
    band = np.zeros((n + 1, n), complex)
    band[(n - 1 + i - j)[upper], j[upper]] = -hess[upper]
    sweep = np.empty((zz.size, d.size))
    for row, z in enumerate(zz):
        shifted = band.copy()
        shifted[n - 1] += z  # the main diagonal of zI - Hs
        x = linalg.solve_banded((1, n - 1), shifted, qb, check_finite=False)
        sweep[row] = np.abs(1 + np.sum(cq.T * x, axis=0) + d - 0.5)
    near = np.flatnonzero(np.any(sweep >= (1 - 1e-4) * np.max(sweep, axis=0), axis=1))
    solved = np.array(
        [
            np.abs(1 + np.diag(lifted.C @ np.linalg.solve(zz[r] * np.eye(n) - lifted.A, lifted.B)) + d - 0.5)
            for r in near
        ]
    )
    np.testing.assert_allclose(sweep[near] / np.max(sweep, axis=0), solved / np.max(sweep, axis=0), rtol=0, atol=1e-6)
    return np.max(solved, axis=0)


def test_uars_margins_over_the_attitude_band_exclude_the_momentum_mode_by_name(uars_plant):
    """A band from 1 mHz (above the orbit rate, 0.17 mHz): the precessing wheel momentum is named as
    excluded, with its eigenvalue; the spectral radius is the lifted loop's without that pair alone
    (independently: the eigenvalues of the one-tick transition); the in-band disk margin of each loop is
    1 / max |S - 1/2| over the band on a dense grid of the lifted break evaluated here, and the whole-band
    one is the mode's (smaller)."""
    op = linear.OperatingPoint.nominal(uars_plant)
    band = (2 * math.pi * 1e-3, math.inf)
    got = margins.margins(uars_plant, op, band=band)
    whole = margins.margins(uars_plant, op)
    (mode,) = got.excluded_modes
    assert got.light_modes == () and mode == whole.light_modes[0]
    assert set(mode.states) == {"rw_roll.speed", "rw_yaw.speed"} and mode.frequency < band[0]
    assert got.band == (pytest.approx(band[0], rel=1e-12), pytest.approx(math.pi / uars_plant.base_tick, rel=1e-12))
    text = got.format()
    assert "EXCLUDED" in text and "rw_roll.speed" in text and "margins over the band 0.001 to 3.906 Hz" in text
    maps = linear.tick_maps(uars_plant, op)
    z = np.linalg.eigvals(maps.transition(0))
    assert np.min(np.abs(z - mode.eigenvalue)) < 1e-9
    others = z[(np.abs(z - mode.eigenvalue) > 1e-9) & (np.abs(z - np.conj(mode.eigenvalue)) > 1e-9)]
    # the loops see every strictly stable mode of UARS's transition; the rest (z = 1: orbit, quaternion
    # norm, free gimbals; held states) is out of them
    inside = others[np.abs(others) < 1 - 1e-9]
    assert got.loop_spectral_radius == pytest.approx(np.max(np.abs(inside)), abs=1e-12)
    assert got.stable and whole.loop_spectral_radius > got.loop_spectral_radius
    lifted = margins.lifted_break(maps, margins.breaks(uars_plant, ["acs.output"]))
    omega = np.geomspace(band[0], math.pi / uars_plant.base_tick, 20000)
    peaks = _dense_sensitivity_peaks(lifted, np.exp(1j * omega * lifted.dt))
    for k, m in enumerate(got.loops):
        dense = 1 / peaks[k]
        # ours is refined between its grid points: at or below the dense grid's by its quadratic error
        # (log spacing 4.7e-4: a relative 1e-6 at most about a smooth maximum)
        assert dense * (1 - 1e-6) <= m.disk_margin <= dense * (1 + 1e-9)
        assert band[0] <= m.disk_margin_frequency <= math.pi / uars_plant.base_tick
        # pitch (no precession) is the same over both bands
        if k == 1:
            assert m.disk_margin == pytest.approx(whole.loops[1].disk_margin, rel=1e-9)
        else:
            assert whole.loops[k].disk_margin < 0.6 < m.disk_margin


def test_band_refusals_and_a_band_above_the_crossover(pd_plant, capsys):
    """A band above the PD crossover keeps no phase crossing (inf) and the same band-edge gain margin;
    an empty band, or one above the Nyquist frequency, is a user error; --band is checked on the command
    line (one line, exit 2)."""
    op = linear.OperatingPoint.nominal(pd_plant)
    whole = margins.margins(pd_plant, op)
    w_pm = whole.loops[0].phase_margin_frequency
    high = margins.margins(pd_plant, op, band=(3 * w_pm, math.inf))
    assert high.loops[0].phase_margin == math.inf
    assert high.loops[0].gain_margin == pytest.approx(whole.loops[0].gain_margin, rel=1e-12)
    assert high.loops[0].disk_margin >= whole.loops[0].disk_margin
    for band in ((2.0, 1.0), (100.0, 200.0)):
        with pytest.raises(PlantError, match="frequency band"):
            margins.margins(pd_plant, op, band=band)
    for text in ("3:1", "x:", "0.1"):
        assert main(["margins", "--generated", str(GENERATED), "--band", text, "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert "--band" in err and len(err.splitlines()) == 1
