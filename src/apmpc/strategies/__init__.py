"""The controller-side strategies, one module per algorithm of the thesis.

Every strategy is a :class:`apmpc.loop.strategy.Strategy`: it turns a reported state into a
:class:`apmpc.loop.protocol.ControlPacket`.  The names used in scenario files are registered in
:mod:`apmpc.scenario.registry`.
"""

from ..loop.strategy import SolveLog, Strategy
from .adaptive_samples import AdaptiveSamples
from .contractive_set import ContractiveSetMPC
from .dual_mode import DualModeStrategy
from .feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback
from .multiple_discretizations import MultipleDiscretizations
from .periodic import LinearMPCBase, PeriodicLinearMPC, PeriodicNonlinearMPC
from .tracking import Segment, Tracking
from .variable_horizon import (
    IntermittentEventMPC,
    SelfTriggeredVariableHorizonMPC,
    VariableHorizonMPC,
)

__all__ = [
    "AdaptiveSamples",
    "ContractiveSetMPC",
    "DualModeStrategy",
    "EventTriggeredFeedback",
    "IntermittentEventMPC",
    "LinearMPCBase",
    "MultipleDiscretizations",
    "PeriodicLinearMPC",
    "PeriodicNonlinearMPC",
    "Segment",
    "SelfTriggeredFeedback",
    "SelfTriggeredVariableHorizonMPC",
    "SolveLog",
    "Strategy",
    "Tracking",
    "VariableHorizonMPC",
]
