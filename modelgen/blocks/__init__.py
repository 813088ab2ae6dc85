"""Controller blocks: one class per kind, registered in `KINDS` (see `base` for the shared
machinery and for how to add a kind).

Settings of each kind are documented in its class docstring (SI units):

============================  ==================  ==============================================
module                        kind                class
============================  ==================  ==============================================
`memoryless`                  gain, saturation,   `Gain`, `Saturation`, `Quantiser`, `RateLimit`
                              quantiser,
                              rate_limit
`linear`                      pid, state_space,   `Pid`, `StateSpace`, `TransferFunction`,
                              transfer_function,  `LeadLag`
                              lead_lag
`delay`                       digital_delay,      `DigitalDelay`, `AnalogDelay`
                              analog_delay
`mode_logic`                  mode_logic          `ModeLogic`
`stepper`                     stepper             `StepperMotor`
============================  ==================  ==============================================
"""

from csisynth.modelgen.blocks.base import (
    KINDS,
    Block,
    BlockKind,
    Clock,
    Scope,
    Setting,
    build_block,
    check_block_settings,
    register,
)

# the kinds register themselves in KINDS on import, in this order (that of error messages)
# isort: off
from csisynth.modelgen.blocks.memoryless import Gain, Quantiser, RateLimit, Saturation
from csisynth.modelgen.blocks.linear import LeadLag, Pid, StateSpace, TransferFunction
from csisynth.modelgen.blocks.delay import AnalogDelay, DigitalDelay
from csisynth.modelgen.blocks.mode_logic import ModeLogic
from csisynth.modelgen.blocks.stepper import StepperMotor
# isort: on

__all__ = [
    "KINDS",
    "AnalogDelay",
    "Block",
    "BlockKind",
    "Clock",
    "DigitalDelay",
    "Gain",
    "LeadLag",
    "ModeLogic",
    "Pid",
    "Quantiser",
    "RateLimit",
    "Saturation",
    "Scope",
    "Setting",
    "StateSpace",
    "StepperMotor",
    "TransferFunction",
    "build_block",
    "check_block_settings",
    "register",
]
