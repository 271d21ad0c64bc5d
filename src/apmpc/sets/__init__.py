"""Polytopes for Section 3.2: H/V-representations, exact projection, redundancy removal, gauge.

The main object is :class:`Polytope`, P = {x : H x <= h}, used for the constraint sets
X, U (3.25)-(3.26), the iterates of (3.31) and the lambda-contractive set S (3.34) with its
gauge function Psi_S (Lemma 3.3).
"""

from .plotting import order_vertices_2d, plot_polytope
from .polytope import (
    DUPLICATE_DECIMALS,
    INTERIOR_TOL,
    REDUNDANCY_TOL,
    ROW_ZERO_TOL,
    VERIFY_TOL,
    VERTEX_MERGE_TOL,
    Polytope,
)
from .projection import eliminate_variable, fourier_motzkin

__all__ = [
    "DUPLICATE_DECIMALS",
    "INTERIOR_TOL",
    "REDUNDANCY_TOL",
    "ROW_ZERO_TOL",
    "VERIFY_TOL",
    "VERTEX_MERGE_TOL",
    "Polytope",
    "eliminate_variable",
    "fourier_motzkin",
    "order_vertices_2d",
    "plot_polytope",
]
