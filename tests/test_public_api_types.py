"""Issue 27, item 6: every public callable answers a wrong-typed argument with an InputError.

The test enumerates the public names of :mod:`apmpc` (and of :mod:`apmpc.net`,
:mod:`apmpc.study`, :mod:`apmpc.scenario`), calls each with all its required parameters
(positional and keyword-only) set to values hypothesis draws from wrong types -- None, text,
nested lists of text, tables, bare objects, NaN and inf, booleans, negative and fractional
numbers -- and asserts that whatever is raised is an :class:`apmpc.InputError`: never a raw
TypeError, KeyError, AttributeError, ValueError, IndexError or LinAlgError.  The parameters a
deeper check depends on (``model``, ``n``, ``terminal``, ``constraints``) are sometimes given a
valid value; a second property gives the constructors with several checks in a row valid
arguments but one, so that the checks after the first are reached too.
"""

from __future__ import annotations

import contextlib
import inspect
import math
import tempfile
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import apmpc
import apmpc.net
import apmpc.scenario
import apmpc.study
from apmpc.errors import InputError

MODULES = (apmpc, apmpc.net, apmpc.study, apmpc.scenario)

# Records the library builds and hands back (a user reads their fields, never constructs one);
# Result is reached through its readers instead.
RECORDS = {"Result", "ControllerStatus", "PlantStatus", "Envelope", "Cell", "Sweep",
           "SweepOutcome", "BuildContext", "Scenario", "StrategyInfo"}



def _skipped(obj: Any) -> str | None:
    """Why a public name is not called, or None."""
    if not callable(obj):
        return "not callable"
    if inspect.isclass(obj) and issubclass(obj, BaseException):
        # exception classes take any message: raising them is their purpose, and an
        # InputError raised by InputError(...) itself would say nothing
        return "exception class"
    if inspect.isclass(obj) and (inspect.isabstract(obj) or getattr(obj, "_is_protocol", False)):
        # Strategy and PlantAdapter are interfaces to subclass, never instantiated
        return "abstract base class"
    return None


def _public_callables() -> dict[str, Callable[..., Any]]:
    found: dict[str, Callable[..., Any]] = {}
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            if name in RECORDS or _skipped(obj):
                continue
            if any(obj is seen for seen in found.values()):    # re-exported: call it once
                continue
            found[f"{module.__name__}.{name}"] = obj
    found["apmpc.Result.from_json"] = apmpc.Result.from_json
    found["apmpc.Result.from_dict"] = apmpc.Result.from_dict
    return found


CALLABLES = _public_callables()


def _signature(obj: Callable[..., Any]) -> inspect.Signature:
    """The signature that names the parameters: a constructor forwarding ``*args`` to its base
    (IntermittentEventMPC, SelfTriggeredFeedback, ...) is read from that base."""
    sig = inspect.signature(obj)
    bases = inspect.getmro(obj)[1:] if inspect.isclass(obj) else ()
    for base in bases:
        if not any(p.kind is p.VAR_POSITIONAL for p in sig.parameters.values()):
            break
        if "__init__" in vars(base):
            sig = inspect.signature(base.__init__)
            sig = sig.replace(parameters=list(sig.parameters.values())[1:])   # self
    return sig


def _parameters(obj: Callable[..., Any]) -> list[str]:
    """The required parameters (positional and keyword-only); all named ones when none is
    required (``cart_pendulum(m=..., ...)``)."""
    named = [p for p in _signature(obj).parameters.values()
             if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]
    required = [p.name for p in named if p.default is p.empty]
    return required or [p.name for p in named]


_text = st.text(alphabet="ab1.-x ", max_size=4)
WRONG = st.one_of(
    st.none(),
    _text,
    st.recursive(_text, lambda inner: st.lists(inner, min_size=1, max_size=3), max_leaves=5),
    st.dictionaries(_text, st.one_of(_text, st.integers(-3, 3), st.none()), max_size=2),
    st.builds(object),
    st.sampled_from([math.nan, math.inf, -math.inf]),
    st.booleans(),
    st.integers(-10**6, -1),
    st.floats(-1e6, -1e-6),
    st.sampled_from([0, 0.5, 1.5, 2.5]),        # numbers where a count or an object belongs
)

_MODEL = apmpc.spring_mass_damper()
VALID = {
    "model": _MODEL,
    "n": 2,
    "constraints": apmpc.Constraints(2, 1, u_min=-1.0, u_max=1.0),
    "terminal": apmpc.TerminalIngredients(np.eye(2), np.zeros((1, 2)), 1.0),
}


def _call(obj: Callable[..., Any], kwargs: dict[str, Any]) -> None:
    with tempfile.TemporaryDirectory() as here, contextlib.chdir(here), \
            warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            obj(**kwargs)
        except InputError:
            pass
        except Exception as exc:
            pytest.fail(f"{type(exc).__name__} escaped {obj.__qualname__}"
                        f"({', '.join(f'{k}={v!r:.40}' for k, v in kwargs.items())}): {exc}")


def _draw_and_call(name: str, data: st.DataObject) -> None:
    obj = CALLABLES[name]
    kwargs = {p: data.draw(st.one_of(st.just(VALID[p]), WRONG) if p in VALID else WRONG,
                           label=p)
              for p in _parameters(obj)}
    _call(obj, kwargs)


@pytest.mark.parametrize("name", sorted(CALLABLES))
@settings(max_examples=60, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_wrong_typed_arguments_raise_input_error(name: str, data: st.DataObject) -> None:
    _draw_and_call(name, data)


_C = apmpc.Constraints(2, 1, u_min=-1.0, u_max=1.0, du_max=5.0)
_TERMINAL = apmpc.continuous_terminal(_MODEL, np.eye(2), [[0.1]], _C)
_QR = {"model": _MODEL, "Q": np.eye(2), "R": [[0.1]]}
_VH = {**_QR, "T0": 3.0, "delta": 0.1, "constraints": _C, "terminal": _TERMINAL, "alpha": 0.5,
       "L_phi": 1.0}
#: Valid required arguments of the constructors and functions with several checks in a row.
VALID_CALLS: dict[str, dict[str, Any]] = {
    "PeriodicLinearMPC": {**_QR, "horizon": 2.0, "delta": 0.1},
    "PeriodicNonlinearMPC": {**_QR, "horizon": 2.0, "delta": 0.1},
    "MultipleDiscretizations": {**_QR, "horizon": 2.0, "delta": 0.1, "M": 3},
    "EventTriggeredFeedback": _QR,
    "SelfTriggeredFeedback": _QR,
    "ContractiveSetMPC": {**_QR, "delta": 0.1, "M": 3, "lam": 0.9, "constraints": apmpc.Constraints(
        2, 1, u_min=-1.0, u_max=1.0, x_min=-5.0, x_max=5.0)},
    "IntermittentEventMPC": _VH,
    "SelfTriggeredVariableHorizonMPC": _VH,
    "AdaptiveSamples": {**_QR, "horizon": 2.0, "delta": 0.1, "constraints": _C,
                        "constants": {"L_phi": 1.0, "L_f": 2.0}},
    "continuous_terminal": _QR,
    "discrete_terminal": {**_QR, "delta": 0.1},
    "w_hat_max": {"terminal": _TERMINAL, "Q": np.eye(2), "R": [[0.1]]},
    "ConstantDisturbance": {"n": 2, "bound": 0.1, "direction": [1.0, 0.0]},
    "SinusoidDisturbance": {"n": 2, "bound": 0.1, "direction": [1.0, 0.0]},
    "UniformDisturbance": {"n": 2, "bound": 0.1},
    "steady_state": {"model": _MODEL, "x": [0.0, 0.0]},
}
@pytest.mark.parametrize(("name", "parameter"), [
    pytest.param(name, p, id=f"{name}-{p}") for name, kwargs in VALID_CALLS.items()
    for p in kwargs])
@settings(max_examples=20, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_one_wrong_argument_among_valid_ones_raises_input_error(
        name: str, parameter: str, data: st.DataObject) -> None:
    """The checks after the first: every required argument valid but one."""
    kwargs = {**VALID_CALLS[name], parameter: data.draw(WRONG, label=parameter)}
    _call(getattr(apmpc, name), kwargs)


def test_every_public_name_is_called_or_skipped_for_a_reason() -> None:
    """The enumeration above does not silently lose a name: each one is called, a record, or
    skipped as an exception class / abstract base (a non-callable constant)."""
    for module in MODULES:
        for name in module.__all__:
            obj = getattr(module, name)
            called = any(obj is c for c in CALLABLES.values())
            assert called or name in RECORDS or _skipped(obj), f"{module.__name__}.{name}"
    assert "apmpc.simulate" in CALLABLES and "apmpc.Tracking" in CALLABLES


def test_input_error_takes_any_message() -> None:
    """InputError itself never fails on the message it is given (a number, None)."""
    assert InputError(1.5, key="k").one_line() == "k: 1.5"
    assert str(InputError(None)) == "None"
