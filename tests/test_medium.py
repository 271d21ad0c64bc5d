"""Many loops on one shared medium (issue 15): the MACs, the channel's accounting, the loops'
guarantees on it, and the number of loops that fit."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest

from apmpc.errors import InputError
from apmpc.loop.medium import CSMA, TDMA, PriorityMAC
from apmpc.scenario.capacity import capacity, loops_fit
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario, scenario_from_dict
from apmpc.scenario.network_file import _network, load_network

NETWORK = EXAMPLES_DIR / "networks" / "ten-motors.toml"


def _submit(medium, items):
    """Submit (t, loop, size, deadline) items in time order, letting the MAC act before each;
    returns the messages."""
    out = []
    for t, loop, size, deadline in items:
        medium.advance(t)
        out.append(medium.submit(t, loop, "up", None, size, deadline))
    medium.advance(math.inf)
    return out


def test_tdma_gives_each_loop_its_slots() -> None:
    """Loop i transmits only in its own slots [k F + i s, k F + i s + s), one message per slot,
    first in first out, never before it was submitted; the delay stays within F + s while a
    loop has at most one message queued."""
    medium = TDMA(capacity=10000.0, loops=3, slot=0.01)
    rng = np.random.default_rng(1)
    items = sorted((float(t), int(rng.integers(3)), int(rng.integers(20, 90)), 0.0)
                   for t in rng.uniform(0, 2.0, 60))
    msgs = _submit(medium, items)
    frame = medium.frame
    for m in msgs:
        assert m.t_start >= m.t_submit - 1e-12
        phase = (m.t_start - m.loop * medium.slot) / frame
        assert abs(phase - round(phase)) < 1e-9                 # at the start of its slot
        assert m.t_end <= m.t_start + medium.slot + 1e-12       # within it
    for loop in range(3):
        own = [m for m in msgs if m.loop == loop]
        starts = [m.t_start for m in own]
        assert starts == sorted(starts)                          # FIFO
        assert len(set(np.round(starts, 9))) == len(starts)      # one per slot
    single = TDMA(capacity=10000.0, loops=4, slot=0.01)
    lone = _submit(single, [(0.0123 * k + 0.1 * k, k % 4, 50, 0.0) for k in range(12)])
    assert max(m.t_end - m.t_submit for m in lone) <= single.worst_case_delay() + 1e-12


def test_tdma_refuses_a_datagram_longer_than_its_slot() -> None:
    medium = TDMA(capacity=1000.0, loops=2, slot=0.01)
    with pytest.raises(InputError) as err:
        medium.submit(0.0, 0, "up", None, 50, 0.0)
    assert err.value.key == "slot" and "longer than the slot" in str(err.value)


def test_priority_mac_serves_the_most_urgent_first() -> None:
    """While the medium is busy, messages queue; each time it frees, the smallest deadline
    goes next (ties by arrival), without preemption."""
    medium = PriorityMAC(capacity=1000.0, loops=4)
    msgs = _submit(medium, [(0.0, 0, 100, 5.0),       # occupies [0, 0.1)
                            (0.01, 1, 100, 3.0), (0.02, 2, 100, 1.0), (0.03, 3, 100, 2.0),
                            (0.04, 0, 100, 1.0)])
    order = [m.seq for m in sorted(msgs, key=lambda m: m.t_start)]
    assert order == [0, 2, 4, 3, 1]
    starts = sorted(m.t_start for m in msgs)
    assert starts == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4])   # back to back, no overlap


def test_csma_collisions_drop_both_and_a_busy_medium_defers() -> None:
    """With a backoff window of one slot, two messages submitted in the same slot start
    together and are both lost; a message submitted while the medium is busy waits until it is
    free (and is then delivered)."""
    medium = CSMA(capacity=1000.0, loops=3, slot=0.001, window=1, seed=0)
    a = medium.submit(0.0, 0, "up", None, 50, 0.0)
    b = medium.submit(0.0, 1, "up", None, 50, 0.0)
    medium.advance(0.0)
    assert a.outcome == b.outcome == "collision" and a.t_arrival is None
    c = medium.submit(0.06, 2, "up", None, 50, 0.0)       # free again at 0.05: sent at once
    d = medium.submit(0.0605, 0, "up", None, 50, 0.0)     # busy until 0.11: deferred
    medium.advance(math.inf)
    assert c.outcome == d.outcome == "delivered"
    assert d.t_start >= c.t_end - 1e-12


@pytest.fixture(scope="module")
def ten_motors():
    net = load_network("example:ten-motors")
    assert net.source == str(NETWORK)
    return net, net.run()


def test_channel_accounting(ten_motors) -> None:
    """The bytes carried in any second stay within the capacity; per loop, sent = delivered +
    lost + collisions + dropped, the medium carried exactly the bytes of the loop's ledger, and
    the loop's books balance (sent = received + lost in both directions)."""
    net, run = ten_motors
    ch = run.channel
    stats_bytes = [row["bytes"] for row in ch["per_loop"]]
    assert ch["utilisation"]["max"] <= 1.0 + 1e-9
    assert ch["max_bytes_per_second"] <= net.capacity * (1 + 1e-9)
    for row, res, nbytes in zip(ch["per_loop"], run.results, stats_bytes, strict=True):
        assert row["sent"] == row["delivered"] + row["lost"] + row["collisions"] \
            + row["dropped"]
        assert res.ledger.balanced()
        assert nbytes == res.ledger.bytes_up + res.ledger.bytes_down
        assert row["sent"] == res.ledger.reports_sent + res.ledger.packets_sent
    assert ch["lost"] > 0                                  # the 2 % loss did act


def test_bytes_per_second_never_exceed_a_saturated_channel() -> None:
    """Overloaded (periodic MPC on a channel for a few loops): the medium queues, drops and
    misses deadlines, but never carries more than its capacity in any second."""
    net = load_network(NETWORK)
    net.capacity, net.mac, net.tau_d, net.duration = 4000.0, "priority", 0.0, 3.0
    run = net.run(count=6, strategy="periodic")
    ch = run.channel
    assert ch["utilisation"]["max"] <= 1.0 + 1e-9
    assert ch["utilisation"]["max"] >= 0.95                      # it is saturated
    # the most bytes in any window of one second, at every position (not only whole seconds)
    assert 0.95 * 4000.0 <= ch["max_bytes_per_second"] <= 4000.0 * (1 + 1e-9)
    ok, broke = loops_fit(run)
    assert not ok and broke


def test_theorem_3_1_holds_on_every_loop_when_tau_d_covers_the_tdma_delay(ten_motors) -> None:
    """Ten Algorithm 3.1 loops on TDMA with tau_d = 2 (F + s) (Remark 3.2): no packet arrives
    after its start, so each loop runs as designed: at every decision of every loop the chosen
    cost decreases, J*_{i_k} <= J*_{i_{k-1}} - gamma F (Theorem 3.1), the loops converge and
    keep |u| <= 5 and the state box."""
    _, run = ten_motors
    assert run.channel["late"] == 0 and run.channel["deadline_misses"] == 0
    for res in run.results:
        assert res.completed and not res.failures
        assert res.metrics["convergence_time"] is not None
        assert res.metrics["max_constraint_violation"] <= 1e-9
        tau = res.settings["strategy"]["tau_d"]
        assert tau == pytest.approx(2 * (0.05 + 0.005))
        prev = None
        for d in res.decisions:
            c = d["certificate"]
            assert "theorem_3_1_violation" not in c
            if prev is not None:
                assert c["cost"] <= prev["cost"] - 0.5 * prev["stage_cost"] \
                    + 1e-9 * max(1.0, prev["cost"])
            prev = c


def test_one_loop_on_an_ample_medium_is_the_simulated_loop() -> None:
    """One loop, no loss, a capacity so large that airtime vanishes: the shared-medium runner
    reproduces the single-loop simulator exactly (report times, trajectory, cost)."""
    net = load_network(NETWORK)
    net.capacity, net.channel_table, net.tau_d = 1e15, {}, 0.0
    net.mac = "priority"
    run = net.run(count=1)
    sim = load_scenario(EXAMPLES_DIR / "dc-motor.toml").run()
    res = run.results[0]
    assert res.report_times == pytest.approx(sim.report_times, abs=1e-9)
    np.testing.assert_allclose(res.x[-1], sim.x[-1], atol=1e-9)
    assert res.metrics["cost"] == pytest.approx(sim.metrics["cost"], rel=1e-9)


def test_capacity_finds_the_largest_count_that_fits_on_every_seed() -> None:
    """The search's answer fits on both seeds and the next count does not, on at least one;
    at a count that fits every loop of every seed meets the criterion (completed, violation
    <= 1e-6, no deadline miss, at most 10 % on the fallback, converged within 2x its own
    single-loop time on an ideal channel), and no theorem check is violated with no fault."""
    net = load_network(NETWORK)
    net.capacity, net.slot, net.duration = 8000.0, 0.04, 4.0
    out = capacity(net, ["multiple-discretizations"], 2, 5, seeds=2)["multiple-discretizations"]
    runs = {r["count"]: r for r in out["runs"]}
    best = out["fits"]
    assert {2, 4} <= set(runs) and len(runs) == 3               # doubling, then bisection
    assert 2 <= best < 5 and runs[best]["fits"] and out["first_failure"]["count"] == best + 1
    assert not all(c["fits"] for c in runs[best + 1]["cells"])
    for r in out["runs"]:
        assert [c["seed"] for c in r["cells"]] == [0, 1]
        assert r["fits"] == all(c["fits"] for c in r["cells"])
        for cell in r["cells"]:
            for row in cell["loops"] if r["fits"] else ():
                assert row["completed"] and row["max_constraint_violation"] <= 1e-6
                assert row["deadline_misses"] == 0 and row["fallback_share"] <= 0.1
                assert row["convergence_time"] <= 2 * row["reference_convergence_time"]
    assert out["theorem_checks"]["held"] > 0 and out["theorem_checks"]["violated_no_fault"] == 0
    first, second = (c["loops"] for c in runs[best]["cells"])
    assert [r["reference_convergence_time"] for r in first] \
        != [r["reference_convergence_time"] for r in second]    # the seeds jitter x0 apart


def test_a_run_seed_draws_the_losses_and_the_jitter_afresh() -> None:
    """Seed 0 is the file as it is; another seed gives other initial states and other losses,
    the same every time it is run."""
    net = load_network(NETWORK)
    net.duration, net.channel_table["loss"] = 1.0, 0.3
    plain = net.run(count=2)
    zero, one, again = (net.run(count=2, seed=k) for k in (0, 1, 1))
    x0 = [[r.settings["x0"] for r in run.results] for run in (plain, zero, one, again)]
    assert x0[0] == x0[1] and x0[2] == x0[3] and x0[1][1:] != x0[2][1:]
    assert x0[1][0] == x0[2][0]                           # the first copy is not jittered
    lost = [[row["lost"] for row in run.channel["per_loop"]] for run in (zero, one, again)]
    assert lost[1] == lost[2] and lost[0] != lost[1]


def test_fallback_time_is_the_time_from_a_schedules_end_to_the_next_packet() -> None:
    """Algorithm 3.1 with tau_d = 0 on a channel of 10 ms each way: every packet but the first
    arrives 20 ms after the end of the schedule before it, so the plant is on its fallback
    law 20 ms per decision (the initial input before the first packet is not the fallback)."""
    data = _data_of(EXAMPLES_DIR / "dc-motor.toml")
    data["channel"], data["controller"]["tau_d"] = {"delay": 0.01}, 0.0
    res = scenario_from_dict(data, base=EXAMPLES_DIR).run()
    times = [d["t"] for d in res.decisions]
    assert len(times) > 5
    assert res.metrics["fallback_time"] == pytest.approx(
        sum(min(0.02, res.settings["duration"] - t) for t in times[1:]), abs=1e-9)
    assert load_scenario(EXAMPLES_DIR / "dc-motor.toml").run().metrics["fallback_time"] == 0.0


def _data_of(path) -> dict:
    import tomllib
    return tomllib.loads(path.read_text())


def _data() -> dict:
    return _data_of(NETWORK)


@pytest.mark.parametrize(("edit", "key"), [
    (lambda d: d["channel"].pop("capacity"), "[channel] capacity"),
    (lambda d: d["channel"].update(mac="aloha"), "[channel] mac"),
    (lambda d: d["channel"].pop("slot"), "[channel] slot"),
    (lambda d: d["channel"].update(mac="priority", tau_d="mac"), "[channel] tau_d"),
    (lambda d: d.update(loop=[]), "[[loop]]"),
    (lambda d: d["loop"][0].update(strategy="magic"), "[[loop]] 1 strategy"),
    (lambda d: d["loop"][0].update(colour="red"), "[[loop]] 1 colour"),
    (lambda d: d.update(extra=1), "extra"),
])
def test_bad_network_files(edit, key) -> None:
    data = copy.deepcopy(_data())
    edit(data)
    with pytest.raises(InputError) as err:
        _network(data, str(NETWORK), NETWORK.parent)
    assert err.value.key == key, err.value


def test_bytes_per_window_against_a_brute_force_count() -> None:
    """The sliding-window maximum of the bytes carried equals a brute-force scan over a fine
    grid of window positions (to the grid's resolution)."""
    medium = PriorityMAC(capacity=1000.0, loops=2)
    rng = np.random.default_rng(4)
    _submit(medium, sorted((float(t), 0, int(rng.integers(10, 200)), 0.0)
                           for t in rng.uniform(0, 5.0, 40)))
    got = medium.stats.bytes_per_window(1.0)
    intervals = medium.stats.busy_intervals()
    grid = np.arange(-1.0, 6.0, 1e-3)
    brute = max(sum(max(0.0, min(b, s + 1.0) - max(a, s)) for a, b in intervals)
                for s in grid) * 1000.0
    assert brute <= got + 1e-6 and got <= brute + 2 * 1e-3 * 1000.0


def test_cli_network_and_capacity(tmp_path) -> None:
    """`apmpc network` prints every loop and the channel, writes the JSON (per loop results,
    the channel's statistics) and the figure; `apmpc capacity` writes its answer and its bar
    chart; bad options are exit 2 with one line."""
    import json

    from typer.testing import CliRunner

    from apmpc.cli import app
    runner = CliRunner()
    out, png = tmp_path / "n.json", tmp_path / "n.png"
    res = runner.invoke(app, ["network", "example:ten-motors", "--json", str(out), "--plot",
                              str(png)])
    assert res.exit_code == 0, res.output
    assert "dc-motor#10" in res.output and "deadline misses 0" in res.output
    doc = json.loads(out.read_text())
    assert len(doc["loops"]) == 10 and doc["channel"]["mac"] == "tdma"
    assert png.stat().st_size > 10_000
    net = tmp_path / "small.toml"
    net.write_text(NETWORK.read_text().replace("count = 10", "count = 1")
                   .replace('"../dc-motor.toml"', f'"{EXAMPLES_DIR / "dc-motor.toml"}"')
                   .replace("duration = 6.0", "duration = 3.0"))
    cap, bars = tmp_path / "c.json", tmp_path / "c.png"
    res = runner.invoke(app, ["capacity", str(net), "--strategies", "periodic",
                              "--loops", "1:1", "--seeds", "2", "--workers", "2", "--json",
                              str(cap), "--plot", str(bars)])
    assert res.exit_code == 0, res.output
    assert "theorem checks over every run tried" in res.output
    answer = json.loads(cap.read_text())["strategies"]["periodic"]   # ran on Dask
    assert 0 <= answer["fits"] <= 1 and answer["runs"]
    for run in answer["runs"]:
        assert [c["seed"] for c in run["cells"]] == [0, 1]
        assert {"convergence_ratio", "cost_ratio", "fallback_share", "theorem_checks"} <= set(run)
    assert bars.stat().st_size > 5_000
    for args, key in ((["capacity", str(net), "--loops", "5:2"], "--loops"),
                      (["capacity", str(net), "--strategies", "magic"], "--strategies"),
                      (["capacity", str(net), "--seeds", "0"], "--seeds"),
                      (["network", str(tmp_path / "none.toml")], "no such file")):
        res = runner.invoke(app, args)
        assert res.exit_code == 2, res.output
        assert key in res.output and "\n" not in res.output.strip()
