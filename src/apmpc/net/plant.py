"""The plant process: the plant node of the loop on its own clock, talking to a controller
process over authenticated UDP.

Scenario time runs with the wall clock, ``t = time_scale * (monotonic() - start)``.  The loop
is the simulator's: the event engine :class:`apmpc.loop.engine.PlantLoop` around the plant node
(schedules applied by the plant's own clock from their stamped start time, next-report rules,
fallback when a schedule runs out, retries with back-off), driven by the wall clock and real
arrivals instead of a virtual clock and a queue of events.

What is driven is either the scenario's model (:class:`apmpc.loop.engine.ModelDrive`: the plant
is simulated in real time, exactly between events, with the scenario's disturbance) or the
user's hardware through a :class:`PlantAdapter` (:class:`AdapterDrive`: the state is read and
the input written every ``actuation_step`` of scenario time).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .._validation import (
    Array,
    as_vector,
    choice,
    in_interval,
    instance,
    positive_int,
    positive_scalar,
)
from ..errors import InputError
from ..loop.engine import ModelDrive, PlantLoop, numeric_law, retry_timeout
from ..loop.ledger import Ledger
from ..loop.metrics import SoftRows
from ..loop.plant_node import PlantNode
from ..loop.propagation import Recorder
from ..loop.protocol import ControlPacket, InputLaw, StateReport, packet_problem
from ..loop.sensing import ObservedDrive
from ..loop.watch import COMPUTE_SHARE, AssumptionWatch, OnFault, WatchSettings
from ..scenario.loading import Scenario
from .log import DropLog, EventLog
from .secure import MAX_DATAGRAM, Envelope, key_bytes, plant_id_number
from .transport import Endpoint, address, callback, open_endpoint

_EPS = 1e-10
NO_ANSWER_REPORTS = 3
"""Reports without any packet back after which the plant says that nobody answers ..."""
NO_ANSWER_WALL = 1.0
"""... once at least this many wall-clock seconds have passed since its first report."""
SILENCE_TIMEOUTS = 10.0
"""Default of the controller-silence fault: this many retry timeouts without a packet while
a report is unanswered (:mod:`apmpc.loop.watch`) ..."""
SILENCE_WALL = 5.0
"""... and at least this many wall-clock seconds (a loaded machine may stall a controller
for a moment without it being gone)."""


@runtime_checkable
class PlantAdapter(Protocol):
    """Real hardware (or any external plant) standing in for the scenario's model.

    ``apmpc plant SCENARIO --adapter module:factory`` calls ``factory(scenario)`` and drives
    what it returns.  The plant process reads the state and writes the input every
    ``actuation_step`` seconds of scenario time (and at every report); the input follows the
    received schedules, fallbacks and local controllers exactly as the simulator's plant node
    applies them.

    Example
    -------
    ::

        class Rig:
            def read_state(self) -> np.ndarray:      # x, shape (n,)
                return np.array(sensors.read())
            def write_input(self, u: np.ndarray) -> None:   # u, shape (m,)
                actuator.set(u)
            def close(self) -> None:                  # optional
                actuator.set(np.zeros(1))

        def make(scenario):
            return Rig()
    """

    def read_state(self) -> Array: ...

    def write_input(self, u: Array) -> None: ...


class AdapterDrive:
    """A :class:`PlantAdapter`, sampled and actuated every ``step`` of scenario time."""

    def __init__(self, adapter: PlantAdapter, n: int, m: int, step: float):
        self.adapter = instance(adapter, "adapter", PlantAdapter,
                                "a PlantAdapter (an object with read_state() and "
                                "write_input(u))")
        self.n, self.m = positive_int(n, "n"), positive_int(m, "m")
        self.step = positive_scalar(step, "step")
        self.t = 0.0
        self.recorder = Recorder(n, m)
        self.law: InputLaw | None = None
        self._written: tuple[float, Array] | None = None
        self.x = self._read()
        self.exact_cost = False

    def _read(self) -> Array:
        key = "the adapter's read_state()"     # (a scalar is a state of one entry only)
        x = as_vector(self.adapter.read_state(), key, 1 if self.n == 1 else None)
        if x.size != self.n:
            raise InputError(f"returned {x.size} numbers; expected the state's {self.n}",
                             key=key)
        return x

    def next_wake(self, t: float) -> float:
        return (math.floor(t / self.step + 1e-9) + 1) * self.step

    def set_law(self, t: float, law: InputLaw) -> None:
        self.law = law
        self._actuate(t)

    def _actuate(self, t: float) -> None:
        u = np.asarray(self.law.value(t, self.x), float).ravel()  # type: ignore[union-attr]
        last = self._written
        if last is not None and abs(t - last[0]) <= _EPS and np.array_equal(u, last[1]):
            return                                   # already written at this instant
        self.adapter.write_input(u)
        self._written = (t, u)
        self.recorder.append(t, self.x, u)

    def advance(self, t: float) -> Array:
        self.t = max(self.t, t)
        self.x = self._read()
        if self.law is not None:
            self._actuate(t)
        return self.x

    def close(self, u_last: Array) -> None:
        """Close the adapter (its optional ``close()``: e.g. a safe input)."""
        closer = getattr(self.adapter, "close", None)
        if callable(closer):
            closer()


@dataclass
class PlantStatus:
    """What the live status line shows."""

    t: float = 0.0
    duration: float = 0.0
    norm_x: float = 0.0
    ledger: Ledger = field(default_factory=Ledger)
    dropped: int = 0
    in_fallback: bool = False

    def line(self) -> str:
        led = self.ledger
        return (f"plant t = {self.t:7.2f} / {self.duration:g}  ||x|| = {self.norm_x:.3g}  "
                f"reports {led.reports_sent} (retries {led.report_retries})  "
                f"packets {led.packets_received} (stale {led.packets_stale})  "
                f"dropped {self.dropped}{'  FALLBACK' if self.in_fallback else ''}")


class PlantProcess:
    """One run of the plant over the network.

    Parameters
    ----------
    scenario : Scenario
        The loaded scenario (model, x0, duration, disturbance, the strategy's local laws and
        weights; its ``[channel]`` tables give the expected delay, which sets the retry
        timeout).
    controller : (host, port)
        Where the controller process listens.
    key : bytes
        The shared key, or with ``plant_id`` this plant's own key.
    plant_id : int, optional
        This plant's id: its datagrams carry it (envelope version 2, sealed with ``key``) and
        it accepts only answers sealed for it with ``key`` (a controller with ``--key-dir``
        holding ``PLANT_ID.key``).  Default: version 1 under the shared key.
    time_scale : float
        Scenario seconds per wall-clock second (> 1 runs faster than real time).
    log : EventLog, optional
    adapter : PlantAdapter, optional
        Hardware in place of the model.
    actuation_step : float, optional
        With an adapter: scenario time between two reads and writes (default the scenario's
        output step).
    timeout, backoff, max_backoff : float, optional
        Retries of an unanswered report (default timeout: ``[channel] timeout``, else the
        strategy's base interval, at least twice the scenario's worst round trip and twice
        the delay bound tau_d the strategy compensates; back-off 2, at most 8 times).
    local : (host, port), optional
        Where the plant's socket binds (default: any port, in the controller's address
        family).
    status : callable, optional
        Receives the :class:`PlantStatus` after every event.
    notice : callable, optional
        Receives a one-line message once when no packet has come back from the controller
        after :data:`NO_ANSWER_REPORTS` reports and :data:`NO_ANSWER_WALL` seconds of wall
        time (is the controller running, does it use the same key?), and every warning of the
        assumption watch.  A run that ends without any packet received records that as a
        failure.
    on_fault : {"stop", "continue"}, optional
        What a fault of the assumption watch (:mod:`apmpc.loop.watch`: the state leaves the
        region the guarantee covers, or the controller falls silent) does: "stop" ends the
        run, recorded as a failure (the adapter's ``close()`` then sets its safe input);
        "continue" records it and runs on, the plant on its saturated fallback.  Default:
        "stop" for the simulated plant, "continue" with an adapter.
    silence : float, optional
        Scenario seconds without a packet, while a report is unanswered, that make the
        controller-silence fault (default :data:`SILENCE_TIMEOUTS` retry timeouts, and at
        least :data:`SILENCE_WALL` seconds of wall time).
    divergence : float
        The factor of the divergence fault (:class:`~apmpc.loop.watch.WatchSettings`), > 1.
    compute_share : float
        The share of tau_d, in (0, 1], that the controller's compute time (its answer's
        departure less the report's, in scenario time) may take before the assumption watch
        warns; the plant's own steps over it are counted (default
        :data:`~apmpc.loop.watch.COMPUTE_SHARE`).

    Raises
    ------
    InputError
        An argument of the wrong type or out of its range (one line naming it).
    """

    def __init__(self, scenario: Scenario, controller: tuple[str, int], key: bytes, *,
                 plant_id: int | None = None, time_scale: float = 1.0,
                 log: EventLog | None = None,
                 adapter: PlantAdapter | None = None, actuation_step: float | None = None,
                 timeout: float | None = None, backoff: float = 2.0, max_backoff: float = 8.0,
                 max_size: int = MAX_DATAGRAM, local: tuple[str, int] | None = None,
                 status: Callable[[PlantStatus], None] | None = None,
                 notice: Callable[[str], None] | None = None,
                 on_fault: OnFault | None = None, silence: float | None = None,
                 divergence: float = 10.0, compute_share: float = COMPUTE_SHARE):
        self.scenario = instance(scenario, "scenario", Scenario,
                                 "a Scenario (apmpc.scenario.load_scenario)")
        self.n, self.m = scenario.model.n, scenario.model.m
        self.controller = address(controller, "controller")
        self.key = key_bytes(key, "key")
        self.plant_id = None if plant_id is None else plant_id_number(plant_id, "plant_id")
        self.time_scale = positive_scalar(time_scale, "time_scale")
        self.log = EventLog(None) if log is None else instance(log, "log", EventLog,
                                                               "an EventLog")
        self._drops = DropLog(self.log)
        self.max_size = positive_int(max_size, "max_size")
        self.local = None if local is None else address(local, "local")
        self.status_cb = callback(status, "status")
        self.notice_cb = callback(notice, "notice")
        if actuation_step is not None:
            positive_scalar(actuation_step, "actuation_step")
        if timeout is not None:
            positive_scalar(timeout, "timeout")
        backoff = in_interval(backoff, "backoff", 1.0, math.inf, closed="[)")
        max_backoff = in_interval(max_backoff, "max_backoff", 1.0, math.inf, closed="[)")
        if on_fault is not None:
            choice(on_fault, "on_fault", ("stop", "continue"))
        if silence is not None:
            positive_scalar(silence, "silence")
        divergence = in_interval(divergence, "divergence", 1.0, math.inf, closed="()")
        compute_share = in_interval(compute_share, "compute_share", 0.0, 1.0, closed="(]")
        self.no_answer_noticed = False
        self._first_report_wall: float | None = None
        self._task: asyncio.Task[Any] | None = None
        self._stop_reason = "interrupted"
        strategy = scenario.strategy
        model = scenario.model
        self.Q, self.R = np.asarray(strategy.Q, float), np.asarray(strategy.R, float)
        self.ledger = Ledger()
        laws = strategy.local_laws()
        if timeout is None:
            timeout = (scenario.timeout if scenario.timeout is not None else
                       retry_timeout(scenario.uplink, scenario.downlink, strategy))
        sensor = (scenario.sensor if scenario.estimator is None
                  else scenario.estimator.sensor)
        self.node = PlantNode(model.n, model.m, self.ledger, timeout=timeout, backoff=backoff,
                              max_backoff=max_backoff,
                              local_laws={k: numeric_law(f) for k, f in laws.items()},
                              input_box=strategy.plant_constraints.input_box(),
                              sample_period=None if sensor is None else sensor.period,
                              standing_faults=() if scenario.disturbance is None
                              or strategy.covers_disturbance(scenario.disturbance)
                              else ("disturbance",))
        if sensor is not None and adapter is not None:
            raise InputError("output feedback ([measurement], [estimator]) runs on the model: "
                             "an adapter reads the full state", key="--adapter")
        if adapter is None:
            self.drive: ModelDrive | AdapterDrive | ObservedDrive = ModelDrive(
                model, scenario.x0, self.Q, self.R, scenario.output_step,
                scenario.disturbance, laws, scenario.reltol,
                targets=strategy.target_schedule())
            if sensor is not None:          # the node sees the estimate (loop.sensing)
                self.drive = ObservedDrive(self.drive, sensor, scenario.estimator,
                                           self.ledger, m=model.m, x_hat0=scenario.x_hat0)
        else:
            self.drive = AdapterDrive(adapter, model.n, model.m,
                                      actuation_step or scenario.output_step)
        self.status = PlantStatus(duration=scenario.duration, ledger=self.ledger)
        cons = strategy.plant_constraints
        self.watch = AssumptionWatch(
            WatchSettings(tau_d=strategy.tau_d,
                          loss_up=scenario.uplink.stationary_loss or 0.0,
                          loss_down=scenario.downlink.stationary_loss or 0.0,
                          timeout=timeout,
                          silence=(max(SILENCE_TIMEOUTS * timeout,
                                       SILENCE_WALL * self.time_scale)
                                   if silence is None else silence),
                          divergence=divergence, compute_share=compute_share,
                          on_fault=on_fault or ("continue" if adapter is not None else "stop")),
            scenario.x0, targets=strategy.target_schedule(),
            radius=scenario.convergence_radius, state_rows=cons.hard_state_polytope(),
            warn=self._warn)
        self.failures: list[dict[str, Any]] = []
        self.max_lag = 0.0
        # (arrival, packet, bytes, controller session, its send time), scenario time
        self._inbox: list[tuple[float, ControlPacket, int, int, float]] = []
        self._wake = asyncio.Event()
        self._logged = 0
        self._t0 = 0.0
        self._last_report = -1      # seq of the last report sent
        self._answered = -1         # newest report a received packet answers
        self.endpoint: Endpoint | None = None

    # ---- clock -----------------------------------------------------------------------------
    def now(self) -> float:
        """The scenario time of the wall clock."""
        return self.time_scale * (time.monotonic() - self._t0)

    # ---- messages --------------------------------------------------------------------------
    def _on_packet(self, msg: StateReport | ControlPacket, peer: tuple[str, int],
                   size: int, envelope: Envelope) -> None:
        ep = self.endpoint
        assert ep is not None
        if not isinstance(msg, ControlPacket) or msg.reply_to > self._last_report:
            ep.count_drop("unexpected", peer, size)   # a report, or answering none we sent
            return
        if packet_problem(msg, self.n, self.m, self.node.local_laws) is not None:
            ep.count_drop("invalid", peer, size)
            return
        now = self.now()
        # when the controller sent it, on this clock: its authenticated send time (Unix)
        answered = now - self.time_scale * (time.time() - envelope.sent_at)
        self._inbox.append((now, msg, size, envelope.session, answered))
        self._wake.set()

    def _on_drop(self, reason: str, peer: tuple[str, int], size: int) -> None:
        self.status.dropped += 1
        self._drops.drop(reason, peer, size, t=self.now())

    def _peer(self) -> str:
        host, port = self.controller
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def _check_answered(self) -> None:
        """Say once that the controller does not answer (before another report goes out)."""
        now = time.monotonic()
        if self._first_report_wall is None:
            self._first_report_wall = now
        if self.no_answer_noticed or self.ledger.packets_received \
                or self.ledger.reports_sent < NO_ANSWER_REPORTS \
                or now - self._first_report_wall < NO_ANSWER_WALL:
            return
        self.no_answer_noticed = True
        text = (f"no answer from {self._peer()} after {self.ledger.reports_sent} reports: is "
                f"the controller running, and does it {self._key_question()}?")
        self.log.write("no-answer", t=self.now(), reports=self.ledger.reports_sent,
                       wall_seconds=now - self._first_report_wall)
        if self.notice_cb is not None:
            self.notice_cb(text)

    def _warn(self, text: str) -> None:
        """A warning of the assumption watch: logged, and told through ``notice``."""
        self.log.write("warning", t=self.now(), text=text)
        if self.notice_cb is not None:
            self.notice_cb(text)

    def _key_question(self) -> str:
        if self.plant_id is None:
            return "use the same key"
        return f"have this plant's key ({self.plant_id}.key in its --key-dir)"

    def stop(self, reason: str = "interrupted") -> None:
        """End the run now (a signal): the log is closed with its ``end`` event, the run's
        failures say ``reason``."""
        self._stop_reason = reason
        if self._task is not None and not self._task.done():
            self._task.cancel()

    def _send(self, report: StateReport) -> None:
        self._check_answered()
        datagram, size = self.endpoint.seal(report)               # type: ignore[union-attr]
        self.ledger.reports_sent += 1
        self.ledger.bytes_up += size
        self._last_report = report.seq
        self.watch.report_sent(report.t, report.seq, report.reason, left=self.now())
        self.log.write("report", t=report.t, seq=report.seq, reason=report.reason,
                       x=report.x, bytes=size)      # logged before it leaves (Endpoint.seal)
        self.endpoint.send_sealed(datagram, self.controller)     # type: ignore[union-attr]

    # ---- the loop --------------------------------------------------------------------------
    def _log_samples(self, final: bool = False) -> None:
        rec = self.drive.recorder
        # the last sample may still be replaced by a newer input at the same instant: it is
        # logged once a later one exists, or at the end
        stop = rec.size if final else rec.size - 1
        for j in range(self._logged, stop):
            tj, xj, uj = rec.row(j)
            self.log.write("sample", t=tj, x=xj, u=uj)
        self._logged = max(self._logged, stop)

    # ---- the plant's link (the engine's PlantLink) ----------------------------------------
    def send(self, report: StateReport) -> None:
        self._send(report)

    def deliver(self, t: float, receive: Callable[[ControlPacket], bool]) -> bool:
        due = [item for item in self._inbox if item[0] <= t + _EPS]
        self._inbox = [item for item in self._inbox if item[0] > t + _EPS]
        for ta, packet, size, session, answered in due:
            self.watch.packet_arrived(ta, packet, answered=answered)
            self._count_packet(t, packet, size, session, applied=receive(packet), arrived=ta,
                               answered=answered)
        return bool(due)

    def next_arrival(self) -> float:
        return math.inf          # packets arrive when they arrive: _sleep_until wakes up

    async def _sleep_until(self, t_next: float) -> float:
        """Wait until scenario time t_next or the next packet; the scenario time reached."""
        while True:
            now = self.now()
            if self._inbox:
                return min(max(now, self.drive.t), t_next)
            if now >= t_next:
                self.max_lag = max(self.max_lag, (now - t_next) / self.time_scale)
                await asyncio.sleep(0)      # let datagrams and signals in, even when late
                return t_next
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(),
                                       timeout=(t_next - now) / self.time_scale)

    async def run(self) -> Ledger:
        """Run the loop over the scenario's duration; returns the plant's ledger."""
        loop = asyncio.get_running_loop()
        self._task = asyncio.current_task()
        # resolve the controller once (sendto would resolve a name at every report), and
        # bind the plant's socket in the controller's address family
        family, *_, addr = (await loop.getaddrinfo(*self.controller, type=socket.SOCK_DGRAM))[0]
        self.controller = (str(addr[0]), int(addr[1]))
        local = self.local or (("::", 0) if family == socket.AF_INET6 else ("0.0.0.0", 0))
        self.endpoint = await open_endpoint(self.key, local, on_message=self._on_packet,
                                            on_drop=self._on_drop, max_size=self.max_size,
                                            plant_id=self.plant_id)
        sc, strategy = self.scenario, self.scenario.strategy
        targets, cons = strategy.target_schedule(), strategy.plant_constraints
        terminal = strategy.terminal if targets is None else None   # about the origin only
        self.log.write(
            "start", scenario=sc.name, source=sc.source, strategy=strategy.name,
            n=sc.model.n, m=sc.model.m, x0=sc.x0, duration=sc.duration,
            state_names=list(sc.model.state_names), input_names=list(sc.model.input_names),
            state_units=sc.model.state_units, input_units=sc.model.input_units,
            time_scale=self.time_scale, output_step=sc.output_step,
            convergence_radius=sc.convergence_radius, Q=self.Q, R=self.R,
            bounds=cons.bounds(), targets=targets,
            soft=None if (soft := SoftRows.of(cons)) is None else soft.as_dict(),
            terminal=({"P": terminal.P, "level": terminal.level}
                      if terminal is not None else None),
            local=list(self.endpoint.address), controller=list(self.controller),
            session=self.endpoint.sealer.session, plant_id=self.plant_id,
            timeout=self.node.timeout,
            drive="adapter" if isinstance(self.drive, AdapterDrive) else "model",
            **(self.drive.settings() if isinstance(self.drive, ObservedDrive) else {}))
        completed = True
        engine = PlantLoop(self.node, self.drive, self, sc.duration,
                           on_fallback=lambda t: self.log.write("fallback", t=t))
        self._t0 = time.monotonic()
        try:
            engine.start()
            step = time.perf_counter()        # the plant's own step: a pass of this loop
            while True:
                engine.settle()
                self._update_status(engine.t, engine.x)
                fault = self.watch.check(engine.t, engine.x,
                                         self.node.in_fallback and self.node.packet is not None)
                if fault is not None:
                    self.log.write("fault", t=engine.t, reason=fault,
                                   action=self.watch.settings.on_fault)
                    if self.watch.settings.on_fault == "stop":
                        completed = False
                        self.failures.append({"t": engine.t, "reason": f"stopped: {fault}",
                                              "fallback": self._stop_action()})
                        break
                    self._warn(f"fault (going on, --on-fault continue): {fault}")
                if engine.done:
                    break
                t_next = engine.plan()
                self.watch.plant_step(self.time_scale * (time.perf_counter() - step))
                reached = await self._sleep_until(t_next)
                step = time.perf_counter()
                engine.advance(reached)
                self._log_samples()
            await self._drain(engine.t)
        except (asyncio.CancelledError, KeyboardInterrupt):
            completed = False
            self.failures.append({"t": engine.t, "reason": self._stop_reason,
                                  "fallback": "run stopped; the log up to t is kept"})
        except Exception as exc:
            completed = False
            self.failures.append({"t": engine.t, "reason": f"{type(exc).__name__}: {exc}",
                                  "fallback": "run stopped; the log up to t is kept"})
        finally:
            try:
                self.drive.close(self.node.last_u)
            except Exception as exc:        # e.g. an adapter's close(): the log still ends
                completed = False
                self.failures.append({"t": engine.t, "reason": f"{type(exc).__name__}: {exc}",
                                      "fallback": "closing the plant failed"})
            self._logged = min(self._logged, self.drive.recorder.size)
            self._log_samples(final=True)
            self._drops.flush()
            if not self.ledger.packets_received and self.ledger.reports_sent:
                self.failures.append({
                    "t": engine.t, "reason": f"no packet received from {self._peer()} "
                    f"({self.ledger.reports_sent} reports sent, none answered): is the "
                    f"controller running, and does it {self._key_question()}?",
                    "fallback": "the initial input was applied throughout"})
            self.log.write("end", t=engine.t, ledger=self.ledger.as_dict(),
                           assumptions=self.watch.summary(engine.t),
                           dropped=self.endpoint.dropped, completed=completed,
                           max_lag=self.max_lag, failures=self.failures,
                           no_packet=not self.ledger.packets_received,
                           cost=self.drive.recorder.cost if self.drive.exact_cost else None)
            self.endpoint.close()
        return self.ledger

    def _stop_action(self) -> str:
        """What the actuator is left with when a fault stops the run."""
        if isinstance(self.drive, AdapterDrive):
            return ("run stopped; the adapter's close() sets its safe input"
                    if callable(getattr(self.drive.adapter, "close", None)) else
                    "run stopped; the adapter has no close(): the last input stays")
        return "run stopped; the log up to t is kept"

    def closing_line(self) -> str:
        """Whether the run kept its assumptions (:meth:`AssumptionWatch.closing_line`)."""
        return self.watch.closing_line(max(self.drive.t, 1e-300))

    def _count_packet(self, t: float, packet: ControlPacket, size: int, session: int, *,
                      applied: bool, arrived: float, answered: float,
                      late: bool = False) -> None:
        """A received packet in the ledger and the log (``late``: after the end, not
        applied; ``arrived``: the scenario time of the wall clock when it came in;
        ``answered``: when the controller sent it, on the same clock)."""
        self.ledger.packets_received += 1
        self.ledger.bytes_down += size
        self._answered = max(self._answered, packet.reply_to)
        self.log.write("packet", t=t, seq=packet.seq, reply_to=packet.reply_to,
                       start=packet.schedule_start, end=packet.schedule_end, bytes=size,
                       applied=applied, arrived=arrived, answered=answered,
                       controller_session=session,
                       **({"late": True} if late else {}))

    async def _drain(self, t: float) -> None:
        """After the end, count (not apply) the packets still arriving: those waiting in the
        inbox and those that arrive within one retry timeout (at least 1 s and at most 2 s of
        wall time: a loaded machine may take that long to answer) while the last report is
        unanswered -- as the simulator delivers what is in flight at the end, so that sent =
        received + lost."""
        wait = min(max(self.node.timeout / self.time_scale, 1.0), 2.0)
        deadline = time.monotonic() + wait
        while True:
            for ta, packet, size, session, answered in self._inbox:
                self._count_packet(t, packet, size, session, applied=False, arrived=ta,
                                   answered=answered, late=True)
            self._inbox = []
            left = deadline - time.monotonic()
            if self._answered >= self._last_report or left <= 0:
                return
            self._wake.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._wake.wait(), timeout=left)

    def _update_status(self, t: float, x: Array) -> None:
        if self.status_cb is None:
            return
        self.status.t = t
        self.status.norm_x = float(np.linalg.norm(x))
        self.status.in_fallback = self.node.in_fallback and self.node.packet is not None
        self.status_cb(self.status)
