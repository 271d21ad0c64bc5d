"""Optimal control problems, described apart from their solvers: the sampled-data QP of
Problem 3.1, the one-step LP of Problem 3.2, the continuous-time nonlinear OCP of Problems 4.1
and 5.1 (direct multiple shooting with CasADi).  The QP/LP solvers behind them are the adapters
of :mod:`apmpc.numerics.solvers`."""

from .linear_qp import QPSolution, SampledDataProblem, SampledDataQP
from .one_step_lp import OneStepLP

__all__ = ["OneStepLP", "QPSolution", "SampledDataProblem", "SampledDataQP"]
