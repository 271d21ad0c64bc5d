"""Builders of the built-in strategies from scenario files (see :mod:`apmpc.scenario`)."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .._validation import choice, positive_int, positive_scalar
from ..errors import InputError
from ..models import LinearModel
from . import StrategyInfo, register
from .base import Strategy
from .feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback
from .periodic import PeriodicLinearMPC, PeriodicNonlinearMPC

if TYPE_CHECKING:
    from ..scenario import BuildContext

_OCP_KEYS = {
    "horizon": "prediction horizon T_p",
    "delta": "sampling / update interval",
}
_NONLINEAR_OCP_KEYS = {
    "intervals": "shooting intervals of the nonlinear OCP (default T_p / delta)",
    "parametrization": "input between OCP nodes: \"hold\" or \"linear\" (required by du_max)",
    "substeps": "RK4 steps per shooting interval (default 4)",
    "solver": "CasADi nlpsol plugin (default \"ipopt\")",
    "solver_options": "options table passed to casadi.nlpsol",
}


def _build_periodic(ctx: BuildContext) -> Strategy:
    horizon = ctx.value("horizon", positive_scalar, required=True)
    delta = ctx.value("delta", positive_scalar, required=True)
    if isinstance(ctx.model, LinearModel) and ctx.value("ocp", default="sampled-data") \
            == "sampled-data":
        extra = set(ctx.controller) & (set(_NONLINEAR_OCP_KEYS) | {"apply"})
        if extra:
            raise InputError("is a key of the continuous-time OCP; set ocp = "
                             "\"continuous\" to use it on a linear plant",
                             key=f"[controller] {sorted(extra)[0]}")
        terminal = ctx.discrete_terminal(delta)
        return PeriodicLinearMPC(ctx.model, ctx.Q, ctx.R, horizon=horizon, delta=delta,
                                 constraints=ctx.constraints, terminal=terminal)
    terminal = ctx.continuous_terminal(decrease=1.0, convention="x'Px <= epsilon")
    options = ctx.value("solver_options", default={})
    if not isinstance(options, dict):
        raise InputError("expected a table of solver options",
                         key="[controller] solver_options")
    return PeriodicNonlinearMPC(
        ctx.model, ctx.Q, ctx.R, horizon=horizon, delta=delta, constraints=ctx.constraints,
        terminal=terminal, intervals=ctx.value("intervals", positive_int),
        parametrization=ctx.value("parametrization"),
        apply=ctx.value("apply", lambda v, k: choice(v, k, ("hold", "trajectory")), "hold"),
        substeps=ctx.value("substeps", positive_int, 4),
        solver=ctx.value("solver", default="ipopt"), solver_options=options)


register(StrategyInfo(
    name="periodic",
    aliases=(),
    summary="periodic MPC: Problem 3.1 (pattern 1) for linear plants, the continuous-time "
            "Problem 4.1 (multiple shooting, IPOPT) for nonlinear ones",
    keys={**_OCP_KEYS, "ocp": "\"sampled-data\" (linear plants, default) or \"continuous\"",
          **_NONLINEAR_OCP_KEYS,
          "apply": "nonlinear OCP: \"hold\" u*(t_k) for delta, or send the \"trajectory\""},
    build=_build_periodic,
))


_TRIGGER_KEYS = {
    "K": "feedback gain u = K x (default LQR of Q, R)",
    "Q_V": "right-hand side of the Lyapunov equation of V (default I)",
    "sigma": "threshold of (2.3), below sigma_max (default 0.9 sigma_max)",
    "check_period": "plant-side check period / resolution of Gamma(x) (default 0.01)",
    "max_interval": "longest interval between transmissions (default 10)",
}


def _trigger_builder(cls: type) -> object:
    def build(ctx: BuildContext) -> Strategy:
        return cls(ctx.model, ctx.Q, ctx.R, K=ctx.value("K"), Q_V=ctx.value("Q_V"),
                   sigma=ctx.value("sigma"), check_period=ctx.value("check_period", None, 0.01),
                   max_interval=ctx.value("max_interval", None, 10.0))
    return build


register(StrategyInfo(
    name="event-triggered-feedback", aliases=(),
    summary="Chapter 2: u = K x(t_k), the plant reports when (2.3) fails at its check times",
    keys=_TRIGGER_KEYS, build=_trigger_builder(EventTriggeredFeedback),  # type: ignore[arg-type]
))
register(StrategyInfo(
    name="self-triggered-feedback", aliases=(),
    summary="Chapter 2: u = K x(t_k), t_{k+1} = t_k + Gamma(x(t_k)) (2.4)",
    keys=_TRIGGER_KEYS, build=_trigger_builder(SelfTriggeredFeedback),  # type: ignore[arg-type]
))
