"""Constrained tuning with IPOPT: exact margin and objective gradients against central differences,
a tuned loop that meets its requirement, refusals of bad input and of an unstable start."""

from __future__ import annotations

import dataclasses
import math

import control
import models
import numpy as np
import pytest
from conftest import GENERATED
from test_margins import H, _pd_craft

from csisynth.analysis import environment as env
from csisynth.analysis import frequency_tuning as ft
from csisynth.analysis import jitter, linear, margins, sensitivity
from csisynth.api import linear as linear_api
from csisynth.cli.main import main
from csisynth.modelgen.contract.errors import UsageError
from csisynth.modelgen.description.spec import Block
from csisynth.runtime.plant import PlantError

# acs.gain is 3 x 6, stored by columns: [0] is -kp of roll, [9] -kd of roll
KP_ROLL, KD_ROLL = "acs.gain[0]", "acs.gain[9]"


@pytest.fixture(scope="module")
def pd_plant(compile_plant):
    return compile_plant(_pd_craft())


def _richardson(g, h):
    """d/dt g(t) at 0 by central differences at steps h and h/2, Richardson-extrapolated: truncation
    O(h⁴) (~1e-12 relative at h = 2e-3), and the margins' evaluation noise (~1e-12 relative: modal sums,
    a peak refined to ~1e-8 of its frequency) divided by h: ~1e-9. Plain central differences at 1e-5
    would see that noise at 1e-7 and their truncation at 1e-10: not enough margin for a 1e-6 check."""

    def central(step):
        return (g(step) - g(-step)) / (2 * step)

    return (4 * central(h / 2) - central(h)) / 3


def _fd(plant, op, label, f, rel=2e-3):
    j = plant.parameters.scalar_index(label)

    def g(step):
        p = op.p.copy()
        p[j] += step
        return f(dataclasses.replace(op, p=p))

    return _richardson(g, rel * max(1.0, abs(op.p[j])))


@pytest.mark.parametrize("quantity", list(ft.QUANTITIES))
def test_margin_gradients_equal_central_differences(pd_plant, quantity):
    """Gains of the block (in the update) and an inertia (in the ode, through expm's Fréchet
    derivative): the envelope-theorem derivative against differences of the refined margin."""
    op = linear.OperatingPoint.nominal(pd_plant)
    labels = [KP_ROLL, KD_ROLL, "bus.inertia_xx", "bus.inertia_yy"]
    got = ft.margin_sensitivities(pd_plant, op, "acs.output[0]", quantity, labels)
    attr = ft.QUANTITIES[quantity][1]

    def value(o):
        result = margins.margins(pd_plant, o, ["acs.output[0]"])
        return result.loop_spectral_radius if attr is None else getattr(result.loops[0], attr)

    for lab, d in zip(labels, got.derivative):
        fd = _fd(pd_plant, op, lab, value)
        # 1e-6 relative to the quantity's scale (|d| alone may be 0: inertia_yy does not reach roll)
        assert d == pytest.approx(fd, rel=1e-6, abs=1e-9 * got.value)
    # the spectral radius is the slowest closed-loop mode's, pitch's here: only the pitch inertia moves it
    assert np.count_nonzero(np.abs(got.derivative) > 1e-6) >= (1 if quantity == "spectral_radius" else 2)


SINGLE_RATE = (
    Block(
        "acs",
        "gain",
        H,
        ("bus.attitude", "bus.rate"),
        ("rw_x.torque", "rw_y.torque"),
        {"gain": [[2.0, 0.0, 0.0, 40.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0, 40.0, 0.0]]},
    ),
    Block("yaw", "gain", H, ("bus.attitude[2]", "bus.rate[2]"), ("bus.torque[2]",), {"gain": [[-2.0, -40.0]]}),
    Block(
        "damper",
        "gain",
        H,
        ("gimbal.rate",),
        ("gimbal.axis0.torque", "gimbal.axis1.torque"),
        {"gain": [[-0.5, 0.0], [0.0, -0.5]]},
    ),
)


def test_objective_and_requirement_gradients_on_a_flexible_craft(compile_plant):
    """The observatory (flexible boom and array) under single-rate loops: the problem IPOPT sees, a
    jitter term (exact, `sensitivity`) plus a disk margin, and a requirement on a peak; its gradient in
    the scaled parameters against central differences (1e-6 relative)."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=SINGLE_RATE))
    op = linear.OperatingPoint.nominal(plant)
    labels = ("acs.gain[0]", "damper.gain[0]", "boom.damping[0]")
    terms = (
        ft.JitterTerm("damper.output[1]", "antenna_los.los_angle[0]", jitter.Weight("rpe", window=2.0), 1.0, 1e3),
        ft.MarginTerm("damper.output[0]", "disk_margin", -1.0),
    )
    reqs = (ft.Requirement("acs.output[0]", "peak_sensitivity", 3.0),)
    cols = [plant.parameters.scalar_index(lab) for lab in labels]
    scale = np.abs(op.p[cols])
    x0 = op.p[cols] / scale
    jitter_only = ft._Problem(plant, op, labels, terms[:1], (), scale)
    margins_only = ft._Problem(plant, op, labels, terms[1:], reqs, scale)
    problem = ft._Problem(plant, op, labels, terms, reqs, scale)
    f, df, _, jac = problem.evaluate(x0)
    fj, dfj, _, _ = jitter_only.evaluate(x0)
    term = terms[0]
    chain = sensitivity.sensitivities(plant, op, term.input, term.output, term.weight, labels, term.q).chain
    fm, dfm, _, jacm = margins_only.evaluate(x0)
    np.testing.assert_allclose([f, *df], [fj + fm, *(dfj + dfm)], rtol=1e-12)
    np.testing.assert_allclose(jac, jacm, rtol=1e-12)
    for i in range(len(labels)):
        e = np.eye(len(labels))[i]
        # the jitter term is exact for the frequency grid frozen at its point (`sensitivity.Chain`);
        # central differences at 1e-5 of that σ(p) (its test's convention; rounding noise ~1e-10)
        fd_j = (chain(jitter_only.point(x0 + 1e-5 * e).p) - chain(jitter_only.point(x0 - 1e-5 * e).p)) / 2e-5
        assert dfj[i] == pytest.approx(1e3 * fd_j, rel=1e-6, abs=1e-9 * abs(fj))
        # each evaluation re-chooses the grid: the value IPOPT sees agrees with that gradient to ~1e-3
        fd_regridded = (jitter_only.evaluate(x0 + 1e-5 * e)[0] - jitter_only.evaluate(x0 - 1e-5 * e)[0]) / 2e-5
        assert dfj[i] == pytest.approx(fd_regridded, rel=1e-3, abs=1e-9 * abs(fj))
        fd_m = _richardson(lambda t, e=e: margins_only.evaluate(x0 + t * e)[0], 2e-3)
        fd_v = _richardson(lambda t, e=e: margins_only.evaluate(x0 + t * e)[2][0], 2e-3)
        # abs: the boom damping barely moves the wheel loop's peak (1e-8): there the noise decides
        assert dfm[i] == pytest.approx(fd_m, rel=1e-6, abs=1e-9 * abs(fm))
        assert jacm[0, i] == pytest.approx(-fd_v, rel=1e-6, abs=1e-9)  # the slack of "<=": bound - value
    assert np.count_nonzero(df) == len(labels)


def test_directions_are_evaluated_once_a_point_only_where_the_jacobians_are_affine(compile_plant):
    """`_Problem` keeps the tick Jacobians' derivatives of its first x when CasADi proves them independent
    of the tuned parameters (block gains of linear laws, a modal damping), not for a parameter they hold
    nonlinearly (a modal frequency). Evaluated at a second x after the first, it agrees with a problem
    evaluated there first (same operations: 1e-12 relative), and its gradients still match central
    differences of what it evaluates."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=SINGLE_RATE))
    op = linear.OperatingPoint.nominal(plant)
    gains = ("acs.gain[0]", "acs.gain[6]", "damper.gain[0]")
    index = plant.parameters.scalar_index
    assert ft._affine_in(plant, tuple(index(lab) for lab in gains))
    # a modal damping enters A as 2 ζ ω (affine); a modal frequency as ω² (not), and so with a gain
    assert ft._affine_in(plant, (index("boom.damping[0]"),))
    assert not ft._affine_in(plant, (index("boom.frequency[0]"),))
    assert not ft._affine_in(plant, (index("acs.gain[0]"), index("boom.frequency[0]")))
    environment = env.Environment(lines=(env.Line("bus.torque[0]", 0.37, 0.01),))
    terms = (ft.EnvironmentTerm("antenna_los.los_angle[0]", environment, jitter.Weight("rpe", window=2.0)),)
    reqs = (ft.Requirement("acs.output[0]", "disk_margin", 0.5),)
    cols = [index(lab) for lab in gains]
    scale = np.abs(op.p[cols])
    x0, x1 = op.p[cols] / scale, op.p[cols] / scale * np.array([1.1, 0.9, 1.2])
    kept = ft._Problem(plant, op, gains, terms, reqs, scale)
    kept.evaluate(x0)
    first = kept._directions
    moved = kept.evaluate(x1)
    assert kept._directions is first  # not evaluated again at x1
    fresh = ft._Problem(plant, op, gains, terms, reqs, scale).evaluate(x1)
    for a, b in zip(moved, fresh):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=0)
    for i in range(len(gains)):
        e = np.eye(len(gains))[i]
        fd_v = _richardson(lambda t, e=e: kept.evaluate(x1 + t * e)[2][0], 2e-3)
        # the slack of ">=": value - bound; abs: the damper's gain barely moves the roll wheel's margin
        # (5e-5), where the margin's evaluation noise (~1e-12 of 0.5) over the step (1e-3) decides
        assert moved[3][0, i] == pytest.approx(fd_v, rel=1e-6, abs=1e-9)


def test_tuning_maximises_a_disk_margin_under_a_peak_requirement(pd_plant):
    """Roll kp, kd tuned for the largest disk margin with |T| <= 1.3: IPOPT converges, the requirement
    holds, and the optimum is a KKT point (kp on its bound, the margin stationary in kd)."""
    op = linear.OperatingPoint.nominal(pd_plant)
    result = ft.tune(
        pd_plant,
        op,
        [(KP_ROLL, -40.0, -0.5), (KD_ROLL, -200.0, -5.0)],
        [ft.MarginTerm("acs.output[0]", "disk_margin", -1.0)],
        [ft.Requirement("acs.output[0]", "peak_complementary", 1.3)],
    )
    # IPOPT stops at its acceptable level when the last steps reach the margin's evaluation noise (~1e-12):
    # whether it reports "succeeded" depends on round-off (main 20e90cb, this venv: acceptable, 49
    # iterations); optimality is checked below instead (kp on its bound, the margin stationary in kd)
    assert result.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert result.met and result.feasible_start
    assert result.objective_tuned < result.objective_initial - 0.2
    assert result.tuned[0] == pytest.approx(-0.5, abs=1e-6)
    tuned = dataclasses.replace(op, p=op.p.copy())
    tuned.p[[pd_plant.parameters.scalar_index(KP_ROLL), pd_plant.parameters.scalar_index(KD_ROLL)]] = result.tuned
    g = ft.margin_sensitivities(pd_plant, tuned, "acs.output[0]", "disk_margin", [KP_ROLL, KD_ROLL]).derivative
    assert g[0] > 0  # gain[0] = -kp up towards 0 would raise the margin further: its upper bound holds it
    # stationary in kd: the scaled gradient at IPOPT's tolerance (1e-8, the margin ~1.9)
    assert abs(g[1] * result.tuned[1]) < 1e-5 * abs(result.objective_tuned)
    assert "acs.gain[9]" in result.format()


def test_bad_tuning_input_and_unstable_start(pd_plant):
    op = linear.OperatingPoint.nominal(pd_plant)
    margin = [ft.MarginTerm("acs.output[0]", "disk_margin", -1.0)]
    with pytest.raises(PlantError, match=r"lower -1 > upper -2"):
        ft.tune(pd_plant, op, [(KP_ROLL, -1.0, -2.0)], margin)
    with pytest.raises(PlantError, match="unknown parameter"):
        ft.tune(pd_plant, op, [("acs.gian[0]", -1.0, 1.0)], margin)
    with pytest.raises(PlantError, match="outside its bounds"):
        ft.tune(pd_plant, op, [(KP_ROLL, 1.0, 2.0)], margin)
    with pytest.raises(PlantError, match="unknown requirement"):
        ft.Requirement("acs.output[0]", "disk", 0.5)
    # a requirement is at one loop: an actuator or a sensor, scalar (`test_margins_sensors` for the others)
    for loop, match in (("bus.rate", r"'bus.rate' has 3 loops"), ("bus.rat[0]", "nor a plant output")):
        with pytest.raises(PlantError, match=match):
            ft.tune(pd_plant, op, [(KP_ROLL, -40.0, -0.5)], margin, [ft.Requirement(loop, "disk_margin", 0.5)])
    # roll's gain margin is 2 J / (kd h) = 20.8: kd x 25 is past it
    p = op.p.copy()
    p[pd_plant.parameters.scalar_index(KD_ROLL)] *= 25
    with pytest.raises(PlantError, match="starting point is unstable"):
        ft.tune(
            pd_plant,
            dataclasses.replace(op, p=p),
            [(KP_ROLL, -40.0, -0.5)],
            margin,
            [ft.Requirement("acs.output[0]", "disk_margin", 0.5)],
        )


def test_quantisation_noise_asked_of_a_model_without_a_sampled_quantiser_is_refused(pd_plant):
    """`tune_frequency(..., quantisation=True)` (`csi tune --quantisation`) on a model with no sampled
    quantiser would add nothing: refused in one line (a UsageError, exit 2), before any tuning."""
    environment = env.Environment(lines=(env.Line("bus.torque[0]", 0.37, 0.01),))
    with pytest.raises(UsageError, match="has no sampled quantiser"):
        linear_api.tune_frequency(
            pd_plant, "bus.attitude[0]", [f"{KP_ROLL}=-40:-0.5"], environment, quantisation=True, max_iter=1
        )


def test_sampled_loop_jitter_under_an_environment_and_its_gradient(compile_plant):
    """The RMS of the sampled closed loop's line-of-sight RPE under a PSD and a line at the bus torque:
    its value against `environment.environment_jitter` of the same discrete loop (built here from the tick
    maps), its gradient for block gains (update), a damping (ode: Fréchet derivative of the ZOH) against
    central differences of the value on the grid frozen at the start (1e-6 relative)."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=SINGLE_RATE))
    op = linear.OperatingPoint.nominal(plant)
    environment = env.Environment(
        psds=(env.PSD("bus.torque[0]", np.array([1e-3, 0.1, 1.0, 3.0]), np.array([1e-4, 1e-4, 1e-5, 1e-6])),),
        lines=(env.Line("bus.torque[0]", 0.37, 0.01),),
    )
    weight = jitter.Weight("rpe", window=2.0)
    output = "antenna_los.los_angle[0]"
    labels = ("acs.gain[0]", "acs.gain[6]", "damper.gain[0]", "boom.damping[0]")
    got = ft.sampled_jitter(plant, op, output, environment, weight, labels)
    maps = linear.tick_maps(plant, op, ["bus.torque[0]"], [output])
    Phi = maps.transition(0)
    # ξ+ = Φ ξ + Γ w, y = C ξ + D w: the output after the tick's update, the torque held over the tick
    Gam = np.vstack([maps.Bdz @ maps.Fu[0] + maps.Bdu, maps.Fu[0]])
    C = np.hstack([maps.Cx + maps.Dz @ maps.Fx[0], maps.Dz @ maps.Fz[0]])
    D = maps.Dz @ maps.Fu[0] + maps.Du
    loop = control.ss(Phi, Gam, C, D, plant.base_tick, inputs=["bus/torque[0]"], outputs=["y"])
    # the environment module interpolates |H|² G by splines, sampled_jitter by hats on the same kind of grid
    assert got.value == pytest.approx(env.environment_jitter(loop, "y", environment, weight).rms, rel=1e-3)
    frozen = np.linalg.eigvals(Phi)
    for lab, d in zip(labels, got.derivative):
        fd = _fd(
            plant,
            op,
            lab,
            lambda o: ft.sampled_jitter(plant, o, output, environment, weight, grid_modes=frozen).value,
            rel=1e-4,
        )
        # abs: the roll rate gain's derivative is 1/300 of the largest; the differences' noise (~1e-12 of σ
        # over a step of 1e-4) decides there
        assert d == pytest.approx(fd, rel=1e-6, abs=1e-6 * np.max(np.abs(got.derivative)))
    assert np.all(got.derivative != 0)


def test_tune_frequency_lowers_the_sampled_loop_jitter_under_a_disk_margin(compile_plant):
    """`cs.api.linear.tune_frequency` on the observatory's single-rate loops: the gimbal damper's gain and
    the roll gains tuned against the antenna's RPE under a bus-torque PSD, with the roll loop's disk margin
    kept >= 0.8. The tuned objective is recomputed here independently (`environment.environment_jitter`
    of the discrete loop at the tuned values), the requirement checked on `margins` after."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=SINGLE_RATE))
    environment = env.Environment(
        psds=(env.PSD("bus.torque[0]", np.array([1e-3, 0.1, 1.0, 3.0]), np.array([1e-4, 1e-4, 1e-5, 1e-6])),)
    )
    output = "antenna_los.los_angle[0]"
    got = linear_api.tune_frequency(
        plant,
        output,
        ["damper.gain[0]=-5:-0.05", "acs.gain[0]=0.5:20", "acs.gain[6]=5:400"],
        environment,
        requirements=["disk_margin@acs.output[0]>=0.8"],
        max_iter=40,
    )
    t = got.tuning
    assert t.met and t.objective_tuned < 0.9 * t.objective_initial
    assert got.margins_tuned.loop("acs.output[0]").disk_margin >= 0.8 * (1 - 1e-6)
    op = linear.OperatingPoint.nominal(plant)
    tuned = dataclasses.replace(op, p=got.tuned_vector(plant))
    maps = linear.tick_maps(plant, tuned, ["bus.torque[0]"], [output])
    Gam = np.vstack([maps.Bdz @ maps.Fu[0] + maps.Bdu, maps.Fu[0]])
    C = np.hstack([maps.Cx + maps.Dz @ maps.Fx[0], maps.Dz @ maps.Fz[0]])
    D = maps.Dz @ maps.Fu[0] + maps.Du
    loop = control.ss(maps.transition(0), Gam, C, D, plant.base_tick, inputs=["bus/torque[0]"], outputs=["y"])
    weight = jitter.Weight("rpe", window=2.0)
    # the two quadratures (hats here, splines there) of the same loop: 1e-3 (as above)
    assert t.objective_tuned == pytest.approx(env.environment_jitter(loop, "y", environment, weight).rms, rel=1e-3)
    text = got.format(plant)
    assert "--set damper.gain[0]=" in text and "gain = [[" in text and "margins after:" in text


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--tune", "acs.gain[0]=400:20"], "LOWER < UPPER"),
        (["--tune", "acs.gian[0]=20:400"], "acs.gian"),
        (["--require", "disk_margin@acs.output[7]>=0.5"], "acs.output"),
        (["--require", "disk_margins@acs.output[1]>=0.5"], "unknown requirement"),
        (["--require", "disk_margin@acs.output[1]<=0.5"], "bounded with >="),
        (["--require", "sad_drive.output>=0.5"], "QUANTITY@LOOP"),
        (["--metric", "peak_to_peak"], "time-domain peak"),
    ],
)
def test_csi_tune_frequency_bad_input_is_one_line_exit_2(uars_plant, capsys, tmp_path, argv, match):
    psd = tmp_path / "sad.psd"
    psd.write_text("0.001 1e-4\n1.0 1e-4\n")
    base = ["tune", "all-payloads", "--generated", str(GENERATED), "--quiet", "--domain", "frequency"]
    base += ["--signal", "haloe.los_angle[0]", "--psd", f"sad_disturbance.torque[0]={psd}"]
    if "--tune" not in argv:
        base += ["--tune", "acs.gain[0]=20:400"]
    assert main([*base, *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert match in err and "\n" not in err and "Traceback" not in err


def test_csi_tune_bad_environments_are_one_line_exit_2(uars_plant, capsys, tmp_path):
    base = ["tune", "all-payloads", "--generated", str(GENERATED), "--quiet", "--signal", "haloe.los_angle[0]"]
    base += ["--tune", "acs.gain[0]=20:400"]
    bad = tmp_path / "bad.psd"
    for table, match in (("1.0 1e-4\n0.5 1e-4\n", "strictly increasing"), ("0.1 1e-4\n1.0 -1e-4\n", "negative")):
        bad.write_text(table)
        assert main([*base, "--domain", "frequency", "--psd", f"sad_disturbance.torque[0]={bad}"]) == 2
        assert match in capsys.readouterr().err
    assert main([*base, "--domain", "frequency", "--line", "sad_disturbance.torque[0]=fast"]) == 2
    assert "INPUT=FREQUENCY_HZ:AMPLITUDE" in capsys.readouterr().err
    assert main([*base, "--domain", "frequency", "--line", "nowhere.torque=0.5:1"]) == 2
    assert "nowhere" in capsys.readouterr().err
    for flag in (["--require", "disk_margin@acs.output[1]>=0.5"], ["--quantisation"]):
        assert main([*base, *flag]) == 2
        assert "need --domain frequency" in capsys.readouterr().err


def test_gain_and_phase_margin_gradients_at_interior_crossings_on_uars(uars_plant):
    """UARS's pitch loop: the gain margin's crossing (Im L = 0 at 3.7 Hz, inside the band) and the phase
    margin's (|L| = 1 at 0.012 Hz) both move with the gains; the implicit-function derivative against
    central differences of the refined margins (1e-6 relative, as above)."""
    op = linear.OperatingPoint.nominal(uars_plant)
    labels = ["acs.gain[4]", "acs.gain[13]"]  # pitch kp, kd
    for quantity in ("gain_margin", "phase_margin"):
        got = ft.margin_sensitivities(uars_plant, op, "acs.output[1]", quantity, labels)
        m = margins.margins(uars_plant, op, ["acs.output[1]"]).loops[0]
        assert m.gain_margin_frequency < 0.99 * np.pi / uars_plant.base_tick  # not at the band edge
        attr = ft.QUANTITIES[quantity][1]
        for lab, d in zip(labels, got.derivative):
            fd = _fd(
                uars_plant,
                op,
                lab,
                lambda o, attr=attr: getattr(margins.margins(uars_plant, o, ["acs.output[1]"]).loops[0], attr),
            )
            assert d == pytest.approx(fd, rel=1e-6, abs=1e-9 * abs(got.value))
        assert np.all(got.derivative != 0)


def test_robust_tuning_minimises_the_worst_point_and_meets_requirements_at_each(compile_plant):
    """Two operating points (the boom's first mode damped 1 % and 0.2 %): the worst-case tuning's objective
    is the larger of the two sampled-loop jitters recomputed here at the tuned values, every point meets
    the disk-margin requirement, and the worst case is no better than the tuning for the worse point alone."""
    plant = compile_plant(models.observatory(kinematic=False, damping=0.01, blocks=SINGLE_RATE))
    environment = env.Environment(
        psds=(env.PSD("bus.torque[0]", np.array([1e-3, 0.1, 1.0, 3.0]), np.array([1e-4, 1e-4, 1e-5, 1e-6])),)
    )
    output, weight = "antenna_los.los_angle[0]", jitter.Weight("rpe", window=2.0)
    bounds = ["damper.gain[0]=-5:-0.05", "acs.gain[6]=5:400"]
    points = [["boom.damping[0]=0.01"], ["boom.damping[0]=0.002"]]
    reqs = ["disk_margin@acs.output[0]>=0.8"]
    got = linear_api.tune_frequency(
        plant, output, bounds, environment, requirements=reqs, operating_points=points, max_iter=40
    )
    assert got.tuning.met
    values = []
    for overrides in points:
        point = dataclasses.replace(linear_api.operating_point(plant, overrides), p=got.tuned_vector(plant))
        point.p[plant.parameters.scalar_index("boom.damping[0]")] = float(overrides[0].split("=")[1])
        values.append(ft.sampled_jitter(plant, point, output, environment, weight).value)
        assert margins.margins(plant, point, ["acs.output[0]"]).loops[0].disk_margin >= 0.8 * (1 - 1e-6)
    assert got.tuning.objective_tuned == pytest.approx(max(values), rel=1e-9)
    alone = linear_api.tune_frequency(
        plant, output, bounds, environment, requirements=reqs, operating_points=points[1:], max_iter=40
    )
    # IPOPT's tolerance (1e-8 of the scaled objective) apart, the worst case cannot beat the worse point's optimum
    assert got.tuning.objective_tuned >= alone.tuning.objective_tuned * (1 - 1e-6)


@pytest.mark.parametrize("quantisation", [False, True])
def test_csi_tune_takes_the_descriptions_environment_by_default(uars_plant, capsys, quantisation):
    """Without --psd and --line, `csi tune --domain frequency` tunes against the description's
    [[environment]] (UARS: the MLS scan's lines): its starting objective is the sampled-loop RPE under
    that environment, evaluated here (`sampled_jitter`), and --band reaches the margins it prints. The
    surrogates' line says the fine sensor's quantisation noise is left out, or with --quantisation that it
    is in the environment (at the nominal state, night, the fine-track loop is open: it reaches no loop and
    the objective is the same)."""
    argv = ["tune", "all-payloads", "--generated", str(GENERATED), "--quiet", "--domain", "frequency"]
    argv += ["--signal", "haloe.los_angle[1]", "--tune", "acs.gain[4]=45:750", "--max-iter", "1"]
    argv += ["--duration", "3", "--band", "0.001:", "--require", "disk_margin@acs.output[1]>=0.6646"]
    assert main([*argv, *(["--quantisation"] if quantisation else [])]) == 0
    out = capsys.readouterr().out
    op = linear.OperatingPoint.nominal(uars_plant)
    want = ft.sampled_jitter(
        uars_plant, op, "haloe.los_angle[1]", linear_api.description_environment(), jitter.Weight("rpe", window=2.0)
    ).value
    start = float(out.split("(sampled loop, environment) ")[1].split(" ->")[0])
    assert start == pytest.approx(want, rel=1e-5)  # printed to 6 significant digits
    assert "margins over the band 0.001 to 3.906 Hz" in out and "EXCLUDED" in out
    noise = "haloe_fine_sensor: unit gain, its quantisation white noise of variance q²/12 = 5.01e-10 in the environment"
    left_out = "haloe_fine_sensor: unit gain (the quantisation, of variance q²/12, left out)"
    assert (noise in out, left_out in out) == (quantisation, not quantisation)


def test_margin_gradients_inside_a_band_equal_central_differences(pd_plant):
    """A band whose lower edge is above roll's disk-margin and |T|-peak frequencies: the maxima over the
    band sit on its edge (a fixed frequency: the derivative at fixed θ), below it the same as without
    a band; both against differences of the band-limited margins (1e-6 relative)."""
    op = linear.OperatingPoint.nominal(pd_plant)
    whole = margins.margins(pd_plant, op, ["acs.output[0]"]).loops[0]
    band = (2 * max(whole.disk_margin_frequency, whole.peak_complementary_frequency), math.inf)
    labels = [KP_ROLL, KD_ROLL, "bus.inertia_xx"]
    for quantity in ("disk_margin", "peak_complementary"):
        got = ft.margin_sensitivities(pd_plant, op, "acs.output[0]", quantity, labels, band)
        m = margins.margins(pd_plant, op, ["acs.output[0]"], band).loops[0]
        at = getattr(m, ft.QUANTITIES[quantity][2])
        assert at == pytest.approx(band[0], rel=1e-12)  # on the edge
        assert got.value != pytest.approx(getattr(whole, ft.QUANTITIES[quantity][1]), rel=1e-3)
        for lab, d in zip(labels, got.derivative):
            fd = _fd(
                pd_plant,
                op,
                lab,
                lambda o, q=quantity: getattr(
                    margins.margins(pd_plant, o, ["acs.output[0]"], band).loops[0], ft.QUANTITIES[q][1]
                ),
            )
            assert d == pytest.approx(fd, rel=1e-6, abs=1e-9 * got.value)
        assert np.count_nonzero(got.derivative) == len(labels)
