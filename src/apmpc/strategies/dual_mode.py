"""The dual mode of Chapters 4 and 5: once x(t_k) is in Phi the local controller kappa takes
over, in one of the two ways of Remark 4.1.

* ``"plant"``: kappa runs at the plant, continuously, and nothing is transmitted any more.
* ``"network"``: the controller sends kappa(x(t_k)) to be held for delta_l and asks for the
  next report after delta_l (sample-and-hold over the network).

kappa is the gain K of the terminal ingredients (u = K x) or a nonlinear law (a casadi Function
x -> u, installed at the plant under the name ``"kappa"``).  Both act on the error e = x - x_s
of the strategy's target: the packets are built in plant coordinates by the strategy that owns
the dual mode (:meth:`~apmpc.loop.strategy.Strategy.local_feedback`,
:meth:`~apmpc.loop.strategy.Strategy.plant_input`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from .._validation import Array, choice, positive_scalar
from ..errors import InputError
from ..loop.protocol import ControlPacket, LocalFeedback, NoReport, ReportAt, SampleAndHold
from ..loop.strategy import Strategy
from ..numerics.lipschitz import outside_region
from ..numerics.terminal import TerminalIngredients

LAW_NAME = "kappa"


class DualMode:
    """Local control inside Phi (one job: the packets of the dual mode).

    Parameters
    ----------
    terminal : TerminalIngredients
        Phi = {x'Px <= level} and the gain K.
    local_mode : {"plant", "network"}
    delta_l : float
        Sample-and-hold period of kappa over the network, and of the plant-side fallback.
    local_law : casadi.Function, optional
        A nonlinear kappa (used instead of K).
    """

    def __init__(self, terminal: TerminalIngredients, local_mode: str, delta_l: float,
                 local_law: Any = None):
        if terminal.K is None and local_law is None:
            raise InputError("the dual mode needs a local controller: a gain K or a local law",
                             key="terminal.K")
        self.terminal = terminal
        self.local_mode = choice(local_mode, "local_mode", ("plant", "network"))
        self.delta_l = positive_scalar(delta_l, "delta_l")
        self.local_law = local_law

    def contains(self, x: Array) -> bool:
        """x in Phi."""
        return bool(self.terminal.contains(x))

    def laws(self) -> dict[str, Any]:
        """The nonlinear local law to install at the plant, if any."""
        return {LAW_NAME: self.local_law} if self.local_law is not None else {}

    def kappa(self, x: Array) -> Array:
        if self.local_law is not None:
            return np.asarray(self.local_law(x), float).ravel()
        return self.terminal.K @ np.asarray(x, float)

    def _law(self) -> tuple[Array | None, str | None]:
        """(K, law name) of kappa for a :class:`LocalFeedback`."""
        if self.local_law is not None:
            return None, LAW_NAME
        return self.terminal.K, None

    def fallback(self, owner: Strategy) -> LocalFeedback:
        """kappa sampled every delta_l at the plant (for schedules that run out), in the plant
        coordinates of ``owner``'s target."""
        K, law = self._law()
        return owner.coords.local_feedback(K, period=self.delta_l, law=law)

    def packet(self, t: float, x: Array, owner: Strategy) -> ControlPacket:
        """The dual-mode packet at the error x(t_k) - x_s in Phi, in the plant coordinates of
        ``owner``'s target."""
        cert = {"local": True, "V_f": float(self.terminal.value(x))}
        if self.local_mode == "plant":
            K, law = self._law()
            sched = owner.coords.local_feedback(K, None, math.inf, law=law)
            return ControlPacket(t=t, schedule=sched, next_report=NoReport(), fallback=sched,
                                 mode="local", certificate=cert)
        u = owner.coords.plant_input(self.kappa(x))
        return ControlPacket(t=t, schedule=SampleAndHold(u[None, :], np.array([self.delta_l])),
                             next_report=ReportAt(t + self.delta_l),
                             fallback=self.fallback(owner), mode="local", certificate=cert)

    def settings(self) -> dict[str, Any]:
        return {"local_mode": self.local_mode, "delta_l": self.delta_l,
                "local_law": LAW_NAME if self.local_law is not None else "K x"}


class DualModeStrategy(Strategy):
    """A strategy with a dual mode ``self.dual``: its local laws and fallback, and the switch
    to kappa inside Phi at the top of ``decide`` (Algorithms 4.2, 5.1 and 5.2)."""

    dual: DualMode
    terminal: TerminalIngredients

    def local_laws(self) -> dict[str, Any]:
        return self.dual.laws()

    def fallback(self) -> LocalFeedback:
        return self.dual.fallback(self)

    #: The box {x_min, x_max} the scheme's Lipschitz constants were bounded over (None: they
    #: hold everywhere, e.g. ||A||_{P_f} of an LTI plant, or are still pending).
    region: dict[str, Any] | None = None

    def outside_constants_region(self, t: float, x: Array, constants: str) -> bool:
        """Whether the error state x lies outside :attr:`region`, the box the constants
        ``constants`` (their names, for the warning) were bounded over; warned about once per
        run.  The decision is then marked ``outside_constants_region``."""
        if not outside_region(self.region, x):
            return False
        self.warn_once("region", f"the state left the region of {constants} at t = {t:g}: "
                       "they are bounded only inside it (constants() \"how\"; the decisions "
                       "are marked outside_constants_region)")
        return True

    def local_packet(self, t: float, x: Array) -> ControlPacket | None:
        """The dual mode's packet when the error x is in Phi (None outside)."""
        if not self.dual.contains(x):
            return None
        return self.dual.packet(t, x, self)
