"""Optimal control problems: the sampled-data QP of Problem 3.1 and the continuous-time
nonlinear OCP of Problem 4.1 (direct multiple shooting with CasADi)."""

from .linear_qp import QPSolution, SampledDataProblem, SampledDataQP

__all__ = ["QPSolution", "SampledDataProblem", "SampledDataQP"]
