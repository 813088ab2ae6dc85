"""What the compiler records about the model for the runtime: blocks, kinematic drivers, flexible bodies."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BlockDescriptor", "DriverDescriptor", "FlexibleBodyDescriptor", "block_switch", "driver_scale"]

# the start time (s) a stepper block's unused pulse slot holds (a pulse that never comes)
STEPPER_IDLE_SLOT = 1e30


def block_switch(block: str) -> str:
    """Label of the parameter that switches the commands of block ``block`` to the plant (1 on, 0 off)."""
    return f"{block}.enabled"


def driver_scale(axis: str) -> str:
    """Label of the parameter that scales the ``steps`` schedule driving joint axis ``axis`` (0 stops it)."""
    return f"{axis}.scale"


@dataclass(frozen=True)
class BlockDescriptor:
    """One controller block of the synthesised system.

    Parameters
    ----------
    name : str
        The block's name (its signals are ``<name>.<signal>``).
    kind : str
        The block kind (``"gain"``, ``"pid"``, ``"stepper"``, ``"mode_logic"`` ...).
    period : float
        Sampling period, s (0: a continuous block).
    ticks : int
        Sampling period in base ticks (period / base_tick; 0 for a continuous block).
    modes : tuple of str
        Mode names of a ``mode_logic`` block, in the order of its mode index; empty otherwise.
    step_time : float
        A ``stepper`` block's pulse length, s (the etd loop integrates its rate pulses in closed form
        between their edges); 0 otherwise.
    delay : float
        An ``analog_delay`` block's delay, s (its interpolated output breaks its slope a delay after
        each base tick: the etd loop splits its steps there); 0 otherwise.
    readings : tuple of str
        A block with discrete states: the scalar labels of the signals it reads at its instants (every
        base tick if ``ticks`` is 0), in the order of its input vector: its slice of the perturbation and
        the readings of the graph ``sensed_update`` (loops broken at sensor outputs); empty otherwise.
    surrogate : str
        The block's linear surrogate in words, which the linear analyses use in its place (the graphs
        ``linear_ode``, ``linear_outputs``, ``linear_update`` and ``sensed_update``); empty for none.
    """

    name: str
    kind: str
    period: float
    ticks: int
    modes: tuple[str, ...] = ()
    step_time: float = 0.0
    readings: tuple[str, ...] = ()
    surrogate: str = ""
    delay: float = 0.0

    @property
    def switch(self) -> str:
        """Label of the parameter that switches the block's commands to the plant (:func:`block_switch`);
        in the parameter table only for a block that drives plant inputs."""
        return block_switch(self.name)


@dataclass(frozen=True)
class DriverDescriptor:
    """One kinematic joint driver (the joint angle a closed-form function of time).

    Parameters
    ----------
    label : str
        The driven joint axis, ``<joint>.axis<i>``.
    kind : str
        ``"sine"`` or ``"steps"`` (a schedule of cycloidal stepper pulses).
    times : tuple of float
        Start times of the pulses within a cycle, s (steps).
    step_time : float
        Duration of one pulse, s (steps).
    period : float
        Repetition period of the schedule, s (0: runs once).
    t0 : float
        Start of the schedule, s.
    """

    label: str
    kind: str
    times: tuple[float, ...]
    step_time: float
    period: float
    t0: float

    @property
    def scale(self) -> str:
        """Label of the parameter that scales a ``steps`` schedule (:func:`driver_scale`)."""
        return driver_scale(self.label)


@dataclass(frozen=True)
class FlexibleBodyDescriptor:
    """The kept modes of one flexible body.

    Parameters
    ----------
    name : str
        The body's name.
    modes : int
        Number of kept elastic modes.
    frequencies_hz : tuple of float
        Their natural frequencies, Hz.
    damping : tuple of float
        Their damping ratios (1).
    """

    name: str
    modes: int
    frequencies_hz: tuple[float, ...]
    damping: tuple[float, ...]
