"""Round-trip latency of one report and its packet on loopback, and the decision throughput of
the controller process under a stream of reports (issue 7).

The controller is a separate process, ``python -m apmpc controller SCENARIO --listen
127.0.0.1:0 --key-file F -q --idle-timeout 300 [--log L]``, stopped in a ``finally`` (SIGINT,
then SIGKILL); its client is one :class:`apmpc.net.Endpoint` in this process (one plant
session, so the controller never restarts its node), with the same key.  The reports replay
the states of the scenario's simulated closed loop (``Scenario.run``) in order and cyclically,
with increasing ``seq`` and with ``t`` shifted by a constant per cycle (so Algorithm 3.1 sees
the report times it asked for and takes the same non-initial path as in the simulation).  Scenarios:
src/apmpc/examples/cart-pendulum-periodic.toml (Example 3.2, periodic MPC, N_p = 100) and
src/apmpc/examples/cart-pendulum-self-triggered.toml (Example 3.2, Algorithm 3.1, M = 30,
bisection).

* **Round trip** -- one report outstanding at a time: ``time.perf_counter`` just before
  ``Endpoint.send`` and again when the answering packet (``reply_to == seq``) has been opened
  and decoded by the client's ``on_message``; 2000 samples per path after 100 unrecorded warm-up
  ones (``--quick``: 200 after 20).  All servers run at once and the paths are measured in 10
  interleaved rounds of 200 (``--quick``: 4 of 50), so that a slow spell of the machine hits
  every path alike.  The controller writes its log (``--log``), so each sample is
  split into the controller's decision time (``decision_time`` of the log's decision event:
  the wall time of ``strategy.decide`` in ``ControllerNode.receive``) and the rest (network,
  envelope, encoding, asyncio on both sides and the controller's bookkeeping and log).
  Baselines, timed the same way, in the same run: (a) a raw asyncio UDP echo of a datagram of
  the same size, server on this process's event loop; (b) the same echo as a separate process;
  (c) an authenticated echo, a separate process with an ``Endpoint`` that answers every report
  with a fixed packet of the scenario (encode, seal, open and decode both ways, no decision, no
  log); (d) the periodic controller without ``--log``.
* **Crypto and codec** -- in-process microbenchmark of ``wire.encode``, ``Sealer.seal``,
  ``Opener.open`` and ``wire.decode`` of the replayed report and of the scenario's packet (per
  call, from batches of 100 calls), and of the HMAC alone (``hmac.new(...).digest()`` as in
  ``secure._tag``, and the one-shot ``hmac.digest``).  The three ``EventLog.write`` calls the
  controller makes per answered report (report, decision, packet; to a temporary file): as they
  are, with ``sanitize`` only when ``json.dumps`` refuses a non-finite float (the proposed
  change), and that without the flush per line.  Also the replay's decisions in this process
  (``ControllerNode.receive``).
* **Throughput** -- for each strategy, streams of reports at fixed offered rates (paced by the
  event loop, in bursts of whatever is due) and a flood (as fast as this process can seal and
  send, yielding to the loop every 8 reports), each for 3 s (``--quick``: 1 s) and at most
  ``rate x duration`` (flood: 200000) reports, then drained until no packet arrived for 0.5 s.
  Reported: reports sent; received by the controller and stale (its log); lost uplink (sent -
  received: the controller's socket buffer overflowed); packets received and lost downlink (the
  client's buffer); the kernel's RcvbufErrors (the whole network namespace: uplink + downlink
  losses); decisions per second (packets received / (last receipt - first send)); the age of
  the answered reports (send to receipt of their packet); the controller's decision times; its
  CPU seconds per wall second of that span and per decision (``/proc/PID/stat``, 10 ms ticks:
  coarse at the low rates).  The same flood against the periodic controller without ``--log``.
  Then a flood of reports sealed under a wrong key: the controller's CPU and log bytes per
  dropped datagram.  The controller's resident memory after startup and at the end.

Everything goes to 127.0.0.1 only; every load is bounded in count and time.  The machine has 2
cores shared by the client, the controller and whatever else runs (load averages recorded).

Run:  ``python benchmarks/network.py [--quick]``; results go to benchmarks/results/network.json.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import functools
import hmac
import json
import os
import queue
import re
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from _stats import (
    CLK_TCK,
    machine,
    process_cpu_s,
    process_rss_kib,
    stop_process,
    summary,
    write_results,
)

from apmpc._json import json_default, sanitize
from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.ledger import Ledger
from apmpc.loop.protocol import ControlPacket, StateReport
from apmpc.loop.wire import decode, encode
from apmpc.net import EventLog, Opener, Sealer, load_key, new_key_file, open_endpoint
from apmpc.net import secure as _secure
from apmpc.scenario.loading import load_scenario

EXAMPLES = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"
SCENARIOS = {"periodic": EXAMPLES / "cart-pendulum-periodic.toml",
             "alg31": EXAMPLES / "cart-pendulum-self-triggered.toml"}
LABELS = {"periodic": "periodic MPC, Example 3.2 (N_p = 100)",
          "alg31": "Algorithm 3.1, Example 3.2 (M = 30, bisection)"}
HOST = "127.0.0.1"
RATES = (100.0, 1000.0, 3000.0, None)          # offered reports per second; None: flood
FLOOD_MAX = 200_000
TIMEOUT = 2.0                                   # a round trip longer than this counts as lost

ECHO = r"""
import asyncio, dataclasses, sys, time

IDLE, LIMIT = 30.0, 900.0      # stop after 30 s without a datagram, 900 s in all


async def main():
    loop = asyncio.get_running_loop()
    last = [time.monotonic()]
    if sys.argv[1] == "raw":
        class Echo(asyncio.DatagramProtocol):
            def connection_made(self, tr):
                self.tr = tr

            def datagram_received(self, data, addr):
                last[0] = time.monotonic()
                self.tr.sendto(data, addr)

        tr, _ = await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", 0))
        port = tr.get_extra_info("sockname")[1]
    else:
        from apmpc.net import load_key, open_endpoint
        from apmpc.loop.protocol import StateReport
        from apmpc.loop.wire import decode
        template = decode(bytes.fromhex(sys.argv[3]))
        seq = [0]

        def answer(msg, peer, size, envelope):
            last[0] = time.monotonic()
            if isinstance(msg, StateReport):
                ep.send(dataclasses.replace(template, t=msg.t, reply_to=msg.seq, seq=seq[0]),
                        peer)
                seq[0] += 1

        ep = await open_endpoint(load_key(sys.argv[2]), ("127.0.0.1", 0), on_message=answer)
        port = ep.address[1]
    print(f"echo listening on 127.0.0.1:{port}", file=sys.stderr, flush=True)
    start = time.monotonic()
    while time.monotonic() - last[0] < IDLE and time.monotonic() - start < LIMIT:
        await asyncio.sleep(0.5)


asyncio.run(main())
"""


# ---- statistics ------------------------------------------------------------------------------
def stats(samples) -> dict[str, float]:
    """_stats.summary plus p99."""
    out = summary(samples)
    out["p99"] = float(np.percentile(np.asarray(samples, float), 99))
    return out


def us(s: dict[str, float]) -> str:
    return (f"median {1e6 * s['median']:.1f} us (p90 {1e6 * s['p90']:.1f}, p99 "
            f"{1e6 * s['p99']:.1f}, max {1e6 * s['max']:.0f}; n = {s['n']})")


def row(name: str, s: dict[str, float]) -> str:
    return (f"| {name} | {1e6 * s['median']:.0f} us | {1e6 * s['p90']:.0f} us | "
            f"{1e6 * s['p99']:.0f} us | {1e6 * s['max']:.0f} us | {s['n']} |")


# ---- the replayed reports --------------------------------------------------------------------
@dataclasses.dataclass
class Replay:
    """The closed loop's decision states, in order and cyclically; ``t`` shifted per cycle."""

    t: np.ndarray
    x: np.ndarray
    packet: ControlPacket                         # a packet of the scenario (the first one)
    sim_decision: dict[str, float]               # decision times of the simulated run

    def report(self, k: int) -> StateReport:
        i, cycle = k % len(self.t), k // len(self.t)
        period = float(self.t[-1]) + 1.0
        return StateReport(k, float(self.t[i]) + cycle * period, self.x[i],
                           "initial" if k == 0 else "scheduled")


def replay_of(path: Path) -> Replay:
    sc = load_scenario(path)
    res = sc.run()
    t = np.array([d["t"] for d in res.decisions])
    x = np.array([d["x"] for d in res.decisions])
    node = ControllerNode(load_scenario(path).strategy, Ledger())
    packet = node.receive(StateReport(0, float(t[0]), x[0], "initial"), float(t[0]))
    return Replay(t, x, packet, stats([d["decision_time"] for d in res.decisions]))


# ---- processes -------------------------------------------------------------------------------
class Server:
    """A subprocess that prints 'listening on HOST:PORT' on stderr; stderr is drained by a
    thread so that the process can never block on it."""

    def __init__(self, cmd: list[str], timeout: float = 120.0):
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str] = queue.Queue()
        self.stderr: list[str] = []
        threading.Thread(target=self._drain, daemon=True).start()
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.lines.get(timeout=max(deadline - time.monotonic(), 0.01))
            except queue.Empty:
                self.stop()
                raise RuntimeError(f"no 'listening on' from {cmd[:4]} within {timeout:g} s: "
                                   + "".join(self.stderr)) from None
            # rich wraps the line at 80 columns when stderr is not a terminal
            m = re.search(r"listening\s+on\s+(\S+):(\d+)\s", "".join(self.stderr))
            if m:
                self.address = (m.group(1), int(m.group(2)))
                break
            if self.proc.poll() is not None and self.lines.empty():
                raise RuntimeError(f"{cmd[:4]} exited: " + "".join(self.stderr))
        self.startup_s = time.perf_counter() - t0

    def _drain(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr.append(line)
            self.lines.put(line)

    def cpu_s(self) -> float:
        """User + system CPU seconds of the process so far."""
        return process_cpu_s(self.proc.pid)

    def rss_kib(self) -> int:
        return process_rss_kib(self.proc.pid)

    def stop(self) -> None:
        """SIGINT (the controller writes its 'end' event), then kill after 10 s."""
        stop_process(self.proc, 10)


@contextlib.contextmanager
def server(cmd: list[str]) -> Iterator[Server]:
    srv = None
    try:
        srv = Server(cmd)
        yield srv
    finally:
        if srv is not None:
            srv.stop()


def controller_cmd(scenario: Path, key_file: Path, log: Path | None) -> list[str]:
    cmd = [sys.executable, "-m", "apmpc", "controller", str(scenario), "--listen", f"{HOST}:0",
           "--key-file", str(key_file), "-q", "--idle-timeout", "300"]
    return cmd + (["--log", str(log)] if log is not None else ["--no-log"])


def udp_rcvbuf_errors() -> int:
    """The kernel's UDP RcvbufErrors (this network namespace)."""
    lines = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines()
             if ln.startswith("Udp:")]
    return int(lines[1][lines[0].index("RcvbufErrors")])


# ---- clients ---------------------------------------------------------------------------------
class Client:
    """One Endpoint: records the receipt time of every packet by ``reply_to``."""

    def __init__(self) -> None:
        self.received: dict[int, float] = {}
        self.waiting: tuple[int, asyncio.Future] | None = None
        self.endpoint = None

    async def open(self, key: bytes) -> Client:
        self.endpoint = await open_endpoint(key, (HOST, 0), on_message=self._on_message)
        return self

    def _on_message(self, msg, peer, size, envelope) -> None:
        now = time.perf_counter()
        if isinstance(msg, ControlPacket):
            self.received.setdefault(msg.reply_to, now)
            w = self.waiting
            if w is not None and w[0] == msg.reply_to and not w[1].done():
                w[1].set_result(now)

    def send(self, report: StateReport, peer) -> None:
        self.endpoint.send(report, peer)  # type: ignore[union-attr]

    def close(self) -> None:
        if self.endpoint is not None:
            self.endpoint.close()


class RawClient(asyncio.DatagramProtocol):
    """A plain asyncio UDP socket: datagram k carries k in its first 8 bytes."""

    def __init__(self, size: int):
        self.size = size
        self.waiting: tuple[int, asyncio.Future] | None = None
        self.transport = None

    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        now = time.perf_counter()
        w = self.waiting
        if w is not None and int.from_bytes(data[:8], "little") == w[0] and not w[1].done():
            w[1].set_result(now)

    def send(self, k: int, peer) -> None:
        self.transport.sendto(k.to_bytes(8, "little") + bytes(self.size - 8), peer)


class RawEcho(asyncio.DatagramProtocol):
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr) -> None:
        self.transport.sendto(data, addr)


async def ping(client, send: Callable[[int], None], first: int, n: int) -> dict:
    """n round trips, one outstanding at a time; keys first, first + 1, ..."""
    loop = asyncio.get_running_loop()
    rtt, keys, lost = [], [], 0
    for k in range(first, first + n):
        fut = loop.create_future()
        client.waiting = (k, fut)
        t0 = time.perf_counter()
        send(k)
        try:
            t1 = await asyncio.wait_for(fut, TIMEOUT)
        except TimeoutError:
            lost += 1
            continue
        rtt.append(t1 - t0)
        keys.append(k)
    client.waiting = None
    return {"rtt": rtt, "keys": keys, "lost": lost}


# ---- the controller's log --------------------------------------------------------------------
def read_controller_log(path: Path) -> dict:
    """seq -> stale, decision_time, initial, failure, log wall times of every report in the
    controller's log; drop counts by reason; the end event."""
    reports: dict[int, dict] = {}
    drops: dict[str, int] = {}
    last = None
    end = None
    for line in path.read_text().splitlines():
        ev = json.loads(line)
        kind = ev["event"]
        if kind == "report":
            last = reports[int(ev["seq"])] = {"stale": bool(ev["stale"]), "wall": ev["wall"]}
        elif kind == "packet" and int(ev["reply_to"]) in reports:
            reports[int(ev["reply_to"])]["packet_wall"] = ev["wall"]
        elif kind == "drop":                      # (a line may stand for "count" drops)
            drops[ev["reason"]] = drops.get(ev["reason"], 0) + int(ev.get("count", 1))
        elif kind == "decision" and last is not None:
            last["decision_time"] = float(ev["decision_time"])
            last["initial"] = bool((ev.get("certificate") or {}).get("initial", False))
            last["failure"] = ev.get("failure")
        elif kind == "end":
            end = ev
    return {"reports": reports, "end": end, "drops": drops}


# ---- throughput ------------------------------------------------------------------------------
async def stream(cl: Client, peer, replay: Replay, seq0: int, rate: float | None,
                 duration: float, srv: Server) -> dict:
    """Reports seq0, seq0 + 1, ... at ``rate`` per second (None: as fast as possible)."""
    sent: dict[int, float] = {}
    cpu0, buf0 = srv.cpu_s(), udp_rcvbuf_errors()
    limit = FLOOD_MAX if rate is None else int(rate * duration)
    reports = [replay.report(seq0 + j) for j in range(limit)]
    t_start = time.perf_counter()
    k = 0
    while k < limit:
        now = time.perf_counter()
        if now - t_start >= duration:
            break
        due = limit if rate is None else min(int((now - t_start) * rate) + 1, limit)
        burst = 0
        while k < due and burst < (8 if rate is None else 32):
            sent[seq0 + k] = time.perf_counter()
            cl.send(reports[k], peer)
            k += 1
            burst += 1
        await asyncio.sleep(0 if rate is None or k < due else 0.0005)
    t_last_send = time.perf_counter()
    quiet_since, deadline = time.perf_counter(), t_last_send + 20.0
    count = -1
    while time.perf_counter() < deadline:                   # drain the controller's backlog
        await asyncio.sleep(0.05)
        got = sum(1 for s in range(seq0, seq0 + k) if s in cl.received)
        if got != count:
            count, quiet_since = got, time.perf_counter()
        elif time.perf_counter() - quiet_since >= 0.5:
            break
    cpu1, buf1 = srv.cpu_s(), udp_rcvbuf_errors()
    answered = [s for s in range(seq0, seq0 + k) if s in cl.received]
    last_rx = max((cl.received[s] for s in answered), default=t_last_send)
    span = last_rx - t_start
    ages = [cl.received[s] - sent[s] for s in answered]
    return {"offered_rate": rate, "sent": k, "send_span_s": t_last_send - t_start,
            "sent_rate": k / (t_last_send - t_start), "packets": len(answered),
            "decisions_per_s": len(answered) / span, "span_s": span,
            "age": stats(ages) if ages else None,
            "controller_cpu_share": (cpu1 - cpu0) / span,
            "controller_cpu_s": cpu1 - cpu0,
            "kernel_rcvbuf_errors": buf1 - buf0, "seq_range": [seq0, seq0 + k]}


async def forged_flood(peer, replay: Replay, duration: float, srv: Server,
                       log_path: Path) -> dict:
    """Reports sealed under a wrong key, as fast as possible: what each costs the controller
    (they are dropped as "unauthenticated", and each drop is a line of its log)."""
    loop = asyncio.get_running_loop()
    wrong = Sealer(b"not the shared key, 32 bytes...")
    datagrams = [wrong.seal(encode(replay.report(k))) for k in range(1000)]
    tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=(HOST, 0))
    cpu0, buf0, size0 = srv.cpu_s(), udp_rcvbuf_errors(), log_path.stat().st_size
    t0, k = time.perf_counter(), 0
    try:
        while k < FLOOD_MAX and time.perf_counter() - t0 < duration:
            for _ in range(8):
                tr.sendto(datagrams[k % len(datagrams)], peer)
                k += 1
            await asyncio.sleep(0)
        await asyncio.sleep(1.0)                          # let the controller catch up
    finally:
        tr.close()
    wall = time.perf_counter() - t0
    cpu, buf = srv.cpu_s() - cpu0, udp_rcvbuf_errors() - buf0
    return {"sent": k, "sent_rate": k / duration, "wall_s": wall, "controller_cpu_s": cpu,
            "controller_cpu_share": cpu / wall, "kernel_rcvbuf_errors": buf,
            "log_bytes": log_path.stat().st_size - size0}


def account(phase: dict, log: dict) -> None:
    """Add the controller's side of a phase from its log."""
    lo, hi = phase.pop("seq_range")
    recs = [r for s, r in log["reports"].items() if lo <= s < hi]
    received = len(recs)
    phase["controller_received"] = received
    phase["stale"] = sum(r["stale"] for r in recs)
    phase["lost_in_socket"] = phase["sent"] - received
    dt = [r["decision_time"] for r in recs if "decision_time" in r]
    phase["decision"] = stats(dt) if dt else None
    phase["controller_decisions"] = len(dt)
    phase["packets_lost_downlink"] = len(dt) - phase["packets"]
    walls = [r["wall"] for r in recs] + [r["packet_wall"] for r in recs if "packet_wall" in r]
    phase["controller_decisions_per_s"] = (len(dt) / (max(walls) - min(walls))
                                           if len(walls) > 1 else None)
    phase["controller_cpu_per_decision_s"] = phase.pop("controller_cpu_s") / max(len(dt), 1)
    phase["decisions_initial"] = sum(r.get("initial", False) for r in recs)
    phase["failures"] = sum(1 for r in recs if r.get("failure"))


# ---- in-process microbenchmarks --------------------------------------------------------------
def per_call(fn: Callable[[int], object], n: int, batch: int = 100) -> dict[str, float]:
    """Per-call times of fn(i), i = 0 .. n - 1, from batches of ``batch`` calls."""
    out = []
    for b in range(0, n, batch):
        t0 = time.perf_counter()
        for i in range(b, b + batch):
            fn(i)
        out.append((time.perf_counter() - t0) / batch)
    return stats(out)


def codec(replay: Replay, key: bytes, n: int) -> dict:
    report, packet = replay.report(1), replay.packet
    out: dict = {}
    for name, msg in (("report", report), ("packet", packet)):
        payload = encode(msg)
        sealer, opener, fresh = Sealer(key), Opener(key), Sealer(key)
        datagrams = [sealer.seal(payload) for _ in range(n)]
        res = {"payload_bytes": len(payload), "datagram_bytes": len(datagrams[0]),
               "encode": per_call(lambda i, m=msg: encode(m), n),
               "seal": per_call(lambda i, p=payload, s=fresh: s.seal(p), n),
               "open": per_call(lambda i, d=datagrams, o=opener: o.open(d[i]), n),
               "decode": per_call(lambda i, p=payload: decode(p), n)}
        body = datagrams[0][:-_secure.TAG_SIZE]
        res["hmac_new_digest"] = per_call(lambda i, b=body: _secure._tag(key, b), n)
        res["hmac_digest_oneshot"] = per_call(lambda i, b=body: hmac.digest(key, b, "sha256"),
                                              n)
        res["total"] = sum(res[k]["median"] for k in ("encode", "seal", "open", "decode"))
        out[name] = res
    out["round_trip_total_s"] = out["report"]["total"] + out["packet"]["total"]
    return out


def proposed_write(fh, flush: bool, event: str, **fields) -> None:
    """EventLog.write as proposed: ``sanitize`` only when json.dumps refuses a non-finite
    float (numpy floats are floats to json, so they raise too)."""
    rec = {"event": event, "wall": time.time(), **fields}
    try:
        line = json.dumps(rec, default=json_default, allow_nan=False)
    except ValueError:
        line = json.dumps(sanitize(rec), default=json_default, allow_nan=False)
    fh.write(line + "\n")
    if flush:
        fh.flush()


def in_process(path: Path, replay: Replay, n: int) -> dict:
    """The replay's decisions through ControllerNode in this process, and the cost of the
    controller's three log lines per answered report."""
    node = ControllerNode(load_scenario(path).strategy, Ledger())
    times = []
    for k in range(n):
        r = replay.report(k)
        t0 = time.perf_counter()
        node.receive(r, r.t)
        times.append(time.perf_counter() - t0)
    decisions = node.decisions
    out = {"receive": stats(times[1:]), "decide": stats([d.decision_time for d in decisions[1:]])}
    with tempfile.TemporaryDirectory() as tmp:
        for variant in ("as_is", "sanitize_on_error", "sanitize_on_error_no_flush"):
            fh = (Path(tmp) / f"{variant}.jsonl").open("w", encoding="utf-8")
            log = EventLog(Path(tmp) / "as_is.jsonl") if variant == "as_is" else None
            write = log.write if log is not None else functools.partial(
                proposed_write, fh, variant == "sanitize_on_error")
            w = []
            for k, d in enumerate(decisions):
                t0 = time.perf_counter()
                write("report", t=d.t, seq=k, session=1, reason="scheduled", stale=False)
                write("decision", **d.as_dict(), solve_times=d.solve_times)
                write("packet", t=d.t, seq=k, reply_to=k, bytes=113)
                w.append(time.perf_counter() - t0)
            if log is not None:
                log.close()
            fh.close()
            out[f"log_three_lines_{variant}"] = stats(w)
    return out


# ---- the run ---------------------------------------------------------------------------------
@dataclasses.dataclass
class Pinger:
    """One round-trip path: its client, how to send key k, and what it measured."""

    client: object
    send: Callable[[int], None]
    next: int = 0
    rtt: list[float] = dataclasses.field(default_factory=list)
    keys: list[int] = dataclasses.field(default_factory=list)
    lost: int = 0
    first_rtt_s: float | None = None

    async def run(self, n: int, record: bool) -> None:
        res = await ping(self.client, self.send, self.next, n)
        self.next += n
        if record:
            self.rtt += res["rtt"]
            self.keys += res["keys"]
            self.lost += res["lost"]
        elif self.first_rtt_s is None and res["rtt"]:
            self.first_rtt_s = res["rtt"][0]

    def result(self) -> dict:
        return {"rtt": stats(self.rtt), "lost": self.lost, "first_rtt_s": self.first_rtt_s}


async def raw_pinger(stack: contextlib.ExitStack, peer, size: int) -> Pinger:
    loop = asyncio.get_running_loop()
    tr, cl = await loop.create_datagram_endpoint(lambda: RawClient(size), local_addr=(HOST, 0))
    stack.callback(tr.close)
    return Pinger(cl, lambda k: cl.send(k, peer))


async def endpoint_pinger(stack: contextlib.ExitStack, key: bytes, peer, replay: Replay
                          ) -> Pinger:
    cl = await Client().open(key)
    stack.callback(cl.close)
    return Pinger(cl, lambda k: cl.send(replay.report(k), peer))


def with_decisions(p: Pinger, log: dict) -> dict:
    """The round trips of a controller with a log, split into decision and the rest."""
    out = p.result()
    pairs = [(r, log["reports"][k]["decision_time"]) for r, k in zip(p.rtt, p.keys, strict=True)
             if "decision_time" in log["reports"].get(k, {})]
    rtt, dec = np.array(pairs).T
    out.update(decision=stats(dec), rest=stats(rtt - dec), decision_share=stats(dec / rtt),
               decision_share_of_medians=float(np.median(dec) / np.median(rtt)))
    return out


async def run(key: bytes, key_file: Path, tmp: Path, warmup: int, n: int, rounds: int,
              duration: float) -> dict:
    loop = asyncio.get_running_loop()
    replays = {name: replay_of(path) for name, path in SCENARIOS.items()}
    rp = replays["periodic"]
    size = len(Sealer(key).seal(encode(rp.report(1))))
    logs = {name: tmp / f"controller-{name}.jsonl" for name in SCENARIOS}
    out: dict = {"datagram_bytes": size}
    with contextlib.ExitStack() as stack:
        srv = {"raw": stack.enter_context(server([sys.executable, "-c", ECHO, "raw"])),
               "sealed": stack.enter_context(server([sys.executable, "-c", ECHO, "sealed",
                                                     str(key_file), encode(rp.packet).hex()])),
               "periodic_no_log": stack.enter_context(server(controller_cmd(
                   SCENARIOS["periodic"], key_file, None)))}
        for name, path in SCENARIOS.items():
            srv[name] = stack.enter_context(server(controller_cmd(path, key_file, logs[name])))
        out["startup_s"] = {k: v.startup_s for k, v in srv.items()}
        rss0 = {name: srv[name].rss_kib() for name in SCENARIOS}
        echo, _ = await loop.create_datagram_endpoint(RawEcho, local_addr=(HOST, 0))
        stack.callback(echo.close)
        pingers = {
            "raw_echo_same_process": await raw_pinger(stack, echo.get_extra_info("sockname"),
                                                      size),
            "raw_echo_subprocess": await raw_pinger(stack, srv["raw"].address, size),
            "authenticated_echo_subprocess": await endpoint_pinger(stack, key,
                                                                   srv["sealed"].address, rp),
            "controller_periodic_no_log": await endpoint_pinger(
                stack, key, srv["periodic_no_log"].address, rp)}
        for name in SCENARIOS:
            pingers[f"controller_{name}"] = await endpoint_pinger(stack, key, srv[name].address,
                                                                  replays[name])
        for p in pingers.values():
            await p.run(warmup, record=False)
        order = list(pingers.values())
        for r in range(rounds):                  # interleaved: a slow spell hits every path
            for p in order[r % len(order):] + order[:r % len(order)]:
                await p.run(n // rounds, record=True)
        out["round_trip"] = {k: p.result() for k, p in pingers.items()}
        for name in SCENARIOS:                   # streams from the same Endpoint, seq going on
            p = pingers[f"controller_{name}"]
            res: dict = {"load_at_start": load()}
            phases = []
            for rate in RATES:
                phases.append(await stream(p.client, srv[name].address, replays[name], p.next,
                                           rate, duration, srv[name]))
                p.next = phases[-1]["seq_range"][1]
            res["throughput"] = phases
            res["forged_flood"] = await forged_flood(srv[name].address, replays[name],
                                                     duration, srv[name], logs[name])
            res["rss_kib"] = (rss0[name], srv[name].rss_kib())
            out[name] = res
        p = pingers["controller_periodic_no_log"]
        flood = await stream(p.client, srv["periodic_no_log"].address, rp, p.next, None,
                             duration, srv["periodic_no_log"])
        flood.pop("seq_range")
        out["periodic"]["flood_without_log"] = flood
        for v in srv.values():
            v.stop()
    for name in SCENARIOS:
        log = read_controller_log(logs[name])
        res = out[name]
        out["round_trip"][f"controller_{name}"] = with_decisions(pingers[f"controller_{name}"],
                                                                 log)
        for ph in res["throughput"]:
            account(ph, log)
        forged = res["forged_flood"]
        dropped = log["drops"].get("unauthenticated", 0)
        forged.update(controller_dropped=dropped,
                      controller_cpu_per_drop_s=forged["controller_cpu_s"] / max(dropped, 1),
                      log_bytes_per_drop=forged["log_bytes"] / max(dropped, 1))
        rss = res.pop("rss_kib")
        decided = sum(1 for r in log["reports"].values() if "decision_time" in r)
        res["controller_memory"] = {"rss_kib_after_startup": rss[0], "rss_kib_end": rss[1],
                                    "decisions": decided,
                                    "bytes_per_decision": 1024 * (rss[1] - rss[0])
                                    / max(decided, 1)}
        res["controller_end_event"] = ({k: log["end"][k] for k in ("ledger", "dropped")}
                                       if log["end"] else None)
        res.update(scenario=str(SCENARIOS[name].relative_to(EXAMPLES.parent)),
                   replay_reports_per_cycle=len(replays[name].t),
                   simulated_run_decision=replays[name].sim_decision,
                   packet_bytes=len(encode(replays[name].packet)),
                   in_process=in_process(SCENARIOS[name], replays[name], 2000))
    return out


def cpu_ticks() -> tuple[float, float]:
    """CPU seconds the whole machine was busy (user, nice, system, irq, softirq) and stolen by
    the hypervisor (/proc/stat)."""
    f = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    return (f[0] + f[1] + f[2] + f[5] + f[6]) / CLK_TCK, f[7] / CLK_TCK


def own_cpu_s() -> float:
    """CPU seconds of this process and its reaped children."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def load() -> dict:
    up = subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()
    return {"loadavg": list(os.getloadavg()), "uptime": up}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="200 round trips per path, 1 s streams, smaller microbenchmarks")
    args = ap.parse_args()
    warmup, n, rounds, duration, micro = ((20, 200, 4, 1.0, 2000) if args.quick
                                          else (100, 2000, 10, 3.0, 20000))
    out: dict = {"machine": machine(), "load_before": load(), "settings": {
        "host": HOST, "warmup": warmup, "round_trips": n, "rounds": rounds,
        "stream_duration_s": duration, "offered_rates": list(RATES), "flood_max": FLOOD_MAX,
        "timeout_s": TIMEOUT, "controller": " ".join(["python", *controller_cmd(
            Path("SCENARIO"), Path("F"), Path("L"))[1:]])}}
    (busy0, steal0), own0, wall0 = cpu_ticks(), own_cpu_s(), time.perf_counter()
    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        key_file = new_key_file(tmp / "key")
        key = load_key(key_file)
        out["codec"] = codec(replay_of(SCENARIOS["periodic"]), key, micro)
        out.update(asyncio.run(run(key, key_file, tmp, warmup, n, rounds, duration)))
    out["load_after"] = load()
    (busy, steal), own = cpu_ticks(), own_cpu_s() - own0
    wall, busy, steal = time.perf_counter() - wall0, busy - busy0, steal - steal0
    out["cpu_during_run"] = {"wall_s": wall, "machine_busy_cpu_s": busy, "own_cpu_s": own,
                             "other_processes_cpu_s": busy - own,
                             "other_processes_cores": (busy - own) / wall,
                             "stolen_cpu_s": steal}
    report(out)
    write_results("network", out)


def report(out: dict) -> None:
    rt, c, u = out["round_trip"], out["codec"], out["cpu_during_run"]
    print(f"load average before {out['load_before']['loadavg']}, after "
          f"{out['load_after']['loadavg']} ({out['machine']['cores']} cores); during the run "
          f"other processes used {u['other_processes_cores']:.2f} cores on average, "
          f"{u['stolen_cpu_s']:.1f} CPU s stolen")
    print(f"Round trip of one report and its packet on loopback ({out['datagram_bytes']}-byte "
          f"report datagram, one outstanding, {out['settings']['rounds']} interleaved rounds):")
    print("| path | median | p90 | p99 | max | n |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(row("raw UDP echo, server on the same event loop", rt["raw_echo_same_process"]["rtt"]))
    print(row("raw UDP echo, separate process", rt["raw_echo_subprocess"]["rtt"]))
    print(row("authenticated echo (Endpoint, fixed packet), separate process",
              rt["authenticated_echo_subprocess"]["rtt"]))
    print(row("controller, periodic MPC, no log", rt["controller_periodic_no_log"]["rtt"]))
    for name in SCENARIOS:
        r = rt[f"controller_{name}"]
        print(row(f"controller, {LABELS[name]}, --log", r["rtt"]))
        print(row("  of which decision (its log's decision_time)", r["decision"]))
        print(row("  rest (RTT - decision)", r["rest"]))
    for name in SCENARIOS:
        r = rt[f"controller_{name}"]
        print(f"{name}: decision share median {100 * r['decision_share']['median']:.0f} % "
              f"(ratio of medians {100 * r['decision_share_of_medians']:.0f} %); lost "
              f"{r['lost']}; first round trip {1e3 * r['first_rtt_s']:.1f} ms; controller "
              f"startup {out['startup_s'][name]:.2f} s")
    print(f"crypto + codec per round trip (encode, seal, open, decode of report and packet): "
          f"{1e6 * c['round_trip_total_s']:.1f} us")
    for m in ("report", "packet"):
        r = c[m]
        print(f"  {m} ({r['payload_bytes']} B payload, {r['datagram_bytes']} B datagram): "
              + ", ".join(f"{k} {1e6 * r[k]['median']:.2f}" for k in
                          ("encode", "seal", "open", "decode", "hmac_new_digest",
                           "hmac_digest_oneshot")) + " us")
    for name in SCENARIOS:
        ip = out[name]["in_process"]
        print(f"{name} in process: ControllerNode.receive {us(ip['receive'])}; three log lines "
              f"{us(ip['log_three_lines_as_is'])}; sanitize only on error "
              f"{1e6 * ip['log_three_lines_sanitize_on_error']['median']:.1f} us, and no flush "
              f"{1e6 * ip['log_three_lines_sanitize_on_error_no_flush']['median']:.1f} us")
    print("Throughput under a stream of reports (offered: target rate, sent rate in brackets;"
          " decisions/s: packets received / (last receipt - first send); age: send of a report"
          " to receipt of its packet; CPU: the controller's CPU seconds per wall second and "
          "per decision):")
    print("| strategy | offered /s | sent | received by controller | stale | lost uplink | "
          "packets (lost downlink) | decisions/s | age median | age p99 | decision median | "
          "controller CPU | CPU per decision |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name in SCENARIOS:
        for ph in out[name]["throughput"]:
            offered = "flood" if ph["offered_rate"] is None else f"{ph['offered_rate']:g}"
            age = ph["age"] or {"median": float("nan"), "p99": float("nan")}
            dec = ph["decision"]["median"] if ph["decision"] else float("nan")
            print(f"| {name} | {offered} ({ph['sent_rate']:.0f}) | {ph['sent']} | "
                  f"{ph['controller_received']} | {ph['stale']} | {ph['lost_in_socket']} | "
                  f"{ph['packets']} ({ph['packets_lost_downlink']}) | "
                  f"{ph['decisions_per_s']:.0f} | {1e3 * age['median']:.2f} ms | "
                  f"{1e3 * age['p99']:.2f} ms | {1e6 * dec:.0f} us | "
                  f"{100 * ph['controller_cpu_share']:.0f} % | "
                  f"{1e6 * ph['controller_cpu_per_decision_s']:.0f} us |")
    f = out["periodic"]["flood_without_log"]
    print(f"periodic flood without --log: sent {f['sent']}, packets {f['packets']}, "
          f"{f['decisions_per_s']:.0f} decisions/s, age median {1e3 * f['age']['median']:.1f} ms, "
          f"controller CPU {100 * f['controller_cpu_share']:.0f} %, "
          f"{1e6 * f['controller_cpu_s'] / max(f['packets'], 1):.0f} us per packet")
    for name in SCENARIOS:
        g = out[name]["forged_flood"]
        print(f"{name} forged flood (wrong key): sent {g['sent']}, dropped by the controller "
              f"{g['controller_dropped']} ({1e6 * g['controller_cpu_per_drop_s']:.0f} us CPU "
              f"and {g['log_bytes_per_drop']:.0f} log bytes per drop, "
              f"{g['log_bytes'] / g['wall_s'] / 1e6:.2f} MB/s of log)")
    for name in SCENARIOS:
        m = out[name]["controller_memory"]
        print(f"{name} controller RSS {m['rss_kib_after_startup']} -> {m['rss_kib_end']} KiB "
              f"over {m['decisions']} decisions ({m['bytes_per_decision']:.0f} B per decision)")


if __name__ == "__main__":
    main()
