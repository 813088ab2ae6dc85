"""Memoryless blocks: y = f(u), applied at the sampling instants and held, or at every
instant for a continuous block (period 0, where the kind allows it)."""

from __future__ import annotations

from abc import abstractmethod

import casadi as ca
import numpy as np

from csisynth.modelgen.blocks.base import BlockKind, Clock, Scope, Setting, register


class Memoryless(BlockKind):
    """A block whose output is a law of its inputs sampled at the instant; every setting is
    a parameter ``<block>.<setting>``. Sampled, the held output is its one discrete state
    ``<block>.output``."""

    params: dict[str, ca.SX]

    def declare(self, scope: Scope) -> None:
        self.params = self.settings_as_parameters(scope)
        self.n_out = self.output_width(scope)
        if self.block.period:
            self.declare_discrete(scope, [("output", self.n_out)])

    def output_width(self, scope: Scope) -> int:
        """Scalar outputs (as many as inputs unless the kind says otherwise)."""
        return self.n_in

    @abstractmethod
    def law(self, u: ca.SX) -> ca.SX:
        """The output for the inputs ``u`` at the instant."""

    def update(self, u: ca.SX, clock: Clock) -> ca.SX:
        return self.law(u)

    def output(self, u: ca.SX, t: ca.SX) -> ca.SX:
        return self.law(u) if self.block.period == 0 else self.held()


@register
class Gain(Memoryless):
    """``gain``: y = k u; period 0 allowed.

    A matrix product for a matrix gain (n_out x n_in), element-wise otherwise.

    Settings
    --------
    gain : float, list of float or list of lists
        k: a number, one factor per input, or a matrix (rows of numbers); in output units
        per input unit. The parameter ``<block>.gain``.
    """

    kind = "gain"
    settings = {"gain": Setting(required=True, doc="gain")}
    may_be_continuous = True

    def output_width(self, scope: Scope) -> int:
        gain = np.atleast_1d(np.array(self.block.settings["gain"], dtype=float))
        if gain.ndim == 2 and gain.shape[1] != self.n_in:
            raise scope.error("gain", f"a {gain.shape} gain matrix for {self.n_in} inputs")
        return gain.shape[0] if gain.ndim == 2 else self.n_in

    def law(self, u: ca.SX) -> ca.SX:
        k = self.params["gain"]
        return k @ u if np.ndim(self.block.settings["gain"]) == 2 else k * u


@register
class Saturation(Memoryless):
    """``saturation``: y = min(max(u, lower), upper); period 0 allowed.

    Settings
    --------
    lower, upper : float or list of float
        The bounds (units of the input), one for all inputs or one per input. Parameters
        ``<block>.lower``, ``<block>.upper``.
    """

    kind = "saturation"
    settings = {
        "lower": Setting(of_output=True, required=True, doc="lower saturation limit"),
        "upper": Setting(of_output=True, required=True, doc="upper saturation limit"),
    }
    may_be_continuous = True

    def law(self, u: ca.SX) -> ca.SX:
        return ca.fmin(ca.fmax(u, self.params["lower"]), self.params["upper"])


@register
class Quantiser(Memoryless):
    """``quantiser``: y = q floor(u / q + 1/2), the nearest multiple of q (halves up).

    Linear surrogate (`BlockKind.linear_update`): y = u.

    Settings
    --------
    step : float
        q > 0 (units of the input). The parameter ``<block>.step``.
    """

    kind = "quantiser"
    settings = {"step": Setting(of_output=True, required=True, positive=True, doc="quantisation step")}

    def law(self, u: ca.SX) -> ca.SX:
        q = self.params["step"]
        return q * ca.floor(u / q + 0.5)

    @property
    def surrogate(self) -> str:
        return "unit gain (the quantisation, of variance q²/12, left out)"

    def linear_update(self, u: ca.SX, clock: Clock) -> ca.SX:
        """Unit gain: the rounding's derivative is zero almost everywhere, which would open every loop
        through the block; its mean effect on a signal that spans many steps is none, and what it adds is
        white noise of variance q²/12 (an environment's PSD, if wanted)."""
        return u


@register
class RateLimit(Memoryless):
    """``rate_limit``: y_k = y_(k-1) + clip(u_k - y_(k-1), -d, d); y before the first sample is 0.

    Settings
    --------
    max_change : float
        d > 0, the largest change per sample (units of the input). The parameter
        ``<block>.max_change``.
    """

    kind = "rate_limit"
    settings = {
        "max_change": Setting(
            of_output=True, required=True, positive=True, doc="largest change of the output per sample"
        )
    }

    def law(self, u: ca.SX) -> ca.SX:
        held, d = self.held(), self.params["max_change"]
        return held + ca.fmin(ca.fmax(u - held, -d), d)
