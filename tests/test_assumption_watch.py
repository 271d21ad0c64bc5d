"""The plant's watch over the assumptions of a real-time loop (apmpc.loop.watch), and the
plant process that uses it: a loop that degrades says so, a loop whose controller is gone
stops with one line and exit 1, and a loop on a starved machine either converges or says what
broke -- never diverges or ends unconverged without a word.

The watch is tested on scenario times given by the test (no clock).  The network tests assert
nothing that depends on how fast the machine is: either outcome of a race is checked for what
it must say."""

from __future__ import annotations

import multiprocessing
import time
from pathlib import Path

import numpy as np
import pytest
from test_network import (
    STARTUP,
    ControllerThread,
    events,
    of,
    runner,
    scenario_file,
    wait_for,
)

from apmpc.cli import app
from apmpc.loop.protocol import ControlPacket, ReportAt, SampleAndHold
from apmpc.loop.watch import AssumptionWatch, WatchSettings
from apmpc.net import new_key_file, summarize
from apmpc.scenario.loading import load_scenario


def _settings(**kw):
    base = {"tau_d": 0.1, "loss_up": 0.0, "loss_down": 0.0, "timeout": 0.2, "silence": 2.0}
    return WatchSettings(**{**base, **kw})


def _packet(reply_to: int, t: float, start: float | None = None) -> ControlPacket:
    return ControlPacket(t=t, schedule=SampleAndHold([[0.0]], [0.5]),
                         next_report=ReportAt(t + 0.5), start=start, reply_to=reply_to,
                         seq=reply_to)


def _watch(**kw):
    said: list[str] = []
    return AssumptionWatch(_settings(**kw), np.array([1.0, 0.0]), warn=said.append), said


def test_a_loop_within_its_assumptions_keeps_them():
    """Round trips within tau_d, packets before their start: nothing to say."""
    watch, said = _watch()
    for k in range(5):
        t = 0.5 * k
        watch.report_sent(t, k, "scheduled")
        watch.packet_arrived(t + 0.05, _packet(k, t, start=t + 0.1))
        assert watch.check(t + 0.05, np.array([0.5, 0.0]), False) is None
    assert said == [] and watch.kept
    assert watch.summary(2.5)["round_trip"]["max"] == pytest.approx(0.05)
    assert watch.closing_line(2.5).startswith("assumptions kept: 5 exchanges")


def test_round_trips_over_tau_d_and_late_packets_are_warned_with_their_levers():
    """The first time, then each time the count doubles: 1, 2, 4, 8 of 10."""
    watch, said = _watch()
    for k in range(10):
        t = 0.5 * k
        watch.report_sent(t, k, "scheduled")
        watch.packet_arrived(t + 0.15, _packet(k, t, start=t + 0.1))   # 0.05 s late
    trips = [s for s in said if s.startswith("round trip")]
    late = [s for s in said if s.startswith("packet")]
    assert len(trips) == len(late) == 4
    assert "exceeds the strategy's tau_d = 0.1 s (1 of 1 exchanges)" in trips[0]
    assert "--time-scale" in trips[0] and "[controller] tau_d" in late[0]
    assert not watch.kept
    line = watch.closing_line(5.0)
    assert "round trip up to 0.15 s > tau_d = 0.1 s" in line and "10 late packets" in line


def test_retries_beyond_what_the_loss_explains_are_warned():
    """10 % loss each way leaves p = 19 % of reports unanswered: every other report a retry
    first exceeds r p + 3 sqrt(r p (1 - p)) + 2 at 13 retries among 26 reports (12.9); 12
    among 24 is still within it (12.3)."""
    watch, said = _watch(loss_up=0.1, loss_down=0.1)
    for k in range(16):
        watch.report_sent(k, 2 * k, "scheduled")
        watch.report_sent(k + 0.2, 2 * k + 1, "retry")
    assert watch.retries == 16
    assert len(said) == 1, said
    assert "13 retries among 26 reports, more than a loss of 19 % explains" in said[0]
    assert "[channel] timeout" in said[0]
    quiet, nothing = _watch(loss_up=0.1, loss_down=0.1)
    for k in range(16):
        quiet.report_sent(k, k, "retry" if k % 4 == 0 else "scheduled")
    assert nothing == []


def test_divergence_constraints_and_silence_are_faults():
    watch, _ = _watch()
    assert watch.check(0.0, np.array([5.0, 0.0]), False) is None
    reason = watch.check(0.1, np.array([11.0, 0.0]), False)
    assert reason is not None and "diverges" in reason and watch.fault["t"] == 0.1
    assert watch.check(0.2, np.array([100.0, 0.0]), False) is None     # declared once
    boxed = AssumptionWatch(_settings(), np.array([1.0, 0.0]),
                            state_rows=(np.array([[1.0, 0.0]]), np.array([2.0])))
    assert boxed.check(0.0, np.array([2.01, 0.0]), False) is None     # within 1 % of 2
    assert "violates its constraints by 0.1" in boxed.check(0.1, np.array([2.1, 0.0]), False)
    silent, _ = _watch()
    silent.report_sent(0.0, 0, "initial")
    silent.packet_arrived(0.05, _packet(0, 0.0, start=0.1))
    silent.report_sent(0.5, 1, "scheduled")
    assert silent.check(2.4, np.array([0.5, 0.0]), True) is None
    reason = silent.check(2.6, np.array([0.5, 0.0]), True)
    assert reason is not None and "has not answered for 2.1 s" in reason
    assert silent.fallback_time == pytest.approx(0.2)


def test_a_compute_time_over_its_share_of_tau_d_is_warned_and_keeps_the_assumptions():
    """The controller answers 0.06 s after each report left (its envelope's send time on the
    plant's clock), over the 50 % of tau_d = 0.1 s its compute may take, while the round trip
    (0.08 s) stays within tau_d: one line the first time and whenever the count doubles
    (1, 2, 4, 8 of 10), naming the figures and --time-scale; the guarantee's assumption (the
    round trip) holds, so the run keeps its assumptions and the closing line says the
    margin was eaten."""
    watch, said = _watch()
    for k in range(10):
        t = 0.5 * k
        watch.report_sent(t, k, "scheduled", left=t + 0.01)
        watch.packet_arrived(t + 0.08, _packet(k, t, start=t + 0.1), answered=t + 0.07)
    assert len(said) == 4, said
    assert said[0] == ("the controller answered 0.06 s (scenario time) after the report left, "
                       "60 % of tau_d = 0.1 s, more than the 50 % its compute time may take "
                       "(1 of 1 exchanges): lower --time-scale, or give the controller a "
                       "faster machine")
    assert "(8 of 8 exchanges)" in said[3]
    summary = watch.summary(5.0)
    assert watch.kept and summary["kept"]
    assert summary["compute"]["median"] == pytest.approx(0.06)
    assert summary["compute"]["source"] == "plant" and summary["compute_share"] == 0.5
    assert summary["compute"]["over_share"] == 10
    line = watch.closing_line(5.0)
    assert line.startswith("assumptions kept: 10 exchanges")
    assert "the controller's answer up to 0.06 s > 50 % of tau_d = 0.1 s" in line


def test_a_compute_time_within_its_share_or_without_a_delay_bound_is_not_warned():
    """0.03 s of the controller within 50 % of tau_d = 0.1 s; and with tau_d = 0 there is no
    share to compare with (a late packet says it instead): measured, not warned."""
    for tau_d, answer in ((0.1, 0.03), (0.0, 0.3)):
        watch, said = _watch(tau_d=tau_d)
        for k in range(4):
            t = float(k)
            watch.report_sent(t, k, "scheduled")
            watch.packet_arrived(t + answer + 0.01, _packet(k, t, start=t + 0.5),
                                 answered=t + answer)
        assert said == [], said
        assert watch.summary(4.0)["compute"]["max"] == pytest.approx(answer)


def test_an_answer_sent_outside_its_exchange_by_the_clocks_gives_no_compute_time():
    """Hosts whose clocks disagree: an answer 'sent' before its report left, or after it
    arrived, is no measure of the controller (counted, not used, not warned)."""
    watch, said = _watch()
    watch.report_sent(0.0, 0, "initial")
    watch.packet_arrived(0.05, _packet(0, 0.0, start=0.1), answered=-0.5)
    watch.report_sent(1.0, 1, "scheduled")
    watch.packet_arrived(1.05, _packet(1, 1.0, start=1.1), answered=1.5)
    summary = watch.summary(2.0)
    assert said == [] and summary["compute_unmeasured"] == 2
    assert summary["compute"]["median"] is None and summary["exchanges"] == 2


def test_the_plant_steps_are_measured_against_the_same_share():
    """The plant's own step (its wall time times the time scale, given here): 5 slow steps of
    0.2 s among 105 counted over the 50 % of tau_d = 0.1 s, the median and the largest
    reported; not warned (the plant's delays are inside the round trip it measures)."""
    watch, said = _watch()
    for _ in range(100):
        watch.plant_step(0.001)
    for _ in range(5):
        watch.plant_step(0.2)
    step = watch.summary(1.0)["plant_step"]
    assert step["over_share"] == 5 and said == [] and watch.kept
    assert step["median"] == pytest.approx(0.001) and step["max"] == pytest.approx(0.2)


def test_the_scale_of_a_setpoint_run_is_the_largest_step():
    """A setpoint step of 4 from a start 1 away: 10 times 4 is the divergence limit."""
    watch = AssumptionWatch(_settings(), np.array([1.0]),
                            targets=[{"t": 0.0, "x_s": [0.0]}, {"t": 5.0, "x_s": [4.0]}])
    assert watch.scale == pytest.approx(4.0)
    assert watch.check(6.0, np.array([-30.0]), False) is None
    assert watch.check(6.1, np.array([-40.0]), False) is not None


# ---- the plant process --------------------------------------------------------------------

@pytest.fixture
def key(tmp_path: Path) -> Path:
    return new_key_file(tmp_path / "key")


@pytest.mark.slow
def test_a_controller_killed_mid_run_stops_the_plant_with_one_line_and_exit_1(
        tmp_path: Path, key: Path) -> None:
    """The controller stops answering at t ~ 3 and never comes back: after --silence (10 s of
    scenario time, 2.5 s of wall time at scale 4: a margin against a stalled machine, which
    must not fake the fault before the kill) the plant stops (exit 1), its failure and
    closing line say the controller is silent, and the log's end event records the fault."""
    scenario = scenario_file(tmp_path, "smd", duration=60.0)
    clog, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    result: dict = {}

    def plant() -> None:
        result["res"] = runner.invoke(app, [
            "plant", str(scenario), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
            str(key), "--time-scale", "4", "--log", str(plog), "--silence", "10", "-q"])

    import threading
    thread = threading.Thread(target=plant)
    thread.start()
    try:
        wait_for("t = 3", lambda: [r for r in of(events(plog), "report") if r["t"] >= 3.0],
                 STARTUP)
    finally:
        ctrl.stop()                                  # the controller is gone
    thread.join(timeout=120)
    assert not thread.is_alive()
    res = result["res"]
    assert res.exit_code == 1, res.output
    assert "stopped: the controller has not answered for" in res.output
    closing = [line for line in res.output.splitlines() if line.startswith("assumptions")]
    assert len(closing) == 1 and closing[0].startswith("assumptions broken: fault at t =")
    end = of(events(plog), "end")[-1]
    assert not end["completed"] and "has not answered" in end["assumptions"]["fault"]["reason"]
    assert end["t"] < 60.0
    summary = summarize(plog)
    assert summary.metrics["assumptions"]["kept"] is False


def _hog(stop_at: float) -> None:        # pragma: no cover - runs in a child process
    while time.monotonic() < stop_at:
        sum(i * i for i in range(10000))


@pytest.mark.slow
def test_on_a_starved_machine_the_plant_converges_or_says_what_broke(
        tmp_path: Path, key: Path) -> None:
    """Example 3.2 under periodic MPC at time scale 20, plant and controller sharing the two
    cores with two busy processes: whatever the machine does, the plant either converges with
    its assumptions kept, or its closing line says what broke; it never diverges silently
    (a divergence is a fault that stops it, exit 1) and never ends unconverged without a
    word.  `apmpc summarize` of the run gives the round trip against tau_d, the late packets
    and the fallback time."""
    scenario = scenario_file(tmp_path, "periodic", duration=20.0)
    clog, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    ctx = multiprocessing.get_context("spawn")
    hogs = [ctx.Process(target=_hog, args=(time.monotonic() + 60.0,), daemon=True)
            for _ in range(2)]
    for h in hogs:
        h.start()
    ctrl = ControllerThread(scenario, key, clog)
    try:
        res = runner.invoke(app, [
            "plant", str(scenario), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
            str(key), "--time-scale", "20", "--log", str(plog), "-q"])
    finally:
        ctrl.stop()
        for h in hogs:
            h.terminate()
    closing = [line for line in res.output.splitlines() if line.startswith("assumptions")]
    assert len(closing) == 1, res.output
    summary = summarize(plog, clog)
    watch = summary.metrics["assumptions"]
    converged = summary.metrics["convergence_time"] is not None
    if watch["kept"]:
        assert closing[0].startswith("assumptions kept")
        assert converged or "did not converge" in closing[0]
    else:
        assert closing[0].startswith("assumptions broken")
        assert watch["warnings"] or watch["fault"] is not None
    if not converged:
        assert res.exit_code == 1 or "did not converge" in closing[0] or not watch["kept"]
    norms = np.linalg.norm(summary.x, axis=1)
    if norms.max() > 10.0 * np.linalg.norm(summary.x[0]):
        assert watch["fault"] is not None and res.exit_code == 1     # never silently
    # periodic MPC compensates no delay (tau_d = 0): every packet answers after its start,
    # and the summary says so with the figures
    assert watch["tau_d"] == 0.0 and watch["late_packets"] >= 1
    assert watch["round_trip"]["max"] > 0 and watch["fallback_time"] >= 0


@pytest.mark.slow
def test_a_controller_slow_against_the_time_scale_is_named_with_its_compute_time(
        tmp_path: Path, key: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Example 3.1 under periodic MPC compensating tau_d = 0.2, its controller made slow: every
    decision sleeps 50 ms of wall time, 0.25 s of scenario time at --time-scale 5, over the
    50 % of tau_d its compute may take.  The plant says so in one line naming the figures and
    --time-scale (rate-limited: the first time and whenever the count doubles), and
    `apmpc summarize` reports the compute time next to the round trip -- from the
    controller's log (its decision times times the time scale) and as the plant measured it
    (the answer's departure less the report's).  Only lower bounds are asserted: a loaded
    machine makes the controller slower still, never faster."""
    scenario = scenario_file(tmp_path, "smd", duration=20.0, extra="tau_d = 0.2\n")
    strategy = type(load_scenario(scenario).strategy)
    decide = strategy.decide

    def slow(self, t, x):
        time.sleep(0.05)
        return decide(self, t, x)

    monkeypatch.setattr(strategy, "decide", slow)
    clog, plog = tmp_path / "controller.jsonl", tmp_path / "plant.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        runner.invoke(app, ["plant", str(scenario), "--controller", f"127.0.0.1:{ctrl.port}",
                            "--key-file", str(key), "--time-scale", "5", "--log", str(plog),
                            "-q", "--on-fault", "continue"])
    finally:
        ctrl.stop()
    summary = summarize(plog, clog)
    watch = summary.metrics["assumptions"]
    assert watch["exchanges"] >= 1, watch
    said = [w["text"] for w in of(events(plog), "warning")
            if w["text"].startswith("the controller answered")]
    assert 1 <= len(said) <= 2 + np.log2(watch["exchanges"]), said
    assert "of tau_d = 0.2 s, more than the 50 % its compute time may take" in said[0]
    assert "lower --time-scale" in said[0]
    assert watch["compute"]["source"] == "controller log"
    assert watch["compute"]["median"] >= 0.25 and watch["compute"]["p99"] >= 0.25
    assert watch["compute_at_plant"]["max"] >= 0.25       # the same clock: the sleep's share
    assert watch["round_trip"]["max"] >= 0.25 and watch["tau_d"] == 0.2
    assert watch["plant_step"]["median"] is not None
