"""Closed-form cases: hub-appendage coupled frequency, and the second-order terms."""

from __future__ import annotations

import math

import numpy as np
import pytest

from csisynth.modelgen.description.spec import FlexibleBody, Joint, RigidBody, Spacecraft
from csisynth.modelgen.structure.modal import ModalData, from_lumped_masses


def _oscillation_frequencies(A: np.ndarray) -> np.ndarray:
    lam = np.linalg.eigvals(A)
    return np.sort(np.abs(lam.imag[lam.imag > 1e-9]))


def test_single_mode_appendage_on_free_hub(compile_plant):
    """J th'' + l eta'' = 0 and l th'' + eta'' + w^2 eta = 0 give w_c / sqrt(1 - l^2 / J),
    J the rigid inertia of hub plus appendage about the axis (translation decoupled:
    no first moment and no translational participation)."""
    J_hub, J_app, l, f = 300.0, 50.0, 6.0, 0.5
    modal = ModalData(
        frequency=np.array([f]),
        damping=np.array([0.0]),
        mass=20.0,
        first_moment=np.zeros(3),
        inertia=np.diag([10.0, 10.0, J_app]),
        translation_participation=np.zeros((3, 1)),
        rotation_participation=np.array([[0.0], [0.0], [l]]),
        node_names=("root",),
        node_positions=np.zeros((1, 3)),
        node_translation=np.zeros((1, 3, 1)),
        node_rotation=np.zeros((1, 3, 1)),
    )
    hub = RigidBody("bus", 500.0, (0.0, 0.0, 0.0), ((400.0, 0, 0), (0, 450.0, 0), (0, 0, J_hub)), {"root": (0, 0, 0)})
    craft = Spacecraft(
        "hub", hub, flexible_bodies=(FlexibleBody("panel", modal),), joints=(Joint("mount", "bus", "root", "panel"),)
    )
    plant = compile_plant(craft)
    p = plant.parameters.nominal()
    A = plant.state_jacobian(0.0, plant.states.nominal(), plant.discrete.nominal(), plant.inputs.nominal(), p)
    freqs = _oscillation_frequencies(A)
    expected = 2 * math.pi * f / math.sqrt(1 - l**2 / (J_hub + J_app))
    assert freqs.shape == (1,)
    # an eigenvalue of an exact Jacobian: only round-off separates the two
    assert freqs[0] == pytest.approx(expected, rel=1e-6)


R, M_TIP, J_HUB, F_N, SPIN = 2.0, 10.0, 40.0, 0.4, 0.6  # m, kg, kg m^2, Hz, rad/s


def _spinning_craft(second_order: bool) -> Spacecraft:
    """Two tip masses of M_TIP/2 at +-R x on a hub spinning about z; one symmetric radial mode."""
    shapes = np.zeros((2, 3, 1))
    shapes[0, 0, 0], shapes[1, 0, 0] = 1.0, -1.0
    modal = from_lumped_masses([M_TIP / 2, M_TIP / 2], [[R, 0, 0], [-R, 0, 0]], shapes, [F_N], 0.0, ("a", "b"))
    hub = RigidBody("bus", 100.0, (0.0, 0.0, 0.0), ((60.0, 0, 0), (0, 70.0, 0), (0, 0, J_HUB)), {"c": (0, 0, 0)})
    return Spacecraft(
        "spinner",
        hub,
        flexible_bodies=(FlexibleBody("rotor", modal),),
        joints=(Joint("mount", "bus", "c", "rotor"),),
        second_order_terms=second_order,
    )


@pytest.mark.parametrize("second_order", [True, False])
def test_second_order_terms_spinning_deformed(compile_plant, second_order):
    """With r = R + u and eta = sqrt(m) u, the hand derivation (Lagrange with the spin
    angle cyclic) gives, at spin rate W:
      steady deflection  u_s = W^2 R / (w_n^2 - W^2)          (centrifugal stretching)
      radial frequency   w^2 = w_n^2 - W^2 + 4 m r^2 W^2 / (J + m r^2)   (r = R + u_s)
    Without second-order terms the mass properties are frozen: u_s = 0 and w = w_n."""
    plant = compile_plant(_spinning_craft(second_order))
    w_n = 2 * math.pi * F_N
    if second_order:
        u_s = SPIN**2 * R / (w_n**2 - SPIN**2)
        r = R + u_s
        w_expected = math.sqrt(w_n**2 - SPIN**2 + 4 * M_TIP * r**2 * SPIN**2 / (J_HUB + M_TIP * r**2))
    else:
        u_s, w_expected = 0.0, w_n
    x = plant.states.vector({"bus.rate": [0.0, 0.0, SPIN], "rotor.eta": math.sqrt(M_TIP) * u_s})
    args = (plant.discrete.nominal(), plant.inputs.nominal(), plant.parameters.nominal())
    xdot = plant.xdot(0.0, x, *args)
    # a relative equilibrium: no modal or rate acceleration (round-off of O(1) terms)
    assert np.max(np.abs(xdot[plant.states.index("rotor.eta_dot")])) < 1e-12
    assert np.max(np.abs(xdot[plant.states.index("bus.rate")])) < 1e-12
    A = plant.state_jacobian(0.0, x, *args)
    keep = [
        plant.states.index("bus.rate[2]"),
        plant.states.index("rotor.eta[0]"),
        plant.states.index("rotor.eta_dot[0]"),
    ]
    others = [i for i in range(plant.states.size) if i not in keep and i >= plant.states.index("bus.velocity[0]")]
    # by symmetry the spin/radial subsystem is decoupled from the other rates and velocities
    assert np.max(np.abs(A[np.ix_(keep, others)])) < 1e-12
    assert np.max(np.abs(A[np.ix_(others, keep)])) < 1e-12
    freqs = _oscillation_frequencies(A[np.ix_(keep, keep)])
    assert freqs.shape == (1,)
    assert freqs[0] == pytest.approx(w_expected, rel=1e-9)
    if second_order:
        # the terms change the frequency by far more than the tolerance
        assert abs(w_expected / w_n - 1) > 1e-2
