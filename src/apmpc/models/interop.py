"""python-control interop: a ``control.StateSpace`` as an apmpc plant, with its names.

python-control is never imported here: a ``StateSpace`` is recognised by its attributes (``A``,
``B``, ``C``, ``D``, ``dt`` and the ``state_labels``, ``input_labels``, ``output_labels`` of
python-control >= 0.10), so apmpc does not depend on that package.  The way back, a run's
trajectory as a ``control.TimeResponseData``, is
:meth:`apmpc.Result.to_control_timeresponse`.
"""

from __future__ import annotations

from typing import Any

from ..errors import InputError
from .linear import LinearModel, state_space_parts
from .nonlinear import NonlinearModel


def from_control(sys: Any, **labels: Any) -> LinearModel:
    """The continuous LTI plant x' = A x + B u, y = C x of a python-control ``StateSpace``.

    Parameters
    ----------
    sys : control.StateSpace
        A continuous-time system (``dt == 0``; python-control's unspecified ``dt = None`` is
        read as continuous) with D = 0, or any object with ``A``, ``B`` and ``dt``.
    **labels
        ``name``, ``state_names``, ``input_names``, ``output_names``, ``state_units``,
        ``input_units`` or ``C`` in place of the system's own (see :class:`LinearModel`).

    Returns
    -------
    LinearModel
        With ``A``, ``B``, ``C`` and the system's name (unless python-control generated it,
        "sys[3]") and its ``state_labels``, ``input_labels`` and ``output_labels`` as
        ``state_names``, ``input_names`` and ``output_names``: a run's result records the
        state and input names (``settings["state_names"]``, ``settings["input_names"]``).

    Raises
    ------
    InputError
        For a discrete-time system (apmpc discretises the continuous plant itself), a direct
        feedthrough D != 0 without ``C`` given (apmpc's outputs are y = C x), or an object
        without ``A`` and ``B``.
    """
    return LinearModel(sys, **labels)


def as_model(model: Any, *, who: str = "apmpc", key: str = "model"
             ) -> LinearModel | NonlinearModel:
    """A plant argument as an apmpc model: a :class:`LinearModel` or :class:`NonlinearModel`
    as it is, a continuous-time python-control ``StateSpace`` through :func:`from_control`.

    Parameters
    ----------
    model : LinearModel, NonlinearModel or control.StateSpace
    who : str
        What takes the plant, for the message about a discrete-time system (e.g. "the
        periodic strategy").
    key : str
        The parameter's name in the errors.

    Raises
    ------
    InputError
        (key ``key``) for a discrete-time system or an object that is no plant.
    """
    if isinstance(model, LinearModel | NonlinearModel):
        return model
    if not (hasattr(model, "A") and hasattr(model, "B")):
        raise InputError(f"expected a LinearModel, a NonlinearModel or a continuous-time "
                         f"control.StateSpace, got {type(model).__name__}", key=key,
                         source="argument")
    state_space_parts(model, outputs=False, who=who, key=key)
    return from_control(model)
