"""Optimal control problems: the sampled-data QP of Problem 3.1, the one-step LP of Problem 3.2,
the continuous-time nonlinear OCP of Problem 4.1 (direct multiple shooting with CasADi), and the
QP/LP solvers behind them (:mod:`apmpc.ocp.solvers`)."""

from .linear_qp import QPSolution, SampledDataProblem, SampledDataQP
from .one_step_lp import OneStepLP
from .solvers import LP, QP, SOLVERS, Solver, SolverResult, available_solvers, make_solver

__all__ = ["LP", "QP", "SOLVERS", "OneStepLP", "QPSolution", "SampledDataProblem",
           "SampledDataQP", "Solver", "SolverResult", "available_solvers", "make_solver"]
