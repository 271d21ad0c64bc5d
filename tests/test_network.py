"""The loop over a real network (issues 7 and 18): plant and controller as two processes
exchanging authenticated UDP datagrams.

* loopback runs of Example 3.2 under periodic MPC and under Algorithm 3.1, checked for what
  the theory and the plant's rules guarantee under the delays that actually occurred (taken
  from the logs), with the ledger and both logs agreeing; one exact comparison with the
  simulated run on a generous time scale, skipped (with the measured lateness) when the
  machine stalled the loop;
* bad traffic (random bytes, truncated, wrong key, replayed, from the future, oversized, ...)
  sent to both processes during a run: dropped, counted by reason, never applied;
* the controller killed mid-run: the plant falls back to u = K x and retries with back-off, its
  state stays bounded, and the loop resumes when a new controller process starts;
* real impairments (netem delay and loss on a veth pair between two network namespaces of the
  test's own; root, ``ip`` and ``tc`` with netem needed, skipped otherwise), and the same in
  userspace: a delaying, lossy proxy on loopback, also delaying packets beyond tau_d on purpose;
* the envelope of :mod:`apmpc.net.secure`, the key file and the commands' bad input;
* a user's :class:`apmpc.net.PlantAdapter` (``apmpc plant --adapter file.py:factory``);
* loud failures: no controller, another key, a bind that fails, SIGTERM, a killed process's
  log, a strategy that raises.

Every process is started by the test, talks only to 127.0.0.1 (or ::1, or the test's own
namespaces), and is killed in a finally (the ``procs`` fixture).  Runs are short through the
plant's time scale.  Nothing asserted depends on how fast the machine is: a loaded machine
delays packets and fires retries, and the checks take the arrivals and retries from the logs
(every wait is bounded).  The processes run with one BLAS thread (see ``Processes.start``).
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import os
import random
import re
import select
import shutil
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
import warnings
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.loop.protocol import StateReport, hold_packet
from apmpc.loop.wire import encode
from apmpc.net import (
    Endpoint,
    Envelope,
    Opener,
    Rejected,
    Sealer,
    load_key,
    new_key_file,
    summarize,
)
from apmpc.net.secure import HEADER, KEY_ENV, MAX_DATAGRAM, REPLAY_BITS, TAG_SIZE
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

# The thesis's examples of src/apmpc/examples/ (written out here, so that the exact comparisons do
# not move with edits of the example files)
CART = """
name = "{name}"

[plant]
model = "cart-pendulum"
parameters = {{ m = 1.0, M = 5.0, l = 2.0, g = 9.8 }}

[constraints]
u_min = [-10.0]
u_max = [10.0]

[cost]
Q = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
R = [[0.1]]

[terminal]
epsilon = 0.01

[controller]
{controller}
{extra}
[simulation]
x0 = [1.0, 0.0, 0.0, 0.0]
duration = {duration}
convergence_radius = 1e-3
"""
SCENARIOS = {
    # Example 3.2 under periodic sampled-data MPC, delta = 0.1
    "periodic": (CART, 'strategy = "periodic"\nhorizon = 10.0\ndelta = 0.1', 30.0),
    # Example 3.2 under Algorithm 3.1 (M = 30), delay compensation tau_d = 0.2 (Remark 3.2)
    "algorithm-3.1": (CART, 'strategy = "multiple-discretizations"\nhorizon = 10.0\n'
                      'delta = 0.1\nM = 30\nbeta = 1.0\ngamma = 0.5\ntau_d = 0.2', 40.0),
    # Example 3.1: the spring-mass-damper (stable) under periodic MPC, delta = 0.2
    "smd": ("""
name = "{name}"

[plant]
model = "spring-mass-damper"
parameters = {{ m = 1.0, k = 1.0, c = 0.2 }}

[cost]
Q = [[1, 0], [0, 1]]
R = [[0.1]]

[terminal]
P = [[6.82, 1.23], [1.23, 2.43]]
epsilon = 1.0

[controller]
{controller}
{extra}
[simulation]
x0 = [2.5, 2.0]
duration = {duration}
""", 'strategy = "periodic"\nhorizon = 10.0\ndelta = 0.2', 50.0),
}
STARTUP = 60.0          # wall seconds a process may take to start (generous: a loaded machine)
IDLE = "90"             # --idle-timeout of every controller: it stops by itself
MARK = 999_999          # seq of every forged message: must never show up in a log as accepted
runner = CliRunner()


# ---- processes and logs -------------------------------------------------------------------------
@dataclass
class Proc:
    name: str
    popen: subprocess.Popen[bytes]
    stderr_path: Path

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.popen.poll() is None

    def go(self, args: list[str]) -> None:
        """Run ``apmpc ARGS`` in a process started by :meth:`Processes.warm`."""
        assert self.popen.stdin is not None, f"{self.name} was not started warm"
        self.popen.stdin.write((json.dumps(args) + "\n").encode())
        self.popen.stdin.close()


# A process that imports apmpc first (seconds of wall time on a loaded machine) and then
# waits for its command line on stdin: the test starts the processes it needs at once and
# runs each command when its turn comes, without waiting for an import in between.
WARM = """
import json, sys
import apmpc.cli, apmpc.net, apmpc.scenario.loading
line = sys.stdin.readline()
if not line:
    sys.exit(3)
sys.argv = ["apmpc", *json.loads(line)]
apmpc.cli.main()
"""


class Processes:
    """Starts ``python -m apmpc ...`` (optionally inside a network namespace) and kills
    whatever is left at teardown."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.started: list[Proc] = []

    def start(self, name: str, args: list[str], netns: str | None = None) -> Proc:
        """``python -m apmpc ARGS``."""
        return self._popen(name, ["-m", "apmpc", *args], netns, subprocess.DEVNULL)

    def warm(self, name: str, netns: str | None = None) -> Proc:
        """A process that has imported apmpc and waits for :meth:`Proc.go`."""
        return self._popen(name, ["-c", WARM], netns, subprocess.PIPE)

    def _popen(self, name: str, argv: list[str], netns: str | None, stdin: Any) -> Proc:
        prefix = ["ip", "netns", "exec", netns] if netns else []
        err = self.tmp / f"{name}.stderr"
        # One BLAS thread: OpenBLAS's idle worker threads otherwise spin, a whole core per
        # process (the plant measured 1.96 s of CPU per 2 s of wall time), which on a 2-core
        # machine delays datagrams by up to ~20 ms and fires retries at high time scales.
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1",
               "OMP_NUM_THREADS": "1"}
        env.pop(KEY_ENV, None)
        with err.open("wb") as fh_err, (self.tmp / f"{name}.stdout").open("wb") as fh_out:
            popen = subprocess.Popen([*prefix, sys.executable, *argv],
                                     stdin=stdin, stdout=fh_out, stderr=fh_err,
                                     cwd=self.tmp, env=env)
        proc = Proc(name, popen, err)
        self.started.append(proc)
        return proc

    def kill_all(self) -> None:
        for proc in self.started:
            if proc.popen.poll() is None:
                proc.popen.kill()
            try:
                proc.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:     # pragma: no cover - reported, not hidden
                print(f"{proc.name} (pid {proc.popen.pid}) did not die", file=sys.stderr)


@pytest.fixture
def procs(tmp_path: Path):
    p = Processes(tmp_path)
    try:
        yield p
    finally:
        p.kill_all()


@pytest.fixture
def key(tmp_path: Path) -> Path:
    return new_key_file(tmp_path / "key")


def events(path: Path) -> list[dict[str, Any]]:
    """The complete lines of a log that may still be written."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return []
    out = []
    for line in text.splitlines(keepends=True):
        if not line.endswith("\n"):
            break
        out.append(json.loads(line))
    return out


def of(evs: list[dict[str, Any]], kind: str) -> list[dict[str, Any]]:
    return [e for e in evs if e["event"] == kind]


def wait_for(what: str, predicate, timeout: float, watch: tuple[Proc, ...] = ()) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        for proc in watch:
            if not proc.alive():
                pytest.fail(f"{proc.name} exited ({proc.popen.returncode}) while waiting for "
                            f"{what}:\n{proc.stderr()}")
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.02)


def start_controller(procs: Processes, name: str, scenario: Path, key: Path, log: Path, *,
                     listen: str = "127.0.0.1:0", netns: str | None = None,
                     quiet: bool = True, proc: Proc | None = None) -> tuple[Proc, int]:
    """``apmpc controller`` (in ``proc``, a warm process, if given); waits until it listens."""
    proc = proc or procs.warm(name, netns)
    proc.go(["controller", str(scenario), "--listen", listen, "--key-file", str(key), "--log",
             str(log), "--idle-timeout", IDLE, *(["-q"] if quiet else [])])
    # (rich wraps the line at 80 columns when stderr is not a terminal: match across it)
    m = wait_for(f"{name} to listen",
                 lambda: re.search(r"^controller of \S+ \(\S+\) listening on\s+(\S+):(\d+)\s*$",
                                   proc.stderr(), re.M),
                 STARTUP, (proc,))
    return proc, int(m.group(2))


def start_plant(procs: Processes, name: str, scenario: Path, key: Path, log: Path, port: int,
                *, time_scale: float, host: str = "127.0.0.1", netns: str | None = None,
                extra: tuple[str, ...] = (), proc: Proc | None = None) -> Proc:
    """``apmpc plant`` (in ``proc``, a warm process, if given)."""
    proc = proc or procs.warm(name, netns)
    proc.go(["plant", str(scenario), "--controller", f"{host}:{port}", "--key-file", str(key),
             "--time-scale", repr(time_scale), "--log", str(log), "-q", *extra])
    return proc


def finish_plant(plant: Proc, timeout: float) -> None:
    try:
        rc = plant.popen.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{plant.name} did not finish within {timeout:g} s")
    assert rc == 0, f"{plant.name} exited with {rc}:\n{plant.stderr()}"


def stop_controller(ctrl: Proc, log: Path) -> None:
    """SIGINT: the controller closes its log with an 'end' event."""
    assert ctrl.alive(), f"{ctrl.name} died:\n{ctrl.stderr()}"
    ctrl.popen.send_signal(signal.SIGINT)
    try:
        ctrl.popen.wait(timeout=30)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{ctrl.name} did not stop on SIGINT")
    assert of(events(log), "end"), f"{ctrl.name} wrote no end event:\n{ctrl.stderr()}"


def scenario_file(tmp_path: Path, kind: str, *, duration: float | None = None,
                  extra: str = "") -> Path:
    """One of :data:`SCENARIOS` as a file (optionally shorter, with extra tables)."""
    text, controller, default = SCENARIOS[kind]
    path = tmp_path / f"{kind}.toml"
    path.write_text(text.format(name=kind, controller=controller, extra=extra,
                                duration=duration or default), encoding="utf-8")
    return path


class ControllerThread:
    """The scenario's controller (:class:`apmpc.net.ControllerProcess`, what ``apmpc
    controller`` runs) on 127.0.0.1 in a thread of the test process, with its own event loop:
    the loopback runs need no process start-up (seconds of wall time each on a loaded
    machine); the commands themselves are run as processes by the other tests."""

    def __init__(self, scenario: Path, key: Path | Any, log: Path, **options: Any):
        """``key``: a key file, or the key itself (bytes or a ``KeyRing``); ``options``: the
        process's session options (``session_timeout``, ``max_sessions``, ...).  The
        process's notices are kept in ``notices``."""
        import asyncio

        from apmpc.net import ControllerProcess, EventLog
        self.log = EventLog(log)
        self.notices: list[str] = []
        self.proc = ControllerProcess(load_scenario(scenario), ("127.0.0.1", 0),
                                      load_key(key) if isinstance(key, Path) else key,
                                      log=self.log, notice=self.notices.append, **options)
        self.error: BaseException | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self._bound = threading.Event()
        self.thread = threading.Thread(target=self._run, name="controller", daemon=True)
        self.thread.start()
        if not self._bound.wait(STARTUP):
            pytest.fail("the controller thread did not bind its socket")
        if self.error is not None:
            raise self.error
        self.port = self.proc.address[1]

    def _run(self) -> None:
        import asyncio

        async def main() -> None:
            self.loop = asyncio.get_running_loop()
            try:
                await self.proc.bind()
            finally:
                self._bound.set()
            await self.proc.serve()

        try:
            asyncio.run(main())
        except asyncio.CancelledError:
            pass
        except BaseException as exc:      # reported by the test, not lost in a thread
            self.error = exc
            self._bound.set()

    def stop(self) -> None:
        """Stop serving: the log is closed with its end event."""
        if self.loop is not None and self.thread.is_alive():
            self.loop.call_soon_threadsafe(self.proc.stop)
        self.thread.join(timeout=30)
        assert not self.thread.is_alive(), "the controller thread did not stop"
        self.log.close()
        if self.error is not None:
            raise self.error


def assert_cli_exit_2(tmp_path: Path, key: Path, args: list[str], fragments: list[str],
                      what: str) -> None:
    """The command ``args`` ({scenario}, {tmp}, {key} filled in) exits 2 with one line that
    contains every fragment, and no traceback."""
    fill = {"scenario": str(scenario_file(tmp_path, "smd")), "tmp": str(tmp_path),
            "key": str(key)}
    res = runner.invoke(app, [a.format(**fill) for a in args])
    assert res.exit_code == 2, (what, res.output, res.exception)
    message = res.output.strip()
    assert "\n" not in message, message
    assert message.startswith("error: ") and "Traceback" not in message
    for frag in fragments:
        assert frag in message, (frag, message)


def run_plant(scenario: Path, key: Path, log: Path, port: int, *, time_scale: float,
              extra: tuple[str, ...] = ()) -> None:
    """``apmpc plant`` in the test process (its command line, its exit status), to the end of
    its scenario."""
    res = runner.invoke(app, ["plant", str(scenario), "--controller", f"127.0.0.1:{port}",
                              "--key-file", str(key), "--time-scale", repr(time_scale),
                              "--log", str(log), "-q", *extra])
    assert res.exit_code == 0, (res.output, res.exception)


def run_loop(tmp_path: Path, tag: str, scenario: Path, key: Path,
             time_scale: float) -> tuple[Path, Path]:
    """One loopback run: controller, plant until its end, controller stopped; the logs."""
    plog, clog = tmp_path / f"plant-{tag}.jsonl", tmp_path / f"controller-{tag}.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        run_plant(scenario, key, plog, ctrl.port, time_scale=time_scale)
    finally:
        ctrl.stop()
    return plog, clog


def check_books(plog: Path, clog: Path, *, lossless: bool = True):
    """summarize() of both logs, checked against each side's live ledger (the 'end' events),
    against each other and against the drop events."""
    res = summarize(plog, clog)
    P, C = events(plog), events(clog)
    pend, cend = of(P, "end")[-1], of(C, "end")[-1]
    led = res.ledger
    assert pend["completed"] and res.completed and not res.failures, pend["failures"]
    for k in ("reports_sent", "report_retries", "packets_received", "packets_stale",
              "bytes_up", "bytes_down"):
        assert pend["ledger"][k] == getattr(led, k), k
    for k in ("reports_received", "reports_stale", "packets_sent", "ocp_solves"):
        assert cend["ledger"][k] == getattr(led, k), k
    # every fresh report is decided and answered by exactly one packet
    assert len(res.decisions) == cend["decisions"] == led.packets_sent \
        == led.reports_received - led.reports_stale
    fresh = [r for r in of(C, "report") if not r["stale"]]
    assert [d["t"] for d in res.decisions] == [r["t"] for r in fresh]
    assert [p["reply_to"] for p in of(C, "packet")] == [r["seq"] for r in fresh]
    # sent = received + lost in both directions; the received ones are the sent ones
    sent_reports = {r["seq"] for r in of(P, "report")}
    got_reports = {r["seq"] for r in of(C, "report")}
    sent_packets = {p["seq"] for p in of(C, "packet")}
    got_packets = {p["seq"] for p in of(P, "packet")}
    assert got_reports <= sent_reports and got_packets <= sent_packets
    assert led.reports_lost == len(sent_reports - got_reports) \
        == led.reports_sent - led.reports_received
    assert led.packets_lost == len(sent_packets - got_packets) \
        == led.packets_sent - led.packets_received
    if lossless:        # loopback: nothing lost, byte counts agree on both sides
        assert led.reports_lost == 0 and led.packets_lost == 0, led
        assert pend["ledger"]["bytes_up"] == cend["ledger"]["bytes_up"]
        assert pend["ledger"]["bytes_down"] == cend["ledger"]["bytes_down"]
    # each sample logged once, in order, up to the end
    ts = [e["t"] for e in of(P, "sample")]
    assert all(b > a for a, b in itertools.pairwise(ts)) and ts[-1] == pytest.approx(pend["t"])
    # the drop counters of both endpoints equal their drop events (a line stands for
    # ``count`` drops: a flood of bad datagrams is logged at most once a second per reason)
    for evs, end in ((P, pend), (C, cend)):
        counted = {k: v for k, v in end["dropped"].items() if v}
        assert counted == {k: sum(d.get("count", 1) for d in of(evs, "drop")
                                  if d["reason"] == k) for k in counted}
        assert sum(end["dropped"].values()) == sum(d.get("count", 1) for d in of(evs, "drop"))
    return res


def lateness(plog: Path) -> list[tuple[int, float]]:
    """(seq, scenario s) of every packet the plant took after its stamped start: how much
    later than the start it arrived (``arrived``: the plant's clock when the datagram came in;
    ``t``: when the loop took it)."""
    return [(p["seq"], p["t"] - p["start"]) for p in of(events(plog), "packet")
            if not p.get("late") and p["t"] > p["start"] + 1e-9]


def check_report_rules(plog: Path, delta: float, timeout: float, *, backoff: float = 2.0,
                       max_backoff: float = 8.0) -> dict[str, int]:
    """The plant's reports under periodic MPC follow the rules of
    :class:`apmpc.loop.plant_node.PlantNode` under the arrivals that actually occurred, whatever
    the machine's scheduling made of them: a report at t = 0, then

    * "scheduled": at max(t_j + delta, a), the packet answering report j taken at a (the
      newest packet taken before; every packet taken leads to one);
    * "retry": exactly the retry wait after the previous report (timeout, times ``backoff``
      after a retry, at most ``max_backoff`` times the timeout), when no packet answering
      the previous report was taken before.

    Returns the count of reports by reason."""
    P = events(plog)
    reports = of(P, "report")
    taken = [p for p in of(P, "packet") if p["applied"] and not p.get("late")]
    by_seq = {r["seq"]: r for r in reports}
    assert [r["seq"] for r in reports] == list(range(len(reports)))
    assert reports[0]["reason"] == "initial" and reports[0]["t"] == 0.0
    wait = timeout
    counts: dict[str, int] = {"initial": 1}
    for prev, r in itertools.pairwise(reports):
        counts[r["reason"]] = counts.get(r["reason"], 0) + 1
        before = [p for p in taken if p["t"] <= r["t"] + 1e-9]
        if r["reason"] == "scheduled":
            p = before[-1]
            assert r["t"] == pytest.approx(max(by_seq[p["reply_to"]]["t"] + delta, p["t"]),
                                           abs=1e-9), (r, p)
        else:
            assert r["reason"] == "retry", r
            wait = min(wait * backoff, max_backoff * timeout) if prev["reason"] == "retry" \
                else timeout
            assert r["t"] == pytest.approx(prev["t"] + wait, abs=1e-9), (prev, r)
            assert not [p for p in before if p["reply_to"] >= prev["seq"]], (prev, r)
    return counts


def check_decrease(decisions: list[dict[str, Any]], on_time: list[bool], beta: float,
                   gamma: float) -> int:
    """Theorem 3.1 at the decisions the theory covers under the delays that occurred:
    (3.17)-(3.18) for pattern 1 at every decision, and the decrease J*_{i_k}(x_k) <=
    J*_{i_{k-1}}(x_{k-1}) - gamma F where the (at most two) packets before decision k were
    applied from their stamped starts (``on_time``: per decision, its packet arrived before
    its start), so that the plant applied exactly the inputs the controller predicted with
    (Remark 3.2).
    Returns how many decreases were checked."""
    checked = 0
    for k, d in enumerate(decisions):
        c = d["certificate"]
        assert "theorem_3_1_violation" not in c, (k, c)
        J1 = c["costs"]["1"]
        assert c["cost"] <= J1 + beta + 1e-9 * max(1.0, J1)
        if k >= 1 and on_time[k - 1] and (k == 1 or on_time[k - 2]):
            prev = decisions[k - 1]["certificate"]
            assert c["bound"] + 1e-9 * max(1.0, J1) >= J1
            assert c["cost"] <= prev["cost"] - gamma * prev["stage_cost"] \
                + c["disturbance_term"] + 1e-9 * max(1.0, prev["cost"]), k
            checked += 1
    return checked


# ---- 1. loopback: what the theory guarantees under the delays that occurred -----------------
@pytest.mark.slow
def test_periodic_over_loopback_follows_the_rules_under_the_actual_delays(
        tmp_path, key) -> None:
    """Example 3.2 under periodic MPC (delta = 0.1, 16 s at time scale 3, ~5 s of wall time)
    over loopback.  The packet of each report arrives a little after it (it is applied from
    its arrival, with the fallback u = K x in between), by however much the machine's
    scheduling delays it: what is checked holds for any such delays.  The books balance (both
    logs, both live ledgers, sent = received + lost with nothing lost); every report's time
    and reason follow from the arrivals in the log (:func:`check_report_rules`); the inputs
    respect |u| <= 10; the loop converges (||x|| <= 1e-3) as the simulated run does."""
    scenario = scenario_file(tmp_path, "periodic", duration=16.0)
    sim = load_scenario(scenario).run()
    plog, _ = run_loop(tmp_path, "periodic", scenario, key, 3.0)
    res = check_books(plog, tmp_path / "controller-periodic.jsonl")
    counts = check_report_rules(plog, 0.1, of(events(plog), "start")[0]["timeout"])
    led = res.ledger
    late = lateness(plog)
    print(f"periodic over loopback: {counts}, packets applied after their start: {len(late)} "
          f"(largest {max((d for _, d in late), default=0.0):.3g} scenario s)")
    assert led.report_retries == counts.get("retry", 0)
    # without a stall (no retry) the transmissions are the simulated run's 161
    if not led.report_retries:
        assert len(res.report_times) == len(sim.report_times) == 161
        np.testing.assert_allclose(res.report_times, sim.report_times, rtol=0, atol=1e-9)
    assert res.metrics["max_constraint_violation"] <= 1e-9
    assert res.metrics["convergence_time"] is not None
    assert res.metrics["terminal_entry_time"] is not None
    assert np.linalg.norm(res.x[-1]) < 1e-3
    assert res.settings["network"]["plant_dropped"] == {}
    assert res.settings["network"]["controller_dropped"] == {}
    assert res.settings["network"]["controller_restarts"] == 0


@pytest.mark.slow
def test_algorithm_3_1_over_loopback_equals_simulation(tmp_path, key) -> None:
    """Example 3.2 under Algorithm 3.1 with the delay compensation of Remark 3.2 (tau_d = 0.2),
    15 s at time scale 1.5: a packet has 0.2 scenario s = 133 ms of wall time to arrive before
    its stamped start, so the networked run reproduces the simulated one exactly: the same
    report times, decisions and trajectory, and Theorem 3.1's decrease at every decision.
    The only way it can differ is a stall of the machine (a packet later than tau_d, a retry):
    that is reported as a skip with the measured lateness, not as a failure (the properties
    that hold under any delay are checked by the other tests)."""
    scenario = scenario_file(tmp_path, "algorithm-3.1", duration=15.0)
    sc = load_scenario(scenario)
    sim = sc.run()
    assert sim.metrics["terminal_entry_time"] is not None and len(sim.report_times) == 7
    plog, clog = run_loop(tmp_path, "alg31", scenario, key, 1.5)
    res = check_books(plog, clog)
    late = lateness(plog)
    retries = res.ledger.report_retries
    if late or retries:
        worst = max((d for _, d in late), default=0.0)
        pytest.skip(f"the machine stalled the loop: {len(late)} packets arrived after their "
                    f"start, the latest by {worst:.3f} scenario s = {worst / 1.5 * 1e3:.0f} ms "
                    f"(tau_d = 0.2 = 133 ms), {retries} retries; largest lag of the plant "
                    f"behind its clock {of(events(plog), 'end')[-1]['max_lag'] * 1e3:.0f} ms")
    np.testing.assert_allclose(res.report_times, sim.report_times, rtol=0, atol=1e-9)
    led, sled = res.ledger, sim.ledger
    for k in ("reports_sent", "reports_received", "packets_sent", "packets_received",
              "ocp_solves", "bytes_up", "bytes_down"):
        assert getattr(led, k) == getattr(sled, k), k
    assert led.report_retries == led.packets_stale == led.reports_lost == 0
    # the same decisions (time and interval of each) and the same trajectory
    for field in ("t", "interval"):
        assert [d[field] for d in res.decisions] == pytest.approx(
            [d[field] for d in sim.decisions], abs=1e-9), field
    assert check_decrease(res.decisions, [True] * len(res.decisions), sc.strategy.beta,
                          sc.strategy.gamma) == len(res.decisions) - 1
    np.testing.assert_allclose(res.x[-1], sim.x[-1], rtol=1e-6, atol=1e-9)
    assert res.metrics["cost"] == pytest.approx(sim.metrics["cost"], rel=1e-6)
    assert res.metrics["terminal_entry_time"] == pytest.approx(
        sim.metrics["terminal_entry_time"], abs=0.02)
    assert res.metrics["max_constraint_violation"] <= 1e-9
    # apmpc summarize: the same result as JSON, and the plot of a simulated run
    out, png = tmp_path / "summary.json", tmp_path / "summary.png"
    cli = runner.invoke(app, ["summarize", str(plog), "--controller-log", str(clog), "--json",
                              str(out), "--plot", str(png)])
    assert cli.exit_code == 0, cli.output
    assert "dropped datagrams: plant none, controller none, controller restarts 0" in cli.output
    summary = json.loads(out.read_text())
    assert summary["metrics"]["transmissions"] == 7
    assert summary["metrics"]["cost"] == pytest.approx(res.metrics["cost"])
    assert png.stat().st_size > 10_000


def test_setpoints_and_soft_rows_over_loopback_are_measured_as_in_simulation(tmp_path,
                                                                            key) -> None:
    """The plant's log states the setpoint schedule and the soft rows, so the summary of a
    networked run measures what the simulator does: per-segment convergence against each x_s,
    and the violation of the soft rows over time.  Only properties that survive late packets
    on a loaded machine are asserted (the segments and their targets, convergence within each,
    the violation's shape)."""
    setpoints = EXAMPLES_DIR / "two-zone-setpoints.toml"
    sim = load_scenario(setpoints).run()
    plog, clog = run_loop(tmp_path, "setpoints", setpoints, key, 20.0)
    res = check_books(plog, clog)
    segs, ref = res.metrics["segments"], sim.metrics["segments"]
    np.testing.assert_allclose([s["x_s"] for s in segs], [s["x_s"] for s in ref], atol=1e-12)
    assert all(s["convergence_time"] is not None for s in segs)
    assert np.linalg.norm(res.x[-1] - np.array(segs[-1]["x_s"])) <= 0.01
    assert res.metrics["convergence_time"] == segs[-1]["convergence_time"]

    soft = EXAMPLES_DIR / "cart-wall-soft.toml"
    sim = load_scenario(soft).run()
    plog, clog = run_loop(tmp_path, "soft", soft, key, 10.0)
    res = check_books(plog, clog)
    m, ref = res.metrics["soft_constraints"], sim.metrics["soft_constraints"]
    assert m["rows"] == ref["rows"] == ["x_max"]
    # the violation is that of the logged trajectory (position <= 1, velocity <= 3): how
    # large it is depends on how late the packets were (a late first packet holds u = 0)
    expected = np.maximum(0.0, np.max(res.x - np.array([1.0, 3.0]), axis=1))
    assert res.violation is not None and res.violation.shape == res.t.shape
    np.testing.assert_allclose(res.violation, expected, atol=1e-12)
    assert m["max_violation"] == pytest.approx(float(expected.max()), abs=1e-12)
    assert m["final_violation"] == 0.0 and m["satisfied_from"] is not None


# ---- 2. bad traffic ---------------------------------------------------------------------------
def bad_datagrams(key: bytes, kind: str, peer_session: int, rng: np.random.Generator
                  ) -> list[tuple[str, str, bytes]]:
    """(what, expected drop reason, datagram) aimed at the side that receives ``kind``
    ("packet": the plant, "report": the controller).  ``peer_session`` is the session of the
    process that legitimately talks to it: a datagram under it with seq 0 is a replay."""
    now = time.time()
    report = StateReport(MARK, 1.0, np.full(4, 0.5), "scheduled")
    packet = replace(hold_packet(1.0, [9.0], 5.0), reply_to=MARK, seq=MARK)
    wanted, other = (packet, report) if kind == "packet" else (report, packet)
    good = Sealer(key).seal(encode(wanted))
    twice = Sealer(key).seal(encode(other))
    noise = rng.bytes(120)
    if noise[:2] == b"AN":
        noise = b"XX" + noise[2:]
    return [
        ("random bytes", "malformed", noise),
        ("a few bytes", "malformed", b"\x00\x01\x02"),
        ("truncated: tag cut", "unauthenticated", good[:-5]),
        ("truncated: half a header", "malformed", good[:HEADER.size // 2]),
        ("a flipped bit", "unauthenticated", good[:40] + bytes([good[40] ^ 1]) + good[41:]),
        ("wrong key", "unauthenticated", Sealer(b"k" * 32).seal(encode(wanted))),
        ("from the future", "out-of-window",
         Sealer(key).seal(encode(wanted), sent_at=now + 3600)),
        ("from the past", "out-of-window", Sealer(key).seal(encode(wanted), sent_at=now - 3600)),
        ("oversized", "oversized", Sealer(key).seal(encode(wanted) + bytes(MAX_DATAGRAM))),
        ("authenticated garbage", "undecodable", Sealer(key).seal(b"AP\x01garbage")),
        ("the wrong kind of message", "unexpected", twice),
        ("the same datagram again", "replayed", twice),
        ("a replay of the peer's first datagram", "replayed",
         Sealer(key, session=peer_session).seal(encode(wanted))),
    ]


@pytest.mark.slow
def test_bad_traffic_to_both_processes_is_dropped_and_counted(procs, tmp_path, key) -> None:
    """During a run, two salvos of bad datagrams to each process: every one is dropped and
    counted under its reason, none reaches the loop, both processes keep running and the loop
    converges with the books balanced."""
    scenario = scenario_file(tmp_path, "periodic", duration=16.0)
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    warm = procs.warm("plant")
    ctrl, port = start_controller(procs, "controller", scenario, key, clog)
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=4.0, proc=warm)
    secret = load_key(key)
    rng = np.random.default_rng(7)
    expected: dict[str, dict[str, int]] = {"plant": {}, "controller": {}}
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        start = wait_for("the plant's first packet",
                         lambda: of(events(plog), "packet") and of(events(plog), "start")[0],
                         STARTUP, (plant, ctrl))
        plant_port = int(start["local"][1])
        ctrl_session = of(events(clog), "start")[0]["session"]
        for salvo_t in (4.0, 9.0):          # scenario time of each salvo
            wait_for(f"t = {salvo_t}", lambda t=salvo_t: any(
                r["t"] >= t for r in of(events(plog), "report")), 60.0, (plant, ctrl))
            for side, target, kind, session in (
                    ("plant", plant_port, "packet", ctrl_session),
                    ("controller", port, "report", start["session"])):
                for _what, reason, data in bad_datagrams(secret, kind, session, rng):
                    sock.sendto(data, ("127.0.0.1", target))
                    expected[side][reason] = expected[side].get(reason, 0) + 1
                    time.sleep(0.002)
            assert plant.alive() and ctrl.alive()
        finish_plant(plant, 60.0)
        assert ctrl.alive(), ctrl.stderr()
        stop_controller(ctrl, clog)
    finally:
        sock.close()
    res = check_books(plog, clog)
    net = res.settings["network"]
    assert net["plant_dropped"] == expected["plant"]
    assert net["controller_dropped"] == expected["controller"]
    for log, side in ((plog, "plant"), (clog, "controller")):
        dropped = of(events(log), "end")[-1]["dropped"]
        assert {k: v for k, v in dropped.items() if v} == expected[side], side
    # nothing forged was applied: no forged seq anywhere, no new plant session, and the
    # plant received exactly the controller's packets
    P, C = events(plog), events(clog)
    assert all(e.get("seq") != MARK and e.get("reply_to") != MARK for e in P + C)
    assert not of(C, "restart") and net["controller_restarts"] == 0
    assert {r["session"] for r in of(C, "report")} == {of(P, "start")[0]["session"]}
    assert sorted((p["seq"], p["reply_to"]) for p in of(P, "packet")) \
        == sorted((p["seq"], p["reply_to"]) for p in of(C, "packet"))
    assert res.ledger.packets_received == res.ledger.packets_sent
    assert len(res.decisions) == res.ledger.reports_received == res.ledger.reports_sent
    assert res.metrics["convergence_time"] is not None
    assert np.linalg.norm(res.x[-1]) < 1e-3


# ---- 3. the controller killed mid-run ---------------------------------------------------------
@pytest.mark.slow
def test_controller_killed_plant_falls_back_and_loop_resumes(procs, tmp_path, key) -> None:
    """Example 3.2, periodic, time scale 5: the controller is SIGKILLed at t ~ 3 and a new one
    started on the same port at t ~ 7.  Meanwhile the plant runs u = K x (the packets'
    fallback, sampled every delta), retries with back-off 0.1, 0.2, 0.4, 0.8, 0.8, ... and
    stays bounded; then the new controller, starting from nothing, answers and the loop
    converges (40 s of scenario time: room for a slow start of the new controller)."""
    scenario = scenario_file(tmp_path, "periodic", duration=40.0)
    sc = load_scenario(scenario)
    K = np.asarray(sc.strategy.terminal.K, float)
    plog = tmp_path / "plant.jsonl"
    clog1, clog2 = tmp_path / "controller-1.jsonl", tmp_path / "controller-2.jsonl"
    warm = {name: procs.warm(name) for name in ("controller-1", "plant", "controller-2")}
    ctrl1, port = start_controller(procs, "controller-1", scenario, key, clog1,
                                   proc=warm["controller-1"])
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=5.0,
                        proc=warm["plant"], extra=("--on-fault", "continue"))

    def reached(t: float):
        return lambda: [r for r in of(events(plog), "report") if r["t"] >= t]

    wait_for("t = 3", reached(3.0), STARTUP, (plant, ctrl1))
    kill_wall = time.time()
    ctrl1.popen.kill()
    ctrl1.popen.wait(timeout=10)
    wait_for("t = 7", reached(7.0), 30.0, (plant,))
    ctrl2, port2 = start_controller(procs, "controller-2", scenario, key, clog2,
                                    listen=f"127.0.0.1:{port}", proc=warm["controller-2"])
    assert port2 == port
    finish_plant(plant, 60.0)
    stop_controller(ctrl2, clog2)

    P, C1, C2 = events(plog), events(clog1), events(clog2)
    assert not of(C1, "end")                     # killed: its log just stops
    c2_start = of(C2, "start")[0]
    reports, packets = of(P, "report"), of(P, "packet")
    before = [p for p in packets if p["wall"] < c2_start["wall"]]
    last_answered = max(p["reply_to"] for p in before)
    t_back = c2_start["wall"]
    outage = [r for r in reports if r["seq"] > last_answered and r["wall"] < t_back]
    # every report follows the plant's rules under the arrivals that occurred
    check_report_rules(plog, 0.1, of(P, "start")[0]["timeout"])
    # the plant falls back when the schedule of the last packet it took runs out (or at once,
    # if that packet came after its end) ...
    last = [p for p in before if p["applied"]][-1]        # (the log is in taking order)
    fb = max(last["end"], last["t"])
    assert any(abs(f["t"] - fb) < 1e-6 for f in of(P, "fallback")), (last, of(P, "fallback"))
    # ... and then, answered by nobody, retries with back-off 0.1, 0.2, 0.4, 0.8, 0.8, ...
    n_retry = next((i for i, r in enumerate(reversed(outage)) if r["reason"] != "retry"),
                   len(outage))
    retrying = [r for r in reports if r["seq"] >= outage[-n_retry]["seq"] - 1][:n_retry + 1]
    assert n_retry >= 5, outage
    gaps = np.diff([r["t"] for r in retrying])
    nominal = np.minimum(0.1 * 2.0 ** np.arange(len(gaps)), 0.8)
    np.testing.assert_allclose(gaps, nominal, rtol=0, atol=1e-6)
    # ... applying u = K x(t_i), held from each sample time t_i of the fallback on
    window = [s for s in of(P, "sample") if fb + 1e-9 < s["t"] < outage[-1]["t"]]
    changes = [s for a, s in itertools.pairwise(window) if s["u"] != a["u"]]
    assert len(changes) >= 0.8 * (window[-1]["t"] - window[0]["t"]) / 0.1
    for s in changes:
        np.testing.assert_allclose(s["u"], K @ np.asarray(s["x"]), rtol=1e-9, atol=1e-12)
    # bounded throughout, and converging after the new controller took over
    norms = np.linalg.norm([s["x"] for s in of(P, "sample")], axis=1)
    assert norms.max() <= 1.5, norms.max()
    res = summarize(plog, [clog1, clog2])          # both controllers' logs: the whole run
    assert res.completed and np.linalg.norm(res.x[-1]) < 1e-3
    # one controller restart, seen by the plant (two controller sessions answered it) and
    # by the logs (two controller logs served this plant session)
    assert res.settings["network"]["controller_restarts"] == 1
    assert summarize(plog).settings["network"]["controller_restarts"] == 1
    assert len({p["controller_session"] for p in packets}) == 2
    cli = runner.invoke(app, ["summarize", str(plog), "--controller-log", str(clog1),
                              "--controller-log", str(clog2)])
    assert "controller restarts 1" in cli.output, cli.output
    assert res.ledger.packets_sent == len(of(C1, "packet")) + len(of(C2, "packet"))
    assert res.ledger.reports_lost >= 0 and res.ledger.packets_lost >= 0
    assert res.metrics["convergence_time"] is not None
    # the new controller started fresh: its own session, no 'restart' (it never knew the
    # plant), packets numbered from 0, the first answering a retry of the plant's session
    c1_start = of(C1, "start")[0]
    assert c2_start["session"] != c1_start["session"] and not of(C2, "restart")
    r2, p2 = of(C2, "report"), of(C2, "packet")
    assert r2[0]["seq"] > last_answered and r2[0]["reason"] == "retry"
    assert {r["session"] for r in of(C1, "report") + r2} == {of(P, "start")[0]["session"]}
    assert p2[0]["seq"] == 0 and p2[0]["reply_to"] == r2[0]["seq"]
    assert of(C2, "end")[-1]["ledger"]["reports_received"] == len(r2)
    # after the restart every report is answered, and the plant got every answer
    assert [p["reply_to"] for p in p2] == [r["seq"] for r in r2]
    got = {p["reply_to"] for p in packets}
    assert all(r["seq"] in got for r in r2)
    # every report went to the first controller, was lost while none listened, or went to
    # the second
    # (the killed controller's log misses its last batch, at most 0.5 s of events: the reports
    # it answered in that time are known from the plant's packets of its session)
    seqs1 = {r["seq"] for r in of(C1, "report")} | {
        p["reply_to"] for p in packets if p["controller_session"] == c1_start["session"]}
    seqs2 = {r["seq"] for r in r2}
    lost = {r["seq"] for r in reports if r["seq"] not in seqs1 | seqs2}
    assert {r["seq"] for r in outage} - seqs1 <= lost
    # (a report is logged just after it is sent: allow for a descheduled plant in between)
    assert lost <= {r["seq"] for r in reports
                    if r["seq"] > last_answered and r["wall"] < t_back + 1.0}
    assert all(r["wall"] >= kill_wall - 1.0 for r in reports if r["seq"] in lost)


# ---- 4. real impairments: netem between two namespaces -----------------------------------------
def _sh(*cmd: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30)


@dataclass
class NetPair:
    ns: tuple[str, str]          # (controller's, plant's)
    dev: tuple[str, str]
    addr: tuple[str, str]
    quiet: bool = False          # nothing but the loop's datagrams crosses the link

    def run(self, i: int, *cmd: str) -> subprocess.CompletedProcess[str]:
        return _sh("ip", "netns", "exec", self.ns[i], *cmd)

    def tx_packets(self, i: int) -> int:
        out = self.run(i, "ip", "-j", "-s", "link", "show", "dev", self.dev[i])
        return int(json.loads(out.stdout)[0]["stats64"]["tx"]["packets"])

    def netem_drops(self, i: int) -> int:
        out = self.run(i, "tc", "-s", "qdisc", "show", "dev", self.dev[i]).stdout
        m = re.search(r"qdisc netem .*?dropped (\d+)", out, re.S)
        assert m, out
        return int(m.group(1))


@pytest.fixture
def netns_pair():
    """Two namespaces of this test joined by a veth pair (10.199.0.1/30 - .2), without ARP
    (static neighbours) and IPv6 (disabled), so that the link counters count only the loop's
    datagrams.  Removed at teardown (the processes in them are killed before: put this
    fixture before ``procs`` in the test's arguments)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create network namespaces and netem qdiscs")
    missing = [t for t in ("ip", "tc") if shutil.which(t) is None]
    if missing:
        pytest.skip(f"needs the {' and '.join(missing)} command(s)")
    tag = f"{os.getpid()}{time.monotonic_ns() % 1000:03d}"
    pair = NetPair((f"apmpc-c{tag}", f"apmpc-p{tag}"), (f"apc{tag}"[:15], f"app{tag}"[:15]),
                   ("10.199.0.1", "10.199.0.2"))
    created: list[str] = []
    try:
        for ns in pair.ns:
            r = _sh("ip", "netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot create a network namespace: {r.stderr.strip()}")
            created.append(ns)
        r = _sh("ip", "link", "add", pair.dev[0], "netns", pair.ns[0], "type", "veth",
                "peer", "name", pair.dev[1], "netns", pair.ns[1])
        if r.returncode != 0:
            pytest.skip(f"cannot create a veth pair: {r.stderr.strip()}")
        macs, quiet = [], True
        for i in (0, 1):
            v6 = f"/proc/sys/net/ipv6/conf/{pair.dev[i]}/disable_ipv6"
            r = pair.run(i, "sh", "-c", f"[ ! -e {v6} ] || {{ echo 1 > {v6} && cat {v6}; }}")
            quiet &= r.returncode == 0 and r.stdout.strip() in ("", "1")
            for cmd in (("ip", "addr", "add", f"{pair.addr[i]}/30", "dev", pair.dev[i]),
                        ("ip", "link", "set", "lo", "up"),
                        ("ip", "link", "set", pair.dev[i], "up")):
                r = pair.run(i, *cmd)
                assert r.returncode == 0, (cmd, r.stderr)
            macs.append(json.loads(pair.run(i, "ip", "-j", "link", "show", "dev",
                                            pair.dev[i]).stdout)[0]["address"])
        for i in (0, 1):
            r = pair.run(i, "ip", "neigh", "replace", pair.addr[1 - i], "lladdr", macs[1 - i],
                         "dev", pair.dev[i], "nud", "permanent")
            assert r.returncode == 0, r.stderr
        pair.quiet = quiet
        yield pair
    finally:
        for ns in created:
            _sh("ip", "netns", "del", ns)       # (the veth pair goes with them)


@pytest.mark.slow
def test_netem_delay_and_loss_between_namespaces(netns_pair, procs, tmp_path, key) -> None:
    """netem delay 20 ms +- 5 ms and 10 % loss on both ends of a veth pair: Example 3.2 under
    periodic MPC (20 s at time scale 2, i.e. one-way delays of 0.03-0.05 scenario s; retry
    timeout 0.3 scenario s = 150 ms, well above the worst round trip) still converges, and
    the losses and retries of the logs are the kernel's: reports lost = netem's drops on the
    plant's side, packets lost = those on the controller's side, what each side received =
    what the other's link transmitted, and the reports follow the plant's rules under the
    arrivals that occurred (:func:`check_report_rules`)."""
    pair = netns_pair
    for i in (0, 1):
        r = pair.run(i, "tc", "qdisc", "add", "dev", pair.dev[i], "root", "netem", "delay",
                     "20ms", "5ms", "loss", "10%")
        if r.returncode != 0:
            pytest.skip(f"tc netem is not available here: {r.stderr.strip()}")
    scenario = scenario_file(tmp_path, "periodic", duration=20.0,
                             extra="[channel]\ntimeout = 0.3\n")
    before = [(pair.tx_packets(i), pair.netem_drops(i)) for i in (0, 1)]
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl, port = start_controller(procs, "controller", scenario, key, clog,
                                  listen=f"{pair.addr[0]}:0", netns=pair.ns[0])
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=2.0,
                        host=pair.addr[0], netns=pair.ns[1])
    finish_plant(plant, 120.0)
    stop_controller(ctrl, clog)
    res = check_books(plog, clog, lossless=False)
    led = res.ledger
    P = events(plog)
    assert of(P, "start")[0]["timeout"] == pytest.approx(0.3)
    drops = [pair.netem_drops(i) - before[i][1] for i in (0, 1)]
    tx = [pair.tx_packets(i) - before[i][0] for i in (0, 1)]
    answered = {p["reply_to"] for p in of(P, "packet")}
    last_unanswered = of(P, "report")[-1]["seq"] not in answered
    summary = (f"{led.reports_sent} reports ({led.report_retries} retries, {led.reports_lost} "
               f"lost, {led.reports_stale} stale), {led.packets_sent} packets "
               f"({led.packets_lost} lost, {led.packets_stale} stale); netem drops: plant's "
               f"side {drops[1]}, controller's side {drops[0]}; links transmitted {tx[1]} "
               f"up, {tx[0]} down; convergence at t = {res.metrics['convergence_time']}, "
               f"largest lag {of(P, 'end')[-1]['max_lag'] * 1e3:.1f} ms")
    print(f"netem run: {summary}")
    # 10 % of ~150 messages each way: some are lost
    assert led.reports_lost > 0 and led.packets_lost > 0, summary
    if pair.quiet:
        assert (led.reports_lost, led.packets_lost) == (drops[1], drops[0]), summary
        assert (led.reports_received, led.packets_received) == (tx[1], tx[0]), summary
    else:
        warnings.warn("IPv6 could not be disabled on the veth pair: the kernel's counters "
                      f"include its traffic and are not compared ({summary})", stacklevel=1)
    # every report's time and reason follow from the arrivals that occurred (a loss, or an
    # answer later than the timeout on a stalled machine, leads to a retry)
    counts = check_report_rules(plog, 0.1, 0.3)
    assert led.report_retries == counts.get("retry", 0), summary
    assert led.report_retries + last_unanswered >= led.reports_lost + led.packets_lost, summary
    assert res.completed and res.metrics["convergence_time"] is not None, summary
    assert np.linalg.norm(res.x[-1]) < 1e-3
    assert res.metrics["max_constraint_violation"] <= 1e-9


# ---- 4b. real impairments in userspace: a delaying, lossy UDP proxy on loopback ----------------
def impairment(seed: int, direction: str, loss: float, delay: tuple[float, float]):
    """The fates of a direction's datagrams, in order: (lost, wall-clock delay) each, from a
    ``random.Random`` of its own seeded with ``seed``."""
    rng = random.Random(f"{seed}/{direction}")
    while True:
        yield rng.random() < loss, rng.uniform(*delay)


class ImpairmentProxy:
    """A userspace netem between the plant and the controller on 127.0.0.1: every datagram
    either way is dropped with probability ``loss`` or forwarded after a wall-clock delay drawn
    uniformly from ``delay`` (per datagram, so it may overtake an earlier one).

    The plant sends to :attr:`port`; the proxy forwards to the controller from a socket of
    its own and sends the controller's replies back to the plant's address, learnt from the
    plant's first datagram.  The k-th datagram of a direction meets the k-th fate of
    :func:`impairment` (the same in every run of a seed).  Everything is counted per
    direction ("up": plant to controller, "down": back); datagrams from anyone else are
    counted as ``foreign`` and not forwarded.  One thread, stopped by :meth:`close` (what is
    still queued then is counted as ``pending``)."""

    def __init__(self, controller_port: int, *, seed: int, loss: float = 0.1,
                 delay: tuple[float, float] = (0.015, 0.025)):
        self.controller = ("127.0.0.1", controller_port)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)   # the plant's side
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)    # the controller's
        for s in (self.front, self.back):
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
        self.plant: tuple[str, int] | None = None
        self.fate = {d: impairment(seed, d, loss, delay) for d in ("up", "down")}
        self.forwarded = {"up": 0, "down": 0}
        self.dropped = {"up": 0, "down": 0}
        self.reordered = {"up": 0, "down": 0}
        self.delays: dict[str, list[float]] = {"up": [], "down": []}   # as delivered, wall s
        self.foreign = 0
        self.pending = 0
        self.errors: list[str] = []
        self._queue: list[tuple[float, int, str, bytes, float]] = []
        self._count = itertools.count()
        self._last = {"up": -1, "down": -1}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="impairment-proxy", daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.front.getsockname()[1])

    def _received(self, direction: str, data: bytes, now: float) -> None:
        lost, wait = next(self.fate[direction])
        if lost:
            self.dropped[direction] += 1
        else:
            heapq.heappush(self._queue, (now + wait, next(self._count), direction, data, now))

    def _deliver(self) -> None:
        now = time.monotonic()
        while self._queue and self._queue[0][0] <= now:
            _, n, direction, data, received = heapq.heappop(self._queue)
            sock, to = ((self.back, self.controller) if direction == "up"
                        else (self.front, self.plant))
            sock.sendto(data, to)
            self.forwarded[direction] += 1
            self.delays[direction].append(time.monotonic() - received)
            self.reordered[direction] += n < self._last[direction]
            self._last[direction] = max(self._last[direction], n)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self._deliver()
                wait = 0.05 if not self._queue else self._queue[0][0] - time.monotonic()
                readable, _, _ = select.select([self.front, self.back], [], [],
                                               min(max(wait, 0.0), 0.05))
                now = time.monotonic()
                for sock in readable:
                    try:
                        data, addr = sock.recvfrom(65536)
                    except (BlockingIOError, ConnectionRefusedError):
                        continue
                    peer = (str(addr[0]), int(addr[1]))
                    if sock is self.front and self.plant in (None, peer):
                        self.plant = peer
                        self._received("up", data, now)
                    elif sock is self.back and peer == self.controller \
                            and self.plant is not None:
                        self._received("down", data, now)
                    else:
                        self.foreign += 1
        except Exception as exc:      # reported by the test, not lost in a thread
            self.errors.append(f"{type(exc).__name__}: {exc}")

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=10)
        self.pending = len(self._queue)
        for s in (self.front, self.back):
            s.close()
        assert not self._thread.is_alive(), "the impairment proxy did not stop"


def predicted_reports(seed: int, loss: float, duration: float, delta: float, timeout: float,
                      backoff: float = 2.0, max_backoff: float = 8.0) -> list[tuple[float, str]]:
    """(t, reason) of the plant's reports under periodic MPC when every answer arrives within
    delta and the k-th datagram each way meets the k-th fate of :func:`impairment`: a report
    answered is followed by the next one delta later; one lost (or its packet lost) is
    retried after the timeout, growing by ``backoff`` from retry to retry up to
    ``max_backoff`` times the timeout (the rules of :class:`apmpc.loop.plant_node.PlantNode`)."""
    up, down = (impairment(seed, d, loss, (0.0, 0.0)) for d in ("up", "down"))
    out: list[tuple[float, str]] = []
    t, reason, wait = 0.0, "initial", timeout
    while t <= duration + 1e-10:
        out.append((t, reason))
        wait = min(wait * backoff, max_backoff * timeout) if reason == "retry" else timeout
        answered = not next(up)[0] and not next(down)[0]
        t, reason = (t + delta, "scheduled") if answered else (t + wait, "retry")
    return out


def proxy_stalls(plog: Path, delta: float) -> str:
    """What made a run through the proxy deviate from its prediction ('' if nothing did):
    packets that arrived later than delta after their report (the next report waits for
    them) or retries of a report answered after all (the answer came after the timeout)."""
    P = events(plog)
    reports = {r["seq"]: r for r in of(P, "report")}
    slow = [round(p["t"] - reports[p["reply_to"]]["t"], 3) for p in of(P, "packet")
            if p["t"] > reports[p["reply_to"]]["t"] + delta - 1e-9]
    answered = {p["reply_to"] for p in of(P, "packet")}
    late = [round(r["t"], 3) for r in reports.values()
            if r["reason"] == "retry" and r["seq"] - 1 in answered]
    return (f"answers after {slow[:8]} scenario s, retries of answered reports at t = "
            f"{late[:8]}" if slow or late else "")


def run_through_proxy(tmp_path: Path, scenario: Path, key: Path, *, time_scale: float,
                      **impair: Any) -> tuple[Path, Path, ImpairmentProxy]:
    """A loopback run with the :class:`ImpairmentProxy` between plant and controller."""
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        proxy = ImpairmentProxy(ctrl.port, **impair)
        try:
            run_plant(scenario, key, plog, proxy.port, time_scale=time_scale)
        finally:
            ctrl.stop()
    finally:
        proxy.close()
    assert not proxy.errors and proxy.foreign == 0 and proxy.pending == 0, \
        (proxy.errors, proxy.foreign, proxy.pending)
    return plog, clog, proxy


@pytest.mark.slow
def test_delay_and_loss_through_a_userspace_proxy(tmp_path, key) -> None:
    """The impairments of the netem test without root: a proxy in the test process delays
    each datagram by 20 ms +- 5 ms of wall time and drops 10 % of them, each way
    (:class:`ImpairmentProxy`, seed 7).  Example 3.2 under periodic MPC (16 s at time scale
    1.5: one-way delays of 0.0225-0.0375 scenario s; retry timeout 0.3 scenario s = 200 ms)
    converges within |u| <= 10, and every loss is in the books exactly: reports lost = the
    proxy's uplink drops, packets lost = its downlink drops, what each side received = what
    the proxy forwarded to it, and every report's time and reason follow from the arrivals
    that occurred (:func:`check_report_rules`).  When the machine did not stall the loop (no
    answer later than delta, no retry of an answered report) the reports are also exactly
    those predicted from the seed's fates."""
    seed, loss, delta, timeout, duration = 7, 0.1, 0.1, 0.3, 16.0
    scenario = scenario_file(tmp_path, "periodic", duration=duration,
                             extra=f"[channel]\ntimeout = {timeout}\n")
    plog, clog, proxy = run_through_proxy(tmp_path, scenario, key, time_scale=1.5,
                                          seed=seed, loss=loss)
    res = check_books(plog, clog, lossless=False)
    led = res.ledger
    P = events(plog)
    assert of(P, "start")[0]["timeout"] == pytest.approx(timeout)
    assert proxy.plant == ("127.0.0.1", int(of(P, "start")[0]["local"][1]))
    up, down = max(proxy.delays["up"]), max(proxy.delays["down"])
    stall = proxy_stalls(plog, delta)
    summary = (f"{led.reports_sent} reports ({led.report_retries} retries, {led.reports_lost} "
               f"lost, {led.reports_stale} stale), {led.packets_sent} packets "
               f"({led.packets_lost} lost, {led.packets_stale} stale); proxy forwarded "
               f"{proxy.forwarded['up']} up, {proxy.forwarded['down']} down, dropped "
               f"{proxy.dropped['up']} up, {proxy.dropped['down']} down, reordered "
               f"{proxy.reordered}, largest delay {up * 1e3:.1f} ms up, {down * 1e3:.1f} ms "
               f"down; convergence at t = {res.metrics['convergence_time']}, largest lag "
               f"{of(P, 'end')[-1]['max_lag'] * 1e3:.1f} ms; stalls: {stall or 'none'}")
    print(f"proxy run: {summary}")
    # the proxy delays at least what was asked for
    assert min(proxy.delays["up"] + proxy.delays["down"]) >= 0.015
    # every datagram the plant or the controller sent went through the proxy and was either
    # dropped there or received by the other side
    assert led.reports_sent == proxy.forwarded["up"] + proxy.dropped["up"], summary
    assert led.packets_sent == proxy.forwarded["down"] + proxy.dropped["down"], summary
    assert (led.reports_lost, led.packets_lost) \
        == (proxy.dropped["up"], proxy.dropped["down"]), summary
    assert (led.reports_received, led.packets_received) \
        == (proxy.forwarded["up"], proxy.forwarded["down"]), summary
    # 10 % of ~120 messages each way: some are lost, and each loss leads to a retry
    assert led.reports_lost > 0 and led.packets_lost > 0, summary
    counts = check_report_rules(plog, delta, timeout)
    assert led.report_retries == counts.get("retry", 0) > 0, summary
    if not stall:        # ... and then they are those the seed's fates predict
        expected = predicted_reports(seed, loss, duration, delta, timeout)
        assert [r["reason"] for r in of(P, "report")] == [e[1] for e in expected], summary
        np.testing.assert_allclose([r["t"] for r in of(P, "report")],
                                   [e[0] for e in expected], rtol=0, atol=1e-9)
    assert res.completed and res.metrics["convergence_time"] is not None, summary
    assert np.linalg.norm(res.x[-1]) < 1e-3
    assert res.metrics["max_constraint_violation"] <= 1e-9


@pytest.mark.slow
def test_packets_later_than_tau_d_are_applied_safely(tmp_path, key) -> None:
    """On purpose, packets that arrive after their stamped start: Algorithm 3.1 compensates
    tau_d = 0.2 (Remark 3.2), but the proxy delays each datagram by 75-125 ms of wall time
    each way at time scale 2, i.e. round trips of 0.3-0.5 scenario s > tau_d, whatever the
    machine's scheduling adds.  The plant applies each late packet from its arrival, never
    retroactively: the previous schedule runs out at the late packet's start, the fallback
    u = K x (sampled every delta) runs until the packet comes in, and from then on the
    packet's schedule.  The books balance, the inputs respect |u| <= 10, every decision keeps
    Theorem 3.1's conditions for pattern 1, and the loop still enters the terminal set."""
    scenario = scenario_file(tmp_path, "algorithm-3.1", duration=12.0,
                             extra="[channel]\ntimeout = 2.0\n")
    sc = load_scenario(scenario)
    K = np.asarray(sc.strategy.terminal.K, float)
    plog, clog, proxy = run_through_proxy(tmp_path, scenario, key, time_scale=2.0,
                                          seed=3, loss=0.0, delay=(0.075, 0.125))
    res = check_books(plog, clog)
    P = events(plog)
    packets = [p for p in of(P, "packet") if not p.get("late")]
    late = lateness(plog)
    print(f"late packets: {len(late)} of {len(packets)}, by {[round(d, 3) for _, d in late]} "
          f"scenario s; largest proxy delay {max(proxy.delays['down']) * 1e3:.0f} ms")
    # every packet came after its start (0.15 scenario s each way at least > tau_d = 0.2 for
    # the round trip), by at least the proxy's delay
    assert len(late) == len(packets) > 3
    assert all(p["arrived"] >= p["start"] + 0.1 - 1e-9 for p in packets)
    assert all(p["t"] >= p["arrived"] - 1e-9 and p["applied"] for p in packets)
    fallbacks = [f["t"] for f in of(P, "fallback")]
    samples = of(P, "sample")
    for prev, p in itertools.pairwise(packets):
        # until the late packet was taken the plant applied what it had: the previous
        # schedule up to its end, then (the schedule ran out) the fallback, holding
        # u = K x(t_i) from each sample time t_i on (every delta from the fallback's start)
        if prev["end"] < p["t"] - 1e-9:
            fb = max(prev["end"], prev["t"])
            assert any(abs(f - fb) < 1e-9 for f in fallbacks), (prev, p)
            ticks = [s for s in samples if fb - 1e-9 <= s["t"] < p["t"] - 1e-9
                     and abs((s["t"] - fb) / 0.1 - round((s["t"] - fb) / 0.1)) < 1e-6]
            assert ticks, (prev, p)
            for s in ticks:
                np.testing.assert_allclose(s["u"], K @ np.asarray(s["x"]), rtol=1e-9,
                                           atol=1e-12)
        # and nothing of the late packet before it was taken: the input changes at its
        # arrival, not at its (passed) start
        assert p["t"] > p["start"]
    # the controller decided on every report, Theorem 3.1 holds for pattern 1 at each
    # decision (its decrease is not claimed: the plant did not apply the predicted inputs)
    assert len(res.decisions) == res.ledger.reports_sent
    check_decrease(res.decisions, [False] * len(res.decisions), sc.strategy.beta,
                   sc.strategy.gamma)
    assert res.metrics["max_constraint_violation"] <= 1e-9
    norms = np.linalg.norm([s["x"] for s in samples], axis=1)
    assert norms.max() <= 1.5 and res.metrics["terminal_entry_time"] is not None, \
        (norms.max(), norms[-1])
    assert norms[-1] < 0.1


# ---- 5. the envelope, the key and bad input ---------------------------------------------------
KEY = b"0123456789abcdef0123456789abcdef"


class Clock:
    def __init__(self, t: float = 1e9):
        self.t = t

    def __call__(self) -> float:
        return self.t


def rejected(opener: Opener, data: bytes) -> str:
    with pytest.raises(Rejected) as info:
        opener.open(data)
    return info.value.reason


def test_seal_open_round_trip_and_tag() -> None:
    clock = Clock()
    sealer, opener = Sealer(KEY, session=42, clock=clock), Opener(KEY, clock=clock)
    payload = encode(StateReport(3, 1.5, [1.0, 2.0], "initial"))
    data = sealer.seal(payload)
    assert len(data) == HEADER.size + len(payload) + TAG_SIZE
    body, env = opener.open(data)
    assert body == payload and (env.session, env.seq, env.sent_at) == (42, 0, clock.t)
    # any flipped bit, anywhere (header, payload or tag), fails the tag
    for i in (5, 12, 20, HEADER.size, len(data) - TAG_SIZE - 1, len(data) - 1):
        bad = bytearray(sealer.seal(payload))
        bad[i] ^= 0x10
        assert rejected(opener, bytes(bad)) == "unauthenticated", i
    assert rejected(opener, Sealer(b"x" * 32, clock=clock).seal(payload)) == "unauthenticated"
    assert rejected(opener, sealer.seal(payload)[:-1]) == "unauthenticated"
    assert rejected(opener, b"AN" + bytes(HEADER.size + TAG_SIZE - 3)) == "malformed"
    assert rejected(opener, b"XY" + sealer.seal(payload)[2:]) == "malformed"
    wrong_version = bytearray(sealer.seal(payload))
    wrong_version[2] = 9
    assert rejected(opener, bytes(wrong_version)) == "malformed"
    assert opener.dropped == {"oversized": 0, "malformed": 3, "unauthenticated": 8,
                              "out-of-window": 0, "replayed": 0}


def test_replay_window() -> None:
    clock = Clock()
    opener = Opener(KEY, clock=clock)
    sealer = Sealer(KEY, session=7, clock=clock)
    sent = [sealer.seal(b"p%d" % i) for i in range(200)]

    def accepted(i: int) -> bool:
        try:
            return opener.open(sent[i])[1] == Envelope(7, i, clock.t)
        except Rejected as exc:
            assert exc.reason == "replayed"
            return False

    assert all(accepted(i) for i in range(10))                   # in order
    assert not accepted(9) and not accepted(0)                   # duplicates
    assert accepted(100)                                         # a gap ...
    assert accepted(50) and accepted(99) and accepted(100 - REPLAY_BITS + 1)  # ... filled later
    assert not accepted(50) and not accepted(99)                 # once only
    assert not accepted(100 - REPLAY_BITS) and not accepted(20)  # older than the window
    assert accepted(101) and not accepted(101)
    assert accepted(199)                                         # a jump past the bitmap
    assert not accepted(101) and not accepted(130)
    assert accepted(150) and accepted(198) and not accepted(198)
    assert opener.dropped["replayed"] == 10
    # a restarted peer (a new session) is accepted at once from seq 0; the old session still
    # refuses its replays
    restarted = Sealer(KEY, session=8, clock=clock)
    assert opener.open(restarted.seal(b"new"))[1] == Envelope(8, 0, clock.t)
    assert opener.open(restarted.seal(b"new"))[1] == Envelope(8, 1, clock.t)
    assert not accepted(199)
    assert opener.dropped == {"oversized": 0, "malformed": 0, "unauthenticated": 0,
                              "out-of-window": 0, "replayed": 11}


def test_forgotten_sessions_and_the_time_window_bound_replays() -> None:
    """Only max_sessions peers are remembered; an old session's datagrams are refused by the
    time window once it could have been forgotten."""
    clock = Clock()
    opener = Opener(KEY, window=30.0, max_sessions=2, clock=clock)
    first = Sealer(KEY, session=1, clock=clock).seal(b"a")
    opener.open(first)
    for session in (2, 3):
        opener.open(Sealer(KEY, session=session, clock=clock).seal(b"b"))
    clock.t += 31.0
    assert rejected(opener, first) == "out-of-window"


def test_time_window_and_size_limit() -> None:
    clock = Clock()
    # a receiver refuses what was sent before it started (its predecessor's traffic)
    fresh, sealer = Opener(KEY, clock=clock), Sealer(KEY, clock=clock)
    assert rejected(fresh, sealer.seal(b"0", sent_at=clock.t - 3.0)) == "out-of-window"
    assert fresh.open(sealer.seal(b"1", sent_at=clock.t - 1.0))
    opener = Opener(KEY, window=30.0, max_size=200, max_skew=math.inf, clock=clock)
    assert opener.open(sealer.seal(b"a", sent_at=clock.t + 30.0))
    assert opener.open(sealer.seal(b"b", sent_at=clock.t - 30.0))
    assert rejected(opener, sealer.seal(b"c", sent_at=clock.t + 30.5)) == "out-of-window"
    assert rejected(opener, sealer.seal(b"d", sent_at=clock.t - 3600)) == "out-of-window"
    assert rejected(opener, sealer.seal(b"e", sent_at=math.nan)) == "out-of-window"
    assert rejected(opener, sealer.seal(b"f", sent_at=math.inf)) == "out-of-window"
    # the receiver's clock decides
    late = sealer.seal(b"g")
    clock.t += 31
    assert rejected(opener, late) == "out-of-window"
    fits = sealer.seal(bytes(200 - HEADER.size - TAG_SIZE))
    assert len(fits) == 200 and opener.open(fits)
    assert rejected(opener, sealer.seal(bytes(201 - HEADER.size - TAG_SIZE))) == "oversized"
    assert rejected(opener, bytes(10**5)) == "oversized"
    assert Opener(KEY).max_size == MAX_DATAGRAM == 16384
    assert opener.dropped["out-of-window"] == 5 and opener.dropped["oversized"] == 2


def test_endpoint_survives_authenticated_garbage(tmp_path: Path) -> None:
    """Valid encodings of a real packet and report, mutated (bytes flipped, cut, appended)
    and then sealed under the right key: each is either a message or dropped as
    'undecodable'; the endpoint never raises."""
    sc = load_scenario(scenario_file(tmp_path, "algorithm-3.1"))
    packet = replace(sc.strategy.decide(0.0, sc.x0), reply_to=3, seq=4)
    seeds = [encode(packet), encode(StateReport(5, 0.5, sc.x0, "retry"))]
    got: list[Any] = []
    dropped: list[str] = []
    ep = Endpoint(KEY, lambda msg, peer, size, envelope: got.append(msg),
                  on_drop=lambda reason, peer, size: dropped.append(reason))
    sealer = Sealer(KEY)
    rng = np.random.default_rng(3)
    count = 0
    for base in seeds:
        ep.datagram_received(sealer.seal(base), ("127.0.0.1", 9))
        for _ in range(1500):
            data = bytearray(base)
            for _ in range(int(rng.integers(1, 4))):
                op = rng.integers(3)
                if op == 0:
                    data[int(rng.integers(len(data)))] = int(rng.integers(256))
                elif op == 1:
                    del data[int(rng.integers(len(data))):]
                else:
                    data += rng.bytes(int(rng.integers(1, 16)))
                if not data:
                    data = bytearray(b"A")
            ep.datagram_received(sealer.seal(bytes(data)), ("127.0.0.1", 9))
            count += 1
    assert len(got) >= 2 and len(got) + len(dropped) == count + 2
    assert set(dropped) <= {"undecodable"} and ep.dropped["undecodable"] == len(dropped)
    assert len(dropped) > count / 2


def test_load_key(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = new_key_file(tmp_path / "key")
    assert path.stat().st_mode & 0o777 == 0o600
    key = load_key(path)
    assert len(key) == 64 and key == path.read_bytes().strip()
    monkeypatch.setenv(KEY_ENV, str(path))
    assert load_key() == key
    monkeypatch.delenv(KEY_ENV)
    with pytest.raises(InputError, match="no key"):
        load_key()
    with pytest.raises(InputError, match="cannot read the key file"):
        load_key(tmp_path / "missing")
    short = tmp_path / "short"
    short.write_text("  tooshort \n")
    short.chmod(0o600)
    with pytest.raises(InputError, match="the key has 8 bytes; expected at least 16"):
        load_key(short)
    monkeypatch.setenv(KEY_ENV, str(short))
    with pytest.raises(InputError) as info:
        load_key()
    assert KEY_ENV in info.value.one_line()
    # readable (or writable) by group or others: refused, as ssh refuses such a private key
    for mode in (0o644, 0o640, 0o604, 0o620, 0o666):
        path.chmod(mode)
        with pytest.raises(InputError, match=f"permissions {mode:04o} are too open"):
            load_key(path)
    path.chmod(0o400)
    assert load_key(path) == key
    # new_key_file makes an owner-only file, also in place of an existing open one
    path.chmod(0o644)
    assert new_key_file(path).stat().st_mode & 0o777 == 0o600 and load_key(path) != key


@pytest.mark.parametrize(("what", "args", "fragments"), [
    ("no key", ["controller", "{scenario}"], ["no key", "--key-file", KEY_ENV]),
    ("missing key file", ["controller", "{scenario}", "--key-file", "{tmp}/nokey"],
     ["--key-file", "cannot read the key file", "nokey"]),
    ("key file readable by others (controller)", ["controller", "{scenario}", "--key-file",
                                                  "{tmp}/open"],
     ["--key-file", "permissions 0644 are too open", "chmod 600", "open"]),
    ("key file readable by others (plant)", ["plant", "{scenario}", "--controller",
                                             "127.0.0.1:1", "--key-file", "{tmp}/open"],
     ["--key-file", "permissions 0644 are too open"]),
    ("short key", ["plant", "{scenario}", "--controller", "127.0.0.1:1", "--key-file",
                   "{tmp}/short"], ["at least 16"]),
    ("bad --listen", ["controller", "{scenario}", "--listen", "localhost", "--key-file",
                      "{key}"], ["--listen", "HOST:PORT", "'localhost'"]),
    ("--listen port out of range", ["controller", "{scenario}", "--listen", "127.0.0.1:70000",
                                    "--key-file", "{key}"], ["--listen", "HOST:PORT"]),
    ("bad --controller", ["plant", "{scenario}", "--controller", "127.0.0.1:", "--key-file",
                          "{key}"], ["--controller", "HOST:PORT"]),
    ("zero --time-scale", ["plant", "{scenario}", "--controller", "127.0.0.1:1", "--key-file",
                           "{key}", "--time-scale", "0"], ["--time-scale", "positive"]),
    ("nan --time-scale", ["plant", "{scenario}", "--controller", "127.0.0.1:1", "--key-file",
                          "{key}", "--time-scale", "nan"], ["--time-scale", "positive"]),
    ("negative --idle-timeout", ["controller", "{scenario}", "--key-file", "{key}",
                                 "--idle-timeout", "-1"], ["--idle-timeout"]),
    ("missing scenario (controller)", ["controller", "{tmp}/nope.toml", "--key-file", "{key}"],
     ["nope.toml", "no such file"]),
    ("missing scenario (plant)", ["plant", "{tmp}/nope.toml", "--controller", "127.0.0.1:1",
                                  "--key-file", "{key}"], ["nope.toml", "no such file"]),
    ("bad --adapter", ["plant", "{scenario}", "--controller", "127.0.0.1:1", "--key-file",
                       "{key}", "--adapter", "{tmp}/none.py:make"], ["--adapter", "none.py"]),
    ("missing plant log", ["summarize", "{tmp}/nolog.jsonl"], ["nolog.jsonl",
                                                               "cannot read the log"]),
    ("not a log", ["summarize", "{tmp}/short"], ["short", "begins with a 'start' event"]),
    ("a controller's log", ["summarize", "{tmp}/clog.jsonl"], ["clog.jsonl",
                                                               "not a plant log"]),
])
def test_cli_bad_input_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, what: str,
                              args: list[str], fragments: list[str]) -> None:
    """Each bad input: exit 2 and one line naming what was wrong, nothing started."""
    monkeypatch.delenv(KEY_ENV, raising=False)
    key = new_key_file(tmp_path / "key")
    (tmp_path / "short").write_text("tooshort\n")
    (tmp_path / "short").chmod(0o600)
    (tmp_path / "open").write_text("0123456789abcdef0123456789abcdef\n")
    (tmp_path / "open").chmod(0o644)
    (tmp_path / "clog.jsonl").write_text('{"event": "start", "wall": 0, "listen": []}\n')
    assert_cli_exit_2(tmp_path, key, args, fragments, what)


def test_key_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """$APMPC_KEY_FILE stands in for --key-file (a bad --listen then is the first error)."""
    monkeypatch.setenv(KEY_ENV, str(new_key_file(tmp_path / "key")))
    res = runner.invoke(app, ["controller", str(scenario_file(tmp_path, "smd")), "--listen",
                              "nonsense"])
    assert res.exit_code == 2 and "--listen" in res.output and "key" not in res.output


# ---- 6. a user's plant adapter ----------------------------------------------------------------
ADAPTER = '''
"""A stand-in for real hardware: the spring-mass-damper m x'' + c x' + k x = u (m = k = 1,
c = 0.2), simulated in real time (wall clock times SCALE) with the input held between
writes; it knows nothing of apmpc."""
import json
import time

import numpy as np
from scipy.linalg import expm

SCALE = {scale!r}
RECORD = {record!r}
A = np.array([[0.0, 1.0], [-1.0, -0.2]])
B = np.array([[0.0], [1.0]])


class SpringRig:
    def __init__(self, x0):
        self.x = np.array(x0, float)
        self.u = np.zeros(1)
        self.t = time.monotonic()
        self.reads = self.writes = 0
        self.first = None           # (scenario time since creation, x) of the first read
        self.last_reads = []        # the states of the last reads

    def _advance(self):
        now = time.monotonic()
        h = SCALE * (now - self.t)
        self.t = now
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A, B
        E = expm(M * h)
        self.x = E[:2, :2] @ self.x + E[:2, 2:] @ self.u

    def read_state(self):
        t0 = self.t
        self._advance()
        self.reads += 1
        if self.first is None:
            self.first = (SCALE * (self.t - t0), self.x.tolist())
        self.last_reads = [*self.last_reads[-4:], self.x.tolist()]
        return self.x.copy()

    def write_input(self, u):
        self._advance()
        self.u = np.asarray(u, float).reshape(1)
        self.writes += 1

    def close(self):
        self._advance()
        with open(RECORD, "w") as fh:
            json.dump({{"reads": self.reads, "writes": self.writes, "x": self.x.tolist(),
                       "first": self.first, "last_reads": self.last_reads}}, fh)


def make(scenario):
    return SpringRig(scenario.x0)
'''


@pytest.mark.slow
def test_plant_adapter_against_a_controller(tmp_path, key) -> None:
    """``apmpc plant --adapter rig.py:make``: the controller's MPC (Example 3.1, periodic,
    12 s at time scale 4) drives a plant it only sees through read_state / write_input, and
    the loop converges; the log is the adapter's trajectory."""
    scenario = scenario_file(tmp_path, "smd", duration=12.0)
    record = tmp_path / "rig.json"
    rig = tmp_path / "rig.py"
    rig.write_text(textwrap.dedent(ADAPTER.format(scale=4.0, record=str(record))))
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        run_plant(scenario, key, plog, ctrl.port, time_scale=4.0,
                  extra=("--adapter", f"{rig}:make"))
    finally:
        ctrl.stop()
    res = check_books(plog, clog)
    P = events(plog)
    assert of(P, "start")[0]["drive"] == "adapter" and of(P, "end")[-1]["cost"] is None
    rec = json.loads(record.read_text())          # close() was called
    samples = of(P, "sample")
    assert rec["reads"] >= len(samples) - 1 and rec["writes"] >= len(samples) - 1
    # the rig runs from its creation on, unforced, for however long the plant process took
    # to start its loop (a loaded machine: tens of ms): the loop's x(0) is the rig's first
    # read, which is x0 propagated over that time
    h, first = rec["first"]
    from scipy.linalg import expm
    np.testing.assert_allclose(first, expm(np.array([[0.0, 1.0], [-1.0, -0.2]]) * h)
                               @ [2.5, 2.0], rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(samples[0]["x"], first, rtol=0, atol=1e-12)
    # the log's states are the rig's: the last one logged is one of its last reads
    assert any(np.allclose(samples[-1]["x"], x, rtol=0, atol=1e-12) for x in rec["last_reads"])
    assert np.linalg.norm(res.x[-1]) < 1e-2, res.x[-1]
    assert res.metrics["convergence_time"] is not None or np.linalg.norm(res.x[-1]) < 1e-2
    # a report every delta = 0.2 after the answer to the previous one, retries where the
    # answer was later than the timeout (a loaded machine): the plant's rules, whatever the
    # delays were
    counts = check_report_rules(plog, 0.2, of(P, "start")[0]["timeout"])
    assert res.ledger.report_retries == counts.get("retry", 0)


# ---- 7. authenticated but unusable traffic ------------------------------------------------------
def _bad_packets(good: Any, report: StateReport) -> list[tuple[str, Any]]:
    """Packets a controller holding the key could send that this plant cannot apply."""
    from apmpc.loop.protocol import GridTrajectory, LocalFeedback, SampleAndHold
    ans = replace(good, reply_to=report.seq, t=report.t, start=None)
    return [
        ("invalid", replace(ans, schedule=SampleAndHold(np.array([[np.nan]]), [0.1]))),
        ("invalid", replace(ans, schedule=SampleAndHold(np.zeros((1, 2)), [0.1]))),
        ("invalid", replace(ans, fallback=LocalFeedback(np.zeros((1, 4)), duration=0.0))),
        ("invalid", replace(ans, fallback=LocalFeedback(np.zeros((1, 4)), period=0.0))),
        ("invalid", replace(ans, schedule=GridTrajectory(np.zeros(1), np.zeros((1, 1))))),
        ("invalid", replace(ans, t=math.nan)),
        ("unexpected", replace(ans, reply_to=2**31 - 1)),     # answers no report sent
    ]


def test_unusable_authenticated_packets_and_reports_are_dropped(tmp_path: Path) -> None:
    """A peer holding the key but sending what the other side cannot use (NaN inputs, the
    wrong input width, a zero-length or zero-period fallback, a one-point grid, a NaN time,
    an answer to a report never sent; a report with the wrong state size or NaN): each is
    dropped as "invalid" or "unexpected", none is applied, and the plant's run completes
    with its end event (no hang, no crash)."""
    import asyncio

    from apmpc.net import EventLog, PlantProcess
    sc = load_scenario(scenario_file(tmp_path, "periodic", duration=1.0))
    good = sc.strategy.decide(0.0, sc.x0)
    expected: dict[str, int] = {}

    async def main() -> dict[str, int]:
        ctrl: dict[str, Any] = {}

        def answer(msg: Any, peer: Any, size: int, envelope: Any) -> None:
            if isinstance(msg, StateReport) and not ctrl.get("done"):
                ctrl["done"] = True                 # answer the first report only, badly
                for reason, bad in _bad_packets(good, msg):
                    expected[reason] = expected.get(reason, 0) + 1
                    ctrl["ep"].send(bad, peer)

        from apmpc.net import open_endpoint
        ctrl["ep"] = await open_endpoint(KEY, ("127.0.0.1", 0), on_message=answer)
        log = EventLog(tmp_path / "plant.jsonl")
        plant = PlantProcess(sc, ctrl["ep"].address, KEY, time_scale=10.0, log=log)
        await asyncio.wait_for(plant.run(), 30.0)
        log.close()
        # reports of the wrong size or with NaN, to a controller endpoint's handler
        from apmpc.net import ControllerProcess
        cp = ControllerProcess(sc, ("127.0.0.1", 0), KEY)
        task = asyncio.create_task(cp.serve())
        await cp.ready.wait()
        for x in (np.zeros(3), np.full(4, np.nan)):
            cp.endpoint.datagram_received(Sealer(KEY).seal(encode(StateReport(0, 0.0, x))),
                                          ("127.0.0.1", 9))
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert cp.endpoint.dropped["invalid"] == 2 and cp.status.decisions == 0
        ctrl["ep"].close()
        return plant.endpoint.dropped

    dropped = asyncio.run(main())
    assert {k: dropped[k] for k in expected} == expected
    P = events(tmp_path / "plant.jsonl")
    assert not of(P, "packet")                       # nothing applied, nothing counted
    end = of(P, "end")[-1]
    assert end["completed"] and end["t"] == pytest.approx(1.0)


# ---- 8. loud failures: nobody answers, another key, a bind that fails -------------------------
def silent_port() -> tuple[socket.socket, int]:
    """A UDP socket on 127.0.0.1 that reads nothing and answers nothing (no ICMP either)."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    return sock, int(sock.getsockname()[1])


def flat(text: str) -> str:
    """Output with rich's line wrapping undone."""
    return " ".join(text.split())


def test_plant_without_a_controller_says_so_and_exits_1(tmp_path: Path, key: Path) -> None:
    """Nobody answers at --controller: the plant says so once on stderr (after its first
    reports and a second of wall time), ends its run with exit status 1 and a failure in its
    log saying why, and ``apmpc summarize`` says "no packet received" first."""
    scenario = scenario_file(tmp_path, "smd", duration=9.0)
    sock, port = silent_port()
    plog = tmp_path / "plant.jsonl"
    try:
        res = runner.invoke(app, ["plant", str(scenario), "--controller", f"127.0.0.1:{port}",
                                  "--key-file", str(key), "--time-scale", "3", "--log",
                                  str(plog), "-q"])
    finally:
        sock.close()
    out = flat(res.output)
    assert res.exit_code == 1, res.output
    notice = re.findall(rf"warning: no answer from 127\.0\.0\.1:{port} after (\d+) reports: is "
                        r"the controller running, and does it use the same key\?", out)
    assert len(notice) == 1 and int(notice[0]) >= 2, res.output
    P = events(plog)
    end = of(P, "end")[-1]
    assert end["no_packet"] and end["completed"] and not of(P, "packet")
    assert len(of(P, "no-answer")) == 1
    assert len(end["failures"]) == 1 and end["failures"][0]["reason"].startswith(
        f"no packet received from 127.0.0.1:{port} ({len(of(P, 'report'))} reports sent")
    assert "failure at t = 9: no packet received" in out
    summary = runner.invoke(app, ["summarize", str(plog)])
    assert summary.exit_code == 1
    assert summary.output.startswith("no packet received: the plant sent "), summary.output
    assert summarize(plog).settings["network"]["no_packet"]


def test_another_key_is_reported_by_both_sides(tmp_path: Path, key: Path) -> None:
    """A plant with another key than the controller's: the controller drops its reports as
    unauthenticated, says once (with the plant's address) that this is likely a key
    mismatch, and counts the drops by reason; the plant hears nothing, says so and exits 1.
    (The controller runs in the test process here; the command's stderr line is checked in
    the SIGTERM test.)"""
    scenario = scenario_file(tmp_path, "smd", duration=9.0)
    clog, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    notices: list[str] = []
    ctrl.proc.notice_cb = notices.append
    other = new_key_file(tmp_path / "other-key")
    try:
        res = runner.invoke(app, ["plant", str(scenario), "--controller",
                                  f"127.0.0.1:{ctrl.port}", "--key-file", str(other),
                                  "--time-scale", "3", "--log", str(plog), "-q"])
        sent = len(of(events(plog), "report"))        # every one taken in before the stop
        wait_for("the unauthenticated drops", lambda: ctrl.proc.endpoint is not None
                 and ctrl.proc.endpoint.dropped["unauthenticated"] >= sent, 60.0)
    finally:
        ctrl.stop()
    assert res.exit_code == 1 and "no answer from" in res.output, res.output
    plant_port = int(of(events(plog), "start")[0]["local"][1])
    assert notices == [f"3 unauthenticated datagrams from 127.0.0.1:{plant_port}: likely a "
                       "key mismatch (does the plant there use the same key file?)"]
    C = events(clog)
    assert [e["peer"] for e in of(C, "key-mismatch")] == [["127.0.0.1", plant_port]]
    assert of(C, "end")[-1]["dropped"]["unauthenticated"] == sent
    assert not of(C, "report")
    assert f"dropped {sent} (unauthenticated {sent})" in ctrl.proc.status.line()


def test_controller_status_line_gives_drops_by_reason() -> None:
    from apmpc.net import ControllerStatus
    status = ControllerStatus(dropped=4, dropped_by={"unauthenticated": 3, "out-of-window": 1,
                                                     "replayed": 0})
    line = status.line()
    assert "dropped 4 (unauthenticated 3, out-of-window 1)" in line
    assert "nan" not in line and "median decision -" in line


def test_controller_bind_failure_is_exit_2_at_once(tmp_path: Path, key: Path) -> None:
    """A port in use (on 127.0.0.1, and on ::1 where IPv6 exists): ``apmpc controller`` exits
    2 with the reason in one line -- no hang (an alarm bounds the wait), no traceback, no
    empty log left behind."""
    scenario = scenario_file(tmp_path, "smd")
    cases = 0

    def hung(signum: int, frame: Any) -> None:
        raise TimeoutError("apmpc controller hangs after its bind failed")

    old = signal.signal(signal.SIGALRM, hung)
    try:
        for family, host in ((socket.AF_INET, "127.0.0.1"), (socket.AF_INET6, "::1")):
            try:
                sock = socket.socket(family, socket.SOCK_DGRAM)
                sock.bind((host, 0))
            except OSError:
                continue                       # no IPv6 here
            with sock:
                port = sock.getsockname()[1]
                listen = f"[{host}]:{port}" if family == socket.AF_INET6 else f"{host}:{port}"
                log = tmp_path / f"controller-{cases}.jsonl"
                signal.alarm(int(STARTUP))
                try:
                    res = runner.invoke(app, ["controller", str(scenario), "--listen", listen,
                                              "--key-file", str(key), "--log", str(log),
                                              "--idle-timeout", IDLE])
                finally:
                    signal.alarm(0)
            assert res.exit_code == 2, (res.output, res.exception)
            assert res.output.strip() == f"error: --listen: cannot listen on {listen}: " \
                                         "Address already in use", res.output
            assert not log.exists()
            cases += 1
    finally:
        signal.signal(signal.SIGALRM, old)
    assert cases


# ---- 9. signals, killed processes and a strategy that raises ----------------------------------
@pytest.mark.slow
def test_sigterm_closes_the_logs_and_summarize_explains_a_killed_run(
        procs, tmp_path: Path, key: Path) -> None:
    """SIGTERM is handled like SIGINT by both processes: the log ends with its end event,
    holding the drop counts (also those not yet logged: drops are logged at most once a
    second per reason), and the exit status is 143.  A plant log cut before its end event (as
    SIGKILL leaves it) is summarized with the reason: "the log ends without an end event: the
    process was killed at t = ..."."""
    scenario = scenario_file(tmp_path, "smd", duration=200.0)
    clog, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    warm = procs.warm("plant")
    ctrl, port = start_controller(procs, "controller", scenario, key, clog, quiet=False)
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=2.0, proc=warm,
                        extra=("--on-fault", "continue"))    # silent controller: go on
    start = wait_for("the plant's packets", lambda: len(of(events(plog), "packet")) >= 3
                     and of(events(plog), "start")[0], STARTUP, (plant, ctrl))
    plant_port = int(start["local"][1])
    junk = Sealer(b"x" * 32).seal(encode(StateReport(MARK, 1.0, np.zeros(2), "scheduled")))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        sock.bind(("127.0.0.1", 0))
        junk_port = sock.getsockname()[1]
        for target in (port, plant_port):
            for _ in range(5):                   # within a second: 4 of them still pending
                sock.sendto(junk, ("127.0.0.1", target))
            # then one of another reason, logged at once: once it is in the log, the five
            # before it (the same socket's queue, in order) have been counted
            sock.sendto(b"\x00\x01\x02", ("127.0.0.1", target))

        def counted(log: Path) -> bool:
            return any(d["reason"] == "malformed" for d in of(events(log), "drop"))

        wait_for("the drops", lambda: counted(clog) and counted(plog), 30.0, (plant, ctrl))
        ctrl.popen.send_signal(signal.SIGTERM)
        assert ctrl.popen.wait(timeout=30) == 143, ctrl.stderr()
    # a burst of datagrams under another key: reported once, with the address, as a likely
    # key mismatch; the last status line gives the drops by reason
    err = flat(ctrl.stderr())
    assert err.count("likely a key mismatch") == 1 and \
        f"warning: 3 unauthenticated datagrams from 127.0.0.1:{junk_port}: likely a key " \
        "mismatch" in err, err
    assert "dropped 6 (unauthenticated 5, malformed 1)" in err, err
    assert "terminated (SIGTERM)" in err, err
    C = events(clog)
    end = of(C, "end")[-1]
    assert end["stopped"] == "terminated (SIGTERM)"
    assert {k: v for k, v in end["dropped"].items() if v} == {"unauthenticated": 5,
                                                              "malformed": 1}
    assert sum(d["count"] for d in of(C, "drop")) == 6
    # the plant goes on in its fallback, without answers; then SIGTERM
    n_reports = len(of(events(plog), "report"))
    wait_for("a retry", lambda: len(of(events(plog), "report")) > n_reports + 1, 30.0, (plant,))
    plant.popen.send_signal(signal.SIGTERM)
    assert plant.popen.wait(timeout=30) == 143, plant.stderr()
    P = events(plog)
    pend = of(P, "end")[-1]
    assert not pend["completed"]
    assert {k: v for k, v in pend["dropped"].items() if v} == {"unauthenticated": 5,
                                                               "malformed": 1}
    assert [f["reason"] for f in pend["failures"]] == ["terminated (SIGTERM)"]
    assert sum(d["count"] for d in of(P, "drop")) == 6
    res = summarize(plog, clog)
    assert not res.completed and res.settings["network"]["plant_dropped"] == {
        "unauthenticated": 5, "malformed": 1}
    # the same log as SIGKILL would have left it: cut before the end event (and mid-line)
    lines = plog.read_text().splitlines(keepends=True)
    cut = tmp_path / "killed.jsonl"
    cut.write_text("".join(lines[:-1]) + lines[-1][:20])
    last_t = max(e["t"] for e in P[:-1] if "t" in e)
    cli = runner.invoke(app, ["summarize", str(cut), "--controller-log", str(clog)])
    assert cli.exit_code == 1, cli.output
    first = cli.output.splitlines()[0]
    assert first.startswith(f"the log ends without an end event: the process was killed at "
                            f"t = {last_t:.6g}"), cli.output
    assert "failure at t = " in cli.output and "Traceback" not in cli.output
    killed = summarize(cut)
    assert not killed.completed and killed.failures[-1]["reason"].startswith(
        "the log ends without an end event")
    # a log that has nothing but its start event is explained too
    only_start = tmp_path / "start-only.jsonl"
    only_start.write_text(lines[0])
    cli = runner.invoke(app, ["summarize", str(only_start)])
    assert cli.exit_code == 1 and "no packet received" in cli.output.splitlines()[0]
    assert "the log ends without an end event" in cli.output


class Runaway(Exception):
    """What a strategy's guard raises (not one of the failures the node handles itself)."""


def test_an_exception_of_the_strategy_ends_the_session(tmp_path: Path) -> None:
    """The controller's strategy raises an exception the node does not handle at its fourth
    decision: the controller records the failure (a session-end event, a notice), sends
    nothing more to that plant session and drops its further reports as "ended-session",
    and keeps serving; the plant runs on in its fallback, and the summary of both logs has
    the failure."""
    import asyncio

    from apmpc.net import ControllerProcess, EventLog, PlantProcess
    scenario = scenario_file(tmp_path, "smd", duration=4.0)
    sc_plant, sc_ctrl = load_scenario(scenario), load_scenario(scenario)
    decide, calls = sc_ctrl.strategy.decide, []

    def guarded(t: float, x: Any) -> Any:
        calls.append(t)
        if len(calls) == 4:
            raise Runaway("too many decisions per unit of scenario time")
        return decide(t, x)

    sc_ctrl.strategy.decide = guarded
    notices: list[str] = []
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"

    async def main() -> bool:
        clog_events = EventLog(clog)
        ctrl = ControllerProcess(sc_ctrl, ("127.0.0.1", 0), KEY, log=clog_events,
                                 notice=notices.append)
        await ctrl.bind()
        task = asyncio.create_task(ctrl.serve())
        plog_events = EventLog(plog)
        plant = PlantProcess(sc_plant, ctrl.address, KEY, time_scale=8.0, log=plog_events)
        await asyncio.wait_for(plant.run(), 60.0)
        plog_events.close()
        alive = not task.done()
        ctrl.stop()
        with pytest.raises(asyncio.CancelledError):
            await task
        clog_events.close()
        return alive

    assert asyncio.run(main()), "the controller stopped serving"
    C, P = events(clog), events(plog)
    ended = of(C, "session-end")
    assert len(ended) == 1 and "Runaway: too many decisions" in ended[0]["error"]
    assert len(notices) == 1 and "that plant session is ended" in notices[0]
    assert len(of(C, "packet")) == len(of(P, "packet")) == 3
    later = [r for r in of(P, "report") if r["seq"] > ended[0]["seq"]]
    assert later and not [p for p in of(P, "packet") if p["reply_to"] >= ended[0]["seq"]]
    assert of(C, "end")[-1]["dropped"]["ended-session"] == len(later)
    res = summarize(plog, clog)
    assert any("Runaway" in f["reason"] and "ended this plant session" in f["fallback"]
               for f in res.failures)
    assert res.settings["network"]["controller_dropped"] == {"ended-session": len(later)}
