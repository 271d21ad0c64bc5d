"""The loop over a real network (issue 7): plant and controller as two processes exchanging
authenticated UDP datagrams.

* loopback runs of Example 3.2 under periodic MPC and under Algorithm 3.1 whose transmissions
  equal those of the simulated run, with the ledger and both logs agreeing;
* bad traffic (random bytes, truncated, wrong key, replayed, from the future, oversized, ...)
  sent to both processes during a run: dropped, counted by reason, never applied;
* the controller killed mid-run: the plant falls back to u = K x and retries with back-off, its
  state stays bounded, and the loop resumes when a new controller process starts;
* real impairments (netem delay and loss on a veth pair between two network namespaces of the
  test's own; root, ``ip`` and ``tc`` with netem needed, skipped otherwise);
* the envelope of :mod:`apmpc.net.secure`, the key file and the commands' bad input;
* a user's :class:`apmpc.net.PlantAdapter` (``apmpc plant --adapter file.py:factory``).

Every process is started by the test, talks only to 127.0.0.1 or the test's own namespaces,
and is killed in a finally (the ``procs`` fixture).  Runs are short through the plant's time
scale; the timing-sensitive exact comparisons with the simulator need the run to be free of
retries (a retry fires when the machine stalls the plant for longer than the retry timeout):
such a run is repeated once (with a warning saying why), and the test fails saying so if the
repetition stalls too.  The processes run with one BLAS thread (see ``Processes.start``).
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
from apmpc.protocol import StateReport, hold_packet
from apmpc.scenario import load_scenario
from apmpc.wire import encode

# The thesis's examples as in examples/ (written out here, so that the exact comparisons do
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


class Processes:
    """Starts ``python -m apmpc ...`` (optionally inside a network namespace) and kills
    whatever is left at teardown."""

    def __init__(self, tmp_path: Path):
        self.tmp = tmp_path
        self.started: list[Proc] = []

    def start(self, name: str, args: list[str], netns: str | None = None) -> Proc:
        prefix = ["ip", "netns", "exec", netns] if netns else []
        err = self.tmp / f"{name}.stderr"
        # One BLAS thread: OpenBLAS's idle worker threads otherwise spin, a whole core per
        # process (the plant measured 1.96 s of CPU per 2 s of wall time), which on a 2-core
        # machine delays datagrams by up to ~20 ms and fires retries at high time scales.
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "OPENBLAS_NUM_THREADS": "1",
               "OMP_NUM_THREADS": "1"}
        env.pop(KEY_ENV, None)
        with err.open("wb") as fh_err, (self.tmp / f"{name}.stdout").open("wb") as fh_out:
            popen = subprocess.Popen([*prefix, sys.executable, "-m", "apmpc", *args],
                                     stdin=subprocess.DEVNULL, stdout=fh_out, stderr=fh_err,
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
                     listen: str = "127.0.0.1:0", netns: str | None = None) -> tuple[Proc, int]:
    proc = procs.start(name, ["controller", str(scenario), "--listen", listen, "--key-file",
                              str(key), "--log", str(log), "--idle-timeout", IDLE, "-q"], netns)
    # (rich wraps the line at 80 columns when stderr is not a terminal: match across it)
    m = wait_for(f"{name} to listen",
                 lambda: re.search(r"^controller of \S+ \(\S+\) listening on\s+(\S+):(\d+)\s*$",
                                   proc.stderr(), re.M),
                 STARTUP, (proc,))
    return proc, int(m.group(2))


def start_plant(procs: Processes, name: str, scenario: Path, key: Path, log: Path, port: int,
                *, time_scale: float, host: str = "127.0.0.1", netns: str | None = None,
                extra: tuple[str, ...] = ()) -> Proc:
    return procs.start(name, ["plant", str(scenario), "--controller", f"{host}:{port}",
                              "--key-file", str(key), "--time-scale", repr(time_scale),
                              "--log", str(log), "-q", *extra], netns)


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


def run_loop(procs: Processes, tmp_path: Path, tag: str, scenario: Path, key: Path,
             time_scale: float, timeout: float) -> tuple[Path, Path]:
    """One loopback run: controller, plant until its end, controller stopped; the logs."""
    plog, clog = tmp_path / f"plant-{tag}.jsonl", tmp_path / f"controller-{tag}.jsonl"
    ctrl, port = start_controller(procs, f"controller-{tag}", scenario, key, clog)
    plant = start_plant(procs, f"plant-{tag}", scenario, key, plog, port, time_scale=time_scale)
    finish_plant(plant, timeout)
    stop_controller(ctrl, clog)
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


def stalls(plog: Path) -> str:
    """What made a run deviate from the ideal loopback timing ('' if nothing did)."""
    P = events(plog)
    retries = [round(r["t"], 3) for r in of(P, "report") if r["reason"] == "retry"]
    late = [round(p["t"] - p["start"], 3) for p in of(P, "packet")
            if p["t"] > p["start"] + 1e-9 and p["start"] > 0 and not p.get("late")]
    end = of(P, "end")[-1]
    if not retries:
        return ""
    return (f"{len(retries)} retries (at t = {retries[:8]}), packets applied late by "
            f"{late[:8]} scenario s, plant's largest lag behind its clock "
            f"{end['max_lag'] * 1e3:.1f} ms wall")


# ---- 1. loopback: the transmissions of the simulated run ---------------------------------------
def run_until_clean(procs, tmp_path, scenario, key, time_scale, timeout, clean) -> tuple:
    """Run; if the machine stalled the plant (a retry fired, or ``clean`` says so), say so and
    run once more; fail if the second run stalls too."""
    notes = []
    for attempt in (1, 2):
        plog, clog = run_loop(procs, tmp_path, f"{scenario.stem}-{attempt}", scenario, key,
                              time_scale, timeout)
        res = check_books(plog, clog)
        why = stalls(plog) or clean(plog)
        if not why:
            return plog, clog, res
        notes.append(f"run {attempt}: {why}")
        if attempt == 1:
            warnings.warn(f"{scenario.name}: the machine stalled the plant, repeating the "
                          f"run: {why}", stacklevel=2)
    pytest.fail(f"{scenario.name}: the machine stalled the plant in both runs, the "
                "transmissions cannot be compared with the simulated run: " + "; ".join(notes))


@pytest.mark.slow
def test_periodic_over_loopback_equals_simulation(procs, tmp_path, key) -> None:
    """Example 3.2 under periodic MPC (delta = 0.1, 30 s at time scale 3, ~10 s of wall time):
    the networked run sends the simulated run's 301 reports at the simulated times, every one
    answered, and converges as the simulation does."""
    scenario = scenario_file(tmp_path, "periodic")
    sim = load_scenario(scenario).run()
    *_, res = run_until_clean(procs, tmp_path, scenario, key, 3.0, 120.0, lambda _: "")
    assert len(res.report_times) == len(sim.report_times) == 301
    np.testing.assert_allclose(res.report_times, sim.report_times, rtol=0, atol=1e-9)
    assert res.metrics["transmissions"] == sim.metrics["transmissions"]
    led, sled = res.ledger, sim.ledger
    assert led.reports_sent == led.reports_received == 301
    assert led.packets_sent == led.packets_received == 301
    for k in ("ocp_solves", "bytes_up", "bytes_down", "report_retries", "packets_stale"):
        assert getattr(led, k) == getattr(sled, k), k
    assert led.report_retries == led.packets_stale == 0
    # the packet of each report arrives a little after it (applied from its arrival, with
    # the fallback u = K x in between): the trajectory is the simulated one up to that
    ct, sim_ct = res.metrics["convergence_time"], sim.metrics["convergence_time"]
    assert ct is not None and abs(ct - sim_ct) < 0.5, (ct, sim_ct)
    assert res.metrics["terminal_entry_time"] is not None
    assert res.metrics["cost"] == pytest.approx(sim.metrics["cost"], rel=0.02)
    assert res.metrics["max_constraint_violation"] <= 1e-9
    assert np.linalg.norm(res.x[-1]) < 1e-3
    assert res.settings["network"]["plant_dropped"] == {}
    assert res.settings["network"]["controller_dropped"] == {}


@pytest.mark.slow
def test_algorithm_3_1_over_loopback_equals_simulation(procs, tmp_path, key) -> None:
    """Example 3.2 under Algorithm 3.1 with the delay compensation of Remark 3.2 (tau_d = 0.2):
    every packet arrives before its stamped start, so the networked run reproduces the
    simulated one exactly: the same 18 report times, the same trajectory; it enters the
    terminal set at t = 12.94 (it does not reach ||x|| <= 1e-3 within its 40 s: ||x(40)|| =
    0.0045)."""
    scenario = scenario_file(tmp_path, "algorithm-3.1")
    sim = load_scenario(scenario).run()
    assert sim.metrics["terminal_entry_time"] is not None and len(sim.report_times) == 18

    def late(plog: Path) -> str:
        packets = [p for p in of(events(plog), "packet") if not p.get("late")]
        bad = [(round(p["t"], 3), round(p["start"], 3)) for p in packets
               if p["t"] > p["start"] + 1e-9]
        return f"packets arrived after their start (t, start): {bad}" if bad else ""

    plog, clog, res = run_until_clean(procs, tmp_path, scenario, key, 5.0, 120.0, late)
    assert len(res.report_times) == 18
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
    np.testing.assert_allclose(res.x[-1], sim.x[-1], rtol=1e-6, atol=1e-9)
    assert res.metrics["cost"] == pytest.approx(sim.metrics["cost"], rel=1e-6)
    assert res.metrics["terminal_entry_time"] == pytest.approx(
        sim.metrics["terminal_entry_time"], abs=0.02)
    assert res.metrics["max_constraint_violation"] <= 1e-9
    assert np.linalg.norm(res.x[-1]) == pytest.approx(np.linalg.norm(sim.x[-1]), rel=1e-6)
    assert res.metrics["convergence_time"] is None and np.linalg.norm(res.x[-1]) < 0.01
    # apmpc summarize: the same result as JSON, and the plot of a simulated run
    out, png = tmp_path / "summary.json", tmp_path / "summary.png"
    cli = runner.invoke(app, ["summarize", str(plog), "--controller-log", str(clog), "--json",
                              str(out), "--plot", str(png)])
    assert cli.exit_code == 0, cli.output
    assert "dropped datagrams: plant {}, controller {}, controller restarts 0" in cli.output
    summary = json.loads(out.read_text())
    assert summary["metrics"]["transmissions"] == 18
    assert summary["metrics"]["cost"] == pytest.approx(res.metrics["cost"])
    assert png.stat().st_size > 10_000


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
    ctrl, port = start_controller(procs, "controller", scenario, key, clog)
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=4.0)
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
    converges."""
    scenario = scenario_file(tmp_path, "periodic")
    sc = load_scenario(scenario)
    K = np.asarray(sc.strategy.terminal.K, float)
    plog = tmp_path / "plant.jsonl"
    clog1, clog2 = tmp_path / "controller-1.jsonl", tmp_path / "controller-2.jsonl"
    ctrl1, port = start_controller(procs, "controller-1", scenario, key, clog1)
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=5.0)

    def reached(t: float):
        return lambda: [r for r in of(events(plog), "report") if r["t"] >= t]

    wait_for("t = 3", reached(3.0), STARTUP, (plant, ctrl1))
    kill_wall = time.time()
    ctrl1.popen.kill()
    ctrl1.popen.wait(timeout=10)
    wait_for("t = 7", reached(7.0), 30.0, (plant,))
    ctrl2, port2 = start_controller(procs, "controller-2", scenario, key, clog2,
                                    listen=f"127.0.0.1:{port}")
    assert port2 == port
    finish_plant(plant, 60.0)
    stop_controller(ctrl2, clog2)

    P, C1, C2 = events(plog), events(clog1), events(clog2)
    assert not of(C1, "end")                     # killed: its log just stops
    c2_start = of(C2, "start")[0]
    reports, packets = of(P, "report"), of(P, "packet")
    last_answered = max(p["reply_to"] for p in packets if p["wall"] < c2_start["wall"])
    t_out = next(r["t"] for r in reports if r["seq"] == last_answered)
    t_back = c2_start["wall"]
    outage = [r for r in reports if r["seq"] > last_answered and r["wall"] < t_back]
    # the plant falls back: the schedule ran out, reports are retries with back-off
    assert any(abs(f["t"] - (t_out + 0.1)) < 1e-6 for f in of(P, "fallback"))
    assert len(outage) >= 6 and all(r["reason"] == "retry" for r in outage[1:])
    gaps = np.diff([r["t"] for r in outage])
    nominal = np.minimum(0.1 * 2.0 ** np.arange(len(gaps)), 0.8)
    np.testing.assert_allclose(gaps, nominal, rtol=0, atol=1e-6)
    # ... applying u = K x(t_i), held from each sample time t_i of the fallback on
    window = [s for s in of(P, "sample") if t_out + 0.1 + 1e-9 < s["t"] < outage[-1]["t"]]
    changes = [s for a, s in itertools.pairwise(window) if s["u"] != a["u"]]
    assert len(changes) >= 0.8 * (window[-1]["t"] - window[0]["t"]) / 0.1
    for s in changes:
        np.testing.assert_allclose(s["u"], K @ np.asarray(s["x"]), rtol=1e-9, atol=1e-12)
    # bounded throughout, and converging after the new controller took over
    norms = np.linalg.norm([s["x"] for s in of(P, "sample")], axis=1)
    assert norms.max() <= 1.5, norms.max()
    res = summarize(plog, [clog1, clog2])          # both controllers' logs: the whole run
    assert res.completed and np.linalg.norm(res.x[-1]) < 1e-3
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
    seqs1, seqs2 = {r["seq"] for r in of(C1, "report")}, {r["seq"] for r in r2}
    lost = {r["seq"] for r in reports if r["seq"] not in seqs1 | seqs2}
    assert {r["seq"] for r in outage} - seqs1 <= lost
    assert lost <= {r["seq"] for r in reports
                    if r["seq"] > last_answered and r["wall"] < t_back + 0.05}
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
    what the other's link transmitted, and one retry per unanswered report."""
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
    # every unanswered report but a last one is retried once, and nothing else is
    assert led.report_retries == len([r for r in of(P, "report") if r["reason"] == "retry"])
    assert led.report_retries + last_unanswered == led.reports_lost + led.packets_lost, summary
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
    ``max_backoff`` times the timeout (the rules of :class:`apmpc.plant_node.PlantNode`)."""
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


@pytest.mark.slow
def test_delay_and_loss_through_a_userspace_proxy(procs, tmp_path, key) -> None:
    """The impairments of the netem test without root: a proxy in the test process delays
    each datagram by 20 ms +- 5 ms of wall time and drops 10 % of them, each way
    (:class:`ImpairmentProxy`, seed 7).  Example 3.2 under periodic MPC (20 s at time scale
    1.5: one-way delays of 0.0225-0.0375 scenario s, round trips well within delta = 0.1;
    retry timeout 0.3 scenario s = 200 ms) converges, and every loss is in the books exactly:
    reports lost = the proxy's uplink drops, packets lost = its downlink drops, what each
    side received = what the proxy forwarded to it, one retry per unanswered report but a
    last one -- and the plant's reports are those predicted from the seed's fates, time and
    reason.  A run in which the machine stalled a process (an answer later than delta, or
    after the retry timeout) is repeated once, saying so."""
    seed, loss, delta, timeout, duration = 7, 0.1, 0.1, 0.3, 20.0
    scenario = scenario_file(tmp_path, "periodic", duration=duration,
                             extra=f"[channel]\ntimeout = {timeout}\n")
    notes: list[str] = []
    for attempt in (1, 2):
        plog = tmp_path / f"plant-{attempt}.jsonl"
        clog = tmp_path / f"controller-{attempt}.jsonl"
        ctrl, port = start_controller(procs, f"controller-{attempt}", scenario, key, clog)
        proxy = ImpairmentProxy(port, seed=seed, loss=loss)
        try:
            plant = start_plant(procs, f"plant-{attempt}", scenario, key, plog, proxy.port,
                                time_scale=1.5)
            finish_plant(plant, 60.0)
            stop_controller(ctrl, clog)
        finally:
            proxy.close()
        why = proxy_stalls(plog, delta)
        if not why:
            break
        notes.append(f"run {attempt}: {why}")
        if attempt == 1:
            warnings.warn(f"the machine stalled the loop, repeating the run: {notes[-1]}",
                          stacklevel=1)
    else:
        pytest.fail("the machine stalled the loop in both runs: " + "; ".join(notes))
    assert not proxy.errors and proxy.foreign == 0 and proxy.pending == 0, \
        (proxy.errors, proxy.foreign, proxy.pending)
    res = check_books(plog, clog, lossless=False)
    led = res.ledger
    P = events(plog)
    assert of(P, "start")[0]["timeout"] == pytest.approx(timeout)
    assert proxy.plant == ("127.0.0.1", int(of(P, "start")[0]["local"][1]))
    answered = {p["reply_to"] for p in of(P, "packet")}
    last_unanswered = of(P, "report")[-1]["seq"] not in answered
    up, down = max(proxy.delays["up"]), max(proxy.delays["down"])
    summary = (f"{led.reports_sent} reports ({led.report_retries} retries, {led.reports_lost} "
               f"lost, {led.reports_stale} stale), {led.packets_sent} packets "
               f"({led.packets_lost} lost, {led.packets_stale} stale); proxy forwarded "
               f"{proxy.forwarded['up']} up, {proxy.forwarded['down']} down, dropped "
               f"{proxy.dropped['up']} up, {proxy.dropped['down']} down, reordered "
               f"{proxy.reordered}, largest delay {up * 1e3:.1f} ms up, {down * 1e3:.1f} ms "
               f"down; last report unanswered: {last_unanswered}; convergence at t = "
               f"{res.metrics['convergence_time']}, largest lag "
               f"{of(P, 'end')[-1]['max_lag'] * 1e3:.1f} ms")
    print(f"proxy run (attempt {attempt}): {summary}")
    # the proxy's delays are those asked for (give or take the thread's wake-ups)
    assert min(proxy.delays["up"] + proxy.delays["down"]) >= 0.015 and max(up, down) < 0.1
    # every datagram the plant or the controller sent went through the proxy and was either
    # dropped there or received by the other side
    assert led.reports_sent == proxy.forwarded["up"] + proxy.dropped["up"], summary
    assert led.packets_sent == proxy.forwarded["down"] + proxy.dropped["down"], summary
    assert (led.reports_lost, led.packets_lost) \
        == (proxy.dropped["up"], proxy.dropped["down"]), summary
    assert (led.reports_received, led.packets_received) \
        == (proxy.forwarded["up"], proxy.forwarded["down"]), summary
    # 10 % of ~150 messages each way: some are lost, none is late enough to be stale
    assert led.reports_lost > 0 and led.packets_lost > 0, summary
    assert led.reports_stale == led.packets_stale == 0, summary
    # every unanswered report but a last one is retried once, and nothing else is
    retries = [r for r in of(P, "report") if r["reason"] == "retry"]
    assert led.report_retries == len(retries) > 0, summary
    assert led.report_retries + last_unanswered == led.reports_lost + led.packets_lost, summary
    # ... and the reports are those the seed's fates predict
    expected = predicted_reports(seed, loss, duration, delta, timeout)
    assert [r["reason"] for r in of(P, "report")] == [e[1] for e in expected], summary
    np.testing.assert_allclose([r["t"] for r in of(P, "report")], [e[0] for e in expected],
                               rtol=0, atol=1e-9)
    assert res.completed and res.metrics["convergence_time"] is not None, summary
    assert np.linalg.norm(res.x[-1]) < 1e-3
    assert res.metrics["max_constraint_violation"] <= 1e-9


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
    with pytest.raises(InputError, match="the key has 8 bytes; expected at least 16"):
        load_key(short)
    monkeypatch.setenv(KEY_ENV, str(short))
    with pytest.raises(InputError) as info:
        load_key()
    assert KEY_ENV in info.value.one_line()


@pytest.mark.parametrize(("what", "args", "fragments"), [
    ("no key", ["controller", "{scenario}"], ["no key", "--key-file", KEY_ENV]),
    ("missing key file", ["controller", "{scenario}", "--key-file", "{tmp}/nokey"],
     ["--key-file", "cannot read the key file", "nokey"]),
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
    (tmp_path / "clog.jsonl").write_text('{"event": "start", "wall": 0, "listen": []}\n')
    fill = {"scenario": str(scenario_file(tmp_path, "smd")), "tmp": str(tmp_path),
            "key": str(key)}
    res = runner.invoke(app, [a.format(**fill) for a in args])
    assert res.exit_code == 2, (what, res.output, res.exception)
    message = res.output.strip()
    assert "\n" not in message, message
    assert message.startswith("error: ") and "Traceback" not in message
    for frag in fragments:
        assert frag in message, (frag, message)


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

    def _advance(self):
        now = time.monotonic()
        h = SCALE * (now - self.t)
        self.t = now
        M = np.zeros((3, 3))
        M[:2, :2], M[:2, 2:] = A, B
        E = expm(M * h)
        self.x = E[:2, :2] @ self.x + E[:2, 2:] @ self.u

    def read_state(self):
        self._advance()
        self.reads += 1
        return self.x.copy()

    def write_input(self, u):
        self._advance()
        self.u = np.asarray(u, float).reshape(1)
        self.writes += 1

    def close(self):
        self._advance()
        with open(RECORD, "w") as fh:
            json.dump({{"reads": self.reads, "writes": self.writes, "x": self.x.tolist()}}, fh)


def make(scenario):
    return SpringRig(scenario.x0)
'''


@pytest.mark.slow
def test_plant_adapter_against_a_controller(procs, tmp_path, key) -> None:
    """``apmpc plant --adapter rig.py:make``: the controller's MPC (Example 3.1, periodic,
    12 s at time scale 4) drives a plant it only sees through read_state / write_input, and
    the loop converges; the log is the adapter's trajectory."""
    scenario = scenario_file(tmp_path, "smd", duration=12.0)
    record = tmp_path / "rig.json"
    rig = tmp_path / "rig.py"
    rig.write_text(textwrap.dedent(ADAPTER.format(scale=4.0, record=str(record))))
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl, port = start_controller(procs, "controller", scenario, key, clog)
    plant = start_plant(procs, "plant", scenario, key, plog, port, time_scale=4.0,
                        extra=("--adapter", f"{rig}:make"))
    finish_plant(plant, 60.0)
    stop_controller(ctrl, clog)
    res = check_books(plog, clog)
    P = events(plog)
    assert of(P, "start")[0]["drive"] == "adapter" and of(P, "end")[-1]["cost"] is None
    rec = json.loads(record.read_text())          # close() was called
    samples = of(P, "sample")
    assert rec["reads"] >= len(samples) - 1 and rec["writes"] >= len(samples) - 1
    # (the rig runs from its creation on: a few ms of wall time before the loop's t = 0)
    np.testing.assert_allclose(samples[0]["x"], [2.5, 2.0], atol=0.05)
    # the log's states are the rig's (its final state a few ms of wall time later)
    assert np.linalg.norm(np.subtract(samples[-1]["x"], rec["x"])) < 1e-2
    assert np.linalg.norm(res.x[-1]) < 1e-2, res.x[-1]
    assert res.metrics["convergence_time"] is not None or np.linalg.norm(res.x[-1]) < 1e-2
    assert res.ledger.reports_sent == res.ledger.packets_received >= 0.9 * 12.0 / 0.2


# ---- 7. authenticated but unusable traffic ------------------------------------------------------
def _bad_packets(good: Any, report: StateReport) -> list[tuple[str, Any]]:
    """Packets a controller holding the key could send that this plant cannot apply."""
    from apmpc.protocol import GridTrajectory, LocalFeedback, SampleAndHold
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
