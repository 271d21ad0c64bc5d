"""``apmpc controller --workers N`` (issue 29, part 3): N worker processes behind one UDP port
with SO_REUSEPORT, the problem data built before the fork, one log per worker, batched.

* the kernel at hand keeps every datagram of one source address and port on one socket of a
  SO_REUSEPORT group, and spreads the sources over the sockets (what the workers rest on);
* three plants with their own keys against ``--workers 2``: each plant session is served by
  one worker alone, its decisions are those of a fresh strategy fed its own reports, its
  transmissions those of its simulated run; SIGINT ends every worker (end events) and the
  controller with exit 130; ``apmpc summarize`` of worker 0's log reads every worker's;
* ``--max-sessions`` counts the sessions of all the workers together;
* a worker that dies is reported in one line and the controller exits 1;
* without SO_REUSEPORT ``--workers 2`` is refused (exit 2); the log's batching.

As in tests/test_network.py nothing asserted depends on how fast the machine is: waits are
bounded and generous, and the checks take what happened from the logs.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import select
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_network import STARTUP, events, lateness, of, runner, scenario_file
from test_network_sessions import key_dir, replayed_decisions, session_of, until, with_x0

from apmpc.cli import app
from apmpc.loop.protocol import StateReport
from apmpc.loop.wire import encode
from apmpc.net import EventLog, PlantProcess, Sealer, load_key, session_table, summarize
from apmpc.net.controller import worker_log
from apmpc.net.log import LOG_BATCH, controller_logs
from apmpc.net.secure import KEY_ENV
from apmpc.net.transport import reuseport_problem, reuseport_sockets
from apmpc.scenario.loading import load_scenario

pytestmark = pytest.mark.skipif(reuseport_problem() is not None,
                                reason=f"no SO_REUSEPORT: {reuseport_problem()}")

X0 = {1: [1.0, 0.0, 0.0, 0.0], 2: [-0.5, 0.0, 0.0, 0.0], 3: [0.6, 0.0, 0.0, 0.0]}
SCALE = 1.5             # wall s per scenario s: a packet has tau_d = 0.2 -> 133 ms to arrive


def start_workers(tmp: Path, scenario: Path, keys: Path, clog: Path, *extra: str
                  ) -> tuple[subprocess.Popen[bytes], int, Path]:
    """``apmpc controller --workers 2 --key-dir KEYS``; waits until it listens."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1"}
    env.pop(KEY_ENV, None)
    err = clog.with_suffix(".stderr")
    with err.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "apmpc", "controller", str(scenario), "--listen",
             "127.0.0.1:0", "--key-dir", str(keys), "--log", str(clog), "--idle-timeout",
             "90", "--workers", "2", "-q", *extra], stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=fh, cwd=tmp, env=env)
    deadline = time.monotonic() + STARTUP
    while True:
        text = err.read_text(errors="replace")
        m = re.search(r"listening on\s+(\S+):(\d+)\s*$", text, re.M)
        if m and len(workers_of(proc.pid)) == 2:
            return proc, int(m.group(2)), err
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the controller did not start:\n{text}")
        time.sleep(0.05)


def workers_of(pid: int) -> list[int]:
    """The child processes of ``pid`` (its workers)."""
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(c) for c in text.split()]


def stop(proc: subprocess.Popen[bytes], sig: int = signal.SIGINT) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
    try:
        return proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def log_set(clog: Path) -> list[list[dict[str, Any]]]:
    """The events of every worker's log."""
    return [events(worker_log(clog, i)) for i in range(2)]


# ---- the kernel ------------------------------------------------------------------------------
def test_reuseport_keeps_each_source_on_one_socket() -> None:
    """Linux's SO_REUSEPORT, on this kernel: the datagrams of one source address and port all
    reach the same socket of the group (so a plant stays on one worker), and 16 sources are
    spread over both sockets (all on one: probability 2^-15 with a uniform hash); the port
    of a group cannot be taken by a second group (EADDRINUSE, as one socket's)."""
    group = reuseport_sockets(("127.0.0.1", 0), 2)
    addr = group[0].getsockname()
    clients = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(16)]
    try:
        assert group[1].getsockname() == addr
        for k in range(10):
            for i, c in enumerate(clients):
                c.sendto(bytes([i, k]), addr)
        seen: dict[int, set[int]] = {}
        received = 0
        deadline = time.monotonic() + STARTUP
        while received < 16 * 10 and time.monotonic() < deadline:
            ready, _, _ = select.select(group, [], [], 1.0)
            for s in ready:
                data = s.recv(16)
                seen.setdefault(data[0], set()).add(group.index(s))
                received += 1
        assert received == 16 * 10
        assert len(seen) == 16, seen
        assert all(len(js) == 1 for js in seen.values()), seen
        assert {next(iter(js)) for js in seen.values()} == {0, 1}, seen
        with pytest.raises(OSError) as exc:
            reuseport_sockets(("127.0.0.1", addr[1]), 2)
        assert exc.value.errno == 98              # EADDRINUSE
    finally:
        for s in [*group, *clients]:
            s.close()


# ---- three plants against two workers ------------------------------------------------------
@dataclass
class Run:
    tmp: Path
    scenario: Path
    plog: dict[int, Path]
    clog: Path
    session: dict[int, int]
    rc: int
    stderr: str


@pytest.fixture(scope="module")
def three_plants(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """Plants 1, 2, 3 (Example 3.2 under Algorithm 3.1, 10 s at time scale 1.5, their own x0
    and keys) against ``apmpc controller --workers 2``, started one after another once the
    previous one is answered and its worker has built its next spare strategy (so that every
    first report is decided at once); then SIGINT."""
    tmp = tmp_path_factory.mktemp("workers")
    keys = key_dir(tmp / "keys")
    base = scenario_file(tmp, "algorithm-3.1", duration=10.0)
    scen = {i: with_x0(base, X0[i], f"plant-{i}.toml") for i in X0}
    plog = {i: tmp / f"plant-{i}.jsonl" for i in X0}
    clog = tmp / "controller.jsonl"
    proc, port, err = start_workers(tmp, base, keys, clog)

    def spares() -> int:
        return sum(len(of(evs, "spare-ready")) for evs in log_set(clog))

    async def drive() -> None:
        plants = {i: PlantProcess(load_scenario(scen[i]), ("127.0.0.1", port),
                                  load_key(keys / f"{i}.key"), plant_id=i, time_scale=SCALE,
                                  log=EventLog(plog[i])) for i in X0}
        tasks = []
        for n, i in enumerate(X0):
            tasks.append(asyncio.create_task(plants[i].run()))
            await until(f"plant {i}'s first packet", lambda i=i: of(events(plog[i]), "packet"),
                        STARTUP)
            await until("the next spare strategy", lambda n=n: spares() >= n + 1, STARTUP)
        await asyncio.wait_for(asyncio.gather(*tasks), 120.0)

    try:
        asyncio.run(drive())
        assert proc.poll() is None, err.read_text()
        rc = stop(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    return Run(tmp, base, plog, clog, {i: of(events(plog[i]), "start")[0]["session"]
                                        for i in X0}, rc, err.read_text())


def test_each_plant_session_stays_on_one_worker_and_decides_as_a_fresh_strategy(
        three_plants: Run) -> None:
    """Every plant session's events are in one worker's log alone; its decisions are exactly
    those of a fresh strategy fed its reports, the first one its simulated run's; the packets
    the plant received are those its worker sent; each worker wrote a start event naming its
    index (worker 0's naming the other's file) and an end event of the SIGINT."""
    run = three_plants
    logs = log_set(run.clog)
    starts = [of(evs, "start")[0] for evs in logs]
    assert [(s["worker"], s["workers"]) for s in starts] == [(0, 2), (1, 2)]
    assert starts[0]["worker_logs"] == ["controller.w1.jsonl"]
    for i, s in run.session.items():
        where = [w for w, evs in enumerate(logs) if session_of(evs, i, s, "report")]
        assert len(where) == 1, (i, where)
        C = logs[where[0]]
        decisions = session_of(C, i, s, "decision")
        assert decisions and all(d["failure"] is None for d in decisions)
        for d, r in zip(decisions, replayed_decisions(run.scenario, decisions), strict=True):
            assert d["interval"] == pytest.approx(r["interval"], abs=1e-12), (i, d["t"])
            assert d["certificate"]["cost"] == pytest.approx(r["certificate"]["cost"],
                                                             rel=1e-7), (i, d["t"])
        sim = load_scenario(run.tmp / f"plant-{i}.toml").run()
        assert decisions[0]["x"] == X0[i]
        assert decisions[0]["interval"] == pytest.approx(sim.decisions[0]["interval"],
                                                         abs=1e-12)
        P = events(run.plog[i])
        assert sorted((p["seq"], p["reply_to"]) for p in of(P, "packet")) == sorted(
            (p["seq"], p["reply_to"]) for p in session_of(C, i, s, "packet"))
        assert {p["controller_session"] for p in of(P, "packet")} == {starts[where[0]]
                                                                      ["session"]}
    assert sum(len(of(evs, "session-start")) for evs in logs) == 3
    assert [of(evs, "end")[-1].get("stopped") for evs in logs] == ["interrupted (SIGINT)"] * 2


def test_sigint_ends_every_worker_and_the_controller_with_130(three_plants: Run) -> None:
    """SIGINT to the controller: both workers close their sessions ("stopped") and write
    their end events; the controller exits with 130 and says why on one line."""
    run = three_plants
    assert run.rc == 130, run.stderr
    assert run.stderr.strip().splitlines()[-1] == "interrupted (SIGINT)"
    for evs in log_set(run.clog):
        closes = of(evs, "session-close")
        assert all(c["reason"] == "stopped" for c in closes)
        assert of(evs, "end")[-1]["sessions"] == len(closes)


def test_summarize_reads_every_workers_log(three_plants: Run) -> None:
    """``summarize PLANT_LOG --controller-log controller.jsonl`` (worker 0's file) reads both
    workers' logs: each plant's books balance with nothing lost; its transmissions equal its
    simulated run's (unless the machine stalled the loop past tau_d); ``--sessions`` lists
    the three sessions."""
    run = three_plants
    assert controller_logs(run.clog) == [str(run.clog), str(worker_log(run.clog, 1))]
    stalled = []
    for i in X0:
        res = summarize(run.plog[i], run.clog)
        led = res.ledger
        assert res.completed and not res.failures
        assert led.reports_lost == 0 and led.packets_lost == 0, led
        assert len(res.decisions) == led.reports_received - led.reports_stale > 0
        assert res.settings["network"]["controller_restarts"] == 0
        if (late := lateness(run.plog[i])) or led.report_retries:
            stalled.append(f"{i} ({len(late)} packets late by up to "
                          f"{max((d for _, d in late), default=0.0):.3g} scenario s, "
                          f"{led.report_retries} retries)")
            continue
        sim = load_scenario(run.tmp / f"plant-{i}.toml").run()
        np.testing.assert_allclose(res.report_times, sim.report_times, rtol=0, atol=1e-9)
        assert led.packets_sent == sim.ledger.packets_sent
    table = session_table(run.clog)
    assert {(r["plant"], r["session"]) for r in table["sessions"]} == set(run.session.items())
    cli = runner.invoke(app, ["summarize", "--controller-log", str(run.clog), "--sessions"])
    assert cli.exit_code == 0 and "3 plant sessions" in cli.output, cli.output
    if stalled:
        pytest.skip(f"the machine stalled the loops of plants {', '.join(stalled)} past "
                    "tau_d = 0.2: their transmissions are not compared with the simulation")


def test_summarize_a_worker_log_cut_by_a_crash(three_plants: Run, tmp_path: Path) -> None:
    """A worker killed outright loses the lines its log kept (at most LOG_BATCH, of its last
    2 x LOG_INTERVAL s): with plant 1's worker log cut before its last packet (no end
    event), the summary says so and counts the packets the plant received beyond the log as
    not lost (instead of refusing the logs as not of one run)."""
    run = three_plants
    i, s = 1, run.session[1]
    w = next(w for w, evs in enumerate(log_set(run.clog)) if session_of(evs, i, s, "report"))
    for k in range(2):
        lines = worker_log(run.clog, k).read_text().splitlines(keepends=True)
        if k == w:
            evs = [json.loads(ln) for ln in lines]
            last = max(n for n, e in enumerate(evs) if e["event"] == "packet"
                       and e.get("plant") == i and e.get("session") == s)
            lines = lines[:last]
        worker_log(tmp_path / "controller.jsonl", k).write_text("".join(lines))
    res = summarize(run.plog[i], tmp_path / "controller.jsonl")
    notes = res.settings["network"]["notes"]
    assert any(f"at most {LOG_BATCH}" in n and "ends without an end event" in n
               for n in notes), notes
    assert res.ledger.packets_lost == 0
    assert res.ledger.packets_sent == res.ledger.packets_received - 1


# ---- the session limit over all workers, a worker that dies, no SO_REUSEPORT --------------
def test_max_sessions_counts_the_sessions_of_all_workers(tmp_path: Path) -> None:
    """``--workers 2 --max-sessions 2``, eight plant ids reporting from eight sockets (spread
    over both workers): plants 1 and 2 are served; the reports of the six others, retried,
    are all dropped as session-limit, whichever worker they reach (a limit per worker would
    admit up to four)."""
    keys = key_dir(tmp_path / "keys", tuple(range(1, 9)))
    scenario = scenario_file(tmp_path, "algorithm-3.1")
    clog = tmp_path / "controller.jsonl"
    proc, port, err = start_workers(tmp_path, scenario, keys, clog, "--max-sessions", "2")
    addr = ("127.0.0.1", port)
    socks = {i: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for i in range(1, 9)}
    sealers = {i: Sealer(load_key(keys / f"{i}.key"), plant_id=i) for i in socks}
    payload = encode(StateReport(0, 0.0, np.array(X0[1]), "initial"))

    def refused() -> int:
        return sum(d["count"] for evs in log_set(clog) for d in of(evs, "drop")
                   if d["reason"] == "session-limit")

    try:
        for s in socks.values():
            s.settimeout(STARTUP)
        for i in (1, 2):                      # served, one after the other
            socks[i].sendto(sealers[i].seal(payload), addr)
            socks[i].recv(65536)
        deadline = time.monotonic() + STARTUP
        while refused() < 6 * 4:              # each of the six refused four times or more
            assert time.monotonic() < deadline, "timed out waiting for the refusals"
            for i in range(3, 9):
                socks[i].sendto(sealers[i].seal(payload), addr)
            time.sleep(0.1)
        rc = stop(proc)
    finally:
        for s in socks.values():
            s.close()
        if proc.poll() is None:
            proc.kill()
    assert rc == 130, err.read_text()
    logs = log_set(clog)
    assert sorted(e["plant"] for evs in logs for e in of(evs, "session-start")) == [1, 2]
    limit = sum(of(evs, "end")[-1]["dropped"]["session-limit"] for evs in logs)
    assert limit == refused() >= 24


def test_a_worker_that_dies_stops_the_controller_with_exit_1(tmp_path: Path) -> None:
    """SIGKILL to worker 1: the controller says so in one line naming it, stops worker 0
    (its end event: SIGTERM) and exits with 1."""
    keys = key_dir(tmp_path / "keys", (1,))
    clog = tmp_path / "controller.jsonl"
    proc, _port, err = start_workers(tmp_path, scenario_file(tmp_path, "algorithm-3.1"),
                                     keys, clog)
    try:
        pids = workers_of(proc.pid)
        os.kill(pids[1], signal.SIGKILL)
        rc = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    lines = [ln for ln in err.read_text().splitlines() if "died" in ln]
    assert rc == 1, err.read_text()
    assert lines == [f"error: worker 1 (pid {pids[1]}) of the controller died (killed by "
                     "SIGKILL): the other workers are stopped"], err.read_text()
    assert of(events(clog), "end")[-1]["stopped"] == "terminated (SIGTERM)"


def test_workers_without_so_reuseport_are_refused(tmp_path: Path,
                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    """Where SO_REUSEPORT is missing, ``--workers 2`` is refused in one line naming the
    option and the reason (exit 2)."""
    import apmpc.net.transport as transport
    key = tmp_path / "k.key"
    from apmpc.net import new_key_file
    new_key_file(key)
    monkeypatch.setattr(transport, "reuseport_problem",
                        lambda: "socket.SO_REUSEPORT is not available in this Python")
    res = runner.invoke(app, ["controller", str(scenario_file(tmp_path, "algorithm-3.1")),
                              "--key-file", str(key), "--workers", "2", "--no-log"])
    assert res.exit_code == 2, res.output
    assert "--workers" in res.output and "SO_REUSEPORT is not available" in res.output


def test_the_controller_log_is_written_in_batches(tmp_path: Path) -> None:
    """An EventLog with batch 3 keeps its lines until the third (a process killed before
    loses those kept), then writes them together; flush_due writes what is kept once the
    interval has passed since the previous write; close writes the rest."""
    path = tmp_path / "log.jsonl"
    log = EventLog(path, batch=3, interval=3600.0)
    log.write("start")
    log.write("a")
    assert path.read_text() == ""
    log.write("b")
    assert [e["event"] for e in events(path)] == ["start", "a", "b"]
    log.write("c")
    log.flush_due()                            # the interval has not passed
    assert len(events(path)) == 3
    log.interval = 0.0
    log.flush_due()
    assert len(events(path)) == 4
    log.write("d")
    log.close()
    assert [e["event"] for e in events(path)] == ["start", "a", "b", "c", "d"]
