"""The plant sessions of a controller process (:mod:`apmpc.net.controller`): their defaults,
one session's record, the live status line and the fresh strategy each new session is served
by."""

from __future__ import annotations

import copy
import statistics
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from .._validation import instance
from ..loop.controller_node import ControllerNode
from ..loop.ledger import Ledger
from ..loop.protocol import StateReport
from ..loop.strategy import Strategy
from ..scenario.loading import (
    EXAMPLE_PREFIX,
    EXAMPLES_DIR,
    THESIS_PREFIX,
    Scenario,
    scenario_from_dict,
)
from .secure import Envelope
from .transport import Address

SESSION_TIMEOUT = 60.0
"""Default wall-clock seconds without a report after which a plant session expires."""
MAX_SESSIONS = 100
"""Default largest number of plant sessions served at once."""
KEY_MISMATCH_BURST = 3
"""Unauthenticated datagrams from one address that are reported as a likely key mismatch."""

SessionKey = tuple[int | None, int]
"""(plant id or None, session) of a plant session."""


@dataclass
class ControllerStatus:
    """What the live status line shows (``ledger``: all sessions together)."""

    ledger: Ledger = field(default_factory=Ledger)
    decisions: int = 0
    failures: int = 0
    dropped: int = 0
    restarts: int = 0
    decision_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    peer: Address | None = None
    dropped_by: dict[str, int] = field(default_factory=dict)
    sessions: int = 0
    """Plant sessions served now."""
    sessions_total: int = 0
    """Plant sessions opened since the start."""
    building: int = 0
    """Sessions waiting for their strategy."""

    def line(self) -> str:
        med = (f"{statistics.median(self.decision_times) * 1e3:.3g} ms"
               if self.decision_times else "-")
        why = ", ".join(f"{k} {v}" for k, v in self.dropped_by.items() if v)
        live = f"live {self.sessions}" + (f", building {self.building}" if self.building
                                          else "")
        return (f"controller reports {self.ledger.reports_received} "
                f"(stale {self.ledger.reports_stale})  decisions {self.decisions} "
                f"(failures {self.failures})  median decision {med}  "
                f"packets {self.ledger.packets_sent}  dropped {self.dropped}"
                f"{f' ({why})' if why else ''}  "
                f"plant sessions {self.sessions_total} ({live})")


def fresh_strategy(scenario: Scenario) -> Strategy:
    """A new instance of the scenario's strategy for a new plant session: a
    :meth:`~apmpc.loop.strategy.Strategy.session` of the scenario's strategy when it
    :attr:`~apmpc.loop.strategy.Strategy.shares_problem` (the matrices and set-ups shared, the
    per-session state new: well under a millisecond), else one built from the scenario's
    table as :func:`apmpc.scenario.loading.load_scenario` built the scenario's (the file is
    not read again: an edit since does not change what a long-running controller serves).

    Raises
    ------
    InputError
        ``scenario`` is not a Scenario, or as loading the scenario would (for example a
        dynamics file that is gone).
    """
    scenario = instance(scenario, "scenario", Scenario,
                        "a Scenario (apmpc.scenario.load_scenario)")
    if scenario.strategy.shares_problem:
        return scenario.strategy.session()
    source = scenario.source
    base: Path | None
    if source.startswith(THESIS_PREFIX):
        base = None
    elif source.startswith(EXAMPLE_PREFIX):
        base = EXAMPLES_DIR
    else:
        base = Path(source).parent
    return scenario_from_dict(copy.deepcopy(scenario.data), source=source, base=base).strategy


@dataclass(eq=False)
class PlantSession:
    """One plant session: its strategy's node (None while the strategy is built), its ledger
    and counters, the report held while it waits."""

    plant: int | None
    session: int
    peer: Address
    started: float                      # monotonic
    last: float                         # monotonic, last datagram
    ledger: Ledger = field(default_factory=Ledger)
    node: ControllerNode | None = None
    pending: tuple[StateReport, Address, int, Envelope] | None = None
    decisions: int = 0
    failures: int = 0
    waiting_since: float | None = None

    @property
    def key(self) -> SessionKey:
        return self.plant, self.session


def peer_text(peer: Address) -> str:
    """``host:port``, ``[host]:port`` for an IPv6 address."""
    host, port = peer
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
