"""The compiled POSIX node (``apmpc-node`` of ``apmpc codegen-node``) against ``apmpc
controller`` over loopback UDP: a periodic scenario (Example 3.2, delta = 0.1), Algorithm 3.1
(Example 3.2 with the delay compensation of Remark 3.2, tau_d = 0.1), the event-triggered
rule (2.3) on the spring-mass-damper and output feedback (the DC motor's Kalman filter at the
node); the periodic run with a plant id (envelope version 2, the plant's own key in the
controller's ``--key-dir``).  The node's assumption watch: a controller killed mid-run stops it
(exit 1, one line), a controller that never answers is named once.

Each run's plant log is read by ``apmpc summarize`` (the books of both logs agree) and counts
the same transmissions as the simulated run of the scenario.  A run can differ from the
simulation only when the machine stalls the loop (a packet later than its start, a retry):
that is reported as a skip with the measured lateness, as tests/test_network.py does.  Every
wait is bounded and generous; nothing asserted depends on the machine's speed.  Skipped, with
the reason, without a C compiler.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from apmpc.net import new_key_file, summarize
from apmpc.nodegen import generate_node
from apmpc.nodegen.host import build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

STARTUP = 60.0
PLANT_ID = 18446744073709551615            # the largest plant id
# (example, scenario seconds, time scale, with a plant id: envelope version 2, --key-dir)
RUNS = [
    ("cart-pendulum-periodic.toml", 3.0, 1.0, True),
    ("cart-pendulum-self-triggered.toml", 6.0, 1.0, False),
    ("spring-mass-damper-event-triggered.toml", 3.0, 0.2, False),   # timeout 0.01 s = 50 ms
    ("dc-motor-encoder.toml", 2.0, 1.0, False),        # output feedback: the Kalman filter
]
# delay bounds given to runs whose example has none: without one (tau_d = 0) every packet
# starts at its report, so any answer is late, by the machine's delay, and moves the run off
# the simulated one; with tau_d the packet starts tau_d after its report at the node as in
# the simulation, and a later answer is a stall of the machine, skipped with the figures
TAU_D = {"dc-motor-encoder.toml": 0.05}


def shortened(example: str, duration: float, tmp: Path) -> Path:
    """The example with ``[simulation] duration`` set, and a noise-free sensor: the node's
    simulated sensor draws its own noise sequence, not numpy's, so only without noise can its
    count of transmissions be compared with the simulation's (the estimator with noise is
    compared in lockstep by tests/test_c_node_estimator.py)."""
    text = (EXAMPLES_DIR / example).read_text(encoding="utf-8")
    text, count = re.subn(r"(?m)^duration\s*=.*$", f"duration = {duration!r}", text)
    assert count == 1
    text = re.sub(r"(?m)^(noise = \{ kind = \"uniform\", bound = )[0-9.e-]+", r"\g<1>0.0", text)
    if example in TAU_D:
        text = text.replace("[controller]\n", f"[controller]\ntau_d = {TAU_D[example]!r}\n", 1)
    path = tmp / example
    path.write_text(text, encoding="utf-8")
    return path


class Controller:
    """``apmpc controller`` on 127.0.0.1 (its port read from its first line)."""

    def __init__(self, scenario: Path, keys: list[str], log: Path):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "apmpc", "controller", str(scenario), "--listen",
             "127.0.0.1:0", *keys, "--log", str(log), "--idle-timeout", "90", "-q"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.err: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        deadline = time.monotonic() + STARTUP
        while True:
            m = re.search(r"listening on\s+(\S+):(\d+)", " ".join(self.err))
            if m:
                self.port = int(m.group(2))
                return
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                pytest.fail("the controller did not start:\n" + "".join(self.err))
            time.sleep(0.05)

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.err.append(line)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.mark.parametrize(("example", "duration", "time_scale", "plant_id"), RUNS,
                         ids=["periodic-plant-id", "algorithm-3.1", "event-triggered",
                              "kalman-filter"])
def test_compiled_node_against_apmpc_controller_counts_the_simulated_transmissions(
        example, duration, time_scale, plant_id, tmp_path):
    scenario = shortened(example, duration, tmp_path)
    sc = load_scenario(scenario)
    sim = sc.run()
    node_dir = tmp_path / "node"
    generate_node(sc, node_dir)
    exe = build(node_dir, "apmpc-node")
    if plant_id:                # the plant's own key, in the controller's --key-dir
        (tmp_path / "keys").mkdir(mode=0o700)
        key = new_key_file(tmp_path / "keys" / f"{PLANT_ID}.key")
        keys, ident = ["--key-dir", str(tmp_path / "keys")], ["--plant-id", str(PLANT_ID)]
    else:
        key = new_key_file(tmp_path / "key")
        keys, ident = ["--key-file", str(key)], []
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = Controller(scenario, keys, clog)
    try:
        run = subprocess.run([str(exe), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
                              str(key), "--time-scale", repr(time_scale), "--log", str(plog),
                              *ident], capture_output=True, text=True,
                             timeout=duration / time_scale + 60)
    finally:
        ctrl.stop()
    assert run.returncode == 0, run.stderr
    res = summarize(plog, clog)             # what `apmpc summarize PLOG --controller-log` reads
    led = res.ledger
    assert res.completed and not res.failures, res.failures
    assert led.reports_lost == 0 and led.packets_lost == 0
    end = [e for e in events(plog) if e["event"] == "end"][-1]
    assert end["ledger"]["reports_sent"] == led.reports_sent
    assert end["ledger"]["packets_received"] == led.packets_received
    assert not any(end["dropped"].values()), end["dropped"]
    assert events(plog)[0]["plant_id"] == (PLANT_ID if plant_id else None)
    late = [(p["seq"], p["t"] - p["start"]) for p in events(plog)
            if p["event"] == "packet" and not p.get("late") and p["t"] > p["start"] + 1e-9]
    if led.report_retries or (late and sc.strategy.tau_d > 0):
        worst = max((d for _, d in late), default=0.0)
        pytest.skip(f"the machine stalled the loop: {len(late)} packets arrived after their "
                    f"start, the latest by {worst:.3f} scenario s, {led.report_retries} "
                    f"retries; largest lag {end['max_lag'] * 1e3:.0f} ms")
    assert led.reports_sent == sim.ledger.reports_sent
    assert led.packets_received == sim.ledger.packets_received
    assert led.bytes_up == sim.ledger.bytes_up and led.bytes_down == sim.ledger.bytes_down
    assert res.metrics["transmissions"] == sim.metrics["transmissions"]


def test_a_controller_killed_mid_run_stops_the_c_node_with_one_line_and_exit_1(tmp_path):
    """As ``apmpc plant``: the controller stops answering at t ~ 3 and never comes back; after
    --silence (10 s of scenario time, 2.5 s of wall time at scale 4: a margin against a stalled
    machine, which must not fake the fault before the kill) the node stops with exit 1 and one
    line naming the silence, and its log's end event records the fault that ``apmpc
    summarize`` reads."""
    scenario = shortened("spring-mass-damper-periodic.toml", 60.0, tmp_path)
    node_dir = tmp_path / "node"
    generate_node(load_scenario(scenario), node_dir)
    exe = build(node_dir, "apmpc-node")
    key = new_key_file(tmp_path / "key")
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = Controller(scenario, ["--key-file", str(key)], clog)
    proc = subprocess.Popen([str(exe), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
                             str(key), "--time-scale", "4", "--log", str(plog), "--silence",
                             "10"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)
    try:
        deadline = time.monotonic() + STARTUP
        while not (plog.exists() and any(e["event"] == "report" and e["t"] >= 3.0
                                         for e in events(plog))):
            assert proc.poll() is None and time.monotonic() < deadline, "no report at t = 3"
            time.sleep(0.05)
    finally:
        ctrl.stop()                                  # the controller is gone
    try:
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    stopped = [line for line in err.splitlines() if line.startswith("stopped:")]
    assert len(stopped) == 1 and stopped[0].startswith(
        "stopped: the controller has not answered for"), err
    print(stopped[0])
    end = events(plog)[-1]
    assert end["event"] == "end" and not end["completed"] and end["t"] < 60.0
    assert "has not answered" in end["assumptions"]["fault"]["reason"]
    assert any(e["event"] == "fault" and e["action"] == "stop" for e in events(plog))
    res = summarize(plog)
    assert res.metrics["assumptions"]["kept"] is False
    assert res.failures[0]["reason"].startswith("stopped: the controller has not answered")


def test_a_controller_that_never_answers_is_named_once(tmp_path):
    """Nobody answers on the controller's port: after its first 3 reports (and 1 s) the node
    says once, on stderr and in its log, whom it expected and what to check; it ends its run
    (no packet: the initial input throughout) and the end event says so."""
    import socket
    scenario = shortened("spring-mass-damper-periodic.toml", 3.0, tmp_path)
    node_dir = tmp_path / "node"
    generate_node(load_scenario(scenario), node_dir)
    exe = build(node_dir, "apmpc-node")
    key = new_key_file(tmp_path / "key")
    plog = tmp_path / "plant.jsonl"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as deaf:   # bound, never read
        deaf.bind(("127.0.0.1", 0))
        port = deaf.getsockname()[1]
        run = subprocess.run([str(exe), "--controller", f"127.0.0.1:{port}", "--key-file",
                              str(key), "--log", str(plog), "--on-fault", "continue"],
                             capture_output=True, text=True, timeout=60)
    notices = [line for line in run.stderr.splitlines() if "no answer" in line]
    assert notices and len(notices) == 1, run.stderr
    assert re.fullmatch(rf"warning: no answer from 127\.0\.0\.1:{port} after \d+ reports: is the "
                        r"controller running, and does it use the same key\?", notices[0])
    log = events(plog)
    assert next(e for e in log if e["event"] == "no-answer")["reports"] >= 3
    end = log[-1]
    assert end["event"] == "end" and end["no_packet"]
    assert "no packet received" in end["failures"][-1]["reason"]
