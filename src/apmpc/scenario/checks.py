"""The rules every scenario section shares: a table has only the keys of its section, an error
raised by code that names a library parameter is moved to the key of the file
(:data:`PARAMETER_LOCATIONS`), and a numerical breakdown while building from validated input is
bad input (:func:`numerics`)."""

from __future__ import annotations

import warnings
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from ..errors import InfeasibleProblem, InputError, SolverFailure
from . import schema


def relocated(exc: InputError, key: str) -> InputError:
    """The same error, at ``key``."""
    return InputError(exc.message, key=key, source=exc.source)


def check_keys(table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
    """``table`` (None: an empty one), refused when it is not a table or has a key outside
    ``allowed``; ``where`` names the section ("[channel]", "(top level)")."""
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise InputError(f"expected a table, got {type(table).__name__}", key=where)
    for key in table:
        if key not in allowed:
            raise InputError(f"unknown key {key!r}; valid keys: {', '.join(allowed)}",
                             key=f"{where} {key}" if where != "(top level)" else key)
    return table


#: Where the parameters of the library live in a scenario file.  The key of an InputError
#: raised by a strategy, the terminal ingredients or the lambda-contractive set names a Python
#: parameter; this table gives its location, ``"[section] key"``, or ``"[section]"`` for a
#: parameter whose entries are keys of that section (``constraints.du_max`` is
#: ``[constraints] du_max``, ``constants.L_phi`` is ``[controller] L_phi``; the entries of
#: ``ocp_options`` are ``[controller]`` keys too).  A parameter not listed, and every
#: parameter that is a ``[controller]`` key of the strategy being built (the feedback gain K
#: of Chapter 2), is the ``[controller]`` key of the same name; a dotted parameter not listed
#: as a whole is located by its first part (``region.x_min`` is ``[controller] region.x_min``).
PARAMETER_LOCATIONS: dict[str, str] = {
    "Q": "[cost] Q", "R": "[cost] R",
    "terminal": "[terminal]", "P": "[terminal] P", "K": "[terminal] K",
    "epsilon": "[terminal] epsilon", "epsilon_f": "[terminal] epsilon_f",
    "level": "[terminal] level", "level_f": "[terminal] level_f",
    "verify": "[terminal] verify",
    "constraints": "[constraints]",
    **{k: f"[constraints] {k}" for k in schema.keys("constraints")},
    "x0": "[simulation] x0",
    "model": "[plant] kind", "model.is_input_affine": "[plant] input_affine",
    "model.linearization": "[plant] dynamics", "A, B": "[plant] A, B",
    "constants": "[controller]", "ocp_options": "[controller]",
    "lam": "[controller] lambda", "method": "[controller] set_method",
}


def scenario_key(parameter: str | None, controller_keys: Collection[str] = ()) -> str:
    """The location in a scenario file of a library parameter (:data:`PARAMETER_LOCATIONS`).

    Parameters
    ----------
    parameter : str or None
        The key of an InputError raised by the library (None: the ``[controller]`` table as a
        whole).  A key that is already a location (``"[plant] kind"``) is returned as it is.
    controller_keys : collection of str
        The ``[controller]`` keys of the strategy being built; they take precedence over the
        table.

    Returns
    -------
    str
        ``"[section] key"`` or ``"[section]"``.
    """
    if parameter is None:
        return "[controller]"
    if parameter.startswith("["):
        return parameter
    head, dot, rest = parameter.partition(".")
    if parameter in controller_keys or head in controller_keys:
        return f"[controller] {parameter}"
    if parameter in PARAMETER_LOCATIONS:
        return PARAMETER_LOCATIONS[parameter]
    where = PARAMETER_LOCATIONS.get(head, f"[controller] {head}")
    if not dot:
        return where
    return f"{where} {rest}" if where.endswith("]") else f"{where}.{rest}"


@contextmanager
def section(name: str) -> Iterator[None]:
    """Prefix keys of the InputErrors raised inside with ``[name]`` (for code that validates
    the keys of that section itself)."""
    try:
        yield
    except InputError as exc:
        key = exc.key
        if key is None:
            key = f"[{name}]"
        elif not key.startswith("["):
            key = f"[{name}] {key}"
        raise relocated(exc, key) from None


@contextmanager
def parameters(controller_keys: Collection[str] = ()) -> Iterator[None]:
    """Locate the keys of the InputErrors raised inside, which name library parameters, in the
    scenario file (:func:`scenario_key`): for building strategies, terminal ingredients and
    lambda-contractive sets."""
    try:
        yield
    except InputError as exc:
        raise relocated(exc, scenario_key(exc.key, controller_keys)) from None


@contextmanager
def numerics(key: str) -> Iterator[None]:
    """Numerical breakdowns while building from (validated) input are bad input at ``key``:
    overflow, singular matrices, exhausted memory, a solver plugin refusing its options."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            yield
    except (InputError, KeyboardInterrupt):
        raise
    except MemoryError:
        raise InputError("not enough memory to build this controller; reduce the problem's "
                         "size (horizon / delta, M, the number of states)", key=key) from None
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, RecursionError) as exc:
        raise InputError(f"numerical failure while building the controller "
                         f"({type(exc).__name__}: {first_line(exc)}); check the magnitudes of "
                         "the plant, cost and controller values", key=key) from None
    except (SolverFailure, InfeasibleProblem) as exc:
        raise InputError(f"the solver failed before the run ({first_line(exc)}); check the "
                         "solver options, the horizon and x0", key=key) from None
    except RuntimeError as exc:           # CasADi: unknown options, plugin errors
        raise InputError(f"the solver could not be set up: {first_line(exc)}",
                         key=key) from None


def first_line(exc: BaseException, limit: int = 200) -> str:
    """The message of ``exc`` on one line, cut at ``limit`` characters."""
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit] + "..."
