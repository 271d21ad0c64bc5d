"""``[controller] solver`` and ``solver_options`` of the nonlinear schemes: an NLP backend of
:data:`apmpc.numerics.nlp_solvers.NLP_SOLVERS` (or any other CasADi nlpsol plugin, through the
generic adapter) and its options table."""

from __future__ import annotations

from typing import Any

import casadi as ca

from ..errors import InputError
from ..numerics.nlp_solvers import nlp_backend


def solver_name(value: Any, key: str) -> str:
    """The name of an NLP backend (``NLP_SOLVERS.choice``, :func:`nlp_backend`): a registered
    one, or a CasADi nlpsol plugin available here (the generic adapter)."""
    return nlp_backend(value, key).name


def solver_options(value: Any, key: str) -> dict[str, Any]:
    """A table of solver options: names to numbers, strings, booleans or lists of them.
    Sub-tables are flattened to dotted names ({ipopt = {max_iter = 50}} is "ipopt.max_iter");
    CasADi checks the names and types when the solver is built."""
    if not isinstance(value, dict):
        raise InputError(f"expected a table of solver options, got {value!r}", key=key)
    flat: dict[str, Any] = {}

    def walk(v: Any, name: str) -> None:
        where = f"{key}.{name}"
        if isinstance(v, dict):
            for k, w in v.items():
                walk(w, f"{name}.{k}")
            return
        if isinstance(v, list):
            if not all(isinstance(w, bool | int | float | str) for w in v):
                raise InputError("expected a list of numbers or strings", key=where)
        elif not isinstance(v, bool | int | float | str):
            raise InputError(f"expected a number, string or boolean, got {v!r}", key=where)
        if "." not in name and _is_plugin(name):
            raise InputError(f"the options of the {name!r} plugin are a table, e.g. "
                             f"{name} = {{max_iter = 100}}, got {v!r}", key=where)
        if name in flat:
            raise InputError("is given twice (as a dotted name and in a sub-table)", key=where)
        flat[name] = v

    for k, v in value.items():
        walk(v, str(k))
    return flat


def _is_plugin(name: str) -> bool:
    try:
        return bool(ca.has_nlpsol(name))
    except Exception:
        return False
