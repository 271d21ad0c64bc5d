"""The NLP backends of the nonlinear OCPs (Problems 4.1 and 5.1) by name: one adapter
(:class:`NLPBackend`) per CasADi ``nlpsol`` plugin, carrying what is solver-specific.

An adapter says which options keep the solver quiet and set its tolerances, which options a
first solve without multipliers and a solve started from shifted multipliers get (the
primal-dual warm start of :mod:`apmpc.ocp.warm_start`), whether it takes the NLP's exact
derivatives as functions (the structured and compiled derivatives of
:mod:`apmpc.ocp.structured`), and how its return status maps to success, infeasibility or
failure.

========== ============ ===============================================================
name       plugin       what it is
========== ============ ===============================================================
"ipopt"    ipopt        interior point (the default): structured, compiled derivatives,
                        primal-dual warm start, an adaptive-barrier first attempt
"sqp"      sqpmethod    CasADi's SQP with qpOASES for its QPs (alias "sqpmethod"): the
                        same structured derivatives (exact Hessian), warm-started
                        multipliers
========== ============ ===============================================================

Any other CasADi nlpsol plugin of this installation is accepted by name through the generic
adapter (:func:`nlp_backend`): the plugin's own defaults, CasADi's AD of the whole NLP, a
primal warm start only, and success as CasADi's ``stats()["success"]`` says.

The built-in backends register through :meth:`NLP_SOLVERS.add
<apmpc._registry.Registry.add>` exactly as a third-party one does through an entry point of the
group ``apmpc.nlp_solvers`` naming an :class:`NLPBackend` (or a list of them)::

    [project.entry-points."apmpc.nlp_solvers"]
    my-nlp = "my_package.nlp:BACKEND"
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Iterator, Mapping
from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca

from .._registry import Key, Registry
from .._validation import instance
from ..errors import InputError
from ..models.constraints import Constraints

__all__ = ["DEFAULT_NLP_SOLVER", "IPOPT_WARM", "NLP_SOLVERS", "IpoptBackend", "NLPBackend",
           "Outcome", "SQPBackend", "nlp_backend"]

#: What a solve came to: an optimum, a proof of infeasibility, or anything else.
Outcome = Literal["success", "infeasible", "failed"]

IPOPT_WARM: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_strategy": "adaptive",
    "ipopt.mu_init": 1e-6,
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
    "ipopt.warm_start_slack_bound_frac": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
}
"""IPOPT's options of a solve started from a shifted primal-dual solution: it then typically
needs 2-5 iterations instead of 14 (``benchmarks/ocp_unicycle.py``)."""

# The solver's own final values are the solution; CasADi need not re-evaluate the gradient of
# the Lagrangian after the solve (it would need AD of the compiled functions).
_NO_REEVAL: dict[str, Any] = {
    "calc_lam_p": False, "calc_lam_x": False, "calc_f": False, "calc_g": False,
    "no_nlp_grad": True,
}


@contextmanager
def _stdout_silenced() -> Iterator[None]:
    """File descriptor 1 sent to the null device: for solvers that print from C on set-up
    whatever their options say (qpOASES's banner), which would corrupt ``apmpc run --json -``."""
    sys.stdout.flush()
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    try:
        with open(os.devnull, "w", encoding="utf-8") as null:
            os.dup2(null.fileno(), 1)
        yield
    finally:
        libc.fflush(None)            # what C buffered goes to the null device, not later
        os.dup2(saved, 1)
        os.close(saved)


@dataclass(frozen=True)
class NLPBackend:
    """An NLP backend: a CasADi nlpsol plugin and what the OCP needs to know about it.

    Attributes
    ----------
    name : str
        The name used in ``[controller] solver`` and the ``solver`` keyword of the nonlinear
        schemes.
    summary : str
        One line for ``apmpc list``.
    plugin : str
        The CasADi nlpsol plugin (default: ``name``).
    aliases : tuple of str
        Other accepted names.
    keys : mapping of str to Key
        The options it documents (``[controller] solver_options``, by CasADi's names).
    defaults : mapping
        Options of every solve: quiet, and the tolerances (``solver_options`` override them).
    first_attempt : mapping or None
        Options of a first attempt of a solve without multipliers, repeated with
        ``defaults`` when it fails (None: no such attempt).
    warm : mapping or None
        Options of a solve started from shifted multipliers (None: the solver takes no
        multipliers as a start, and only the primal guess is shifted).
    structured : bool
        Whether it takes the NLP's exact derivatives as functions (``grad_f``, ``jac_g``,
        ``hess_lag``, :meth:`derivative_options`), so that the interval-wise and compiled
        derivatives are used; else CasADi's AD of the whole NLP.
    generated : mapping of str to str
        The derivative functions CasADi generates for a solver built with AD that the other
        attempts of a solve share: option name to the function's name.
    succeeded, infeasible : frozenset of str
        Return statuses that count as success (besides ``stats()["success"]``) and as a proof
        of infeasibility.
    iteration_limit : str
        The name of its iteration-limit option ("" when it has none that apmpc knows): an
        iteration budget, such as the check before sending of Algorithm 4.1, sets it.
    conics : tuple of str
        CasADi conic (QP) plugins it needs.
    silence_setup : bool
        Whether its set-up prints from C and is silenced (:meth:`quiet`).
    """

    name: str
    summary: str
    plugin: str = ""
    aliases: tuple[str, ...] = ()
    keys: Mapping[str, Key] = field(default_factory=dict)
    defaults: Mapping[str, Any] = field(default_factory=dict)
    first_attempt: Mapping[str, Any] | None = None
    warm: Mapping[str, Any] | None = None
    structured: bool = False
    generated: Mapping[str, str] = field(default_factory=dict)
    succeeded: frozenset[str] = frozenset()
    infeasible: frozenset[str] = frozenset()
    iteration_limit: str = ""
    conics: tuple[str, ...] = ()
    silence_setup: bool = False

    @property
    def casadi_plugin(self) -> str:
        return self.plugin or self.name

    @property
    def installed(self) -> bool:
        """Whether CasADi has its nlpsol plugin (and the QP plugins it needs) here."""
        return _has("nlpsol", self.casadi_plugin) and all(_has("conic", c) for c in self.conics)

    def options(self, constraints: Constraints) -> dict[str, Any]:
        """The options of every solve of an OCP with these constraints: :attr:`defaults`."""
        return dict(self.defaults)

    def derivative_options(self, functions: Mapping[str, ca.Function]) -> dict[str, Any]:
        """The options that hand the NLP's exact derivatives to the solver (only for a
        :attr:`structured` backend): ``functions`` are IPOPT's ``grad_f`` (w, p) -> (f,
        grad f), ``jac_g`` (w, p) -> (g, jac g) and ``hess_lag`` (w, p, sigma, lam) -> the
        upper triangle of the Hessian of sigma f + lam'g."""
        return {**functions, **_NO_REEVAL}

    def shared_derivatives(self, solver: ca.Function) -> dict[str, ca.Function]:
        """The derivative functions CasADi generated for ``solver`` (:attr:`generated`)."""
        return {option: solver.get_function(fn) for option, fn in self.generated.items()
                if solver.has_function(fn)}

    def outcome(self, stats: Mapping[str, Any]) -> Outcome:
        """What the solver's ``stats()`` say the solve came to."""
        status = str(stats.get("return_status", "unknown"))
        if stats.get("success", False) or status in self.succeeded:
            return "success"
        return "infeasible" if status in self.infeasible else "failed"

    def nlpsol(self, name: str, oracle: Any, options: Mapping[str, Any]) -> ca.Function:
        """``casadi.nlpsol(name, plugin, oracle, options)`` (inside :meth:`quiet`)."""
        return ca.nlpsol(name, self.casadi_plugin, oracle, dict(options))

    def quiet(self) -> AbstractContextManager[None]:
        """The context of its set-up: building the solvers and their first memory (a
        solver's buffer interface is one), silenced when :attr:`silence_setup` says."""
        return _stdout_silenced() if self.silence_setup else nullcontext()


def _has(kind: str, plugin: str) -> bool:
    try:
        return bool(ca.has_nlpsol(plugin) if kind == "nlpsol" else ca.has_conic(plugin))
    except Exception:
        return False


class IpoptBackend(NLPBackend):
    """IPOPT, with the options of soft state rows (:meth:`options`)."""

    def options(self, constraints: Constraints) -> dict[str, Any]:
        """:attr:`defaults`, and with soft state rows, whose penalty c1 s + (c2 / 2) s^2 has
        slopes and slack multipliers of the order of c1 (``soft_weight``, 1e4 by default):

        * ``bound_relax_factor = 0``: IPOPT relaxes every bound by 1e-8 before it starts, so
          the slacks would end at s = -1e-8 instead of 0, and the linear term would pay
          c1 1e-8 per slack for that.
        * ``nlp_scaling_max_gradient = s_max = 100 max(1, c1)``: by default IPOPT scales an
          objective whose gradient exceeds 100 down (by about 100 / c1), and relaxes its
          stopping test when the average multiplier exceeds s_max = 100; both loosened the
          solve of a soft problem by about c1 / 100 (its inputs up to 9e-5 from the hard
          optimum with no soft row active, on the pendulum of tests/test_soft_ocp.py).  With
          them the soft optimum equals the hard one to the hard solve's own accuracy, at about
          10 % more iterations on cold solves and up to 70 % on warm-started ones (which had
          stopped early)."""
        opts = dict(self.defaults)
        if constraints.soft_rows:
            c1, _ = constraints.soft_penalty_coefficients
            scale = 100.0 * max(1.0, c1)
            opts.update({"ipopt.bound_relax_factor": 0.0,
                         "ipopt.nlp_scaling_max_gradient": scale, "ipopt.s_max": scale})
        return opts


class SQPBackend(NLPBackend):
    """CasADi's sqpmethod, which takes the derivatives as ``jac_fg`` and a full ``hess_lag``."""

    def derivative_options(self, functions: Mapping[str, ca.Function]) -> dict[str, Any]:
        """``jac_fg`` (w, p) -> (f, grad f, g, jac g) from IPOPT's ``grad_f`` and ``jac_g``,
        and the symmetric Hessian of the Lagrangian from its upper triangle."""
        grad_f, jac_g, hess = functions["grad_f"], functions["jac_g"], functions["hess_lag"]
        w, p = ca.MX.sym("x", grad_f.size1_in(0)), ca.MX.sym("p", grad_f.size1_in(1))
        sigma, lam = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", jac_g.size1_out(0))
        f, df = grad_f(w, p)
        g, dg = jac_g(w, p)
        jac_fg = ca.Function("nlp_jac_fg", [w, p], [f, df, g, dg],
                             ["x", "p"], ["f", "grad_f_x", "g", "jac_g_x"])
        full = ca.Function("nlp_hess_l", [w, p, sigma, lam],
                           [ca.triu2symm(hess(w, p, sigma, lam))],
                           ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
        return {"jac_fg": jac_fg, "hess_lag": full, **_NO_REEVAL}


def _check(entry: NLPBackend) -> None:
    instance(entry, "backend", NLPBackend, "an NLPBackend")
    for attr in ("name", "summary", "plugin"):
        instance(getattr(entry, attr), f"backend.{attr}", str, "a string")
    if not entry.name.strip():
        raise InputError("expected a non-empty name", key="backend.name", source="argument")
    for attr in ("keys", "defaults"):
        instance(getattr(entry, attr), f"backend.{attr}", Mapping, "a mapping")


#: The NLP backends by name: the built-in ones, and those of third-party packages registered
#: under the entry-point group ``apmpc.nlp_solvers`` (:mod:`apmpc._registry`).
NLP_SOLVERS: Registry[NLPBackend] = Registry("NLP solver", "apmpc.nlp_solvers", NLPBackend,
                                             check=_check)

#: The NLP solver of the nonlinear schemes unless ``[controller] solver`` says otherwise.
DEFAULT_NLP_SOLVER = "ipopt"

NLP_SOLVERS.add(IpoptBackend(
    DEFAULT_NLP_SOLVER, "interior point (the default): structured and compiled derivatives, "
    "primal-dual warm start",
    keys={"ipopt.tol": Key("number", "1e-8", "IPOPT's convergence tolerance"),
          "ipopt.max_iter": Key("integer", "500", "iteration limit"),
          "ipopt.mu_strategy": Key("string", "adaptive, then monotone",
                                   "barrier update (given: every attempt uses it)")},
    defaults={"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
              "ipopt.tol": 1e-8, "ipopt.max_iter": 500},
    # the adaptive barrier update needs about half the iterations of the monotone default
    # from a poor guess (the first solve of a closed loop)
    first_attempt={"ipopt.mu_strategy": "adaptive"},
    warm=IPOPT_WARM, structured=True,
    generated={"grad_f": "nlp_grad_f", "jac_g": "nlp_jac_g", "hess_lag": "nlp_hess_l"},
    succeeded=frozenset({"Solve_Succeeded", "Solved_To_Acceptable_Level"}),
    infeasible=frozenset({"Infeasible_Problem_Detected", "Restoration_Failed"}),
    iteration_limit="ipopt.max_iter"))

NLP_SOLVERS.add(SQPBackend(
    "sqp", "CasADi's SQP (sqpmethod) with qpOASES: exact Hessian from the structured "
    "derivatives, warm-started multipliers", plugin="sqpmethod", aliases=("sqpmethod",),
    keys={"tol_pr": Key("number", "1e-9", "primal infeasibility tolerance"),
          "tol_du": Key("number", "1e-9", "dual infeasibility tolerance"),
          "max_iter": Key("integer", "100", "iteration limit")},
    defaults={"qpsol": "qpoases", "qpsol_options": {"printLevel": "none", "error_on_fail": False},
              "print_header": False, "print_iteration": False, "print_status": False,
              "print_time": False, "tol_pr": 1e-9, "tol_du": 1e-9, "max_iter": 100,
              "error_on_fail": False},
    warm={}, structured=True, generated={"jac_fg": "nlp_jac_fg", "hess_lag": "nlp_hess_l"},
    iteration_limit="max_iter", conics=("qpoases",), silence_setup=True))


def nlp_backend(name: object, key: str = "solver") -> NLPBackend:
    """The NLP backend registered under ``name`` (or an alias); any other nlpsol plugin that
    CasADi has here gets the generic adapter (the plugin's defaults, CasADi's AD, primal warm
    start only).  The one check of an NLP solver name.

    Raises
    ------
    InputError
        When ``name`` is neither (the message lists the registered backends and any plug-in
        that could not be loaded), or a registered backend's CasADi plugins are missing, with
        key ``key``.
    """
    found = NLP_SOLVERS.find(name)
    if found is None and isinstance(name, str) and name and _has("nlpsol", name):
        return NLPBackend(name, f"CasADi's nlpsol plugin {name!r} (generic adapter)")
    try:
        entry = NLP_SOLVERS.choice(name, key)
    except InputError as exc:
        raise InputError(f"{exc.message}; CasADi has no nlpsol plugin of that name here",
                         key=key) from None
    if not entry.installed:
        needs = ", ".join((entry.casadi_plugin, *entry.conics))
        raise InputError(f"the NLP solver {name!r} needs the CasADi plugins {needs}, which "
                         "this CasADi does not have", key=key)
    return entry
