"""Small spacecraft built from Python for the tests (the same specs a TOML file gives)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from csisynth.modelgen.description.spec import (
    Disturbance,
    Drive,
    Driver,
    FlexibleBody,
    Instrument,
    Joint,
    RigidBody,
    Spacecraft,
    Wheel,
)
from csisynth.modelgen.structure.modal import from_lumped_masses

EYE = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
# the embedded UARS's inertia about its centre of mass, kg m^2, as its DATASHEET.md gives it (to 1 kg m^2)
UARS_INERTIA_ABOUT_COM = ((39406, -3126, 4640), (-3126, 74822, -109), (4640, -109, 92983))


def lumped_appendage(name: str, n_masses: int, n_modes: int, seed: int, damping: float = 0.0) -> FlexibleBody:
    """A flexible body of random point masses along +y with random (mass-normalised) shapes.

    Its invariants, second-order ones included, are exact for the particle system, so the
    assembled mass matrix is that of a real body."""
    rng = np.random.default_rng(seed)
    masses = rng.uniform(2.0, 6.0, n_masses)
    positions = np.column_stack(
        [rng.uniform(-0.3, 0.3, n_masses), np.linspace(0.5, 4.0, n_masses), rng.uniform(-0.3, 0.3, n_masses)]
    )
    shapes = rng.normal(size=(n_masses, 3, n_modes))
    rotations = 0.2 * rng.normal(size=(n_masses, 3, n_modes))
    freqs = np.sort(rng.uniform(0.2, 3.0, n_modes))
    nodes = tuple(f"n{i}" for i in range(n_masses))
    modal = from_lumped_masses(masses, positions, shapes, freqs, damping, nodes, rotations)
    return FlexibleBody(name, modal)


def observatory(*, kinematic: bool = True, damping: float = 0.0, second_order: bool = False, blocks=()) -> Spacecraft:
    """A bus with a flexible boom, a two-axis gimbaled payload on the boom tip, a second
    flexible body (array) behind a one-axis drive, and two reaction wheels."""
    bus = RigidBody(
        "bus",
        1200.0,
        (0.05, -0.02, 0.1),
        ((900.0, 15.0, -8.0), (15.0, 1100.0, 5.0), (-8.0, 5.0, 800.0)),
        {"boom_root": (0.3, 0.9, 0.1), "array_root": (0.0, -1.0, 0.0), "tip_of_bus": (1.0, 0.0, 0.0)},
    )
    boom = lumped_appendage("boom", 5, 3, seed=1, damping=damping)
    array = lumped_appendage("array", 4, 2, seed=2, damping=damping)
    payload = RigidBody("antenna", 60.0, (0.1, 0.2, 0.3), ((8.0, 0.5, 0.0), (0.5, 6.0, 0.2), (0.0, 0.2, 9.0)))
    scan = Driver("sine", amplitude=0.4, frequency=0.05)
    gimbal_drives = (Drive("kinematic", scan), Drive()) if kinematic else (Drive(), Drive())
    joints = (
        Joint("boom_mount", "bus", "boom_root", "boom"),
        Joint("gimbal", "boom", "n4", "antenna", "revolute", EYE, ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0)), gimbal_drives),
        Joint(
            "sad",
            "bus",
            "array_root",
            "array",
            "revolute",
            ((0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
            ((0.0, 1.0, 0.0),),
            (Drive("dynamic", gear_ratio=100.0, stiffness=2.0e3, damping=5.0 if damping else 0.0),),
        ),
    )
    wheels = (Wheel("rw_x", (1.0, 0.0, 0.0), 0.08, 0.04), Wheel("rw_y", (0.0, 1.0, 0.0), 0.08, 0.04))
    return Spacecraft(
        "observatory",
        bus,
        rigid_bodies=(payload,),
        flexible_bodies=(boom, array),
        joints=joints,
        wheels=wheels,
        instruments=(Instrument("antenna_los", "antenna", (1.0, 0.0, 0.0)),),
        blocks=tuple(blocks),
        second_order_terms=second_order,
    )


def disturbed(craft: Spacecraft) -> Spacecraft:
    """An :func:`observatory` with disturbances at a bus node, a boom node and a node "feed"
    added to the antenna (a rigid body beyond the gimbal on the boom tip)."""
    antenna = replace(craft.rigid_bodies[0], nodes={"feed": (0.2, -0.1, 0.4)})
    return replace(
        craft,
        rigid_bodies=(antenna,),
        disturbances=(
            Disturbance("bus_kick", "bus", "tip_of_bus"),
            Disturbance("boom_kick", "boom", "n2"),
            Disturbance("feed_kick", "antenna", "feed"),
        ),
    )
