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

The names of ``__all__`` are imported on first use (PEP 562): ``import apmpc`` itself loads
no layer, so that ``apmpc --version``, a Dask worker or a controller process pays only for
what it uses (issue 29); ``from apmpc import simulate`` and ``apmpc.simulate`` import the
module the name lives in.  The subpackages (``apmpc.loop``, ``apmpc.strategies``, ...) are
imported on first access the same way.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

__version__ = "0.1.0"

if TYPE_CHECKING:   # what type checkers and the API reference (griffe) read
    from .errors import (
        ApmpcError,
        Cancellation,
        InfeasibleProblem,
        InputError,
        SolverFailure,
        StopRequested,
    )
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

#: The module each public name is imported from on first use (the imports above, at run time).
_EXPORTS: dict[str, tuple[str, ...]] = {
    ".errors": ("ApmpcError", "Cancellation", "InfeasibleProblem", "InputError",
                "SolverFailure", "StopRequested"),
    ".loop.channel": ("Channel",),
    ".loop.result": ("Result",),
    ".loop.simulation": ("simulate",),
    ".models": ("ConstantDisturbance", "InputAffineModel", "LinearModel", "NonlinearModel",
                "SinusoidDisturbance", "UniformDisturbance", "cart_pendulum", "from_control",
                "spring_mass_damper", "unicycle"),
    ".models.constraints": ("Constraints",),
    ".numerics.targets": ("SteadyState", "steady_state"),
    ".numerics.terminal": ("TerminalIngredients", "continuous_terminal", "discrete_terminal",
                           "w_hat_max"),
    ".scenario.loading": ("load_scenario", "scenario_from_dict"),
    ".strategies": ("AdaptiveSamples", "ContractiveSetMPC", "EventTriggeredFeedback",
                    "IntermittentEventMPC", "MultipleDiscretizations", "PeriodicLinearMPC",
                    "PeriodicNonlinearMPC", "Segment", "SelfTriggeredFeedback",
                    "SelfTriggeredVariableHorizonMPC", "Strategy", "Tracking"),
    ".study.store": ("load_sweep",),
}
_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}
#: The subpackages and public modules, imported on first access as attributes.
_SUBMODULES = ("cli", "errors", "loop", "models", "net", "nodegen", "numerics", "ocp",
               "plotting", "scenario", "sets", "strategies", "study", "thesis")


# At run time only: to a type checker, a module __getattr__ would make every misspelt name
# valid; it reads the imports above instead.
if not TYPE_CHECKING:
    def __getattr__(name: str) -> Any:
        """The public name ``name``, imported from its module on first use and then cached in the
        package's namespace (PEP 562); a subpackage of that name is imported likewise."""
        if name in _MODULE_OF:
            value = getattr(importlib.import_module(_MODULE_OF[name], __name__), name)
        elif name in _SUBMODULES:
            value = importlib.import_module(f"{__name__}.{name}")
        else:
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        globals()[name] = value
        return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__, *_SUBMODULES})


__all__ = [
    "AdaptiveSamples",
    "ApmpcError",
    "Cancellation",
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
    "StopRequested",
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
