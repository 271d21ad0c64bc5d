"""Plant models: continuous LTI, nonlinear f(x, u), input-affine f(x) + g(x) u, disturbances,
and the thesis's example plants."""

from .disturbance import (
    ConstantDisturbance,
    Disturbance,
    NoDisturbance,
    SinusoidDisturbance,
    UniformDisturbance,
    weighted_norm,
    worst_case_direction,
)
from .interop import as_model, from_control
from .linear import LinearModel
from .nonlinear import InputAffineModel, NonlinearModel
from .plants import cart_pendulum, spring_mass_damper, unicycle

Model = LinearModel | NonlinearModel

__all__ = [
    "ConstantDisturbance",
    "Disturbance",
    "InputAffineModel",
    "LinearModel",
    "Model",
    "NoDisturbance",
    "NonlinearModel",
    "SinusoidDisturbance",
    "UniformDisturbance",
    "as_model",
    "cart_pendulum",
    "from_control",
    "spring_mass_damper",
    "unicycle",
    "weighted_norm",
    "worst_case_direction",
]
