"""apmpc: aperiodic (event- and self-triggered) model predictive control for networked control
systems.

The user's flow is model -> strategy -> simulate::

    import numpy as np
    import apmpc

    plant = apmpc.cart_pendulum(l=2.0)
    strategy = apmpc.PeriodicLinearMPC(plant, Q=np.eye(4), R=[[0.1]], horizon=10.0, delta=0.1,
                                       constraints=apmpc.Constraints(4, 1, u_min=-10, u_max=10))
    result = apmpc.simulate(plant, strategy, x0=[1, 0, 0, 0], duration=30.0)
    print(result.metrics["transmissions"], result.metrics["convergence_time"])

Scenario files (TOML) describe the same objects; see :func:`load_scenario`.
"""

__version__ = "0.1.0"

from .errors import ApmpcError, InfeasibleProblem, InputError, SolverFailure
from .loop.channel import Channel
from .loop.result import Result
from .loop.simulation import simulate
from .models import (
    ConstantDisturbance,
    InputAffineModel,
    LinearModel,
    NonlinearModel,
    SinusoidDisturbance,
    UniformDisturbance,
    cart_pendulum,
    from_control,
    spring_mass_damper,
    unicycle,
)
from .models.constraints import Constraints
from .numerics.targets import SteadyState, steady_state
from .numerics.terminal import (
    TerminalIngredients,
    continuous_terminal,
    discrete_terminal,
    w_hat_max,
)
from .scenario.loading import load_scenario, scenario_from_dict
from .strategies import (
    AdaptiveSamples,
    ContractiveSetMPC,
    EventTriggeredFeedback,
    IntermittentEventMPC,
    MultipleDiscretizations,
    PeriodicLinearMPC,
    PeriodicNonlinearMPC,
    Segment,
    SelfTriggeredFeedback,
    SelfTriggeredVariableHorizonMPC,
    Strategy,
    Tracking,
)
from .study.store import load_sweep

__all__ = [
    "AdaptiveSamples",
    "ApmpcError",
    "Channel",
    "ConstantDisturbance",
    "Constraints",
    "ContractiveSetMPC",
    "EventTriggeredFeedback",
    "InfeasibleProblem",
    "InputAffineModel",
    "InputError",
    "IntermittentEventMPC",
    "LinearModel",
    "MultipleDiscretizations",
    "NonlinearModel",
    "PeriodicLinearMPC",
    "PeriodicNonlinearMPC",
    "Result",
    "Segment",
    "SelfTriggeredFeedback",
    "SelfTriggeredVariableHorizonMPC",
    "SinusoidDisturbance",
    "SolverFailure",
    "SteadyState",
    "Strategy",
    "TerminalIngredients",
    "Tracking",
    "UniformDisturbance",
    "__version__",
    "cart_pendulum",
    "continuous_terminal",
    "discrete_terminal",
    "from_control",
    "load_scenario",
    "load_sweep",
    "scenario_from_dict",
    "simulate",
    "spring_mass_damper",
    "steady_state",
    "unicycle",
    "w_hat_max",
]
