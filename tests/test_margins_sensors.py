"""Stability margins broken at the sensor outputs: closed forms, python-control, the actuator breaks of a
SISO loop, and a lifted loop written here for a loop with two sensors."""

from __future__ import annotations

import math
from dataclasses import replace

import control
import numpy as np
import pytest
from conftest import GENERATED
from scipy import optimize
from test_margins_tuning import _fd

from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import linear, margins
from csisynth.cli.main import main
from csisynth.modelgen.description.spec import Block, RigidBody, Spacecraft
from csisynth.runtime.plant import PlantError

H = 0.128  # s, the base tick
INERTIA = (40.0, 60.0, 90.0)  # kg m², principal: the three axes decouple
KP, KD = (4.0, 5.0, 9.0), (30.0, 40.0, 60.0)  # N m/rad, N m s/rad


def _bus() -> RigidBody:
    return RigidBody("bus", 100.0, (0.0, 0.0, 0.0), tuple(tuple(np.diag(INERTIA)[i]) for i in range(3)))


def _siso_craft() -> Spacecraft:
    """One sensor per axis: a sampled PD (`pid`) on the attitude alone, u = -(kp θ + kd (θ - θ_prev) / h)."""
    pd = Block("pd", "pid", H, ("bus.attitude",), ("bus.torque",), {"kp": list(KP), "kd": list(KD)})
    return Spacecraft("pd_siso", _bus(), blocks=(pd,), base_tick=H)


def _two_sensor_craft(ticks: int = 1) -> Spacecraft:
    """Two sensors per axis: u = -(kp θ + kd ω), the attitude and the rate read and held at the block's
    instants, every ``ticks`` base ticks."""
    gain = np.hstack([-np.diag(KP), -np.diag(KD)])
    pd = Block("acs", "gain", ticks * H, ("bus.attitude", "bus.rate"), ("bus.torque",), {"gain": gain.tolist()})
    return Spacecraft(f"pd_two_{ticks}", _bus(), blocks=(pd,), base_tick=H)


def _axis(axis: int, h: float = H) -> tuple[np.ndarray, np.ndarray]:
    """θ'' = u/J sampled with ZOH at h: Φ = [[1, h], [0, 1]], Γ = [h²/2J, h/J]."""
    J = INERTIA[axis]
    return np.array([[1.0, h], [0.0, 1.0]]), np.array([[h * h / (2 * J)], [h / J]])


def _siso_loop(axis: int) -> control.TransferFunction:
    """Closed form of the SISO loop: the PD's kp + kd (1 - z⁻¹)/h times the plant [1, 0] (zI - Φ)⁻¹ Γ."""
    Phi, Gam = _axis(axis)
    plant = control.ss2tf(control.ss(Phi, Gam, [[1.0, 0.0]], [[0.0]], H))
    kp, kd = KP[axis], KD[axis]
    return control.tf([kp + kd / H, -kd / H], [1.0, 0.0], H) * plant


def _sensor_loop(axis: int, sensor: int) -> control.StateSpace:
    """Closed form of the two-sensor loop broken at one sensor (0: θ, 1: ω), the other closed:
    L(z) = k_s c_s (zI - Φ + Γ k_o c_o)⁻¹ Γ."""
    Phi, Gam = _axis(axis)
    k = np.array([KP[axis], KD[axis]])
    c = np.eye(2)
    other = 1 - sensor
    closed = Phi - Gam @ (k[other] * c[other])[None, :]
    return control.ss(closed, Gam, k[sensor] * c[sensor][None, :], [[0.0]], H)


@pytest.fixture(scope="module")
def siso(compile_plant):
    return compile_plant(_siso_craft())


@pytest.fixture(scope="module")
def two_sensor(compile_plant):
    return compile_plant(_two_sensor_craft())


def test_siso_pd_at_the_sensor_is_the_actuator_break_closed_form_and_python_control(siso):
    """For a SISO loop the loop transfers at the sensor (C P) and at the actuator (P C) are equal: the
    same margins and peaks; both match the closed form and python-control's `margin`."""
    op = linear.OperatingPoint.nominal(siso)
    at_sensors = margins.margins(siso, op, ["bus.attitude"])
    at_actuators = margins.margins(siso, op)
    assert [m.loop for m in at_sensors.loops] == [f"bus.attitude[{i}]" for i in range(3)]
    assert [m.loop for m in at_actuators.loops] == [f"pd.output[{i}]" for i in range(3)]
    assert at_sensors.stable and at_actuators.stable
    assert "all 3 sensors together" in at_sensors.format()
    omega = np.linspace(1e-4, math.pi / H, 40001)
    for axis, (s, a) in enumerate(zip(at_sensors.loops, at_actuators.loops)):
        # the two breaks' lifted maps differ (other states, other D), their loop transfer does not:
        # agreement to the loci's round-off and Brent's tolerance (1e-13 on θ)
        for attr in (
            "gain_margin",
            "gain_margin_frequency",
            "phase_margin",
            "phase_margin_frequency",
            "disk_margin",
            "peak_sensitivity",
            "peak_complementary",
        ):
            assert getattr(s, attr) == pytest.approx(getattr(a, attr), rel=1e-8), attr
        loop = _siso_loop(axis)
        gm, pm, wgm, wpm = control.margin(loop)
        # python-control on the closed form (roots of its polynomials; our Brent on the locus): 1e-8
        assert s.phase_margin == pytest.approx(pm, rel=1e-8)
        assert s.phase_margin_frequency == pytest.approx(wpm, rel=1e-8)
        assert s.gain_margin == pytest.approx(gm, rel=1e-8)
        assert s.gain_margin_frequency == pytest.approx(wgm, rel=1e-8)
        dm, _, _ = control.disk_margins(loop, omega)
        # python-control's minimum on its grid (spacing 8e-4 rad/s), ours refined between grid points: at
        # or below it by the grid's quadratic error (as in test_margins)
        assert dm * (1 - 1e-5) <= s.disk_margin <= dm * (1 + 1e-12)
        z = np.exp(1j * s.peak_sensitivity_frequency * H)
        assert s.peak_sensitivity == pytest.approx(abs(1 / (1 + complex(loop(z)))), rel=1e-9)


def _rho(axis: int, sensor: int, g: complex, h: float = H) -> float:
    """Spectral radius of the axis' closed loop sampled at h with a gain g on one sensor's reading,
    written here: Φ - Γ (g k_s c_s + k_o c_o) (the held command adds no mode the gain moves)."""
    Phi, Gam = _axis(axis, h)
    k = np.array([KP[axis], KD[axis]], complex)
    k[sensor] *= g
    return float(np.max(np.abs(np.linalg.eigvals(Phi - Gam @ k[None, :]))))


def _crossing(f, lo, hi):
    """The root of f(x) - 1 bracketed in [lo, hi] (Brent's method, to round-off)."""
    return optimize.brentq(lambda x: f(x) - 1, lo, hi, xtol=1e-300, rtol=4 * np.finfo(float).eps)


def _mu_two_scalars(M: np.ndarray) -> np.ndarray:
    """μ of each 2x2 M[i] for diag(δ1, δ2), δ complex scalars: min over d of σ̄(diag(d, 1) M diag(1/d, 1))
    (exact for two scalar blocks), in closed form. The scaling keeps the determinant; σ̄² = (F +
    sqrt(F² - 4 |det M|²)) / 2 grows with F, the squared Frobenius norm, least at d² = |m21 / m12|:
    F = |m11|² + |m22|² + 2 |m12 m21|."""
    F = np.abs(M[:, 0, 0]) ** 2 + np.abs(M[:, 1, 1]) ** 2 + 2 * np.abs(M[:, 0, 1] * M[:, 1, 0])
    det = np.abs(np.linalg.det(M))
    return np.sqrt((F + np.sqrt(np.maximum(F * F - 4 * det * det, 0.0))) / 2)


def test_two_sensor_loop_against_a_lifted_loop_written_here(two_sensor):
    """Attitude and rate read by one PD: each sensor break leaves the other loop closed, so the sensor
    margins differ from the actuator's; they match the closed form, python-control, and the gain and
    the phase on the reading at which the closed loop, written here, reaches the unit circle. The
    multi-loop disk margin at both sensors of an axis is 1 / max μ(S - I/2) with the output sensitivity
    S = (I + C (zI - Φ)⁻¹ Γ K)⁻¹ written here."""
    op = linear.OperatingPoint.nominal(two_sensor)
    actuators = margins.margins(two_sensor, op)
    every = margins.margins(two_sensor, op, at_sensors=True)
    names = [f"bus.attitude[{i}]" for i in range(3)] + [f"bus.rate[{i}]" for i in range(3)]
    assert [m.loop for m in every.loops] == names and every.stable
    for axis in range(3):
        for sensor, label in enumerate((f"bus.attitude[{axis}]", f"bus.rate[{axis}]")):
            m = every.loop(label)
            loop = _sensor_loop(axis, sensor)
            gm, pm, _, wpm = control.margin(loop)
            assert m.phase_margin == pytest.approx(pm, rel=1e-8)
            assert m.phase_margin_frequency == pytest.approx(wpm, rel=1e-8)
            if sensor == 1:  # the rate: its band-edge crossing (z = -1) python-control misses
                assert m.gain_margin_frequency == pytest.approx(math.pi / H, rel=1e-12)
            g = _crossing(lambda g, a=axis, s=sensor: _rho(a, s, g), 1.0, 1e3)
            # bisection to 1e-15 relative, Brent on the loci to 1e-13: agreement to 1e-9
            assert m.gain_margin == pytest.approx(g, rel=1e-9)
            phi = _crossing(lambda p, a=axis, s=sensor: _rho(a, s, np.exp(-1j * math.radians(p))), 0.0, 180.0)
            assert abs(m.phase_margin) == pytest.approx(phi, rel=1e-8)
            # not the actuator's loop (at z = -1 the attitude's term vanishes: the rate's band-edge gain
            # margin is the actuator's there)
            assert abs(m.phase_margin - actuators.loops[axis].phase_margin) > 1.0
    both = margins.margins(two_sensor, op, ["bus.attitude[0]", "bus.rate[0]"])
    Phi, Gam = _axis(0)
    K = np.array([[KP[0], KD[0]]])
    theta = np.linspace(1e-4, math.pi, 4001)
    eye = np.eye(2)
    zI_Phi = np.exp(1j * theta)[:, None, None] * eye - Phi
    S = np.linalg.inv(eye + np.linalg.solve(zI_Phi, np.broadcast_to(Gam, (theta.size, 2, 1))) @ K)
    alpha = 1 / np.max(_mu_two_scalars(S - eye / 2))
    # ours refined between grid points of its own: at or below the dense grid's by its quadratic error
    assert alpha * (1 - 1e-4) <= both.multi_loop_disk_margin <= alpha * (1 + 1e-9)
    assert both.multi_loop_disk_margin <= min(m.disk_margin for m in both.loops) * (1 + 1e-9)


def test_sensor_breaks_of_a_block_firing_every_third_tick(compile_plant):
    """The PD every 3 base ticks (a hyper-period of 3 ticks, one sample per break, the perturbation
    seen at the firing tick only): the margins at each sensor are those of the loop sampled at 3 h,
    the gain and the phase on the reading at which its closed loop, written here, reaches the circle."""
    plant = compile_plant(_two_sensor_craft(3))
    got = margins.margins(plant, linear.OperatingPoint.nominal(plant), ["bus.attitude[1]", "bus.rate[1]"])
    assert got.dt == pytest.approx(3 * H, rel=1e-12) and got.stable
    for sensor, m in enumerate(got.loops):
        assert m.samples == 1
        g = _crossing(lambda g, s=sensor: _rho(1, s, g, 3 * H), 1.0, 1e3)
        assert m.gain_margin == pytest.approx(g, rel=1e-9)  # as in the single-rate loop above
        phi = _crossing(lambda p, s=sensor: _rho(1, s, np.exp(-1j * math.radians(p)), 3 * H), 0.0, 180.0)
        assert abs(m.phase_margin) == pytest.approx(phi, rel=1e-8)


def test_bad_sensor_labels_are_user_errors(two_sensor, compile_plant, capsys):
    """Unknown labels, plant outputs no block reads, a sensor outside the loops, one read at two rates:
    PlantError (one line, exit 2 on the command line)."""
    op = linear.OperatingPoint.nominal(two_sensor)
    monitor = Block("monitor", "gain", 2 * H, ("bus.attitude[0]",), (), {"gain": [[1.0]]})
    two_rates = compile_plant(
        replace(_two_sensor_craft(), name="pd_rates", blocks=(*_two_sensor_craft().blocks, monitor))
    )
    with pytest.raises(PlantError, match=r"read at different rates \(acs every 1 ticks, monitor every 2 ticks\)"):
        margins.margins(two_rates, linear.OperatingPoint.nominal(two_rates), ["bus.attitude[0]"])
    with pytest.raises(PlantError, match="not a block output .* nor a plant output"):
        margins.margins(two_sensor, op, ["bus.nothing[0]"])
    with pytest.raises(PlantError, match="no sampled block reads"):
        margins.margins(two_sensor, op, ["bus.position"])
    # unknown; read by no block; read through a quantiser into a mode logic whose gain on it is zero at night (no loop)
    for label in ("bus.nothing", "haloe.los", "haloe.sun[2]"):
        assert main(["margins", "--generated", str(GENERATED), "--loop", label, "--quiet"]) == 2
        err = capsys.readouterr().err.strip()
        assert label in err and len(err.splitlines()) == 1, err


def test_uars_margins_at_the_sensors_command(uars_plant, capsys):
    """`csi margins --sensors` on UARS: the attitude and rate-error readings of the wheel loops, stable;
    all loops (actuators and sensors) within the bench's 1 s."""
    assert main(["margins", "--generated", str(GENERATED), "--sensors", "--quiet"]) == 0
    out = capsys.readouterr().out
    assert all(f"bus.attitude[{i}]" in out and f"bus.rate_error[{i}]" in out for i in range(3))
    assert "all 6 sensors together" in out and "stable" in out and "UNSTABLE" not in out
    op = linear.OperatingPoint.nominal(uars_plant)
    got = margins.margins(uars_plant, op, ["acs.output"], at_sensors=True)
    assert [m.loop for m in got.loops][:3] == [f"acs.output[{i}]" for i in range(3)] and len(got.loops) == 9
    assert "all 9 breaks together" in got.format()


# -------------------------------------------------------------------------- requirements at sensors (tuning)

# acs.gain is 3 x 6 ([-kp I, -kd I]), stored by columns: [0] is -kp of roll, [9] -kd of roll
KP_ROLL, KD_ROLL = "acs.gain[0]", "acs.gain[9]"


@pytest.mark.parametrize("quantity", list(ft.QUANTITIES))
def test_margin_gradients_at_sensors_equal_central_differences(two_sensor, quantity):
    """At both sensors of the roll axis: the derivative through the sensed update's graph (the loop's b, c
    and D of the reading, `sensed_update` differentiated once more) and the tick Jacobians (the inertia:
    expm's Fréchet derivative) against Richardson-extrapolated central differences of the refined margins
    (`test_margins_tuning._fd`: its noise ~1e-9 relative), 1e-6 relative."""
    op = linear.OperatingPoint.nominal(two_sensor)
    labels = [KP_ROLL, KD_ROLL, "bus.inertia_xx", "bus.inertia_yy"]
    attr = ft.QUANTITIES[quantity][1]
    moved = 0
    for loop in ("bus.attitude[0]", "bus.rate[0]"):
        got = ft.margin_sensitivities(two_sensor, op, loop, quantity, labels)
        assert got.loop == loop and math.isfinite(got.value)

        def value(o, loop=loop):
            result = margins.margins(two_sensor, o, [loop])
            return result.loop_spectral_radius if attr is None else getattr(result.loops[0], attr)

        for lab, d in zip(labels, got.derivative):
            # abs: 1e-9 of the quantity (inertia_yy does not reach roll: its derivative is 0)
            assert d == pytest.approx(_fd(two_sensor, op, lab, value), rel=1e-6, abs=1e-9 * got.value), (loop, lab)
        moved += np.count_nonzero(np.abs(got.derivative) > 1e-6)
    # every quantity moves with some gain at one of the sensors at least (|T| at the attitude sensor peaks at
    # DC, where it is 1 whatever the gains: the loop through it has an integrator)
    assert moved >= 2


def test_tuning_against_margins_at_sensors(two_sensor):
    """The roll PD tuned for the largest disk margin at the attitude sensor with the disk margin at the
    rate sensor >= 1.84 (1.817 at the start: violated, and restored): IPOPT converges, the requirement
    binds (recomputed by `margins` at the tuned gains), kp sits on its bound, and kd is a KKT point: with
    one free variable and one active requirement, the objective's and the requirement's slopes in kd
    have the same sign (a multiplier >= 0)."""
    op = linear.OperatingPoint.nominal(two_sensor)
    result = ft.tune(
        two_sensor,
        op,
        [(KP_ROLL, -40.0, -0.5), (KD_ROLL, -200.0, -5.0)],
        [ft.MarginTerm("bus.attitude[0]", "disk_margin", -1.0)],
        [ft.Requirement("bus.rate[0]", "disk_margin", 1.84)],
    )
    assert result.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level") and result.met
    assert not result.feasible_start and result.values_initial[0] < 1.84
    assert result.tuned[0] == pytest.approx(-0.5, abs=1e-6)
    tuned = replace(op, p=op.p.copy())
    tuned.p[[two_sensor.parameters.scalar_index(KP_ROLL), two_sensor.parameters.scalar_index(KD_ROLL)]] = result.tuned
    after = margins.margins(two_sensor, tuned, ["bus.attitude[0]", "bus.rate[0]"])
    # IPOPT's constraint tolerance (1e-8, scaled by the bound)
    assert after.loop("bus.rate[0]").disk_margin == pytest.approx(1.84, rel=1e-7)
    assert -after.loop("bus.attitude[0]").disk_margin == pytest.approx(result.objective_tuned, rel=1e-9)
    assert result.objective_tuned < result.objective_initial - 0.3
    slope_f = ft.margin_sensitivities(two_sensor, tuned, "bus.attitude[0]", "disk_margin", [KD_ROLL]).derivative
    slope_g = ft.margin_sensitivities(two_sensor, tuned, "bus.rate[0]", "disk_margin", [KD_ROLL]).derivative
    assert np.sign(-slope_f[0]) == np.sign(slope_g[0]) != 0


def test_a_requirement_on_a_margin_with_no_crossing_is_refused(two_sensor):
    """Inside 0.8 to 3.2 Hz the rate sensor's locus never crosses the unit circle (its crossover is at
    0.14 Hz): its phase margin there is inf, which no requirement can hold: PlantError before IPOPT."""
    op = linear.OperatingPoint.nominal(two_sensor)
    band = (2 * math.pi * 0.8, 2 * math.pi * 3.2)
    assert margins.margins(two_sensor, op, ["bus.rate[0]"], band).loops[0].phase_margin == math.inf
    with pytest.raises(
        PlantError, match=r"phase_margin at bus.rate\[0\] is inf at the start: no crossing there inside"
    ):
        ft.tune(
            two_sensor,
            op,
            [(KD_ROLL, -200.0, -5.0)],
            (),
            [ft.Requirement("bus.rate[0]", "phase_margin", 30.0)],
            band=band,
        )


@pytest.mark.parametrize(
    ("require", "match"),
    [
        ("disk_margin@bus.rat[0]>=0.5", "nor a plant output"),  # unknown
        ("phase_margin@haloe.los[0]>=30", "no sampled block reads"),  # a plant output no block reads
        ("gain_margin@haloe.sun[2]>=2", "no loop to break there"),  # HALOE at night: its mode's gains are 0
        ("disk_margin@bus.attitude>=0.5", "has 3 loops"),  # a vector: which of its loops?
    ],
)
def test_csi_tune_bad_sensor_requirements_are_one_line_exit_2(uars_plant, capsys, require, match):
    """A requirement at a label that is no sensor, at a plant output outside the loops, or at a vector:
    one line naming it, exit 2 (before any optimisation)."""
    argv = ["tune", "all-payloads", "--generated", str(GENERATED), "--quiet", "--domain", "frequency"]
    argv += ["--signal", "haloe.los_angle[1]", "--line", "mls_disturbance.torque[1]=0.5:0.2"]
    argv += ["--tune", "acs.gain[4]=20:800", "--require", require]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and require.partition("@")[2].partition(">")[0] in err and "\n" not in err, err
    assert "Traceback" not in err
