"""What a strategy is built from: :class:`BuildContext`, the validated plant, cost and
constraints of a scenario with its raw ``[controller]``, ``[terminal]`` and ``[disturbance]``
tables, handed to the ``build`` of the strategy's :class:`~apmpc.scenario.registry.StrategyInfo`."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import choice, positive_scalar, symmetric_psd
from ..errors import InputError
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from .checks import parameters, relocated
from .solver_choice import solver_name, solver_options


def _ocp_choice(value: Any, key: str) -> str:
    return choice(value, key, ("sampled-data", "continuous"))


#: ``[controller]`` keys shared by several strategies: one rule each, applied by
#: :meth:`BuildContext.value` when the builder gives no validator of its own.
COMMON_KEYS: dict[str, Callable[[Any, str], Any]] = {
    "solver": solver_name,
    "solver_options": solver_options,
    "ocp": _ocp_choice,
}


@dataclass
class BuildContext:
    """What a strategy builder gets from a scenario.

    ``controller``, ``terminal`` and ``disturbance`` are the raw tables; use :meth:`value` to
    read a ``[controller]`` key with a validator, and the ``*_terminal`` helpers to turn the
    ``[terminal]`` table into :class:`TerminalIngredients`.
    """

    source: str
    model: LinearModel | NonlinearModel
    Q: np.ndarray
    R: np.ndarray
    constraints: Constraints
    controller: dict[str, Any]
    terminal: dict[str, Any]
    disturbance: dict[str, Any]
    delay_bound: float = 0.0
    progress: Callable[[str], None] | None = None
    x0: np.ndarray | None = None

    def value(self, key: str, validator: Callable[[Any, str], Any] | None = None,
              default: Any = None, *, required: bool = False) -> Any:
        """A ``[controller]`` value, validated (the validator gets (value, key label))."""
        label = f"[controller] {key}"
        if key not in self.controller:
            if required:
                raise InputError(f"is required by strategy "
                                 f"{self.controller.get('strategy')!r}", key=label)
            return default
        raw = self.controller[key]
        if validator is None:
            validator = COMMON_KEYS.get(key)
        return validator(raw, label) if validator is not None else raw

    def terminal_level(self, key: str, squared: bool) -> float | None:
        """The level of Phi (``key = "level"``) or Phi_f (``"level_f"``) given in [terminal]:
        ``level`` as written (Phi = {x'Px <= level}), or the chapter's ``epsilon`` converted
        (epsilon^2 where the chapter writes x'Px <= epsilon^2, else epsilon); None if neither."""
        t, eps_key = self.terminal, key.replace("level", "epsilon")
        if key in t:
            return positive_scalar(t[key], key)
        if eps_key in t:
            v = positive_scalar(t[eps_key], eps_key)
            return v * v if squared else v
        return None

    @contextmanager
    def _level_keys(self) -> Iterator[None]:
        """Name the key the scenario wrote (``level`` or ``epsilon``) in the InputErrors about
        the size of Phi or Phi_f, which the library raises as either."""
        try:
            yield
        except InputError as exc:
            if exc.key in ("level", "epsilon", "level_f", "epsilon_f"):
                suffix = "_f" if exc.key.endswith("_f") else ""
                key = f"epsilon{suffix}" if f"epsilon{suffix}" in self.terminal \
                    else f"level{suffix}"
                raise relocated(exc, key) from None
            raise

    def discrete_terminal(self, delta: float) -> TerminalIngredients:
        """Assumption 3.1 ingredients for the hold delta (Chapter 3: the level is epsilon)."""
        t = self.terminal
        with parameters(), self._level_keys():
            for key in ("epsilon_f", "level_f"):
                if key in t:
                    raise InputError("is not used by the Chapter 3 strategies", key=key)
            if not isinstance(self.model, LinearModel):
                raise InputError("the Chapter 3 strategies need a linear plant",
                                 key="[plant] kind")
            verify = t.get("verify", True)
            if not isinstance(verify, bool):
                raise InputError("expected true or false", key="verify")
            return discrete_terminal(self.model, self.Q, self.R, delta, self.constraints,
                                     P=t.get("P"), K=t.get("K"),
                                     epsilon=self.terminal_level("level", False),
                                     verify=verify)

    def continuous_terminal(self, *, decrease: float, convention: str) -> TerminalIngredients:
        """Assumption 2.2 / 4.2 (decrease = 1) or Lemma 5.1 (decrease = 1/2) ingredients.

        ``level`` is Phi's level as written; ``epsilon`` follows the scenario's chapter
        (``convention``): the level is epsilon, or epsilon^2.  When P is given without K the
        region is taken as given (a non-linear local controller, e.g. the unicycle's, is not
        checked here).
        """
        t = self.terminal
        sq = convention == "x'Px <= epsilon^2"
        with parameters(), self._level_keys():
            if "verify" in t:
                raise InputError("is defined for the Chapter 3 terminal check only",
                                 key="verify")
            eps, eps_f = self.terminal_level("level", sq), self.terminal_level("level_f", sq)
            if "P" in t and "K" not in t:
                P = symmetric_psd(t["P"], "P", self.model.n, definite=True)
                if eps is None:
                    raise InputError("is required when P is given without K (or epsilon, "
                                     "in the chapter's form)", key="level")
                if eps_f is not None and not eps_f < eps:
                    raise InputError("must be smaller than epsilon (level_f < level: Phi_f "
                                     "inside Phi)", key="level_f")
                return TerminalIngredients(P=P, K=None, level=eps, level_f=eps_f,
                                           convention=convention,  # type: ignore[arg-type]
                                           certificate={"kind": "given", "verified": False})
            if self.progress is not None and not isinstance(self.model, LinearModel):
                self.progress("certifying the terminal region (interval branch and bound)")
            return continuous_terminal(self.model, self.Q, self.R, self.constraints,
                                       decrease=decrease, K=t.get("K"), P=t.get("P"),
                                       level=eps, level_f=eps_f,
                                       convention=convention)  # type: ignore[arg-type]
