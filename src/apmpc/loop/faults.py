"""Faults of the networked loop and the theorem check of every decision.

The thesis's guarantees (Theorems 3.1, 3.2, 4.1, 5.1 and Chapter 2's decrease of V) are proved
for a loop whose messages arrive, in time, and whose plant applies exactly what was planned.
On a real network that is an assumption, and a decision's certificate says whether it held.

**Faults.**  Between two reports the plant node records what went wrong
(:attr:`StateReport.faults <apmpc.loop.protocol.StateReport>`), and the controller node adds
what it sees; the decision that answers the report lists them in its certificate as
``faults`` (sorted names, empty when none):

``late_packet``
    a packet applied since the previous report arrived after its start;
``fallback``
    the plant applied its fallback (the schedule ran out before a newer packet arrived);
``retry``
    this report repeats an unanswered one (a report or its packet was lost or late);
``stale_packet``
    a packet was dropped as older than the one being applied;
``disturbance``
    a disturbance acts on the plant beyond what the scheme's theorem accounts for
    (:meth:`~apmpc.loop.strategy.Strategy.covers_disturbance`; named at every decision of
    such a run: the nominal theorems assume none);
``report_lost``
    the controller never received a report sent before this one (a gap in the sequence);
``outside_region``
    the state lies outside the region where the scheme's local law keeps the input in U
    (Chapter 2's level set of V, set by the strategy).

**Theorem checks.**  A strategy that proves something per decision records it in the
certificate as ``theorem`` (:class:`TheoremCheck`): the quantity checked, the bound it must not
exceed, and whether it held.  :func:`theorem_counts` sorts a run's checks three ways: held,
violated under a fault (outside the theorem's assumptions), and violated with no fault -- the
last is a bug of the scheme or of its implementation and must be 0.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

#: The fault names the plant node sets, in the order of their bits on the wire.
PLANT_FAULTS = ("late_packet", "fallback", "retry", "stale_packet", "disturbance")
#: Every fault name a certificate may list.
FAULTS = (*PLANT_FAULTS, "report_lost", "outside_region")


def fault_bits(faults: Iterable[str]) -> int:
    """The plant faults as a bit mask (bit j: :data:`PLANT_FAULTS` [j])."""
    bits = 0
    for name in faults:
        bits |= 1 << PLANT_FAULTS.index(name)
    return bits


def faults_of_bits(bits: int) -> frozenset[str]:
    """The inverse of :func:`fault_bits`; raises ValueError on an unknown bit."""
    if bits >> len(PLANT_FAULTS):
        raise ValueError(f"unknown fault bits {bits:#x}")
    return frozenset(name for j, name in enumerate(PLANT_FAULTS) if bits >> j & 1)


@dataclass(frozen=True)
class TheoremCheck:
    """One decision's check of its scheme's theorem: ``value <= bound`` (to a tolerance the
    strategy has applied: ``holds`` is the verdict).

    Attributes
    ----------
    name : str
        What is checked, with the thesis's number, e.g. "Theorem 3.1 (3.18)".
    holds : bool or None
        The verdict; None when there is nothing to check at this decision (the first one,
        a restart after a failure).
    value, bound : float or None
        The checked quantity and its bound (for a decrease: the new value and the old one
        less the required decrease).
    reason : str or None
        Why nothing was checked (``holds`` None), where the strategy says.
    """

    name: str
    holds: bool | None
    value: float | None = None
    bound: float | None = None
    reason: str | None = None

    def as_dict(self) -> dict[str, Any]:
        out = {"name": self.name, "holds": self.holds, "value": self.value,
               "bound": self.bound}
        if self.reason is not None:
            out["reason"] = self.reason
        return out


def theorem_counts(certificates: Iterable[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The ``theorem_checks`` metric of a run from its decisions' certificates: ``name``,
    ``held``, ``violated_under_fault``, ``violated_no_fault`` and ``not_checked``; None when no
    decision carries a check (the scheme states none)."""
    counts = {"held": 0, "violated_under_fault": 0, "violated_no_fault": 0, "not_checked": 0}
    names: list[object] = []          # as the certificates carry them (str(None) included)
    for cert in certificates:
        check = cert.get("theorem")
        if not isinstance(check, Mapping):
            continue
        if check.get("name") not in names:
            names.append(check.get("name"))
        holds = check.get("holds")
        if holds is None:
            counts["not_checked"] += 1
        elif holds:
            counts["held"] += 1
        elif cert.get("faults"):
            counts["violated_under_fault"] += 1
        else:
            counts["violated_no_fault"] += 1
    if not names:
        return None
    return {"name": "; ".join(str(n) for n in names), **counts}
