"""The stepper-motor pulse generator: pulses of a commanded rate or of a schedule, placed
exactly inside the ticks, driving the motor rate of a dynamic drive."""

from __future__ import annotations

import math
from typing import NamedTuple

import casadi as ca
import numpy as np

from csisynth.modelgen.blocks.base import Block, BlockKind, Clock, Scope, Setting, check_positive, register
from csisynth.modelgen.contract.descriptors import STEPPER_IDLE_SLOT
from csisynth.modelgen.contract.errors import ModelError
from csisynth.modelgen.equations.symbols import Output


class Schedule(NamedTuple):
    """Pulse times (s after t0), their directions (+1 / -1), the repeat period (s; 0: once)
    and t0 (s)."""

    times: np.ndarray
    directions: np.ndarray
    period: float
    t0: float


@register
class StepperMotor(BlockKind):
    """``stepper``: drives ``<joint>.axisN.motor_rate`` of a dynamic drive.

    Each pulse turns the motor shaft by ``step_angle`` at the preset rate step_angle /
    step_time: the rate jumps to that value when a pulse starts and back to 0 step_time
    later. Pulses come either from a commanded pulse rate (pulses/s, the sign giving the
    direction; the one scalar input, or the constant parameter ``pulse_rate``; limited to
    1 / step_time) through a phase accumulator, the first pulse one pulse interval after the
    command starts; or from a schedule ``pulse_times``. At each sampling instant the block
    places the pulses starting before its next instant exactly, as held start times
    (``<block>.slots``), so the ODE sees the rate as a function of t inside the tick; each
    pulse changes the motor angle by exactly step_angle whatever the base tick. Outputs:
    ``<block>.output`` (the rate, rad/s) and ``<block>.angle``, the commanded motor-shaft
    angle (rad, from 0 at t = 0) in closed form.

    Linear surrogate of a block commanded through its input (`BlockKind.linear_output`): the
    rate is step_angle x the commanded pulse rate (the mean of its pulses), held over the
    period; its pulse bookkeeping has none (a zero update); ``<block>.angle`` keeps its closed form (the drive's
    ``motor_angle`` state integrates the surrogate's rate). A schedule or a constant
    ``pulse_rate`` has none.

    Settings
    --------
    step_angle : float
        Motor-shaft turn per pulse (rad). The parameter ``<block>.step_angle``.
    step_time : float
        Duration of a pulse > 0 (s); a constant of the generated code.
    pulse_rate : float, optional
        The commanded pulse rate (1/s) when the block has no input. The parameter
        ``<block>.pulse_rate``.
    pulse_times : list of float, optional
        A schedule instead of a rate: pulse start times (s after ``t0``), at least
        step_time apart; constants of the generated code.
    directions : list of float, optional
        +1 or -1 for each pulse time; default +1.
    pulse_period : float, optional
        Repeat the schedule with this period (s), at least the block period, the schedule
        (and step_time after its last pulse) fitting in one period.
    t0 : float, optional
        Start of the schedule (s); default 0.
    """

    kind = "stepper"
    settings = {
        "step_angle": Setting(required=True, unit="rad", doc="motor-shaft turn per pulse"),
        "step_time": Setting(required=True, unit="s", positive=True, doc="duration of a pulse"),
        "pulse_rate": Setting(unit="1/s", doc="commanded pulse rate (sign: direction)"),
        "pulse_times": Setting(unit="s", doc="pulse start times of its schedule"),
        "directions": Setting(doc="direction (+1 or -1) of each scheduled pulse"),
        "pulse_period": Setting(unit="s", doc="repeat period of its schedule"),
        "t0": Setting(unit="s", doc="start of its schedule"),
    }
    step_angle: ca.SX  # rad per pulse
    step_time: float  # s
    pulse_rate: ca.SX | None  # 1/s, without an input or a schedule
    schedule: Schedule | None
    slots: int  # pulses held: the one that may still be running, then the new ones

    @classmethod
    def check(cls, source: str, path: str, block: Block) -> None:
        s = block.settings
        if np.ndim(s["step_angle"]) != 0:
            raise ModelError(source, f"{path}.step_angle", "expected a number (rad per pulse)")
        if "pulse_times" in s:
            if "pulse_rate" in s or block.inputs:
                raise ModelError(
                    source, f"{path}.pulse_times", "give either a schedule or a pulse rate (input or pulse_rate)"
                )
            times = np.array(s["pulse_times"], dtype=float)
            if times.ndim != 1 or times.size == 0:
                raise ModelError(source, f"{path}.pulse_times", "expected a list of pulse times (s)")
            d = s["step_time"]
            if np.any(np.diff(times) < d):
                raise ModelError(source, f"{path}.pulse_times", f"pulses must start at least step_time = {d} s apart")
            if "directions" in s:
                dirs = np.array(s["directions"], dtype=float)
                if dirs.shape != times.shape or not np.all(np.abs(dirs) == 1):
                    raise ModelError(source, f"{path}.directions", "expected +1 or -1 for each pulse time")
            if "pulse_period" in s:
                period = s["pulse_period"]
                check_positive(source, f"{path}.pulse_period", period)
                if times[0] < 0 or times[-1] + d > period + times[0] or period < block.period:
                    raise ModelError(
                        source,
                        f"{path}.pulse_period",
                        "the schedule (and step_time after its last pulse) "
                        "must fit in one period, itself at least the block period",
                    )
        else:
            for key in ("directions", "pulse_period", "t0"):
                if key in s:
                    raise ModelError(source, f"{path}.{key}", "only used with pulse_times")
            if ("pulse_rate" in s) == bool(block.inputs):
                raise ModelError(
                    source,
                    f"{path}.pulse_rate",
                    "give the commanded pulse rate either as one input or as pulse_rate (pulses/s), "
                    "or give pulse_times",
                )

    def declare(self, scope: Scope) -> None:
        s, T = self.block.settings, self.block.period
        d = float(s["step_time"])
        self.step_angle = self.parameter(scope, "step_angle", s["step_angle"], self.settings["step_angle"].unit)
        self.step_time, self.pulse_rate, self.schedule = d, None, None
        if "pulse_times" in s:
            times = np.array(s["pulse_times"], dtype=float)
            dirs = np.array(s.get("directions", np.ones_like(times)), dtype=float)
            period = s.get("pulse_period", 0.0)
            reps = 3 if period else 1  # three periods cover every window for the count below
            starts = np.concatenate([times + k * period for k in range(reps)])
            self.schedule = Schedule(times, dirs, period, float(s.get("t0", 0.0)))
            most = max(int(np.sum((starts >= t) & (starts < t + T))) for t in starts)
        else:
            if self.n_in:
                self.need_inputs(scope, 1)
            else:
                self.pulse_rate = self.parameter(scope, "pulse_rate", s["pulse_rate"], self.settings["pulse_rate"].unit)
            most = math.ceil(T / d - 1e-9)
        self.n_out = 1
        self.slots = K = 1 + most
        self.declare_discrete(scope, [("state", 2), ("slots", 2 * K)], {"slots": [STEPPER_IDLE_SLOT] * K + [0.0] * K})

    def update(self, u: ca.SX, clock: Clock) -> ca.SX:
        K, d, T = self.slots, self.step_time, self.block.period
        phase, count = self.z[0], self.z[1]
        starts, dirs = self.pulses()
        t = clock.t
        # carry the latest pulse started by now (it may still run); count the others as done
        carry_s, carry_d, done = ca.SX(STEPPER_IDLE_SLOT), ca.SX(0), ca.SX(0)
        for j in range(K):
            started = starts[j] <= t + 1e-9
            carry_s = ca.if_else(started, starts[j], carry_s)
            carry_d = ca.if_else(started, dirs[j], carry_d)
            done += ca.if_else(started, dirs[j], 0)
        count_next = count + done - carry_d
        if self.schedule is not None:
            new_s, new_d = self._scheduled_pulses(clock, K - 1)
            phase_next = phase
        else:
            rate = self.pulse_rate if self.pulse_rate is not None else u[0]
            rate = ca.fmin(ca.fmax(rate, -1 / d), 1 / d)
            a = ca.fabs(rate)
            crossings = ca.floor(phase + a * T)
            a_safe = ca.fmax(a, 1e-300)
            new_s = [ca.if_else(j <= crossings, t + (j - phase) / a_safe, STEPPER_IDLE_SLOT) for j in range(1, K)]
            new_d = [ca.if_else(j <= crossings, ca.sign(rate), 0) for j in range(1, K)]
            phase_next = phase + a * T - crossings
        return ca.vertcat(phase_next, count_next, carry_s, *new_s, carry_d, *new_d)

    def _scheduled_pulses(self, clock: Clock, n: int) -> tuple[list[ca.SX], list[ca.SX]]:
        """Start times and directions of the (at most n) scheduled pulses starting in
        [t_k, t_k + T), T the block period; STEPPER_IDLE_SLOT and 0 for unused slots."""
        times, dirs, period, t0 = self.schedule
        ticks = self.ticks(clock.base_tick)
        w0, w1 = clock.tick * clock.base_tick, (clock.tick + ticks) * clock.base_tick
        if period:
            base = t0 + ca.floor((w0 - t0) / period) * period
            cand = [base + k * period + ti for k in (0, 1) for ti in times]
            cdir = list(dirs) * 2
        else:
            cand, cdir = [t0 + ti for ti in times], list(dirs)
        before = sum((c < w0 for c in cand), ca.SX(0))
        out_s, out_d = [], []
        for j in range(n):
            s = sum(((before + j == i) * c for i, c in enumerate(cand)), ca.SX(0))
            dj = sum(((before + j == i) * cd for i, cd in enumerate(cdir)), ca.SX(0))
            valid = ca.logic_and(ca.logic_and(before + j < len(cand), s < w1), s >= t0)
            out_s.append(ca.if_else(valid, s, STEPPER_IDLE_SLOT))
            out_d.append(ca.if_else(valid, dj, 0))
        return out_s, out_d

    def pulses(self) -> tuple[ca.SX, ca.SX]:
        """The held pulse start times (s) and directions."""
        K = self.slots
        return self.z[2 : 2 + K], self.z[2 + K :]

    def output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        d = self.step_time
        starts, dirs = self.pulses()
        running = ca.logic_and(t >= starts, t < starts + d)
        return self.step_angle / d * ca.dot(dirs, running)

    @property
    def surrogate(self) -> str:
        if self.schedule is not None or self.pulse_rate is not None:
            return ""  # an open-loop pulse train: no small-signal input to linearise
        return "the mean rate of its pulses, step_angle x the commanded pulse rate held over its period"

    def linear_output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        """The mean rate its pulses give, step_angle x the commanded pulse rate (within ±1/step_time):
        the pulses' start times, through which the rate reaches the plant, have no derivative there. Read
        from a held block output (as the block reads it at its instant: synthesis checks that), it is
        held over the period as the pulses are placed; each pulse's lag of step_time/2 and the motor
        angle's quantisation to whole steps are left out."""
        if self.surrogate == "":
            return self.output(u, t)
        d = self.step_time
        return self.step_angle * ca.fmin(ca.fmax(u[0], -1 / d), 1 / d)

    def linear_update(self, u: ca.SX, clock: Clock) -> ca.SX:
        """Zero: under the surrogate the pulse bookkeeping (phase, count, slots) does not reach the plant,
        so it has no small-signal dynamics; its exact update (the carry of running pulses from slot to
        slot) would add chains of nilpotent, not diagonalisable, modes, and held states on the unit circle
        that the loop's modal sums would have to solve for. Only the derivatives of this update are used."""
        return self.update(u, clock) if self.surrogate == "" else ca.SX.zeros(self.z.shape)

    def angle(self, t: ca.SX) -> ca.SX:
        """The commanded motor-shaft angle (rad) in closed form."""
        starts, dirs = self.pulses()
        progress = ca.fmin(ca.fmax((t - starts) / self.step_time, 0), 1)
        return self.step_angle * (self.z[1] + ca.dot(dirs, progress))

    def extra_outputs(self, t: ca.SX) -> list[Output]:
        angle = self.describe("commanded motor-shaft angle (from 0 at t = 0)")
        return [Output(f"{self.block.name}.angle", self.angle(t), "rad", angle)]
