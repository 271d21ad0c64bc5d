"""Plots of 2-D polytopes (e.g. the lambda-contractive sets of Fig. 3.11)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from ..errors import InputError

if TYPE_CHECKING:
    from .polytope import Polytope


def order_vertices_2d(V: np.ndarray) -> np.ndarray:
    """The vertices of a convex polygon in counter-clockwise order (by angle about the mean)."""
    V = np.asarray(V, float)
    centre = V.mean(axis=0)
    angle = np.arctan2(V[:, 1] - centre[1], V[:, 0] - centre[0])
    return V[np.argsort(angle)]


def plot_polytope(P: Polytope, ax: Any = None, **kwargs: Any) -> Any:
    """Fill the polygon of a 2-D polytope with ``ax.fill`` (kwargs passed on).

    Parameters
    ----------
    P : Polytope
        A 2-D polytope; an empty one draws nothing.
    ax : matplotlib.axes.Axes, optional
        Axes to draw on; a new figure is made when None.
    **kwargs
        Passed to :meth:`matplotlib.axes.Axes.fill` (e.g. ``color``, ``alpha``, ``label``).

    Returns
    -------
    matplotlib.axes.Axes
    """
    if P.dim != 2:
        raise InputError(f"expected a 2-D polytope, got dimension {P.dim}", key="P",
                         source="argument")
    if ax is None:
        import matplotlib.pyplot as plt

        _, ax = plt.subplots()
    if P.is_empty():
        return ax
    V = order_vertices_2d(P.vertices)
    ax.fill(V[:, 0], V[:, 1], **kwargs)
    ax.autoscale_view()
    return ax
