"""The event logs of a run over a real network, and their summary.

Both processes append one JSON object per line.  The plant flushes every line, so that a crash
loses nothing written before it; ``apmpc controller`` batches its lines off the decision path
(:data:`LOG_BATCH` lines or :data:`LOG_INTERVAL` seconds, and at its end or on a signal), so
that a crash of the controller (SIGKILL, a segfault) loses at most the last
:data:`LOG_BATCH` lines and, while its event loop runs, at most the last 2 x
:data:`LOG_INTERVAL` seconds of events.  Every line has ``event``, ``wall`` (Unix time)
and, where it applies, ``t`` (the plant's scenario time).  Plant events::

    start    scenario, strategy, n, m, x0, duration, time_scale, output_step,
             convergence_radius, Q, R, bounds, targets (the setpoint schedule, or null),
             soft (the soft state rows, or null), terminal {P, level}, local, controller,
             session, plant_id (null: no plant id, the shared key)
    report   seq, reason, x, bytes                  (every report sent, retries included)
    packet   seq, reply_to, start, end, bytes,      (every authenticated packet received;
             applied, arrived, answered,             applied = false: dropped as stale;
             controller_session                      late = true: arrived after the end,
             counted and not applied; arrived: the scenario time of the clock when it came in,
             t: when the loop took it, so t > start is a packet applied after its start;
             answered: when the controller sent it, its envelope's send time on the same
             clock; start, end: its schedule's span; controller_session: the sending
             controller process's session)
    fallback                                        (the schedule ran out: fallback started)
    no-answer reports, wall_seconds                 (no packet yet: said once on stderr)
    warning  text                                   (a warning of the assumption watch,
                                                     apmpc.loop.watch: also on stderr)
    fault    reason, action                         (the watch's fault: "stop" or "continue")
    sample   t, x, u                                (the output grid and every event time)
    drop     reason, peer, bytes, count             (datagrams refused, see apmpc.net.secure;
                                                     at most a line per reason and second,
                                                     standing for ``count`` drops)
    end      ledger, dropped, completed, max_lag, failures, no_packet, cost (exact, model
             plants), assumptions (the watch's record: round trip, compute time and plant
             step against tau_d, late packets, retries, fallback time, warnings, fault);
             written on SIGINT and SIGTERM too (failures: how the run stopped)

Controller events (``plant``: the plant id of the session, null for a version-1 session under
the shared key; a plant session is the pair plant, session)::

    start    scenario, strategy, listen, session, shared_key, plants (the number of plant
             keys), session_timeout, max_sessions[, worker, workers, worker_logs]
             (worker: this worker process's index of ``workers``, ``apmpc controller
             --workers``; each writes its own log, worker 0 the --log file, which names the
             others' files in worker_logs: :func:`controller_logs`)
    session-start session, plant, peer, strategy    (a new plant session; strategy "ready":
                                                     answered at once, "building": its
                                                     strategy is built first)
    session-ready session, plant, build_seconds,    (its strategy is built: the held report
             waited                                  is answered now)
    report   seq, t, session, plant, reason, stale, (every valid report received; waiting:
             bytes[, waiting][, error]               superseded while the strategy was built;
                                                     error: the strategy raised, nothing
                                                     was sent)
    decision the decision record of the simulator's result (decision_time: the wall
             seconds of the strategy's decision, its compute time), solve_times, session,
             plant
    packet   seq, reply_to, bytes, session, plant   (every packet sent)
    send-error seq, session, plant, error           (a packet too large to send)
    session-end seq, t, session, plant, peer, error (the strategy raised what the node does
                                                     not handle, or could not be built: the
                                                     session is ended)
    restart  session, plant, replaced, peer         (a new session of a plant id replaces its
                                                     session ``replaced``)
    session-close session, plant, reason, peer,     (a session is forgotten; reason "idle":
             ledger, decisions, failures, seconds,   it expired, "replaced", "ended", or
             idle                                    "stopped": the process ends; ledger: its
                                                     books)
    key-mismatch peer, count                        (a burst of unauthenticated datagrams from
                                                     one address, once per address)
    unknown-plant peer, count, plant                (a burst of datagrams naming a plant id
                                                     without a key, once per address)
    session-limit peer, max_sessions                (the first new session refused)
    spare-ready build_seconds, spares               (a strategy built ahead for the next
                                                     new session)
    build-error error                               (building a spare failed: no more spares)
    drop     reason, peer, bytes, count[, session,  (session, plant: a refused message of that
             plant]                                  session; without: not attributable)
    end      ledger, dropped, decisions, failures,  (also on SIGINT and SIGTERM; stopped:
             ended_sessions, sessions[, stopped]     the signal that stopped it; ledger and
                                                     sessions: all sessions together)

:func:`summarize` turns the plant's log (and the controller's, when given) into the same
:class:`apmpc.loop.result.Result` as a simulated run, counting only that plant session's
events of the controller's log; :func:`session_table` lists every plant session of
controller logs with its counts.  Counts are taken from the events, not from ``end`` or
``session-close``, so a log cut short by a crash still summarises: the result is then
incomplete and its failures say where the log stops.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from .._json import json_default, sanitize
from .._validation import file_path, positive_int, positive_scalar
from ..errors import InputError
from ..loop.ledger import Ledger
from ..loop.metrics import SoftRows, scheduled_target
from ..loop.result import Result, RunRecord, build_result
from ..loop.watch import spread
from ..numerics.terminal import TerminalIngredients

LOG_BATCH = 512
"""Lines ``apmpc controller`` keeps before it writes them (:class:`EventLog` ``batch``)."""
LOG_INTERVAL = 0.25
"""Seconds after which ``apmpc controller`` writes the lines it keeps (``interval``)."""


class EventLog:
    """A JSON-lines file (``path=None``: events are dropped).

    Parameters
    ----------
    path : path or None
    batch : int, optional
        Lines kept before they are written and flushed together (default 1: every line is
        flushed as it is written).
    interval : float, optional
        The lines kept are written at the first event ``interval`` seconds or more after
        the previous write, or at the first call of :meth:`flush_due` then (a serving loop
        calls it on its tick).  A process killed without :meth:`close` loses the lines
        kept: at most ``batch`` - 1, written since the previous write.
    """

    def __init__(self, path: str | os.PathLike[str] | None, *, batch: int = 1,
                 interval: float = LOG_INTERVAL):
        self.path = None if path is None else Path(file_path(path, "path"))
        self.batch = positive_int(batch, "batch")
        self.interval = positive_scalar(interval, "interval", allow_zero=True)
        self._fh: IO[str] | None = None
        self._closed = False
        self._lines: list[str] = []
        self._flushed = time.monotonic()

    def write(self, event: str, **fields: Any) -> None:
        """Append an event (the file is created at the first one: a process that fails
        before its first event leaves no empty log behind)."""
        if self._fh is None:
            if self.path is None or self._closed:
                return
            self._fh = self.path.open("w", encoding="utf-8")
        record = {"event": event, "wall": time.time(), **fields}
        try:        # sanitize (a recursive copy) only when a float is not finite
            line = json.dumps(record, default=json_default, allow_nan=False)
        except ValueError:
            line = json.dumps(sanitize(record), default=json_default, allow_nan=False)
        self._lines.append(line + "\n")
        if len(self._lines) >= self.batch or time.monotonic() - self._flushed >= self.interval:
            self.flush()

    def flush(self) -> None:
        """Write and flush the lines kept."""
        self._flushed = time.monotonic()
        if self._lines and self._fh is not None:
            self._fh.write("".join(self._lines))
            self._fh.flush()
        self._lines.clear()

    def flush_due(self) -> None:
        """:meth:`flush` if the previous write is ``interval`` seconds old or more."""
        if self._lines and time.monotonic() - self._flushed >= self.interval:
            self.flush()

    def close(self) -> None:
        self._closed = True
        if self._fh is not None:
            self.flush()
            self._fh.close()
            self._fh = None


class DropLog:
    """Drop events, at most one line per reason and ``interval`` seconds: a line stands for
    ``count`` drops (itself and those suppressed since the previous line of its reason), so
    that a flood of bad datagrams cannot turn into a flood of log lines.

    A drop attributed to a peer session (``session`` and ``plant`` given: an authenticated
    message of that session the receiver refused) is counted per reason and session, as long
    as at most ``max_keys`` of them are tracked at once; beyond that it is counted as
    unattributed (the lines stay bounded)."""

    def __init__(self, log: EventLog, interval: float = 1.0, max_keys: int = 1024):
        self.log, self.interval, self.max_keys = log, interval, max_keys
        self._last: dict[tuple[str, Any, Any], float] = {}
        self._pending: dict[tuple[str, Any, Any], tuple[int, dict[str, Any]]] = {}

    def drop(self, reason: str, peer: tuple[str, int], size: int, *,
             session: int | None = None, plant: int | None = None, **fields: Any) -> None:
        now = time.monotonic()
        key: tuple[str, Any, Any] = (reason, plant, session)
        if session is not None and key not in self._last and len(self._last) >= self.max_keys:
            self._purge(now)
            if len(self._last) >= self.max_keys:
                key, session = (reason, None, None), None
        count = self._pending.pop(key, (0, {}))[0] + 1
        line = {**fields, "reason": reason, "peer": list(peer), "bytes": size,
                **({"session": session, "plant": plant} if session is not None else {})}
        if now - self._last.get(key, -math.inf) >= self.interval:
            self._last[key] = now
            self.log.write("drop", **line, count=count)
        else:
            self._pending[key] = (count, line)

    def _purge(self, now: float) -> None:
        """Forget the keys whose last line is older than the interval and nothing pending."""
        for k in [k for k, t in self._last.items()
                  if now - t >= self.interval and k not in self._pending]:
            del self._last[k]

    def flush(self) -> None:
        """Write the suppressed drops (before the end event)."""
        for count, line in self._pending.values():
            self.log.write("drop", **line, count=count)
        self._pending.clear()


def read_log(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The events of a log; a last line cut short by a crash is ignored.

    Raises
    ------
    InputError
        ``path`` is not a path, the file cannot be read or is not a log of apmpc's.
    """
    p = Path(file_path(path, "path"))
    try:
        lines = p.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise InputError(f"cannot read the log: {exc.strerror}", source=str(p)) from None
    except UnicodeDecodeError:
        raise InputError("is not a text file (UTF-8); expected a JSON-lines log",
                         source=str(p)) from None
    events = []
    for i, line in enumerate(lines):
        try:
            ev = json.loads(line)
        except ValueError:
            if i == len(lines) - 1:
                break
            raise InputError(f"line {i + 1} is not JSON", source=str(p)) from None
        if not isinstance(ev, dict) or "event" not in ev:
            raise InputError(f"line {i + 1} is not an event object", source=str(p))
        events.append(ev)
    if not events or events[0]["event"] != "start":
        raise InputError("expected a log that begins with a 'start' event (the file "
                         "`apmpc plant --log` writes)", source=str(p))
    return events


def _paths(value: object, key: str) -> list[str]:
    """One path or a sequence of paths, as a list."""
    if isinstance(value, str | os.PathLike):
        return [file_path(value, key)]
    if not isinstance(value, list | tuple):
        raise InputError(f"expected a path or a list of paths, got {type(value).__name__}",
                         key=key, source="argument")
    return [file_path(v, f"{key}[{i}]") for i, v in enumerate(value)]


def controller_logs(value: object, key: str = "controller_log") -> list[str]:
    """Controller log path(s) with the logs of the other worker processes (``apmpc controller
    --workers N``: worker 0 writes the --log file, whose start event names the others' files,
    ``worker_logs``, in the same directory), each log once.

    Raises
    ------
    InputError
        ``value`` is not a path or a list of paths, or a worker's log named is missing.
    """
    out: list[str] = []
    seen: set[Path] = set()
    for path in _paths(value, key):
        try:
            with Path(path).open(encoding="utf-8") as fh:
                first = json.loads(fh.readline())
        except (OSError, UnicodeDecodeError, ValueError):
            first = None                     # (read_log says what is wrong with it)
        names = first.get("worker_logs") if isinstance(first, dict) else None
        siblings = [str(Path(path).parent / str(n)) for n in names or []]
        for p in [path, *siblings]:
            if (real := Path(p).resolve()) in seen:
                continue
            if p != path and not Path(p).is_file():
                raise InputError(f"the log of a worker process of this controller, {p}, is "
                                 "missing (its start event names it)", key=key, source=path)
            seen.add(real)
            out.append(p)
    return out


def _of(events: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] == kind]


def summarize(plant_log: str | os.PathLike[str],
              controller_log: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]
              | None = None) -> Result:
    """The run result of a run over a real network, from its logs.

    Parameters
    ----------
    plant_log : path
        The log of ``apmpc plant --log``.
    controller_log : path or sequence of paths, optional
        The log(s) of ``apmpc controller --log`` (several when the controller was restarted
        during the run; with ``--workers``, the --log file stands for the logs of all the
        workers, :func:`controller_logs`): adds the decisions, the OCP solves and the counts
        the plant cannot know (reports received, packets sent; lost = sent - received in each
        direction).
        Only the events of this plant session count (its session and plant id): one
        controller log may serve many plants at once and several plant runs; its drops that
        cannot be attributed to a session (refused before the envelope is authenticated)
        count for every session.

    Returns
    -------
    Result
        As :func:`apmpc.simulate`, with ``metrics["assumptions"]`` the plant's watch
        (:mod:`apmpc.loop.watch`; its ``compute``, with a controller log, the decision times
        of this plant session in scenario time -- decision_time times the plant's time
        scale, ``source`` "controller log" -- and ``compute_at_plant`` the plant's own
        measure), ``settings["network"]`` holding the drop counts of
        both sides, the plant's largest lag behind its clock, ``controller_restarts`` (the
        controller processes that answered this plant, less one), ``no_packet`` (the plant
        received nothing) and ``notes`` (what the command prints first: no packet received,
        the log ends without an end event).  A log without an end event gives an incomplete
        result whose failures say where the log stops.
    """
    file_path(plant_log, "plant_log")
    try:
        return _summarize(plant_log, controller_log)
    except InputError:
        raise
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise InputError(f"not a complete apmpc log ({type(exc).__name__}: {exc})",
                         source=str(plant_log)) from None


def _summarize(plant_log: str | os.PathLike[str],
               controller_log: str | os.PathLike[str] | Sequence[str | os.PathLike[str]]
               | None) -> Result:
    plant = read_log(plant_log)
    start = plant[0]
    if "n" not in start:
        raise InputError("this is not a plant log (use it as --controller-log)",
                         source=str(plant_log))
    samples = _of(plant, "sample")
    n, m = int(start["n"]), int(start["m"])
    t = np.array([s["t"] for s in samples], float)
    x = np.array([s["x"] for s in samples], float).reshape(-1, n)
    u = np.array([s["u"] for s in samples], float).reshape(-1, m)
    Q, R = np.asarray(start["Q"], float), np.asarray(start["R"], float)
    reports, packets = _of(plant, "report"), _of(plant, "packet")
    end = next(iter(_of(plant, "end")), None)
    notes: list[str] = []
    failures = list(end["failures"]) if end else []
    if not packets:
        notes.append(f"no packet received: the plant sent {len(reports)} reports to "
                     f"{_address(start.get('controller'))} and none was answered (is the "
                     "controller running, and does it use the same key?)")
    if end is None:
        t_last = max((float(e["t"]) for e in plant if isinstance(e.get("t"), int | float)),
                     default=0.0)
        when = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(plant[-1]["wall"])))
        why = (f"the log ends without an end event: the process was killed at t = "
               f"{t_last:.6g} (its last event was written at {when}); the run up to there is "
               "summarized")
        notes.append(why)
        failures.append({"t": t_last, "reason": why.split(";")[0],
                         "fallback": "the run is summarized up to its last event"})
    cost = (float(end["cost"]) if end and end.get("cost") is not None
            else _trapezoid_cost(t, x, u, Q, R))
    led = Ledger(reports_sent=len(reports),
                 report_retries=sum(1 for r in reports if r["reason"] == "retry"),
                 packets_received=len(packets),
                 packets_stale=sum(1 for p in packets
                                   if not p["applied"] and not p.get("late")),
                 measurements=int(end["ledger"]["measurements"]) if end else 0,
                 bytes_up=sum(int(r["bytes"]) for r in reports),
                 bytes_down=sum(int(p["bytes"]) for p in packets))
    network: dict[str, Any] = {"plant_dropped": _dropped(plant), "time_scale":
                               start["time_scale"], "max_lag": end["max_lag"] if end else None,
                               "no_packet": not packets, "notes": notes}
    decisions: list[dict[str, Any]] = []
    solve_times: list[float] = []
    # controller processes that answered (a restarted controller has a new session)
    answered_by = {p["controller_session"] for p in packets if "controller_session" in p}
    restarts = max(len(answered_by) - 1, 0)
    logs = [] if controller_log is None else controller_logs(controller_log)
    if logs:
        mine = (start["session"], start.get("plant_id"))
        full = [read_log(path) for path in logs]
        per_log = [[e for e in evs if _of_session(e, *mine)] for evs in full]
        cut = [path for path, evs in zip(logs, full, strict=True) if evs[-1]["event"] != "end"]
        restarts = max(restarts, sum(1 for evs in per_log
                                     if any(e["event"] == "report" for e in evs)) - 1)
        ctrl = [e for evs in per_log for e in evs]
        creports, cpackets = _of(ctrl, "report"), _of(ctrl, "packet")
        led.reports_received = len(creports)
        led.reports_stale = sum(1 for r in creports if r["stale"])
        led.packets_sent = len(cpackets)
        for ev in _of(ctrl, "decision"):
            d = {k: v for k, v in ev.items() if k not in ("event", "wall", "solve_times")}
            solve_times += ev["solve_times"]
            decisions.append(d)
        led.ocp_solves = len(solve_times)
        led.reports_lost = led.reports_sent - led.reports_received
        led.packets_lost = led.packets_sent - led.packets_received
        if led.packets_lost < 0 <= led.reports_lost and cut:
            notes.append(f"the controller log {cut[0]} ends without an end event (the process "
                         f"was killed): its last lines (at most {LOG_BATCH}, of its last "
                         f"{2 * LOG_INTERVAL:g} s) are missing, with {-led.packets_lost} "
                         "packets the plant received; those count as not lost")
            led.packets_lost = 0
        if led.reports_lost < 0 or led.packets_lost < 0:
            raise InputError(f"the controller log(s) received {led.reports_received} reports "
                             f"and sent {led.packets_sent} packets of this plant session, the "
                             f"plant sent {led.reports_sent} and received "
                             f"{led.packets_received}: not the logs of one run",
                             key="--controller-log")
        network["controller_dropped"] = _dropped(ctrl)
        failures += [{"t": d["t"], "reason": d["failure"], "fallback": "failure packet"}
                     for d in decisions if d.get("failure")]
        failures += [{"t": e["t"], "reason": f"the controller's strategy raised {e['error']}",
                      "fallback": "the controller ended this plant session and sent nothing "
                                  "more"} for e in _of(ctrl, "session-end")]
    network["controller_restarts"] = restarts
    term = start.get("terminal")
    inside = None
    if term is not None:                 # Phi as the plant's log states it
        inside = TerminalIngredients(np.asarray(term["P"], float), None,
                                     float(term["level"])).contains

    assumptions = end.get("assumptions") if end else None
    if assumptions is not None and logs:   # the decision times themselves, in scenario time
        assumptions = {**assumptions, "compute_at_plant": assumptions.get("compute"),
                       "compute": {**spread([float(d["decision_time"]) * start["time_scale"]
                                             for d in decisions]),
                                   "source": "controller log"}}
    target = inside_at = None
    if start.get("targets"):             # the setpoints as the plant's log states them
        target, inside_at = scheduled_target(start["targets"])
    return build_result(RunRecord(
        scenario=start["scenario"], strategy=start["strategy"], t=t, x=x, u=u, cost=cost,
        report_times=[r["t"] for r in reports], duration=float(start["duration"]),
        radius=float(start["convergence_radius"]),
        bounds={k: None if v is None else np.asarray(v, float)
                for k, v in start["bounds"].items()},
        decisions=decisions, solve_times=solve_times, ledger=led, failures=failures,
        terminal=term, inside=inside, constants={},
        settings={"x0": start["x0"], "duration": start["duration"],
                  "output_step": start["output_step"], "network": network,
                  **{k: start[k] for k in ("state_names", "input_names", "state_units",
                                           "input_units", "measurement", "estimator")
                     if k in start},
                  "plant_log": str(plant_log),
                  "controller_log": [str(p) for p in logs] or None},
        completed=bool(end["completed"]) if end else False, target=target,
        inside_at=inside_at, soft=SoftRows.from_dict(start.get("soft")),
        assumptions=assumptions,
        warnings=[w["text"] for w in _of(plant, "warning")]))


def _of_session(e: dict[str, Any], session: int, plant: int | None) -> bool:
    """A controller event of the plant session (session, plant), or a drop of the controller
    that names no session."""
    if e["event"] == "drop" and "session" not in e:
        return True
    return e.get("session") == session and e.get("plant") == plant and e["event"] != "start"


def session_table(controller_log: str | os.PathLike[str]
                  | Sequence[str | os.PathLike[str]]) -> dict[str, Any]:
    """Every plant session of the controller log(s) with its counts, taken from the events
    (a log cut short by a crash is counted up to where it stops).

    Parameters
    ----------
    controller_log : path or sequence of paths
        The log(s) of ``apmpc controller --log`` (several: one process after another, or
        several processes; the --log file of ``--workers`` stands for all its workers' logs,
        :func:`controller_logs`).

    Returns
    -------
    dict
        ``sessions``: one dict per plant session, in the order they first appear, with
        ``plant`` (the plant id, None for the shared key), ``session``, ``peer`` (the last
        address), ``first_wall`` and ``last_wall`` (Unix time of its first and last event),
        ``reports``, ``stale``, ``decisions``, ``failures`` (failed decisions and session
        ends), ``packets``, ``ocp_solves``, ``bytes_up``, ``bytes_down``, ``dropped`` (its
        refused messages by reason), ``restarted`` (it was replaced by a new session of its
        plant id), ``closed`` (the reason of its last ``session-close``, or None: still
        served when the log ends) and ``controllers`` (the logs it appears in);
        ``dropped``: the drops that name no session, by reason; ``logs``: the paths.

    Raises
    ------
    InputError
        A log cannot be read, or is a plant's log.
    """
    logs = controller_logs(controller_log)
    rows: dict[tuple[Any, int], dict[str, Any]] = {}
    unattributed: dict[str, int] = {}
    for path in logs:
        events = read_log(path)
        if "n" in events[0]:
            raise InputError("this is a plant log; --sessions lists the plant sessions of "
                             "controller logs (apmpc controller --log)", source=str(path))
        seen: set[tuple[Any, int]] = set()
        try:
            for e in events:
                kind = e["event"]
                if kind == "drop" and "session" not in e:
                    unattributed[e["reason"]] = (unattributed.get(e["reason"], 0)
                                                 + int(e.get("count", 1)))
                    continue
                if kind in ("start", "end") or "session" not in e:
                    continue
                key = (e.get("plant"), int(e["session"]))
                row = rows.get(key)
                if row is None:
                    row = rows[key] = {
                        "plant": key[0], "session": key[1], "peer": None,
                        "first_wall": e["wall"], "last_wall": e["wall"], "reports": 0,
                        "stale": 0, "decisions": 0, "failures": 0, "packets": 0,
                        "ocp_solves": 0, "bytes_up": 0, "bytes_down": 0, "dropped": {},
                        "restarted": False, "closed": None, "controllers": 0}
                if key not in seen:
                    seen.add(key)
                    row["controllers"] += 1
                row["last_wall"] = max(row["last_wall"], e["wall"])
                if kind == "restart":            # names the new session; it replaced one
                    old = rows.get((key[0], int(e["replaced"])))
                    if old is not None:
                        old["restarted"] = True
                if isinstance(e.get("peer"), list):
                    row["peer"] = e["peer"]
                if kind == "report":
                    row["reports"] += 1
                    row["stale"] += bool(e["stale"])
                    row["bytes_up"] += int(e.get("bytes", 0))
                elif kind == "decision":
                    row["decisions"] += 1
                    row["failures"] += bool(e.get("failure"))
                    row["ocp_solves"] += int(e.get("ocp_solves", len(e.get("solve_times", []))))
                elif kind == "packet":
                    row["packets"] += 1
                    row["bytes_down"] += int(e["bytes"])
                elif kind == "session-end":
                    row["failures"] += 1
                elif kind == "session-close":
                    row["closed"] = e["reason"]
                elif kind == "drop":
                    row["dropped"][e["reason"]] = (row["dropped"].get(e["reason"], 0)
                                                   + int(e.get("count", 1)))
        except (KeyError, TypeError, ValueError) as exc:
            raise InputError(f"not a complete apmpc controller log ({type(exc).__name__}: "
                             f"{exc})", source=str(path)) from None
    return {"sessions": list(rows.values()), "dropped": unattributed,
            "logs": [str(p) for p in logs]}


def _address(addr: Any) -> str:
    if not isinstance(addr, list | tuple) or len(addr) != 2:
        return "the controller"
    host, port = addr
    return f"[{host}]:{port}" if ":" in str(host) else f"{host}:{port}"


def _dropped(events: list[dict[str, Any]]) -> dict[str, int]:
    out: dict[str, int] = {}
    for d in _of(events, "drop"):            # a line stands for ``count`` drops (default 1)
        out[d["reason"]] = out.get(d["reason"], 0) + int(d.get("count", 1))
    return out


def _trapezoid_cost(t: np.ndarray, x: np.ndarray, u: np.ndarray, Q: np.ndarray,
                    R: np.ndarray) -> float:
    """int x'Qx + u'Ru dt over the samples (u piecewise constant from each sample on)."""
    if t.size < 2:
        return 0.0
    fx = np.einsum("ij,jk,ik->i", x, Q, x)
    fu = np.einsum("ij,jk,ik->i", u, R, u)
    dt = np.diff(t)
    return float(np.sum(0.5 * (fx[:-1] + fx[1:]) * dt + fu[:-1] * dt))
