"""The QP/LP backends by name: a registry of descriptions (:class:`QPBackend`), one per
adapter (:class:`apmpc.numerics.qp.Solver`), as CVXPY keys its solvers by name.

The problems (:class:`QP`, :class:`LP`), the adapter contract and the multipliers' sign
convention are in :mod:`apmpc.numerics.qp`; the built-in adapters ("daqp", the default, "osqp",
"piqp", "highs", "clarabel") in :mod:`apmpc.numerics.qp_backends`.  They register through
:meth:`QP_SOLVERS.add <apmpc._registry.Registry.add>` exactly as a third-party backend does
through an entry point of the group ``apmpc.qp_solvers`` naming a :class:`QPBackend` (or a
list of them)::

    [project.entry-points."apmpc.qp_solvers"]
    my-qp = "my_package.qp:BACKEND"

A solver name is checked in one place, :func:`backend` (``[controller] solver``, the
``solver`` keyword of every linear scheme, :func:`make_solver`).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from .._registry import Key, Registry
from .._validation import instance
from ..errors import InputError
from .qp import FAILED, INF, INFEASIBLE, LP, OPTIMAL, QP, Solver, SolverResult, Status
from .qp_backends import ClarabelSolver, DAQPSolver, HiGHSSolver, OSQPSolver, PIQPSolver

__all__ = ["DEFAULT_SOLVER", "FAILED", "INF", "INFEASIBLE", "LP", "OPTIMAL", "QP", "QP_SOLVERS",
           "ClarabelSolver", "DAQPSolver", "HiGHSSolver", "OSQPSolver", "PIQPSolver",
           "QPBackend", "Solver", "SolverResult", "Status", "available_solvers", "backend",
           "make_solver", "solver_class"]


@dataclass(frozen=True)
class QPBackend:
    """A QP/LP backend: what it is, the options it documents, and its adapter.

    Attributes
    ----------
    solver : type of Solver
        The adapter; its ``name`` is the backend's name (``[controller] solver = NAME``), its
        ``package`` the Python package that must be importable.
    summary : str
        One line for ``apmpc list``.
    keys : mapping of str to Key
        The solver options it documents (``[controller] solver_options``; the solver takes
        any of its own settings by its own names, these are the ones worth knowing).
    qp, lp : bool
        Whether it solves QPs and LPs.
    aliases : tuple of str
        Other accepted names.
    """

    solver: type[Solver]
    summary: str
    keys: Mapping[str, Key] = field(default_factory=dict)
    qp: bool = True
    lp: bool = True
    aliases: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return self.solver.name

    @property
    def package(self) -> str:
        return self.solver.package

    @property
    def installed(self) -> bool:
        """Whether its package is importable here (looked up each time: about 1 ms)."""
        return importlib.util.find_spec(self.package) is not None

    def build(self, problem: QP | LP, options: Mapping[str, Any] | None = None) -> Solver:
        """Set ``problem`` up in this solver (:class:`apmpc.numerics.qp.Solver`)."""
        kind, solves = ("LP", self.lp) if isinstance(problem, LP) else ("QP", self.qp)
        if not solves:
            raise InputError(f"the solver {self.name!r} solves no {kind}s; "
                             f"{_installed_choices(lp=kind == 'LP')} do", key="solver")
        return self.solver(problem, options)


def _check(entry: QPBackend) -> None:
    instance(entry, "backend", QPBackend, "a QPBackend")
    if not (isinstance(entry.solver, type) and issubclass(entry.solver, Solver)):
        raise InputError(f"expected a subclass of apmpc.numerics.qp.Solver, got "
                         f"{entry.solver!r}", key="backend.solver", source="argument")
    for attr in ("name", "package", "label"):
        if not isinstance(getattr(entry.solver, attr, None), str):
            raise InputError(f"the adapter {entry.solver.__name__} has no {attr} (a string)",
                             key=f"backend.solver.{attr}", source="argument")
    instance(entry.summary, "backend.summary", str, "a string")
    instance(entry.keys, "backend.keys", Mapping, "a mapping of option names to Keys")
    if not (entry.qp or entry.lp):
        raise InputError("a backend solves QPs, LPs or both", key="backend.qp",
                         source="argument")


#: The QP/LP backends by name: the built-in ones, and those of third-party packages registered
#: under the entry-point group ``apmpc.qp_solvers`` (:mod:`apmpc._registry`).
QP_SOLVERS: Registry[QPBackend] = Registry("QP/LP solver", "apmpc.qp_solvers", QPBackend,
                                           check=_check)

#: The backend of every linear scheme unless ``[controller] solver`` says otherwise.
DEFAULT_SOLVER = DAQPSolver.name


def _tolerance(default: str, meaning: str) -> Key:
    return Key("number", default, meaning)


for _entry in (
        QPBackend(DAQPSolver, "dual active set, dense (the default); keeps its working set "
                  "between QP solves; LPs in the proximal-point mode",
                  {"primal_tol": _tolerance("1e-9 (LP 1e-10)", "primal feasibility tolerance"),
                   "iter_limit": Key("integer", "5000", "iteration limit"),
                   "eta_prox": _tolerance("1e-12 (LP)", "proximal-point weight of an LP")}),
        QPBackend(OSQPSolver, "ADMM, sparse; warm-started, not polished",
                  {"eps_abs": _tolerance("1e-9", "absolute tolerance"),
                   "eps_rel": _tolerance("1e-9", "relative tolerance"),
                   "max_iter": Key("integer", "100000", "iteration limit"),
                   "polishing": Key("boolean", "false", "polish the ADMM solution (OSQP 1.0 "
                                    "then prints on stdout)")}),
        QPBackend(PIQPSolver, "proximal interior point, dense or sparse",
                  {"eps_abs": _tolerance("1e-9", "absolute tolerance"),
                   "eps_rel": _tolerance("1e-9", "relative tolerance")}),
        QPBackend(HiGHSSolver, "HiGHS: dual simplex for LPs (hot-started), active set for QPs",
                  {"primal_feasibility_tolerance": _tolerance("1e-9", "primal feasibility"),
                   "dual_feasibility_tolerance": _tolerance("1e-9", "dual feasibility"),
                   "threads": Key("integer", "1", "threads")}),
        QPBackend(ClarabelSolver, "conic interior point, sparse; no presolve",
                  {"tol_gap_abs": _tolerance("1e-9", "absolute duality gap"),
                   "tol_gap_rel": _tolerance("1e-9", "relative duality gap"),
                   "tol_feas": _tolerance("1e-9", "feasibility tolerance")})):
    QP_SOLVERS.add(_entry)


def available_solvers() -> list[str]:
    """The names of the registered backends whose package is installed."""
    return [b.name for b in QP_SOLVERS.entries() if b.installed]


def backend(name: object, key: str = "solver") -> QPBackend:
    """The installed backend registered under ``name`` (or an alias): the one check of a QP/LP
    solver name.

    Raises
    ------
    InputError
        When ``name`` is not registered (the message lists the valid names and any plug-in
        that could not be loaded) or its package is not installed (it names the installed
        choices), with key ``key``.
    """
    entry = QP_SOLVERS.choice(name, key)
    try:
        importlib.import_module(entry.package)
    except ImportError:
        raise InputError(f"solver {name!r} needs the package {entry.package!r}, which is not "
                         f"installed; the installed solvers are {_installed_choices()}",
                         key=key) from None
    return entry


def solver_class(name: object) -> type[Solver]:
    """The adapter of the installed backend ``name`` (:func:`backend`)."""
    return backend(name).solver


def _installed_choices(lp: bool | None = None) -> str:
    """The installed solvers (of LPs, or of QPs, when ``lp`` says), quoted, for a message
    (looked up only then: finding the packages' specs takes about 3 ms, more than a DAQP
    set-up of Problem 3.1)."""
    return ", ".join(f'"{b.name}"' for b in QP_SOLVERS.entries() if b.installed and (
        lp is None or (b.lp if lp else b.qp)))


def make_solver(problem: QP | LP, name: str = DEFAULT_SOLVER,
                options: Mapping[str, Any] | None = None) -> Solver:
    """Set ``problem`` up in the backend registered as ``name``.

    Parameters
    ----------
    problem : QP or LP
    name : str
        A name of :data:`QP_SOLVERS` ("daqp", the default, "osqp", "piqp", "highs",
        "clarabel", or a plug-in's).
    options : mapping, optional
        The solver's own settings.

    Returns
    -------
    Solver

    Raises
    ------
    InputError
        For an unknown or uninstalled solver, or one that does not solve this kind of
        problem (key ``solver``), or an unknown option (key ``solver_options``).
    SolverFailure
        If the solver refuses the problem.
    """
    return backend(name).build(problem, options)
