"""One controller process, many plants (issue 15, part 4): plant sessions served at once, each
by its own strategy instance and books; a key per plant (envelope version 2); idle expiry and
the session limit; ``apmpc summarize`` over a controller log of many sessions.

* two plants with their own keys (plant ids 1 and 2) against one ``apmpc controller --key-dir``
  process, run at once from this process, while a third plant's node (id 3), compromised and
  knowing only its own key, tries to speak for them: both loops complete, each session's
  decisions are those of a fresh strategy fed that session's reports (nothing of the other
  plant leaks in), every forged datagram is dropped and counted, and the summary of each plant
  has its own books;
* idle sessions expire (and are served afresh when they come back), a restarted plant replaces
  its plant id's session, new sessions beyond ``max_sessions`` are dropped and counted;
* the envelope's version 2 (the plant id under the tag, replay state per plant), key
  directories and the commands' bad input.

As in tests/test_network.py nothing asserted depends on how fast the machine is: waits are
bounded and generous, and the checks take what happened from the logs.
"""

from __future__ import annotations

import asyncio
import json
import os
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
from test_network import (
    MARK,
    STARTUP,
    ControllerThread,
    assert_cli_exit_2,
    events,
    of,
    runner,
    scenario_file,
    wait_for,
)

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.ledger import Ledger
from apmpc.loop.protocol import ControlPacket, StateReport
from apmpc.loop.wire import decode, encode
from apmpc.net import (
    EventLog,
    KeyRing,
    Opener,
    PlantProcess,
    Rejected,
    Sealer,
    load_key,
    load_key_dir,
    new_key_file,
    open_endpoint,
    parse_plant_id,
    session_table,
    summarize,
)
from apmpc.net.secure import HEADER, HEADER_PLANT, KEY_ENV, TAG_SIZE
from apmpc.scenario.loading import load_scenario

X0 = {1: [1.0, 0.0, 0.0, 0.0], 2: [-0.5, 0.0, 0.0, 0.0]}     # plants A and B
LEDGER_KEYS = ("reports_received", "reports_stale", "packets_sent", "ocp_solves",
               "bytes_up", "bytes_down")


def key_dir(path: Path, ids: tuple[int, ...] = (1, 2, 3)) -> Path:
    path.mkdir(mode=0o700)
    for i in ids:
        new_key_file(path / f"{i}.key")
    return path


def with_x0(path: Path, x0: list[float], name: str) -> Path:
    """A copy of a scenario file of tests/test_network.py with another x0."""
    text = path.read_text().replace("x0 = [1.0, 0.0, 0.0, 0.0]", f"x0 = {x0}")
    out = path.with_name(name)
    out.write_text(text)
    return out


def session_of(clog_events: list[dict[str, Any]], plant: int | None, session: int,
               kind: str) -> list[dict[str, Any]]:
    return [e for e in of(clog_events, kind)
            if e.get("plant") == plant and e.get("session") == session]


async def until(what: str, predicate, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            pytest.fail(f"timed out after {timeout:g} s waiting for {what}")
        await asyncio.sleep(0.05)
    return value


# ---- the two plants against one controller process ----------------------------------------
@dataclass
class TwoPlants:
    tmp: Path
    keys: Path
    scenario: Path
    plog: dict[int, Path]
    clog: Path
    session: dict[int, int]
    forger: tuple[str, int]
    forged: dict[str, int]
    answered_forger: list[ControlPacket]


def _start_controller(tmp: Path, scenario: Path, keys: Path, clog: Path
                      ) -> tuple[subprocess.Popen[bytes], int, Path]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1",
           "OMP_NUM_THREADS": "1"}
    env.pop(KEY_ENV, None)
    err = tmp / "controller.stderr"
    with err.open("wb") as fh:
        proc = subprocess.Popen(
            [sys.executable, "-m", "apmpc", "controller", str(scenario), "--listen",
             "127.0.0.1:0", "--key-dir", str(keys), "--log", str(clog), "--idle-timeout",
             "90", "-q"], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=fh,
            cwd=tmp, env=env)
    import re
    deadline = time.monotonic() + STARTUP
    while True:
        text = err.read_text(errors="replace")
        m = re.search(r"listening on\s+(\S+):(\d+)\s*$", text, re.M)
        if m:
            return proc, int(m.group(2)), err
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            pytest.fail(f"the controller did not start:\n{text}")
        time.sleep(0.05)


@pytest.fixture(scope="module")
def two_plants(tmp_path_factory: pytest.TempPathFactory) -> TwoPlants:
    """Plants 1 and 2 (Example 3.2 under Algorithm 3.1, x0 = (1, 0, 0, 0) and (-0.5, 0, 0,
    0), 16 s and 10 s at time scale 2) against one ``apmpc controller --key-dir`` process.
    Plant 2 starts once the controller has built the spare strategy for a next session (plant
    1's session took the scenario's own), so that its first report is decided at once; while
    plant 2 runs, node 3 sends forged datagrams."""
    tmp = tmp_path_factory.mktemp("two-plants")
    keys = key_dir(tmp / "keys")
    base = scenario_file(tmp, "algorithm-3.1", duration=16.0)
    scen = {1: with_x0(base, X0[1], "plant-1.toml"),
            2: with_x0(scenario_file(tmp, "algorithm-3.1", duration=10.0), X0[2],
                       "plant-2.toml")}
    plog = {i: tmp / f"plant-{i}.jsonl" for i in (1, 2)}
    clog = tmp / "controller.jsonl"
    proc, port, err = _start_controller(tmp, base, keys, clog)
    addr = ("127.0.0.1", port)
    forged: dict[str, int] = {}
    answers: list[ControlPacket] = []
    forger: list[tuple[str, int]] = []

    async def drive() -> None:
        plants = {i: PlantProcess(load_scenario(scen[i]), addr, load_key(keys / f"{i}.key"),
                                  plant_id=i, time_scale=2.0, log=EventLog(plog[i]))
                  for i in (1, 2)}
        first = asyncio.create_task(plants[1].run())
        await until("the spare strategy", lambda: of(events(clog), "spare-ready"), STARTUP)
        second = asyncio.create_task(plants[2].run())
        await until("plant 2's first packet", lambda: of(events(plog[2]), "packet"), STARTUP)
        # node 3, compromised: it knows 3.key only
        k3 = load_key(keys / "3.key")
        ep = await open_endpoint(k3, ("127.0.0.1", 0), plant_id=3,
                                 on_message=lambda msg, *_: answers.append(msg))
        forger.append(ep.address)
        session2 = of(events(plog[2]), "start")[0]["session"]
        payload = encode(StateReport(MARK, 0.0, np.array(X0[2]), "initial"))
        for reason, data in [
                ("unauthenticated", Sealer(k3, plant_id=2).seal(payload)),    # as plant 2
                ("unauthenticated", Sealer(k3, plant_id=2, session=session2).seal(payload)),
                ("unauthenticated", Sealer(k3, plant_id=1).seal(payload)),    # as plant 1
                ("unknown-plant", Sealer(k3, plant_id=99).seal(payload)),     # no 99.key
                ("unknown-plant", Sealer(k3, plant_id=2**64 - 1).seal(payload)),
                ("unknown-plant", Sealer(k3).seal(payload))]:                 # no plant id
            forged[reason] = forged.get(reason, 0) + 1
            ep.send_sealed(data, addr)
        # as itself, with plant 2's session number and seq MARK: a session of plant 3, which
        # moves no replay window and no strategy of plant 2
        ep.send_sealed(Sealer(k3, plant_id=3, session=session2).seal(payload), addr)
        try:
            await asyncio.wait_for(asyncio.gather(first, second), 120.0)
            await until("the answer to node 3", lambda: answers, STARTUP)
        finally:
            ep.close()

    try:
        asyncio.run(drive())
        assert proc.poll() is None, err.read_text()
        proc.send_signal(signal.SIGINT)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert of(events(clog), "end"), err.read_text()
    return TwoPlants(tmp, keys, base, plog, clog,
                     {i: of(events(plog[i]), "start")[0]["session"] for i in (1, 2)},
                     forger[0], forged, answers)


def replayed_decisions(scenario: Path, decisions: list[dict[str, Any]]) -> list[Any]:
    """A fresh strategy of the scenario fed the decided reports (t, x) in order: its
    decisions."""
    node = ControllerNode(load_scenario(scenario).strategy, Ledger())
    out = []
    for k, d in enumerate(decisions):
        node.receive(StateReport(k, d["t"], np.asarray(d["x"], float), "scheduled"), d["t"])
        out.append(node.last_decision.as_dict())
    return out


def test_two_plants_with_their_own_keys_on_one_controller(two_plants: TwoPlants) -> None:
    """Both loops complete and approach the origin; each plant session got its own strategy
    instance: its decisions are exactly those of a fresh strategy fed its own reports, and its
    first decision is its own simulated run's first one (x0 differs between the plants).  Each
    plant received exactly the packets of its session.  Node 3, knowing only its own key, cannot
    speak for plants 1 and 2 (their ids under its key: unauthenticated), nor with an id that
    has no key file or without an id (unknown-plant); as itself with plant 2's session number
    it gets a session of its own, and plant 2's session is untouched."""
    tp = two_plants
    C = events(tp.clog)
    for i in (1, 2):
        P = events(tp.plog[i])
        end = of(P, "end")[-1]
        assert end["completed"] and not end["failures"], end
        assert of(P, "start")[0]["plant_id"] == i
        s = tp.session[i]
        decisions = session_of(C, i, s, "decision")
        assert decisions and all(d["failure"] is None for d in decisions)
        replay = replayed_decisions(tp.scenario, decisions)
        for d, r in zip(decisions, replay, strict=True):
            assert d["interval"] == pytest.approx(r["interval"], abs=1e-12), (i, d["t"])
            assert d["certificate"]["pattern"] == r["certificate"]["pattern"]
            assert d["certificate"]["cost"] == pytest.approx(r["certificate"]["cost"],
                                                             rel=1e-7), (i, d["t"])
        sim = load_scenario(tp.tmp / f"plant-{i}.toml").run()
        first, ref = decisions[0], sim.decisions[0]
        assert first["t"] == 0.0 and first["x"] == X0[i]
        assert first["interval"] == pytest.approx(ref["interval"], abs=1e-12)
        assert first["certificate"]["cost"] == pytest.approx(ref["certificate"]["cost"],
                                                             rel=1e-7)
        # the packets of its session, and only those
        assert sorted((p["seq"], p["reply_to"]) for p in of(P, "packet")) == sorted(
            (p["seq"], p["reply_to"]) for p in session_of(C, i, s, "packet"))
        norms = np.linalg.norm([e["x"] for e in of(P, "sample")], axis=1)
        assert norms.max() <= 1.5 and norms[-1] < 0.5 * np.linalg.norm(X0[i]), norms[-1]
    first_costs = [session_of(C, i, tp.session[i], "decision")[0]["certificate"]["cost"]
                   for i in (1, 2)]
    assert first_costs[0] != pytest.approx(first_costs[1])
    # the sessions: 1 and 2, and node 3's own (with plant 2's session number)
    starts = [(e["plant"], e["session"]) for e in of(C, "session-start")]
    assert sorted(starts, key=str) == sorted([(1, tp.session[1]), (2, tp.session[2]),
                                              (3, tp.session[2])], key=str)
    assert [e["strategy"] for e in of(C, "session-start")][:2] == ["ready", "ready"]
    # nothing forged reached plants 1 and 2: no report with seq MARK in their sessions
    for i in (1, 2):
        assert all(r["seq"] != MARK for r in session_of(C, i, tp.session[i], "report"))
    assert [r["seq"] for r in session_of(C, 3, tp.session[2], "report")] == [MARK]
    assert [p.reply_to for p in tp.answered_forger] == [MARK]
    # every forged datagram dropped and counted under its reason, once per datagram
    end = of(C, "end")[-1]
    assert {k: v for k, v in end["dropped"].items() if v} == tp.forged
    assert {r: sum(d["count"] for d in of(C, "drop") if d["reason"] == r)
            for r in tp.forged} == tp.forged
    assert [e["peer"] for e in of(C, "key-mismatch")] == [list(tp.forger)]
    assert [(e["peer"], e["plant"]) for e in of(C, "unknown-plant")] == [(list(tp.forger),
                                                                          None)]
    # no replay window of plant 2 moved: none of its reports dropped
    assert not of(events(tp.plog[2]), "drop")
    assert end["sessions"] == 3


def test_summarize_splits_a_multi_session_controller_log(two_plants: TwoPlants) -> None:
    """``summarize PLANT_LOG --controller-log CLOG`` of each plant gives that plant's own
    books: sent = received + lost in both directions (nothing lost on loopback), the
    controller's counts those of its session's ``session-close`` (its live ledger), its
    decisions only; the drops that name no session (the forged datagrams) count for both.
    ``summarize --controller-log CLOG --sessions`` lists the three sessions with the same
    counts."""
    tp = two_plants
    C = events(tp.clog)
    rows = {}
    for i in (1, 2):
        res = summarize(tp.plog[i], tp.clog)
        led = res.ledger
        assert res.completed and not res.failures
        assert led.reports_sent == led.reports_received + led.reports_lost
        assert led.packets_sent == led.packets_received + led.packets_lost
        assert led.reports_lost == 0 and led.packets_lost == 0, led
        close = session_of(C, i, tp.session[i], "session-close")
        assert [c["reason"] for c in close] == ["stopped"]
        for k in LEDGER_KEYS:
            assert close[0]["ledger"][k] == getattr(led, k), (i, k)
        assert len(res.decisions) == close[0]["decisions"] \
            == led.reports_received - led.reports_stale
        assert res.settings["network"]["controller_dropped"] == tp.forged
        assert res.settings["network"]["controller_restarts"] == 0
        rows[i] = led
    out = tp.tmp / "sessions.json"
    cli = runner.invoke(app, ["summarize", "--controller-log", str(tp.clog), "--sessions",
                              "--json", str(out)])
    assert cli.exit_code == 0, cli.output
    assert "3 plant sessions" in cli.output
    table = json.loads(out.read_text())
    assert table == json.loads(json.dumps(session_table(tp.clog)))
    assert table["dropped"] == tp.forged
    by_key = {(r["plant"], r["session"]): r for r in table["sessions"]}
    assert set(by_key) == {(1, tp.session[1]), (2, tp.session[2]), (3, tp.session[2])}
    for (plant, session), r in by_key.items():
        close = session_of(C, plant, session, "session-close")[-1]
        assert (r["reports"], r["stale"], r["packets"], r["ocp_solves"], r["bytes_up"],
                r["bytes_down"]) == tuple(close["ledger"][k] for k in LEDGER_KEYS)
        assert r["decisions"] == close["decisions"] and r["closed"] == "stopped"
        assert r["controllers"] == 1 and not r["restarted"]
        if plant in rows:
            assert r["reports"] == rows[plant].reports_received
            assert r["packets"] == rows[plant].packets_sent
    cli = runner.invoke(app, ["summarize", str(tp.plog[2]), "--controller-log", str(tp.clog)])
    assert cli.exit_code == 0 and "controller restarts 0" in cli.output, cli.output


# ---- a controller in a thread of this process ----------------------------------------------
class Client:
    """A plant session by hand: reports sealed on a socket of its own, answers opened."""

    def __init__(self, key: bytes, plant_id: int | None = None, session: int | None = None):
        self.sealer = Sealer(key, plant_id=plant_id, session=session)
        self.opener = Opener(key if plant_id is None else KeyRing(plants={plant_id: key}))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(STARTUP)
        self.seq = 0

    @property
    def session(self) -> int:
        return self.sealer.session

    def report(self, port: int, x: Any) -> int:
        seq, self.seq = self.seq, self.seq + 1
        msg = StateReport(seq, 0.2 * seq, np.asarray(x, float), "initial" if not seq
                          else "scheduled")
        self.sock.sendto(self.sealer.seal(encode(msg)), ("127.0.0.1", port))
        return seq

    def answer(self) -> ControlPacket:
        """The next packet (waits up to STARTUP seconds)."""
        data = self.sock.recv(65536)
        msg = decode(self.opener.open(data)[0])
        assert isinstance(msg, ControlPacket)
        return msg

    def nothing_received(self) -> bool:
        self.sock.setblocking(False)
        try:
            self.sock.recv(65536)
        except BlockingIOError:
            return True
        return False

    def close(self) -> None:
        self.sock.close()


def test_idle_sessions_expire_and_a_restarted_plant_replaces_its_session(tmp_path) -> None:
    """With session_timeout 0.3 s, a session that sends nothing expires with a
    ``session-close`` (reason "idle") holding its books, and is served afresh when it comes
    back.  Without expiry, a new session of a plant id (a restarted plant) replaces its old
    one at once (``restart``, ``session-close`` "replaced"); a late report of the old one is
    dropped as "stale-session", attributed to it."""
    scenario = scenario_file(tmp_path, "smd", duration=5.0)
    shared, k7 = load_key(new_key_file(tmp_path / "k")), load_key(new_key_file(tmp_path / "7"))
    x0 = [2.5, 2.0]
    log = tmp_path / "expiry.jsonl"
    ctrl = ControllerThread(scenario, shared, log, session_timeout=0.3)
    c = Client(shared)
    try:
        c.report(ctrl.port, x0)
        assert c.answer().reply_to == 0
        wait_for("the session to expire", lambda: [e for e in of(events(log), "session-close")
                                                   if e["reason"] == "idle"], 60.0)
        c.report(ctrl.port, [2.0, 1.0])                 # it comes back: a session again
        assert c.answer().reply_to == 1
    finally:
        c.close()
        ctrl.stop()
    E = events(log)
    assert [(e["plant"], e["session"]) for e in of(E, "session-start")] == [(None, c.session)] * 2
    closes = of(E, "session-close")
    assert [e["reason"] for e in closes] == ["idle", "stopped"]
    assert closes[0]["ledger"]["reports_received"] == closes[0]["ledger"]["packets_sent"] == 1
    assert closes[0]["idle"] >= 0.3 and closes[0]["decisions"] == 1

    log = tmp_path / "restart.jsonl"
    ctrl = ControllerThread(scenario, KeyRing(plants={7: k7}), log, session_timeout=None)
    old, new = Client(k7, plant_id=7), Client(k7, plant_id=7)
    try:
        old.report(ctrl.port, x0)
        assert old.answer().reply_to == 0
        new.report(ctrl.port, x0)                       # the plant restarted
        assert new.answer().reply_to == 0
        old.report(ctrl.port, [2.4, 1.9])               # a late report of the old process
        wait_for("the stale-session drop", lambda: [
            d for d in of(events(log), "drop") if d["reason"] == "stale-session"], 60.0)
        assert old.nothing_received()
    finally:
        old.close()
        new.close()
        ctrl.stop()
    E = events(log)
    assert [(e["session"], e["replaced"]) for e in of(E, "restart")] == [(new.session,
                                                                         old.session)]
    assert [(e["session"], e["reason"]) for e in of(E, "session-close")] == [
        (old.session, "replaced"), (new.session, "stopped")]
    assert [(d["plant"], d["session"]) for d in of(E, "drop")] == [(7, old.session)]
    assert of(E, "end")[-1]["dropped"]["stale-session"] == 1
    assert not session_of(E, 7, old.session, "packet")[1:]      # one answer, before


def test_the_session_limit_drops_new_sessions_and_counts_them(tmp_path) -> None:
    """max_sessions 2: two sessions are served; the reports of a third new session are
    dropped as "session-limit" and counted (the drop events, the end event, a notice once),
    and it gets nothing."""
    scenario = scenario_file(tmp_path, "smd", duration=5.0)
    shared = load_key(new_key_file(tmp_path / "k"))
    log = tmp_path / "limit.jsonl"
    ctrl = ControllerThread(scenario, shared, log, max_sessions=2, session_timeout=None)
    clients = [Client(shared) for _ in range(3)]
    try:
        for c in clients[:2]:
            c.report(ctrl.port, [2.5, 2.0])
            assert c.answer().reply_to == 0
        for _ in range(3):
            clients[2].report(ctrl.port, [2.5, 2.0])
        # all three datagrams taken in (the controller's live counter) before it is stopped:
        # on a loaded machine the first drop's log line can come before the other two arrive
        wait_for("the three session-limit drops", lambda: ctrl.proc.endpoint is not None
                 and ctrl.proc.endpoint.dropped["session-limit"] >= 3, 60.0)
    finally:
        ctrl.stop()
    E = events(log)
    assert clients[2].nothing_received()
    for c in clients:
        c.close()
    assert [e["session"] for e in of(E, "session-start")] == [c.session for c in clients[:2]]
    assert of(E, "end")[-1]["dropped"]["session-limit"] == 3
    assert sum(d["count"] for d in of(E, "drop") if d["reason"] == "session-limit") == 3
    assert all("session" not in d for d in of(E, "drop"))
    assert len(of(E, "session-limit")) == 1
    assert len(ctrl.notices) == 1 and "--max-sessions" in ctrl.notices[0]
    assert not [e for e in E if e.get("session") == clients[2].session]


def test_plant_command_with_its_plant_id(tmp_path) -> None:
    """``apmpc plant --plant-id 5 --key-file 5.key`` against a controller holding 5.key: the
    loop runs under envelope version 2 (both ways) and the books balance; the same plant
    claiming id 6, which has no key file there, hears nothing, says so and exits 1, and the
    controller counts its datagrams as unknown-plant and names the id once."""
    scenario = scenario_file(tmp_path, "smd", duration=4.0)
    keys = key_dir(tmp_path / "keys", (5,))
    log, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    ctrl = ControllerThread(scenario, KeyRing(plants=load_key_dir(keys)), log)
    try:
        res = runner.invoke(app, ["plant", str(scenario), "--controller",
                                  f"127.0.0.1:{ctrl.port}", "--key-file", str(keys / "5.key"),
                                  "--plant-id", "5", "--time-scale", "4", "--log", str(plog),
                                  "-q"])
        assert res.exit_code == 0, res.output
        wrong = tmp_path / "wrong.jsonl"
        res = runner.invoke(app, ["plant", str(scenario), "--controller",
                                  f"127.0.0.1:{ctrl.port}", "--key-file", str(keys / "5.key"),
                                  "--plant-id", "6", "--time-scale", "4", "--log", str(wrong),
                                  "-q"])
        assert res.exit_code == 1, res.output
        assert "6.key in its --key-dir" in " ".join(res.output.split()), res.output
        sent = len(of(events(wrong), "report"))       # every one taken in before the stop
        wait_for("the unknown-plant drops", lambda: ctrl.proc.endpoint is not None
                 and ctrl.proc.endpoint.dropped["unknown-plant"] >= sent, 60.0)
    finally:
        ctrl.stop()
    P, C = events(plog), events(log)
    session = of(P, "start")[0]["session"]
    assert of(P, "start")[0]["plant_id"] == 5
    res = summarize(plog, log)
    led = res.ledger
    assert res.completed and led.reports_lost == 0 and led.packets_lost == 0
    assert led.reports_received == len(session_of(C, 5, session, "report")) > 0
    assert of(C, "end")[-1]["dropped"]["unknown-plant"] == sent
    assert [e["plant"] for e in of(C, "unknown-plant")] == [6]
    assert any("name plant id 6, which has no key here" in n for n in ctrl.notices)


# ---- the envelope, version 2 -----------------------------------------------------------------
class Clock:
    def __init__(self, t: float = 1e9):
        self.t = t

    def __call__(self) -> float:
        return self.t


KA, KB, KC = (bytes([65 + i]) * 32 for i in range(3))


def reason_of(opener: Opener, data: bytes) -> str:
    with pytest.raises(Rejected) as info:
        opener.open(data)
    return info.value.reason


def test_envelope_version_2_binds_the_plant_id() -> None:
    """Version 2 carries the plant id under the tag: a datagram sealed with plant 1's key
    verifies only as plant 1; another plant's id under it, or the id changed in transit, is
    unauthenticated; an id without a key, or a version-1 datagram where there is no shared
    key, is unknown-plant; flags are reserved.  Version 1 keeps working with a shared key."""
    clock = Clock()
    ring = KeyRing(plants={1: KA, 2: KB})
    opener = Opener(ring, clock=clock)
    payload = encode(StateReport(3, 1.5, [1.0, 2.0], "initial"))
    data = Sealer(KA, plant_id=1, session=42, clock=clock).seal(payload)
    assert len(data) == HEADER_PLANT.size + len(payload) + TAG_SIZE == HEADER.size + 8 \
        + len(payload) + TAG_SIZE
    body, env = opener.open(data)
    assert body == payload and (env.plant_id, env.session, env.seq) == (1, 42, 0)
    as_two = bytearray(Sealer(KA, plant_id=1, clock=clock).seal(payload))
    as_two[4] = 2                                       # the plant id's low byte, 1 -> 2
    assert reason_of(opener, bytes(as_two)) == "unauthenticated"
    assert reason_of(opener, Sealer(KA, plant_id=2, clock=clock).seal(payload)) \
        == "unauthenticated"
    assert reason_of(opener, Sealer(KA, plant_id=3, clock=clock).seal(payload)) \
        == "unknown-plant"
    assert reason_of(opener, Sealer(KA, clock=clock).seal(payload)) == "unknown-plant"
    flagged = bytearray(Sealer(KA, plant_id=1, clock=clock).seal(payload))
    flagged[3] = 1
    assert reason_of(opener, bytes(flagged)) == "malformed"
    assert reason_of(opener, data[:HEADER_PLANT.size + TAG_SIZE - 1]) == "malformed"
    version3 = bytearray(data)
    version3[2] = 3
    assert reason_of(opener, bytes(version3)) == "malformed"
    assert opener.dropped == {"oversized": 0, "malformed": 3, "unauthenticated": 2,
                              "out-of-window": 0, "replayed": 0, "unknown-plant": 2}
    # both kinds at one receiver: version 1 under the shared key, version 2 per plant
    both = Opener(KeyRing(shared=KC, plants={1: KA}), clock=clock)
    assert both.open(Sealer(KC, clock=clock).seal(payload))[1].plant_id is None
    assert both.open(Sealer(KA, plant_id=1, clock=clock).seal(payload))[1].plant_id == 1
    assert reason_of(both, Sealer(KC, plant_id=1, clock=clock).seal(payload)) \
        == "unauthenticated"
    # a controller answers each plant under that plant's key (seal_with), in one session
    sealer = Sealer(None, clock=clock)
    for pid, key in ((1, KA), (2, KB)):
        assert opener.open(sealer.seal_with(key, pid, payload))[1].plant_id == pid
    with pytest.raises(ValueError):
        sealer.seal(payload)


def test_replay_state_is_kept_per_plant_and_survives_forgetting() -> None:
    """Plant 3 sealing with its own key under plant 1's session number, seq far ahead, moves
    no window of plant 1; a replay of plant 1 is still refused.  When the opener forgets a
    session (max_sessions), its datagrams are not taken for a new session: a datagram of a
    session not remembered must be newer than the forgotten ones of its plant."""
    clock = Clock()
    opener = Opener(KeyRing(plants={1: KA, 3: KC}), clock=clock, max_sessions=2)
    one = Sealer(KA, plant_id=1, session=77, clock=clock)
    sent = [one.seal(b"p%d" % i) for i in range(5)]
    for d in sent[:3]:
        opener.open(d)
    spoof = Sealer(KC, plant_id=3, session=77, clock=clock)
    spoof.seq = 10**9
    env = opener.open(spoof.seal(b"x"))[1]
    assert (env.plant_id, env.session, env.seq) == (3, 77, 10**9)
    assert opener.open(sent[3])[1].seq == 3             # plant 1's window did not move
    assert reason_of(opener, sent[1]) == "replayed"
    # forgetting: two more sessions of plant 1 push session 77 out
    clock.t += 1.0
    for session in (78, 79):
        opener.open(Sealer(KA, plant_id=1, session=session, clock=clock).seal(b"y"))
    assert (1, 77) not in opener._sessions
    assert reason_of(opener, sent[0]) == "replayed"     # not a new session
    clock.t += 1.0
    assert opener.open(Sealer(KA, plant_id=1, session=80, clock=clock).seal(b"z"))


def test_plant_endpoint_accepts_only_its_own_plant_id() -> None:
    """A plant with --plant-id seals as that plant and accepts only answers sealed for it
    with its key."""
    from apmpc.net import Endpoint
    got: list[Any] = []
    ep = Endpoint(KA, lambda msg, *_: got.append(msg), plant_id=1)
    packet = encode(StateReport(0, 0.0, [0.0], "initial"))
    ep.datagram_received(Sealer(KA, plant_id=1).seal(packet), ("127.0.0.1", 9))
    ep.datagram_received(Sealer(KA).seal(packet), ("127.0.0.1", 9))             # version 1
    ep.datagram_received(Sealer(KA, plant_id=2).seal(packet), ("127.0.0.1", 9))  # for 2
    assert len(got) == 1 and ep.dropped["unknown-plant"] == 2
    datagram, _ = ep.seal(StateReport(1, 0.1, np.zeros(1), "scheduled"))
    assert datagram[2] == 2 and Opener(KeyRing(plants={1: KA})).open(datagram)[1].plant_id == 1


def test_key_directory_and_plant_ids(tmp_path: Path) -> None:
    keys = key_dir(tmp_path / "keys", (0, 7, 2**64 - 1))
    (keys / "README").write_text("ignored")
    got = load_key_dir(keys)
    assert sorted(got) == [0, 7, 2**64 - 1] and got[7] == load_key(keys / "7.key")
    assert parse_plant_id("0") == 0 and parse_plant_id(str(2**64 - 1)) == 2**64 - 1
    for bad in ("", "-1", "007", "1e3", " 1", "x", str(2**64), "1.0"):
        with pytest.raises(InputError, match="expected a plant id"):
            parse_plant_id(bad)


# ---- bad input -------------------------------------------------------------------------------
@pytest.mark.parametrize(("what", "args", "setup", "fragments"), [
    ("missing --key-dir", ["controller", "{scenario}", "--key-dir", "{tmp}/none"], None,
     ["--key-dir", "cannot read the key directory"]),
    ("--key-dir is a file", ["controller", "{scenario}", "--key-dir", "{tmp}/file"], None,
     ["--key-dir", "is not a directory"]),
    ("empty --key-dir", ["controller", "{scenario}", "--key-dir", "{tmp}/keys"], "empty",
     ["--key-dir", "holds no key file"]),
    ("key file readable by others", ["controller", "{scenario}", "--key-dir", "{tmp}/keys"],
     "open", ["--key-dir", "permissions 0644 are too open", "chmod 600", "1.key"]),
    ("key directory writable by others", ["controller", "{scenario}", "--key-dir",
                                          "{tmp}/keys"], "writable",
     ["--key-dir", "permissions 0777 are too open", "chmod 700"]),
    ("key file not named by a plant id", ["controller", "{scenario}", "--key-dir",
                                          "{tmp}/keys"], "badname",
     ["--key-dir", "'pump.key' is not named PLANT_ID.key"]),
    ("two plants with one key", ["controller", "{scenario}", "--key-dir", "{tmp}/keys"],
     "twice", ["--key-dir", "plants 1 and 2 have the same key"]),
    ("short key in --key-dir", ["controller", "{scenario}", "--key-dir", "{tmp}/keys"],
     "short", ["--key-dir", "at least 16"]),
    ("zero --session-timeout", ["controller", "{scenario}", "--key-file", "{key}",
                                "--session-timeout", "0"], None, ["--session-timeout"]),
    ("zero --max-sessions", ["controller", "{scenario}", "--key-file", "{key}",
                             "--max-sessions", "0"], None, ["--max-sessions", "at least 1"]),
    ("bad --plant-id", ["plant", "{scenario}", "--controller", "127.0.0.1:1", "--key-file",
                        "{key}", "--plant-id", "pump"], None,
     ["--plant-id", "expected a plant id", "'pump'"]),
    ("negative --plant-id", ["plant", "{scenario}", "--controller", "127.0.0.1:1",
                             "--key-file", "{key}", "--plant-id", "-3"], None,
     ["--plant-id", "'-3'"]),
    ("--plant-id too large", ["plant", "{scenario}", "--controller", "127.0.0.1:1",
                              "--key-file", "{key}", "--plant-id", str(2**64)], None,
     ["--plant-id", str(2**64)]),
    ("summarize without a log", ["summarize"], None, ["expected the plant's log"]),
    ("--sessions without --controller-log", ["summarize", "--sessions"], None,
     ["--sessions", "--controller-log"]),
    ("--sessions and a plant log", ["summarize", "{tmp}/file", "--sessions",
                                    "--controller-log", "{tmp}/file"], None,
     ["--sessions", "either"]),
    ("--sessions of a plant's log", ["summarize", "--sessions", "--controller-log",
                                     "{tmp}/plant.jsonl"], None, ["this is a plant log"]),
])
def test_cli_bad_input_exit_2(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, what: str,
                              args: list[str], setup: str | None,
                              fragments: list[str]) -> None:
    """Each bad input: exit 2 and one line naming what was wrong, nothing started."""
    monkeypatch.delenv(KEY_ENV, raising=False)
    key = new_key_file(tmp_path / "key")
    (tmp_path / "file").write_text("x\n")
    (tmp_path / "plant.jsonl").write_text('{"event": "start", "wall": 0, "n": 2}\n')
    keys = tmp_path / "keys"
    keys.mkdir(mode=0o700)
    if setup == "open":
        new_key_file(keys / "1.key").chmod(0o644)
    elif setup == "writable":
        new_key_file(keys / "1.key")
        keys.chmod(0o777)
    elif setup == "badname":
        new_key_file(keys / "1.key")
        new_key_file(keys / "pump.key")
    elif setup == "twice":
        new_key_file(keys / "1.key")
        (keys / "2.key").write_bytes((keys / "1.key").read_bytes())
        (keys / "2.key").chmod(0o600)
    elif setup == "short":
        (keys / "4.key").write_text("tooshort\n")
        (keys / "4.key").chmod(0o600)
    assert_cli_exit_2(tmp_path, key, args, fragments, what)
