"""The ledger: every message, measurement and OCP solve of a run, counted."""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass
class Ledger:
    """Counts of one run.

    ``*_sent = *_received + *_lost`` holds for both directions once a run has finished: the
    simulator delivers the messages still in flight at the end before it closes the ledger.
    ``*_stale`` counts received messages that were dropped because a newer one had already
    arrived (reordering by a random delay).  ``measurements`` counts the plant node's state
    samples that were not reported (event checks, local-controller samples);
    ``sensor_samples`` the output samples of an estimating plant node (output feedback,
    :mod:`apmpc.loop.sensing`), neither of them a transmission.
    """

    reports_sent: int = 0
    reports_received: int = 0
    reports_lost: int = 0
    reports_stale: int = 0
    report_retries: int = 0
    packets_sent: int = 0
    packets_received: int = 0
    packets_lost: int = 0
    packets_stale: int = 0
    measurements: int = 0
    sensor_samples: int = 0
    ocp_solves: int = 0
    bytes_up: int = 0
    bytes_down: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    def balanced(self) -> bool:
        """sent = received + lost in both directions."""
        return (self.reports_sent == self.reports_received + self.reports_lost
                and self.packets_sent == self.packets_received + self.packets_lost)
