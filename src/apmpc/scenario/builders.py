"""Builders of the built-in strategies from scenario files (see :mod:`apmpc.scenario`)."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any, cast

import numpy as np

from .._registry import Key
from .._validation import choice, in_interval, positive_int, positive_scalar
from ..errors import InputError
from ..loop.strategy import Strategy
from ..models import LinearModel
from ..models.plants import builtin_local_laws
from ..numerics.nlp_solvers import DEFAULT_NLP_SOLVER
from ..numerics.solvers import DEFAULT_SOLVER, backend
from ..strategies.feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback
from ..strategies.multiple_discretizations import MultipleDiscretizations
from ..strategies.periodic import PeriodicLinearMPC, PeriodicNonlinearMPC
from ..strategies.variable_horizon import (
    IntermittentEventMPC,
    SelfTriggeredVariableHorizonMPC,
    VariableHorizonMPC,
)
from .registry import StrategyInfo, register

if TYPE_CHECKING:
    from .context import BuildContext

_OCP_KEYS = {
    "horizon": Key("number > 0", "required", "prediction horizon T_p", "s", "T_p"),
    "delta": Key("number > 0", "required", "sampling / update interval", "s", "delta"),
}
_QP_KEYS = {
    "solver": Key("string", '"daqp"', "linear plants: the QP/LP solver, \"daqp\", \"osqp\", "
                  "\"piqp\", \"highs\" or \"clarabel\" where installed"),
    "solver_options": Key("table", "none", "options table of that solver, by its own names"),
}


def _solver_options(ctx: BuildContext) -> dict[str, Any]:
    """``[controller] solver_options``: a table (default empty)."""
    options = ctx.value("solver_options", default={})
    if not isinstance(options, dict):
        raise InputError("expected a table of solver options",
                         key="[controller] solver_options")
    return options


def _qp_solver_name(value: object, key: str) -> str:
    """The name of an installed QP/LP backend (:func:`apmpc.numerics.solvers.backend`)."""
    return backend(value, key).name


def _qp_solver(ctx: BuildContext) -> dict[str, Any]:
    """``solver`` and ``solver_options`` of a linear scheme's QP or LP."""
    return {"solver": ctx.value("solver", _qp_solver_name, DEFAULT_SOLVER),
            "solver_options": _solver_options(ctx)}


_NONLINEAR_OCP_KEYS = {
    "intervals": Key("integer >= 1", "T_p / delta", "shooting intervals of the nonlinear OCP"),
    "parametrization": Key('"hold" | "linear"', '"linear" with du_max, else "hold"',
                           "input between OCP nodes (\"linear\" is required by du_max)"),
    "substeps": Key("integer >= 1", "4", "RK4 steps per shooting interval"),
    "solver": Key("string", '"ipopt"', "CasADi nlpsol plugin"),
    "solver_options": Key("table", "none", "options table passed to casadi.nlpsol"),
}
#: tau_d of every strategy: the delay bound compensated by prediction (Remarks 3.2 / 4.4).
_TAU_D = ("number >= 0", "the channel's worst round trip", "s", "tau_d (Remark 3.2, 4.4)")


#: Smallest ||B|| delta of a sampled-data scheme: below it B_delta ~ delta B is lost in the
#: rounding of the discretisation (and the plant looks uncontrollable).
MIN_SAMPLED_INPUT_GAIN = 1e-7


def sampling_delta(value: object, key: str, model: LinearModel) -> float:
    """The hold interval delta of a sampled-data (Chapter 3) scheme on a linear plant."""
    delta = positive_scalar(value, key)
    gain = delta * float(np.linalg.norm(model.B, 2))
    if gain < MIN_SAMPLED_INPUT_GAIN:
        raise InputError(f"delta = {delta:g} is too small for this plant: the sampled input "
                         f"matrix B_delta ~ delta B has norm {gain:.2g} < "
                         f"{MIN_SAMPLED_INPUT_GAIN:g} and is lost in rounding", key=key)
    return delta


def _linear_plant(ctx: BuildContext) -> LinearModel:
    """The plant of a Chapter 3 scheme: its constructor (or the discrete terminal ingredients)
    refuses a nonlinear one with the key ``[plant] kind``; this only states the type."""
    return cast(LinearModel, ctx.model)


def _discrete_delta(ctx: BuildContext) -> float:
    if not isinstance(ctx.model, LinearModel):
        return ctx.value("delta", positive_scalar, required=True)
    model = ctx.model
    return ctx.value("delta", lambda v, k: sampling_delta(v, k, model), required=True)


def contractive_set_options(ctx: BuildContext) -> dict[str, Any]:
    """The [controller] keys of the lambda-contractive set (Algorithm 3.2 and `apmpc
    contractive-set` read them with the same rules)."""
    return {
        "delta": _discrete_delta(ctx),
        "lam": ctx.value("lambda", lambda v, k: in_interval(v, k, 0.0, 1.0, closed="[)"),
                         required=True),
        "max_iterations": ctx.value("max_iterations",
                                    lambda v, k: positive_int(v, k, minimum=0), 200),
        "max_facets": ctx.value("max_facets", positive_int, 4000),
        "set_method": ctx.value("set_method",
                                lambda v, k: choice(v, k, ("outside-in", "inside-out")),
                                "outside-in"),
    }


def _build_periodic(ctx: BuildContext) -> Strategy:
    horizon = ctx.value("horizon", positive_scalar, required=True)
    sampled = isinstance(ctx.model, LinearModel) and \
        ctx.value("ocp", default="sampled-data") == "sampled-data"
    delta = _discrete_delta(ctx) if sampled else \
        ctx.value("delta", positive_scalar, required=True)
    if sampled:
        extra = set(ctx.controller) & ((set(_NONLINEAR_OCP_KEYS) - set(_QP_KEYS)) | {"apply"})
        if extra:
            raise InputError("is a key of the continuous-time OCP; set ocp = "
                             "\"continuous\" to use it on a linear plant",
                             key=f"[controller] {sorted(extra)[0]}")
        terminal = ctx.discrete_terminal(delta)
        return PeriodicLinearMPC(_linear_plant(ctx), ctx.Q, ctx.R, horizon=horizon, delta=delta,
                                 constraints=ctx.constraints, terminal=terminal,
                                 tau_d=ctx.value("tau_d", None, ctx.delay_bound),
                                 **_qp_solver(ctx))
    terminal = ctx.continuous_terminal(decrease=1.0, convention="x'Px <= epsilon")
    options = _solver_options(ctx)
    return PeriodicNonlinearMPC(
        ctx.model, ctx.Q, ctx.R, horizon=horizon, delta=delta, constraints=ctx.constraints,
        terminal=terminal, intervals=ctx.value("intervals", positive_int),
        parametrization=ctx.value("parametrization"),
        apply=ctx.value("apply", lambda v, k: choice(v, k, ("hold", "trajectory")), "hold"),
        tau_d=ctx.value("tau_d", None, ctx.delay_bound),
        substeps=ctx.value("substeps", positive_int, 4),
        solver=ctx.value("solver", default=DEFAULT_NLP_SOLVER), solver_options=options)


register(StrategyInfo(
    name="periodic",
    aliases=(),
    summary="periodic MPC: Problem 3.1 (pattern 1) for linear plants, the continuous-time "
            "Problem 4.1 (multiple shooting, IPOPT) for nonlinear ones",
    keys={**_OCP_KEYS,
          "ocp": Key('"sampled-data" | "continuous"', '"sampled-data"', "the OCP of a linear "
                     "plant: Problem 3.1, or the continuous-time Problem 4.1"),
          **_NONLINEAR_OCP_KEYS,
          "solver": Key("string", '"daqp" (linear), "ipopt" (nonlinear)', "the QP solver for a "
                        "linear plant (\"daqp\", \"osqp\", \"piqp\", \"highs\", \"clarabel\" "
                        "where installed), the CasADi nlpsol plugin for a nonlinear one"),
          "solver_options": Key("table", "none", "options table of that solver"),
          "apply": Key('"hold" | "trajectory"', '"hold"', "nonlinear OCP: hold u*(t_k) for "
                       "delta, or send the trajectory"),
          "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound of Remarks 3.2 / 4.4: packets start "
                       "ceil(tau_d / delta) periods after their report", *_TAU_D[2:])},
    build=_build_periodic,
))


_TRIGGER_KEYS = {
    "K": Key("m x n matrix", "LQR of Q, R", "feedback gain u = K x", "", "K (2.2)"),
    "Q_V": Key("n x n PD matrix", "I", "right-hand side of the Lyapunov equation of V"),
    "sigma": Key("number in (0, 1)", "0.9 sigma_max", "threshold of (2.3), below sigma_max",
                 "1", "sigma (2.3), (4.26)"),
    "check_period": Key("number > 0", "0.01", "plant-side check period / resolution of "
                        "Gamma(x)", "s"),
    "max_interval": Key("number > 0", "10", "longest interval between transmissions", "s"),
    "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound compensated by prediction, below tau_min",
                 *_TAU_D[2:]),
}


def _trigger_builder(cls: type) -> object:
    """The builder of a Chapter 2 scheme: the keys given, the constructor's defaults for the
    others (tau_d: the channel's worst round trip)."""
    def build(ctx: BuildContext) -> Strategy:
        own = ("K", "Q_V", "sigma", "check_period", "max_interval",
               "min_interval" if cls is SelfTriggeredFeedback else "epsilon")
        return cls(ctx.model, ctx.Q, ctx.R, constraints=ctx.constraints,
                   tau_d=ctx.value("tau_d", None, ctx.delay_bound),
                   **{k: ctx.value(k) for k in own if k in ctx.controller})
    return build


register(StrategyInfo(
    name="event-triggered-feedback", aliases=(),
    summary="Chapter 2: u = K x(t_k), the plant reports when (2.3) fails at its check times",
    keys={**_TRIGGER_KEYS, "epsilon": Key("number >= 0", "0; with an estimator twice its "
                                          "error bound", "absolute term of the mixed rule",
                                          "of x")},
    build=_trigger_builder(EventTriggeredFeedback),  # type: ignore[arg-type]
))
register(StrategyInfo(
    name="self-triggered-feedback", aliases=(),
    summary="Chapter 2: u = K x(t_k), t_{k+1} = t_k + Gamma(x(t_k)) (2.4)",
    keys={**_TRIGGER_KEYS, "min_interval": Key("number >= 0", "check_period",
                                               "floor of Gamma(x) (0: none)", "s")},
    build=_trigger_builder(SelfTriggeredFeedback),  # type: ignore[arg-type]
))


def _build_multiple_discretizations(ctx: BuildContext) -> Strategy:
    delta = _discrete_delta(ctx)
    w_max = ctx.value("w_max", None, None)
    if w_max is None and ctx.disturbance.get("bound") not in (None, "auto"):
        if str(ctx.disturbance.get("norm", "2")) != "2":
            raise InputError("Remark 3.3's term is derived for the 2-norm of w; give w_max "
                             "(the 2-norm bound of w) in [controller]",
                             key="[disturbance] norm")
        w_max = ctx.disturbance["bound"]
    tau_d = ctx.value("tau_d", None, ctx.delay_bound)
    return MultipleDiscretizations(
        _linear_plant(ctx), ctx.Q, ctx.R,
        horizon=ctx.value("horizon", positive_scalar, required=True),
        delta=delta, M=ctx.value("M", required=True), beta=ctx.value("beta", None, 1.0),
        gamma=ctx.value("gamma", None, 0.5),
        selection=ctx.value("selection", None, "bisection"),
        constraints=ctx.constraints, terminal=ctx.discrete_terminal(delta), tau_d=tau_d,
        w_max=0.0 if w_max is None else w_max, L_v=ctx.value("L_v"), **_qp_solver(ctx))


register(StrategyInfo(
    name="multiple-discretizations", aliases=("alg3.1",),
    summary="Algorithm 3.1: Problem 3.1 for patterns i = 1..M, the longest hold with "
            "(3.17)-(3.18)",
    keys={**_OCP_KEYS, "M": Key("integer >= 1", "required", "number of sampling patterns",
                                "", "M (3.11)"),
          "beta": Key("number >= 0", "1", "performance margin of (3.17)", "", "beta (3.17)"),
          "gamma": Key("number in (0, 1]", "0.5", "decrease factor of (3.18)", "1",
                       "gamma (3.18)"),
          "selection": Key('"bisection" | "scan"', '"bisection"', "the search over the "
                           "patterns"),
          "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound of Remark 3.2", *_TAU_D[2:]),
          "w_max": Key("number >= 0", "[disturbance] bound", "disturbance bound of Remark 3.3",
                       "of x per s", "w_max (Remark 3.3)"),
          "L_v": Key("number > 0", "computed at every decision", "constant of Remark 3.3", "",
                     "L_v (Remark 3.3)"),
          **_QP_KEYS},
    build=_build_multiple_discretizations,
))


def _build_contractive_set(ctx: BuildContext) -> Strategy:
    from ..strategies.contractive_set import ContractiveSetMPC
    if ctx.terminal:
        raise InputError("is not used by the contractive-set strategy (the set S takes the "
                         "place of the terminal region)", key="[terminal]")
    opts = contractive_set_options(ctx)
    return ContractiveSetMPC(
        _linear_plant(ctx), ctx.Q, ctx.R, delta=opts["delta"],
        M=ctx.value("M", required=True), lam=opts["lam"],
        beta2=ctx.value("beta2", None, 1.0), gamma2=ctx.value("gamma2", None, 0.9),
        constraints=ctx.constraints, max_iterations=opts["max_iterations"],
        max_facets=opts["max_facets"], set_method=opts["set_method"], **_qp_solver(ctx),
        tau_d=ctx.value("tau_d", None, ctx.delay_bound),
        progress=None if ctx.progress is None else
        (lambda j, f: ctx.progress(f"lambda-contractive set: iteration {j}, {f} facets")))


register(StrategyInfo(
    name="contractive-set", aliases=("alg3.2",),
    summary="Algorithm 3.2: one-step LPs (Problem 3.2) on a lambda-contractive set S, the "
            "gauge of S as Lyapunov function",
    keys={"delta": Key("number > 0", "required", "sampling interval", "s", "delta"),
          "M": Key("integer >= 1", "required", "number of candidate intervals i delta", "",
                   "M (3.11)"),
          "lambda": Key("number in [0, 1)", "required", "contraction factor of S", "1",
                        "lambda (3.30)"),
          "beta2": Key("number >= 1", "1", "weight of (3.43)", "", "beta_2 (3.43)"),
          "gamma2": Key("number in [lambda, 1)", "0.9", "decrease factor of (3.44)", "1",
                        "gamma_2 (3.44)"),
          "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound of Remark 3.2", *_TAU_D[2:]),
          "max_iterations": Key("integer >= 0", "200", "budget of the iteration (3.31)"),
          "max_facets": Key("integer >= 1", "4000", "facet budget of the iteration"),
          "set_method": Key('"outside-in" | "inside-out"', '"outside-in"', "the iteration "
                            "(3.31) from X, or from a lambda-contractive seed"),
          **_QP_KEYS},
    build=_build_contractive_set,
))


def _local_law(ctx: BuildContext) -> object | None:
    """``local_law``: a built-in nonlinear local controller kappa for the dual mode, named by
    its plant (:data:`apmpc.models.plants.PLANTS`)."""
    law = ctx.value("local_law")
    if law is None:
        return None
    laws = builtin_local_laws()
    if law not in laws:
        named = ", ".join(f"\"{name}\" ({f.__module__}.{f.__name__})"
                          for name, f in laws.items())
        raise InputError(f"the built-in local law{' is' if len(laws) == 1 else 's are'} "
                         f"{named}", key="[controller] local_law")
    return laws[law]()


#: What ``local_law`` accepts, for the registered keys (read without loading the plug-ins at
#: import: a plant plug-in may itself import this package).
_LOCAL_LAW = Key('"unicycle"', "none", "the name of a plant with a local controller (apmpc "
                 "list, plant models: \"unicycle\" built in)", "", "kappa")
#: The dual mode of Chapters 4-5: where the local controller kappa runs, and how often.
_LOCAL_MODE = Key('"plant" | "network"', '"plant"', "dual mode: kappa at the plant, or over "
                  "the network")
_DELTA_L = Key("number > 0", "delta", "period of kappa over the network", "s", "delta_l")
#: region: the state box the Lipschitz constants are bounded over.
_REGION = ("table {x_min, x_max}", "the state bounds, else a box around x0 and the target",
           "of x")


def _build_adaptive_samples(ctx: BuildContext) -> Strategy:
    """Algorithm 4.2 with the Python defaults (:class:`AdaptiveSamples`) for the keys not
    given: the constants bounded over ``region`` or its default, fixed at the scenario's x0."""
    from ..strategies.adaptive_samples import CONSTANT_NAMES, AdaptiveSamples
    own = ("N", "sigma", "local_mode", "delta_l", "adaptive_K_u", "grid", "min_interval",
           "bisections", "stretch", "margin", "L_J_factor", "error_bound")
    strategy = AdaptiveSamples(
        ctx.model, ctx.Q, ctx.R, horizon=ctx.value("horizon", positive_scalar, required=True),
        delta=ctx.value("delta", positive_scalar, required=True), constraints=ctx.constraints,
        terminal=ctx.continuous_terminal(decrease=1.0, convention="x'Px <= epsilon"),
        constants={k: ctx.controller[k] for k in CONSTANT_NAMES if k in ctx.controller},
        region=ctx.value("region"), tau_d=ctx.value("tau_d", None, ctx.delay_bound),
        w_max=ctx.value("w_max", None, ctx.disturbance.get("bound", 0.0)
                        if str(ctx.disturbance.get("norm", "2")) == "2"
                        and ctx.disturbance.get("bound") != "auto" else 0.0),
        local_law=_local_law(ctx),
        ocp_options={"substeps": ctx.value("substeps", positive_int, 4),
                     "solver": ctx.value("solver", default=DEFAULT_NLP_SOLVER),
                     "solver_options": ctx.value("solver_options", default={})},
        progress=ctx.progress, **{k: ctx.value(k) for k in own if k in ctx.controller})
    if ctx.x0 is not None:
        strategy.calibrate(ctx.x0)
    return strategy


register(StrategyInfo(
    name="adaptive-samples", aliases=("alg4.2",),
    summary="Algorithm 4.2: continuous-time OCP (Problem 4.1), N samples with hold intervals "
            "from Algorithm 4.1 and the self-triggered condition (4.26)",
    keys={"horizon": _OCP_KEYS["horizon"],
          "delta": Key("number > 0", "required", "grid of the OCP", "s", "delta"),
          "N": Key("integer >= 1", "1", "samples per packet", "", "N (4.26)"),
          "sigma": Key("number in (0, 1)", "0.9", "margin of (4.26)", "1",
                       "sigma (2.3), (4.26)"),
          "local_mode": _LOCAL_MODE, "delta_l": _DELTA_L,
          "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound of Remark 4.4", *_TAU_D[2:]),
          "w_max": Key("number >= 0", "[disturbance] bound (2-norm), else 0",
                       "disturbance bound of Remark 4.5", "of x per s", "w_max (Remark 4.5)"),
          "adaptive_K_u": Key("boolean", "true", "use Remark 4.3's K_u*(t_k)", "",
                              "K_u*(t_k) (Remark 4.3)"),
          "region": Key(_REGION[0], _REGION[1], "state box of the constants", _REGION[2]),
          "L_phi": Key("number > 0", "bounded over region", "Lipschitz constant of phi (4.2)",
                       "1/s", "L_phi (4.2), (5.8)"),
          "L_G": Key("number > 0", "bounded over region", "bound on ||g(x)||", "",
                     "L_G (Assumption 4.1)"),
          "L_F": Key("number > 0", "bounded over region", "Lipschitz constant of F", "",
                     "L_F (4.17)"),
          "L_Vf": Key("number > 0", "bounded over region", "Lipschitz constant of V_f", "",
                      "L_Vf (4.17)"),
          "L_J": Key('"local" | "estimate" | "sound" | number > 0', '"local"', "per decision "
                     "and checked (local), estimated, the sound (4.17), or a number", "",
                     "L_J (4.17), (4.26)"),
          "L_J_factor": Key("number > 0", "1", "initial safety factor of an estimated L_J",
                            "1"),
          "min_interval": Key("number >= 0", "0 (none)", "floor of the interval (a floored "
                              "interval is not verified before sending)", "s"),
          "bisections": Key("integer >= 0", "2", "bisection steps of the check before "
                            "sending"),
          "margin": Key('"local" | "sound"', '"local"', "L_J of the check's disturbance "
                        "margin: the decision's estimate, or (4.17)"),
          "stretch": Key("number >= 1", "2 (at most T_p - tau_d)", "longest candidate of the "
                         "check before sending, times the interval of (4.26)", "1"),
          "error_bound": Key('"sharp" | "printed"', '"sharp"', "h_x of (4.24): sharp, or as "
                             "printed (twice as large)", "", "h_x (4.24)"),
          "local_law": _LOCAL_LAW,
          "grid": Key("number > 0", "1e-3", "resolution of Algorithm 4.1's search", "s"),
          **{k: v for k, v in _NONLINEAR_OCP_KEYS.items() if k in ("substeps", "solver",
                                                                  "solver_options")}},
    build=_build_adaptive_samples,
))


def _build_variable_horizon(cls: type[VariableHorizonMPC],
                            rule: Callable[[BuildContext], dict[str, Any]]
                            ) -> Callable[[BuildContext], Strategy]:
    """The builder of Algorithm 5.1 or 5.2 (``cls``) with the Python defaults
    (:class:`VariableHorizonMPC`) for the keys not given: alpha, and L_phi bounded over
    ``region`` or its default, fixed at the scenario's x0; ``rule`` reads the keys of its
    next-report rule."""
    def build(ctx: BuildContext) -> Strategy:
        from ..errors import InfeasibleProblem
        strategy = cls(
            ctx.model, ctx.Q, ctx.R, T0=ctx.value("T0", positive_scalar, required=True),
            delta=ctx.value("delta", positive_scalar, required=True),
            constraints=ctx.constraints,
            terminal=ctx.continuous_terminal(decrease=0.5, convention="x'Px <= epsilon^2"),
            L_phi=ctx.value("L_phi"), region=ctx.value("region"), **rule(ctx),
            lambda_min=ctx.value("lambda_min"),
            local_mode=ctx.value("local_mode", None, "plant"), delta_l=ctx.value("delta_l"),
            local_law=_local_law(ctx),
            parametrization=ctx.value("parametrization", None, "linear"),
            tau_d=ctx.value("tau_d", None, ctx.delay_bound),
            ocp_options={"substeps": ctx.value("substeps", positive_int, 4),
                         "solver": ctx.value("solver", default=DEFAULT_NLP_SOLVER),
                         "solver_options": ctx.value("solver_options", default={})},
            progress=ctx.progress,
            **({"alpha": ctx.value("alpha")} if "alpha" in ctx.controller else {}))
        if ctx.x0 is not None:
            try:
                strategy.calibrate(ctx.x0)
            except InfeasibleProblem as exc:
                raise InputError(f"Problem 5.1 is infeasible at x0 ({exc}); x0 must reach "
                                 "Phi_f within T0", key="[controller] T0") from None
        return strategy
    return build


_VARIABLE_HORIZON_KEYS = {
    "T0": Key("number > 0", "required", "initial prediction horizon T_0", "s", "T_0"),
    "delta": Key("number > 0", "required", "OCP grid at t_0 (N = T_0 / delta)", "s", "delta"),
    "alpha": Key("number in (0, 1)", "0.8", "horizon shrinking factor", "1",
                 "alpha (T_{k+1} = T_k* - alpha Delta_k)"),
    "L_phi": Key("number > 0", "||A||_P_f for an LTI plant, else bounded soundly over region",
                 "Lipschitz constant of phi in the P_f-norm (5.8)", "1/s",
                 "L_phi (4.2), (5.8)"),
    "region": Key(_REGION[0], _REGION[1], "state box of L_phi", _REGION[2]),
    "lambda_min": Key("number > 0", "computed", "lambda_min(Q^_P) of Lemma 5.1", "",
                      "lambda_min(Q^_P) (Lemma 5.1)"),
    "local_mode": _LOCAL_MODE, "delta_l": _DELTA_L,
    "local_law": _LOCAL_LAW,
    "parametrization": Key('"hold" | "linear"', '"linear"', "u* between OCP nodes"),
    "tau_d": Key(_TAU_D[0], _TAU_D[1], "delay bound compensated by prediction, 2 tau_d <= "
                 "Delta^min(T_0*)", *_TAU_D[2:]),
    **{k: v for k, v in _NONLINEAR_OCP_KEYS.items() if k in ("substeps", "solver",
                                                            "solver_options")},
}


register(StrategyInfo(
    name="intermittent-event", aliases=("alg5.1",),
    summary="Algorithm 5.1: shrinking-horizon OCP (Problem 5.1); the plant checks (5.24)-(5.25) "
            "every delta_k* = gamma Delta_k^min and reports when they fail",
    keys={**_VARIABLE_HORIZON_KEYS, "gamma": Key("number in (0, 1]", "0.5", "the check "
                                                 "period delta_k* = gamma Delta_k^min", "1",
                                                 "gamma (Alg. 5.1)")},
    build=_build_variable_horizon(IntermittentEventMPC,
                                  lambda ctx: {"gamma": ctx.value("gamma", None, 0.5)})))
register(StrategyInfo(
    name="variable-horizon", aliases=("alg5.2",),
    summary="Algorithm 5.2: shrinking-horizon OCP (Problem 5.1), next report at "
            "t_k + min(Delta_k^min, T_k*) (5.27)",
    keys={**_VARIABLE_HORIZON_KEYS,
          "period": Key("number > 0", "none", "a fixed interval in place of Delta_k^min: "
                        "periodic Problem 5.1 (the baseline)", "s"),
          "min_interval": Key("number >= 0", "delta", "floor of the interval (0: none)", "s")},
    build=_build_variable_horizon(SelfTriggeredVariableHorizonMPC,
                                  lambda ctx: {"period": ctx.value("period"),
                                               "min_interval": ctx.value("min_interval")})))
