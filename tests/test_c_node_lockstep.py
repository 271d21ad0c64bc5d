"""The generated C plant node in lockstep with the Python plant node (issue 31).

For each example scenario whose node can be generated, the compiled core (ctypes on
``libapmpc_node.so``) and the Python side of ``apmpc plant`` -- the envelope checks of
:class:`apmpc.net.secure.Opener`, :func:`apmpc.loop.wire.decode`, the "unexpected" and
"invalid" checks of :class:`apmpc.net.plant.PlantProcess` and :class:`PlantNode` driven as
:class:`apmpc.loop.engine.PlantLoop` drives it -- receive the same datagrams, the same
measurements (the scenario's model propagated exactly under the Python node's law) on the
same clock.  The scenario's own controller answers the reports over a seeded lossy, delaying
channel that also duplicates and reorders packets (retries, fallbacks, late and stale
packets), and bad traffic is mixed in: forged, replayed, truncated, wrong envelope version,
wrong wire version, wrong plant id, from the future, oversized, answering no report, invalid
for the plant, a report sent to the plant, a stale packet.

Checked at every step: the sealed reports are bit-identical, the applied inputs agree to
1e-12 relative, the next wake-up times agree, every datagram meets the same fate; at the end,
the books (reports, retries, packets, stale packets, measurements, drops by reason) are equal.
Skipped, with the reason, without a C compiler.
"""

from __future__ import annotations

import heapq
import math
import random
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from apmpc.errors import InputError
from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.engine import ModelDrive
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.protocol import ControlPacket, SampleAndHold, StateReport, packet_problem
from apmpc.loop.wire import DecodeError, decode, encode
from apmpc.net.secure import KeyRing, Opener, Rejected, Sealer
from apmpc.nodegen import generate_node, node_spec
from apmpc.nodegen.generate import PLANS, RULES
from apmpc.nodegen.host import CNode, build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

EPOCH = 1.9e9            # wall = EPOCH + t: both nodes' Unix clock
KEY = b"0123456789abcdef0123456789abcdef"
_EPS = 1e-10
# (example, scenario seconds run), each short; the other examples are in
# test_c_node_lockstep_more.py
EXAMPLES = [
    ("spring-mass-damper-periodic.toml", 4.0),
    ("cart-pendulum-self-triggered.toml", 4.0),          # Algorithm 3.1, tau_d = 0.1
    ("spring-mass-damper-event-triggered.toml", 4.0),    # RelativeErrorRule (2.3)
    ("spring-mass-damper-self-triggered.toml", 3.0),
    ("unstable-contractive-set.toml", 4.0),
    ("two-zone-setpoints.toml", 8.0),                    # setpoint offsets, capped rules
    ("three-state-multiple-discretizations.toml", 4.0),  # m = 2
    ("cart-pendulum-lossy.toml", 3.0),                   # periodic, tau_d compensated
    ("dc-motor.toml", 3.0),
    ("cart-wall-soft.toml", 3.0),
]


class PythonPlant:
    """The plant side of ``apmpc plant`` without its socket: what it does with a datagram,
    and one step of :class:`PlantLoop` (applied, settle, plan)."""

    def __init__(self, sc, spec, plant_id: int | None, session: int):
        strategy = sc.strategy
        self.wall = EPOCH
        self.n, self.m = sc.model.n, sc.model.m
        self.ledger = Ledger()
        box = strategy.plant_constraints.input_box()
        self.node = PlantNode(self.n, self.m, self.ledger, timeout=spec.timeout, backoff=2.0,
                              max_backoff=8.0, input_box=box,
                              sample_period=None if spec.estimator is None
                              else spec.estimator.period,
                              standing_faults=("disturbance",) if spec.standing_faults else ())
        ring = KeyRing(shared=KEY) if plant_id is None else KeyRing(plants={plant_id: KEY})
        self.opener = Opener(ring, clock=lambda: self.wall)
        self.sealer = Sealer(KEY, plant_id=plant_id, session=session, clock=lambda: self.wall)
        self.fates: Counter[str] = Counter()
        self.last_report = -1
        self.law = None
        self.t = 0.0
        self.started = False

    def on_datagram(self, data: bytes, t: float) -> str:
        self.wall = EPOCH + t
        fate = self._fate(data, t)
        self.fates[fate] += 1
        return fate

    def _fate(self, data: bytes, t: float) -> str:
        try:
            payload, _ = self.opener.open(data)
        except Rejected as exc:
            return exc.reason
        try:
            msg = decode(payload)
        except DecodeError:
            return "undecodable"
        if not isinstance(msg, ControlPacket) or msg.reply_to > self.last_report:
            return "unexpected"
        if packet_problem(msg, self.n, self.m, {}) is not None:
            return "invalid"
        self.ledger.packets_received += 1
        return "applied" if self.node.receive(msg, t) else "stale"

    def step(self, t: float, x: np.ndarray) -> tuple[np.ndarray, float, list[StateReport]]:
        node = self.node
        if self.law is not None and t > self.t + _EPS:
            node.applied(self.law.value(t, x))
        self.t = max(self.t, t)
        reports = []
        if not self.started:
            self.started = True
            reports.append(node.initial_report(t, x))
        while (report := node.act(t, x)) is not None:
            reports.append(report)
        law, t_law = node.law(t)
        self.law = law
        if reports:
            self.last_report = reports[-1].seq
        return (np.asarray(law.value(t, x), float), max(min(t_law, node.next_action()), t),
                reports)

    def seal(self, report: StateReport, t: float) -> bytes:
        self.ledger.reports_sent += 1
        return self.sealer.seal(encode(report), sent_at=EPOCH + t)


class Network:
    """The controller of the scenario behind a seeded channel: reports lost with probability
    ``loss``, answered after a random delay, packets lost, duplicated and reordered."""

    def __init__(self, sc, plant_id: int | None, seed: int, loss: float):
        self.controller = ControllerNode(sc.strategy, Ledger())
        self.sealer = Sealer(KEY, plant_id=plant_id, session=0xC0FFEE,
                             clock=lambda: math.nan)
        self.rng = random.Random(seed)
        self.loss = loss
        self.base = sc.strategy.base_interval
        self.queue: list[tuple[float, int, bytes]] = []
        self.order = 0
        self.delivered: list[bytes] = []
        self.packets: list[ControlPacket] = []

    def push(self, t: float, datagram: bytes) -> None:
        heapq.heappush(self.queue, (t, self.order, datagram))
        self.order += 1

    def send(self, report: StateReport) -> None:
        rng = self.rng
        if rng.random() < self.loss:
            return
        t_arr = report.t + rng.uniform(0.0, 0.3) * self.base
        packet = self.decide(report, t_arr)
        if packet is None or rng.random() < self.loss:
            return
        self.packets.append(packet)
        datagram = self.sealer.seal(encode(packet), sent_at=EPOCH + t_arr)
        t_plant = t_arr + rng.uniform(0.0, 0.3) * self.base
        self.push(t_plant, datagram)
        if rng.random() < 0.1:                     # a duplicate, later (replayed)
            self.push(t_plant + rng.uniform(0.0, 1.0) * self.base, datagram)

    def decide(self, report: StateReport, t: float) -> ControlPacket | None:
        """The packet that answers ``report`` (the scenario's controller)."""
        return self.controller.receive(report, t)

    def next_arrival(self) -> float:
        return self.queue[0][0] if self.queue else math.inf

    def due(self, t: float) -> list[bytes]:
        out = []
        while self.queue and self.queue[0][0] <= t + _EPS:
            out.append(heapq.heappop(self.queue)[2])
        self.delivered += out
        return out


def bad_datagrams(net: Network, plant: PythonPlant, plant_id: int | None, t: float,
                  rng: random.Random) -> list[tuple[str, bytes]]:
    """One datagram of every bad kind (name, bytes), sealed now."""
    wall = EPOCH + t
    n, m = plant.n, plant.m
    template = net.packets[-1] if net.packets else None
    good = (encode(template) if template is not None else
            encode(ControlPacket(t, SampleAndHold(np.zeros((1, m)), [0.1]),
                                 net.controller.strategy.failure_packet(t, np.zeros(n))
                                 .next_report, reply_to=0)))
    seal = lambda payload, **kw: net.sealer.seal(payload, sent_at=kw.get("at", wall))  # noqa: E731
    other = Sealer(b"another key, 32 bytes long......", plant_id=plant_id, session=99)
    wrong_id = Sealer(KEY, plant_id=(plant_id or 0) + 5, session=98)
    v1 = Sealer(KEY, plant_id=None, session=97)
    out = [
        ("forged", other.seal(good, sent_at=wall)),
        ("truncated-tag", seal(good)[:-1]),
        ("truncated-header", seal(good)[:30]),
        ("wrong-wire-version", seal(good[:2] + b"\x07" + good[3:])),
        ("wrong-plant-id", wrong_id.seal(good, sent_at=wall)),
        ("from-the-future", seal(good, at=wall + 100.0)),
        ("oversized", b"AN" + bytes(16384)),
        ("random-bytes", rng.randbytes(rng.randrange(1, 200))),
        ("truncated-payload", seal(good[:-3])),
        ("report", seal(encode(StateReport(plant.last_report + 1, t, np.zeros(n))))),
        ("answers-no-report", seal(encode(ControlPacket(
            t, SampleAndHold(np.zeros((1, m)), [0.1]), net.controller.strategy
            .failure_packet(t, np.zeros(n)).next_report, reply_to=plant.last_report + 3)))),
        ("invalid-for-the-plant", seal(encode(ControlPacket(
            t, SampleAndHold(np.zeros((1, m + 1)), [0.1]), net.controller.strategy
            .failure_packet(t, np.zeros(n)).next_report, reply_to=max(plant.last_report, 0))))),
    ]
    bad = bytearray(seal(good))
    bad[2] = 9
    out.append(("wrong-envelope-version", bytes(bad)))
    if plant_id is not None:
        out.append(("shared-key-envelope", v1.seal(good, sent_at=wall)))
    if net.delivered:
        out.append(("replayed", net.delivered[-1]))
    if template is not None:                      # the packet again, freshly sealed: stale
        out.append(("stale", seal(good)))
    return out


def run_lockstep(path: Path, duration: float, tmp: Path, *, plant_id: int | None, seed: int,
                 loss: float = 0.1, every_kind: bool = False, network: type = Network,
                 max_payload: int | None = None) -> tuple[dict, Counter, int, PythonPlant]:
    """Drive both nodes over ``duration`` (``every_kind``: the node generated for every plan
    and rule; ``network``: who answers the reports; ``max_payload``: the node's packet
    buffer, default sized from the scenario's first decision)."""
    sc = load_scenario(path)
    spec = node_spec(sc, max_payload=max_payload)
    if every_kind:
        spec = replace(spec, plans=tuple(PLANS), rules=tuple(RULES))
    generate_node(sc, tmp, spec=spec)
    lib = build(tmp, "shared")
    n, m = sc.model.n, sc.model.m
    py = PythonPlant(sc, spec, plant_id, session=0x5EED)
    c = CNode(lib, n, m, KEY, plant_id=plant_id, session=0x5EED, wall=EPOCH)
    net = network(sc, plant_id, seed, loss)
    strategy = sc.strategy
    drive = ModelDrive(sc.model, sc.x0, np.asarray(strategy.Q, float),
                       np.asarray(strategy.R, float), sc.output_step, sc.disturbance, {},
                       sc.reltol, targets=strategy.target_schedule())
    rng = random.Random(seed + 1)
    bad_times = sorted(rng.uniform(0.1, duration) for _ in range(4))
    t, x, steps = 0.0, drive.x, 0
    while True:
        for datagram in net.due(t):
            assert c.on_datagram(datagram, t, EPOCH + t) == py.on_datagram(datagram, t), t
        while bad_times and bad_times[0] <= t + _EPS:
            bad_times.pop(0)
            for name, datagram in bad_datagrams(net, py, plant_id, t, rng):
                fate_c = c.on_datagram(datagram, t, EPOCH + t)
                assert fate_c == py.on_datagram(datagram, t), (name, t)
                assert name == "stale" or fate_c not in ("applied", "stale"), name
        u_py, t_py, reports = py.step(t, x)
        u_c, t_c = c.step(t, x)
        np.testing.assert_allclose(u_c, u_py, rtol=1e-12, atol=1e-300, err_msg=f"t = {t}")
        assert t_c == pytest.approx(t_py, rel=1e-12, abs=1e-12), t
        for report in reports:
            assert c.poll(EPOCH + t) == py.seal(report, t), (t, report)
            net.send(report)
        assert c.poll(EPOCH + t) is None
        steps += 1
        if t >= duration - _EPS:
            break
        t_next = min(t_py, net.next_arrival(), bad_times[0] if bad_times else math.inf,
                     duration)
        drive.set_law(t, py.law)
        x = drive.advance(t_next)
        t = max(t, t_next)
    return c.ledger(), Counter(py.fates), steps, py


def check_books(cled: dict, fates: Counter, py: PythonPlant) -> None:
    pled = py.ledger
    for k in ("reports_sent", "report_retries", "packets_received", "packets_stale",
              "measurements"):
        assert cled[k] == getattr(pled, k), k
    assert {k: v for k, v in cled["rx"].items() if v} == dict(fates)


@pytest.mark.parametrize(("example", "duration"), EXAMPLES, ids=[e for e, _ in EXAMPLES])
def test_c_node_is_the_python_node_on_the_wire(example, duration, tmp_path):
    """Bit-identical reports, the same inputs (1e-12) and the same fate of every datagram,
    good and bad, under the shared key (envelope version 1)."""
    cled, fates, steps, py = run_lockstep(EXAMPLES_DIR / example, duration, tmp_path,
                                          plant_id=None, seed=31)
    check_books(cled, fates, py)
    assert steps > 10 and cled["reports_sent"] >= 3
    for reason in ("unauthenticated", "malformed", "out-of-window", "oversized", "replayed",
                   "undecodable", "unexpected", "invalid", "unknown-plant", "stale"):
        assert fates[reason] > 0, reason


def test_numpy_sum_of_the_hold_times(tmp_path):
    """SampleAndHold.length is numpy's pairwise sum: the C node's sum is bit-identical for
    every length 0-300."""
    import ctypes
    sc = load_scenario(EXAMPLES_DIR / "spring-mass-damper-periodic.toml")
    generate_node(sc, tmp_path, max_payload=4096)
    lib = ctypes.CDLL(str(build(tmp_path, "shared")))
    lib.apmpc_sum.argtypes = [ctypes.c_void_p, ctypes.c_size_t]
    lib.apmpc_sum.restype = ctypes.c_double
    rng = np.random.default_rng(5)
    for size in range(301):
        a = rng.uniform(0.001, 1.0, size) * 10.0 ** rng.integers(-3, 3, size)
        assert lib.apmpc_sum(a.ctypes.data, size) == float(np.sum(a)), size


def test_codegen_node_writes_the_sources_and_refuses_in_one_line(tmp_path):
    """``apmpc codegen-node``: the sources of a scenario's node; a scenario whose node cannot
    be generated yet (a named nonlinear local controller at the plant: the unicycle's dual
    mode) exits 2 with one line naming what is missing."""
    from typer.testing import CliRunner

    from apmpc.cli import app
    runner = CliRunner()
    out = tmp_path / "node"
    res = runner.invoke(app, ["codegen-node", "example:spring-mass-damper-periodic", "--out",
                              str(out)])
    assert res.exit_code == 0, res.output
    for name in ("apmpc_node.c", "apmpc_node.h", "apmpc_config.h", "sha256.c", "apmpc_model.c",
                 "node_posix.c", "node_board.c", "Makefile"):
        assert (out / name).is_file(), name
    assert "#define APMPC_N 2" in (out / "apmpc_config.h").read_text()
    dual = tmp_path / "unicycle-dual-mode.toml"
    dual.write_text((EXAMPLES_DIR / "unicycle-periodic.toml").read_text()
                    .replace('strategy = "periodic"', 'strategy = "adaptive-samples"\nN = 2\n'
                             'local_law = "unicycle"\n'
                             'region = {x_min = [-11, -6, -4], x_max = [11, 6, 4]}'))
    res = runner.invoke(app, ["codegen-node", str(dual), "--out", str(out)])
    assert res.exit_code == 2
    message = res.output.strip()
    assert "\n" not in message and message.startswith("error: controller.strategy:"), message
    with pytest.raises(InputError, match="local controllers at the plant \\(kappa\\)"):
        node_spec(load_scenario(dual))
