"""The assumption watch of the compiled POSIX node (``apmpc-node``; apmpc.loop.watch is the
Python node's): its faults and its timing of the loop.

* A state that diverges (||x - x_s|| over 10 times the run's scale) or leaves its hard
  constraints (by more than the tolerance) stops the node, as it stops ``apmpc plant``: exit 1,
  one line "stopped: REASON" on stderr, the fault in the log's ``fault`` and ``end`` events,
  where ``apmpc summarize`` reads it.  With ``--on-fault continue`` the fault is logged and
  warned once and the run goes on.  The plants here are open-loop unstable and nobody answers
  their reports (a bound socket that is never read), so they drift away under the initial
  input u = 0: the faults do not depend on the machine's speed, only on the model.
* The controller's share of every exchange, from the report's departure to the answer's
  authenticated send time (the round trip less the downlink), and the node's own steps, in
  scenario time: a controller made slow (every decision sleeps 50 ms of wall time, 0.25 s of
  scenario time at ``--time-scale 5``, over the 50 % of tau_d = 0.2 s its compute may take) is
  warned in one line naming the figures and ``--time-scale``, and the end event's
  ``assumptions.compute`` holds the figures.  Only lower bounds are asserted: a loaded machine
  makes the controller slower still, never faster.

Skipped, with the reason, without a C compiler.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from test_network import ControllerThread, scenario_file

from apmpc.net import new_key_file, summarize
from apmpc.nodegen import generate_node
from apmpc.nodegen.host import build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")


def events(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


@pytest.fixture(scope="module")
def nodes(tmp_path_factory) -> Callable[[str], Path]:
    """The built ``apmpc-node`` of an example (6 s of scenario time), by name, built once."""
    built: dict[str, Path] = {}

    def node(example: str) -> Path:
        if example not in built:
            d = tmp_path_factory.mktemp("node")
            text = (EXAMPLES_DIR / example).read_text(encoding="utf-8")
            text, count = re.subn(r"(?m)^duration\s*=.*$", "duration = 6.0", text)
            assert count == 1
            (d / example).write_text(text, encoding="utf-8")
            generate_node(load_scenario(d / example), d)
            built[example] = build(d, "apmpc-node")
        return built[example]

    return node


def unanswered_run(exe: Path, tmp: Path, *options: str
                   ) -> tuple[subprocess.CompletedProcess, list[dict], Path]:
    """``exe`` whose reports nobody answers: (the run, its log, the log's path)."""
    key = new_key_file(tmp / "key")
    plog = tmp / "plant.jsonl"
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as deaf:   # bound, never read
        deaf.bind(("127.0.0.1", 0))
        run = subprocess.run([str(exe), "--controller", f"127.0.0.1:{deaf.getsockname()[1]}",
                              "--key-file", str(key), "--log", str(plog), *options],
                             capture_output=True, text=True, timeout=120)
    return run, events(plog), plog


def stopped_lines(stderr: str) -> list[str]:
    return [line for line in stderr.splitlines() if line.startswith("stopped:")]


def test_a_diverging_state_stops_the_c_node_with_one_line_and_exit_1(nodes, tmp_path):
    """x' = [[0, 1], [-2, 3]] x (eigenvalues 1 and 2) from x0 = (1, -1) under u = 0 leaves
    10 times the run's scale ||x0|| = 1.41 within a second of scenario time, long before the
    controller's silence (at least 5 s) would stop the run."""
    run, log, plog = unanswered_run(nodes("unstable-self-triggered.toml"), tmp_path)
    assert run.returncode == 1, run.stderr
    stopped = stopped_lines(run.stderr)
    assert len(stopped) == 1 and stopped[0].startswith(
        "stopped: the state diverges: ||x - x_s|| = "), run.stderr
    assert "over 10 times the run's scale 1.41" in stopped[0]
    print(stopped[0])
    fault = next(e for e in log if e["event"] == "fault")
    assert fault["action"] == "stop" and fault["t"] < 2.0
    end = log[-1]
    assert end["event"] == "end" and not end["completed"] and end["t"] == fault["t"]
    assert end["assumptions"]["fault"] == {"t": fault["t"], "reason": fault["reason"]}
    assert stopped[0] == f"stopped: {fault['reason']}"
    x_end = [e for e in log if e["event"] == "sample"][-1]["x"]
    assert np.linalg.norm(x_end) > 10 * np.sqrt(2)          # it did diverge
    res = summarize(plog)
    assert res.metrics["assumptions"]["kept"] is False
    assert res.failures[0]["reason"] == stopped[0]


@pytest.mark.parametrize("on_fault", ["stop", "continue"])
def test_a_violated_state_constraint_stops_the_c_node_or_is_warned_once(on_fault, nodes,
                                                                         tmp_path):
    """x' = [[0, 1], [0.6, -0.3]] x (eigenvalue 0.64) from x0 = (1, -0.5) under u = 0 leaves
    its box |x_i| <= 3 after some 4 s of scenario time (1 s of wall time at --time-scale 4),
    before it leaves 10 times its scale: stopped with exit 1 and one line, or with
    ``--on-fault continue`` logged, warned once, and the run goes on to its end (6 s)."""
    options = ["--time-scale", "4", "--on-fault", on_fault]
    if on_fault == "continue":
        options += ["--silence", "1000"]
    run, log, plog = unanswered_run(nodes("unstable-contractive-set.toml"), tmp_path, *options)
    faults = [e for e in log if e["event"] == "fault"]
    assert len(faults) == 1 and faults[0]["action"] == on_fault
    reason = faults[0]["reason"]
    assert reason.startswith("the state violates its constraints by "), reason
    end = log[-1]
    assert end["event"] == "end" and end["assumptions"]["fault"]["reason"] == reason
    if on_fault == "stop":
        assert run.returncode == 1, run.stderr
        assert stopped_lines(run.stderr) == [f"stopped: {reason}"], run.stderr
        assert not end["completed"] and end["t"] == faults[0]["t"]
        assert summarize(plog).failures[0]["reason"] == f"stopped: {reason}"
    else:
        assert run.returncode == 0, run.stderr
        assert not stopped_lines(run.stderr)
        going_on = [line for line in run.stderr.splitlines() if "going on" in line]
        assert going_on == [f"warning: fault (going on, --on-fault continue): {reason}"]
        assert end["completed"] and end["t"] == pytest.approx(6.0)
    print(reason)


def test_a_slow_controller_is_timed_and_warned_by_the_c_node(tmp_path, monkeypatch):
    """Example 3.1 under periodic MPC compensating tau_d = 0.2, its controller (in this
    process) made slow: the node measures the controller's share of each exchange at 0.25 s of
    scenario time or more, over its 50 % of tau_d, and says so in one rate-limited line naming
    --time-scale; the share is at most the round trip, and the node's own steps are timed."""
    scenario = scenario_file(tmp_path, "smd", duration=6.0, extra="tau_d = 0.2\n")
    sc = load_scenario(scenario)
    generate_node(sc, tmp_path / "node")
    exe = build(tmp_path / "node", "apmpc-node")
    strategy = type(sc.strategy)
    decide = strategy.decide

    def slow(self, t, x):
        time.sleep(0.05)
        return decide(self, t, x)

    monkeypatch.setattr(strategy, "decide", slow)
    key = new_key_file(tmp_path / "key")
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        run = subprocess.run([str(exe), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
                              str(key), "--time-scale", "5", "--log", str(plog),
                              "--on-fault", "continue"], capture_output=True, text=True,
                             timeout=120)
    finally:
        ctrl.stop()
    log = events(plog)
    watch = log[-1]["assumptions"]
    assert watch["exchanges"] >= 1, (watch, run.stderr)
    said = [e["text"] for e in log if e["event"] == "warning"
            and e["text"].startswith("the controller answered")]
    assert 1 <= len(said) <= 2 + np.log2(watch["exchanges"]), said
    assert "of tau_d = 0.2 s, more than the 50 % its compute time may take" in said[0]
    assert "lower --time-scale" in said[0]
    assert [line for line in run.stderr.splitlines()
            if line.startswith("warning: the controller answered")] == [f"warning: {s}"
                                                                        for s in said]
    compute = watch["compute"]
    assert compute["source"] == "plant" and watch["compute_share"] == 0.5
    assert compute["median"] >= 0.25 and compute["p99"] >= 0.25
    assert compute["over_share"] >= 1
    assert compute["max"] <= watch["round_trip"]["max"] + 1e-9
    packets = [e for e in log if e["event"] == "packet"]
    assert all(p["answered"] <= p["arrived"] + 1e-9 for p in packets)
    step = watch["plant_step"]
    assert 0.0 <= step["median"] <= step["max"] and step["p99"] <= step["max"]
    assert summarize(plog, clog).metrics["assumptions"]["compute_at_plant"]["max"] >= 0.25
    print(f"compute median {compute['median']:.3g} s, max {compute['max']:.3g} s, round trip "
          f"max {watch['round_trip']['max']:.3g} s, {watch['exchanges']} exchanges; plant "
          f"step median {step['median'] * 1e6:.3g} us")
