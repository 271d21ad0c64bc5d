"""The plant's watch over the assumptions of a real-time loop.

A scheme's guarantee assumes that every packet answers its report within the delay bound
tau_d the strategy compensates (Remarks 3.2 and 4.4; tau_d = 0: at once), that messages are
lost no more often than the channel says, and that the state stays where the guarantee
covers it.  On a real network, and on a loaded machine at a fast ``--time-scale``, these can
break without a word.  :class:`AssumptionWatch` measures them in scenario time, as the plant
process sees them:

* the **round trip** of every exchange: a report's sending to the arrival of the packet that
  answers it;
* **late packets**: those that arrive after their start (the plant applies them from their
  arrival, with the old input held meanwhile);
* **retries** against what the channel's loss explains: with loss probabilities p_up and
  p_down a report goes unanswered with probability p = 1 - (1 - p_up)(1 - p_down), and more
  than r p + 3 sqrt(r p (1 - p)) + 2 retries among r reports is not loss;
* the **compute time** against tau_d, in scenario time: the controller's share of each
  exchange -- from the report's departure to the answer's, whose authenticated send time its
  envelope carries (:class:`apmpc.net.secure.Envelope`), i.e. the round trip less the
  downlink: the decision, the controller's wait for a CPU and the uplink -- and the plant's
  own step (the wall time of one pass of its loop, times the time scale; measured, not
  warned: the plant's delays lie within the round trip it measures).  The loop leaves them
  :data:`COMPUTE_SHARE` of tau_d (the rest is the network's); a wall-clock time grows with
  the time scale in scenario time, so a fast ``--time-scale`` on a slow machine eats the
  budget.  On two hosts the controller's share is as exact as their clocks agree; an answer
  sent, by these clocks, before its report left or after it arrived gives no figure
  (``compute_unmeasured``).  The controller's log has the decision time itself, which
  ``apmpc summarize --controller-log`` reports instead;
* the **time on the fallback**;
* the **silence** of the controller: no packet for ``silence`` seconds of scenario time while
  a report is unanswered.

It **warns** with one line (``warn``) the first time a kind occurs and again each time its
count doubles, naming the figures and the lever (``--time-scale``, ``[controller] tau_d``,
``[channel] timeout``).  A compute time over its share of tau_d is a warning only: the
guarantee assumes the whole round trip within tau_d, and the run keeps its assumptions
(:attr:`AssumptionWatch.kept`) as long as the round trip does.

It declares a **fault** (:meth:`AssumptionWatch.check` returns the reason) when the state
leaves the region the guarantee covers -- its distance to the target grows beyond
``divergence`` times the largest distance the run started from or was asked to travel, or a
hard state constraint is violated by more than ``violation_tol`` -- or when the controller
stays silent; the plant process then stops or goes on (``--on-fault``).
"""

from __future__ import annotations

import itertools
import math
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from .._validation import Array
from .metrics import active_index
from .protocol import TIME_TOLERANCE, ControlPacket

OnFault = Literal["stop", "continue"]
COMPUTE_SHARE = 0.5
"""The share of tau_d the controller's compute time may take before the watch warns (the
plant's steps over it are counted); the rest of the round trip budget is the network's."""
STEP_SAMPLES = 65536
"""The plant's newest steps whose median and p99 are reported (a long run has many)."""
MARGIN_KINDS = frozenset({"compute"})
"""Warnings about the budget's margin, not about a broken assumption (they leave
:attr:`AssumptionWatch.kept` true)."""


def spread(samples: Sequence[float]) -> dict[str, float | None]:
    """median, p99 and max of times in scenario seconds (None when there are none)."""
    a = np.asarray(samples, float)
    if a.size == 0:
        return {"median": None, "p99": None, "max": None}
    return {"median": float(np.median(a)), "p99": float(np.quantile(a, 0.99)),
            "max": float(a.max())}


@dataclass(frozen=True)
class WatchSettings:
    """What the watch compares its measurements with.

    Attributes
    ----------
    tau_d : float
        The delay bound the strategy compensates (scenario seconds; 0: none).
    loss_up, loss_down : float
        The channels' loss probabilities as configured.
    timeout : float
        The plant's retry timeout (scenario seconds), named in the retry warning.
    silence : float
        Scenario seconds without a packet, while a report is unanswered, that make a fault.
    divergence : float
        The factor of the divergence fault (see the module docstring).
    violation_tol : float
        Relative tolerance of the constraint fault: a hard state row violated by more than
        ``violation_tol * max(1, |h|)``.
    on_fault : {"stop", "continue"}
        What the plant process does at a fault.
    compute_share : float
        The share of tau_d the controller's compute time may take before the watch warns
        (:data:`COMPUTE_SHARE`; the plant's steps over it are counted).
    """

    tau_d: float
    loss_up: float
    loss_down: float
    timeout: float
    silence: float
    divergence: float = 10.0
    violation_tol: float = 0.01
    on_fault: OnFault = "stop"
    compute_share: float = COMPUTE_SHARE


class AssumptionWatch:
    """Measures a run's assumptions at the plant (module docstring).

    Parameters
    ----------
    settings : WatchSettings
    x0 : array_like
        The initial state.
    targets : sequence of dict, optional
        The setpoint schedule (``t``, ``x_s`` per segment; None: the origin).
    radius : float
        The convergence radius (the smallest distance the divergence test scales with).
    state_rows : (H, h), optional
        The hard state constraints H x <= h in plant coordinates.
    warn : callable
        Receives each one-line warning.
    """

    def __init__(self, settings: WatchSettings, x0: Array, *,
                 targets: Sequence[dict[str, Any]] | None = None, radius: float = 1e-3,
                 state_rows: tuple[Array, Array] | None = None,
                 warn: Callable[[str], None] = lambda text: None):
        self.settings = settings
        self.warn = warn
        n = np.size(x0)
        segments = list(targets or [{"t": 0.0, "x_s": np.zeros(n)}])
        self._starts = [float(seg["t"]) for seg in segments]
        self._xs = [np.asarray(seg["x_s"], float) for seg in segments]
        steps = [float(np.linalg.norm(b - a)) for a, b in itertools.pairwise(self._xs)]
        self.scale = max(float(np.linalg.norm(np.asarray(x0, float) - self._xs[0])), *steps,
                         radius)
        self.state_rows = state_rows
        self._sent: dict[int, float] = {}
        self._left: dict[int, float] = {}
        self.round_trips: list[float] = []
        self._over: dict[str, int] = {"round trip": 0, "compute": 0, "plant step": 0}
        self.compute: list[float] = []
        self.compute_unmeasured = 0
        self.plant_steps: deque[float] = deque(maxlen=STEP_SAMPLES)
        self.plant_step_count = 0
        self.plant_step_max = 0.0
        self.exchanges = 0
        self.late = 0
        self.max_lateness = 0.0
        self.reports = 0
        self.retries = 0
        self.fallback_time = 0.0
        self._last_state_t: float | None = None
        self._in_fallback = False
        self._last_packet_t = 0.0
        self._unanswered_since: float | None = None
        self._answered = -1
        self._warned: dict[str, int] = {}
        self.warnings: list[str] = []
        self.fault: dict[str, Any] | None = None

    # ---- events ------------------------------------------------------------------------------
    def report_sent(self, t: float, seq: int, reason: str, *, left: float | None = None
                    ) -> None:
        """A report of the state at scenario time ``t`` left the plant (at ``left``, the
        scenario time of the plant's clock; default ``t``)."""
        self.reports += 1
        self._sent[seq] = t
        self._left[seq] = t if left is None else left
        if reason == "retry":
            self.retries += 1
            self._check_retries()
        if self._unanswered_since is None:
            self._unanswered_since = t

    def packet_arrived(self, t: float, packet: ControlPacket, *,
                       answered: float | None = None) -> None:
        """A packet arrived at scenario time ``t`` (before the plant node decided whether to
        apply it); ``answered``: when the controller sent it, on the plant's clock (from its
        envelope's send time; None: not known)."""
        self._last_packet_t = t
        sent = self._sent.pop(packet.reply_to, None)
        left = self._left.pop(packet.reply_to, None)
        for seq in [s for s in self._sent if s < packet.reply_to]:
            del self._sent[seq]                     # older reports: answered by this one
            del self._left[seq]
        if packet.reply_to > self._answered:
            self._answered = packet.reply_to
            self._unanswered_since = min(self._sent.values()) if self._sent else None
        if sent is not None:
            rtt = t - sent
            self.exchanges += 1
            self.round_trips.append(rtt)
            tau = self.settings.tau_d
            if self._exceeds("round trip", rtt, tau):
                over = self._over["round trip"]
                self._say("round trip", over,
                          f"round trip {rtt:.3g} s (scenario time) exceeds the strategy's "
                          f"tau_d = {tau:.3g} s ({over} of {self.exchanges} exchanges): lower "
                          "--time-scale, or raise [controller] tau_d")
            if answered is not None and left is not None:
                self._controller_share(answered - left, t - left)
        lateness = t - packet.schedule_start
        if lateness > TIME_TOLERANCE:
            self.late += 1
            self.max_lateness = max(self.max_lateness, lateness)
            self._say("late", self.late,
                      f"packet {packet.seq} arrived {lateness:.3g} s after its start ({self.late}"
                      f" late so far; the strategy compensates tau_d = "
                      f"{self.settings.tau_d:.3g} s): raise [controller] tau_d, or lower "
                      "--time-scale")

    def _controller_share(self, c: float, span: float) -> None:
        """The controller's share ``c`` of an exchange whose report left ``span`` before its
        answer arrived (scenario seconds)."""
        if not -TIME_TOLERANCE <= c <= span + TIME_TOLERANCE:
            self.compute_unmeasured += 1            # the two clocks disagree
            return
        c = min(max(c, 0.0), span)
        self.compute.append(c)
        if self._exceeds("compute", c, self.settings.compute_share * self.settings.tau_d):
            over = self._over["compute"]
            self._say("compute", over,
                      f"the controller answered {c:.3g} s (scenario time) after the report "
                      f"left, {100 * c / self.settings.tau_d:.3g} % of tau_d = "
                      f"{self.settings.tau_d:.3g} s, more than the "
                      f"{100 * self.settings.compute_share:.3g} % its compute time may take "
                      f"({over} of {len(self.compute)} exchanges): lower --time-scale, or give "
                      "the controller a faster machine")

    def plant_step(self, seconds: float) -> None:
        """One pass of the plant's loop took ``seconds`` of scenario time (its wall time
        times the time scale): measured and counted against the same share, not warned --
        the plant's own delays lie within the round trip it measures, whose warning names
        them, and a first pass or a first hold length pays one-off set-up costs."""
        self.plant_steps.append(seconds)
        self.plant_step_count += 1
        self.plant_step_max = max(self.plant_step_max, seconds)
        self._exceeds("plant step", seconds, self.settings.compute_share * self.settings.tau_d)

    def _exceeds(self, kind: str, value: float, budget: float) -> bool:
        """Whether ``value`` is over a positive ``budget`` (counted per kind)."""
        over = budget > 0 and value > budget * (1 + 1e-9) + TIME_TOLERANCE
        self._over[kind] += over
        return over

    def check(self, t: float, x: Array, in_fallback: bool) -> str | None:
        """The state ``x`` at scenario time ``t``: accumulate the fallback time; the reason
        of a fault that begins now (None: none, or one already declared)."""
        if self._last_state_t is not None and self._in_fallback:
            self.fallback_time += max(t - self._last_state_t, 0.0)
        self._last_state_t, self._in_fallback = t, in_fallback
        if self.fault is not None:
            return None
        reason = self._state_fault(t, np.asarray(x, float)) or self._silence_fault(t)
        if reason is not None:
            self.fault = {"t": t, "reason": reason}
        return reason

    # ---- what is wrong -----------------------------------------------------------------------
    def _state_fault(self, t: float, x: Array) -> str | None:
        if not np.all(np.isfinite(x)):
            return f"the state is not finite at t = {t:g}"
        x_s = self._xs[active_index(self._starts, t)]
        distance = float(np.linalg.norm(x - x_s))
        limit = self.settings.divergence * self.scale
        if distance > limit:
            return (f"the state diverges: ||x - x_s|| = {distance:.3g} at t = {t:g}, over "
                    f"{self.settings.divergence:g} times the run's scale {self.scale:.3g}")
        if self.state_rows is not None and self.state_rows[1].size:
            H, h = self.state_rows
            excess = H @ x - h
            j = int(np.argmax(excess - self.settings.violation_tol * np.maximum(1, abs(h))))
            if excess[j] > self.settings.violation_tol * max(1.0, abs(float(h[j]))):
                return (f"the state violates its constraints by {float(excess[j]):.3g} at "
                        f"t = {t:g}")
        return None

    def _silence_fault(self, t: float) -> str | None:
        since = self._unanswered_since
        if since is None:
            return None
        silent = t - max(since, self._last_packet_t)
        if silent > self.settings.silence:
            return (f"the controller has not answered for {silent:.3g} s of scenario time "
                    f"(last packet at t = {self._last_packet_t:g}): is it still running?")
        return None

    def _check_retries(self) -> None:
        s = self.settings
        p = 1.0 - (1.0 - s.loss_up) * (1.0 - s.loss_down)
        r = self.reports
        explained = r * p + 3.0 * math.sqrt(r * p * (1.0 - p)) + 2.0
        if self.retries > explained:
            self._say("retries", self.retries,
                      f"{self.retries} retries among {r} reports, more than a loss of "
                      f"{100 * p:.3g} % explains: the controller answers later than the "
                      f"timeout {s.timeout:.3g} s (raise [channel] timeout, or lower "
                      "--time-scale)")

    def _say(self, kind: str, count: int, text: str) -> None:
        """Warn the first time and whenever ``count`` doubles."""
        last = self._warned.get(kind, 0)
        if count >= 2 * last or last == 0:
            self._warned[kind] = max(count, 1)
            self.warnings.append(text)
            self.warn(text)

    # ---- the record --------------------------------------------------------------------------
    @property
    def kept(self) -> bool:
        """Whether every assumption held: no late packet, no round trip over tau_d, no retry
        beyond the loss, no fault (a compute time over its share is a warning only)."""
        return not set(self._warned) - MARGIN_KINDS and self.fault is None

    def summary(self, duration: float) -> dict[str, Any]:
        """The record of the run (the plant log's ``end`` event, ``metrics.assumptions``)."""
        return {"kept": self.kept, "tau_d": self.settings.tau_d,
                "round_trip": spread(self.round_trips),
                "compute": {**spread(self.compute), "over_share": self._over["compute"],
                            "source": "plant"},
                "compute_share": self.settings.compute_share,
                "compute_unmeasured": self.compute_unmeasured,
                "plant_step": {**spread(self.plant_steps),
                               "max": self.plant_step_max if self.plant_step_count else None,
                               "over_share": self._over["plant step"]},
                "exchanges": self.exchanges, "late_packets": self.late,
                "max_lateness": self.max_lateness, "reports": self.reports,
                "retries": self.retries, "fallback_time": self.fallback_time,
                "fallback_fraction": self.fallback_time / duration if duration > 0 else 0.0,
                "warnings": list(self.warnings), "fault": self.fault,
                "on_fault": self.settings.on_fault}

    def closing_line(self, duration: float) -> str:
        """The plant's last line: whether the run kept its assumptions, and if not, why."""
        s = self.summary(duration)
        margin = ([f"the controller's answer up to {s['compute']['max']:.3g} s > "
                   f"{100 * s['compute_share']:.3g} % of tau_d = {s['tau_d']:.3g} s"]
                  if "compute" in self._warned else [])
        if s["kept"]:
            return "; ".join([
                f"assumptions kept: {s['exchanges']} exchanges, every packet on time, "
                f"{s['retries']} retries, {s['fallback_time']:.3g} s on the fallback", *margin])
        parts = []
        if s["fault"] is not None:
            parts.append(f"fault at t = {s['fault']['t']:g}: {s['fault']['reason']}")
        rt = s["round_trip"]
        if rt["max"] is not None and s["tau_d"] > 0 and rt["max"] > s["tau_d"]:
            parts.append(f"round trip up to {rt['max']:.3g} s > tau_d = {s['tau_d']:.3g} s")
        if s["late_packets"]:
            parts.append(f"{s['late_packets']} late packets (up to {s['max_lateness']:.3g} s)")
        if "retries" in self._warned:
            parts.append(f"{s['retries']} retries of {s['reports']} reports")
        parts += margin
        parts.append(f"{s['fallback_time']:.3g} s on the fallback "
                     f"({100 * s['fallback_fraction']:.3g} % of the run)")
        return "assumptions broken: " + "; ".join(parts)
