"""Realistic channels of one loop (issue 15, part 1): Gilbert-Elliott bursty loss, trace replay,
reordering on or off, and the controller's computation delay on the downlink; their scenario
keys and bad input."""

from __future__ import annotations

import itertools
import math
import textwrap
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import apmpc
from apmpc._registry import BUILT_IN
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.loop.channel import Channel, default_timeout
from apmpc.loop.channel_models import (
    CHANNELS,
    Bernoulli,
    ConstantDelay,
    GilbertElliott,
    TraceModel,
    UniformDelay,
)
from apmpc.loop.plant_node import PlantNode
from apmpc.scenario import schema
from apmpc.scenario.loading import EXAMPLES_DIR, build_channels, scenario_from_dict

runner = CliRunner()
N_MESSAGES = 200_000
SIGMAS = 5.0


def _losses(ch: Channel, n: int = N_MESSAGES) -> np.ndarray:
    return np.array([ch.transmit(1e-3 * k) is None for k in range(n)])


def _runs(flags: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True, without a run cut by the end of the sequence."""
    d = np.diff(np.r_[0, flags.astype(int), 0])
    starts, ends = np.flatnonzero(d == 1), np.flatnonzero(d == -1)
    keep = ends < flags.size
    return (ends - starts)[keep]


# --- Gilbert-Elliott ------------------------------------------------------------------------

def test_gilbert_elliott_long_run_loss_rate_is_the_formula() -> None:
    """Over 200000 messages the fraction lost is pi_B loss_bad + pi_G loss_good, within 5
    standard errors of the Markov chain's sample mean.

    With lambda = 1 - p_gb - p_bg the state indicator has autocorrelation lambda^k, so the
    variance of the mean of the loss indicators is (E[l(S)(1 - l(S))] + pi_G pi_B (l_B -
    l_G)^2 (1 + lambda) / (1 - lambda)) / N; the start in G adds a bias of at most pi_B |l_B -
    l_G| / ((1 - lambda) N)."""
    p_gb, p_bg, l_g, l_b = 0.02, 0.25, 0.01, 0.6
    ch = Channel(loss_model="gilbert-elliott", p_gb=p_gb, p_bg=p_bg, loss_good=l_g,
                 loss_bad=l_b, seed=3)
    pi_b = p_gb / (p_gb + p_bg)
    pi_g = 1 - pi_b
    formula = pi_b * l_b + pi_g * l_g
    assert ch.stationary_loss == pytest.approx(formula, rel=1e-15)
    lam = 1 - p_gb - p_bg
    var = (pi_g * l_g * (1 - l_g) + pi_b * l_b * (1 - l_b)
           + pi_g * pi_b * (l_b - l_g) ** 2 * (1 + lam) / (1 - lam)) / N_MESSAGES
    bias = pi_b * abs(l_b - l_g) / ((1 - lam) * N_MESSAGES)
    rate = float(_losses(ch).mean())
    assert abs(rate - formula) <= SIGMAS * math.sqrt(var) + bias, (rate, formula, var)
    # and bursty: a Bernoulli channel of the same rate loses far fewer in a row
    assert ch.mean_burst_length == 4.0


def test_gilbert_elliott_bursts_last_1_over_p_bg() -> None:
    """With loss_bad = 1 and loss_good = 0 a run of consecutive losses is a sojourn in B:
    geometric, mean 1 / p_bg, standard deviation sqrt(1 - p_bg) / p_bg; the mean of the
    bursts of 200000 messages lies within 5 standard errors.  The loss rate is pi_B."""
    p_gb, p_bg = 0.05, 0.2
    ch = Channel(loss_model="gilbert-elliott", p_gb=p_gb, p_bg=p_bg, loss_good=0.0,
                 loss_bad=1.0, seed=4)
    assert ch.mean_burst_length == pytest.approx(1 / p_bg)
    lost = _losses(ch)
    bursts = _runs(lost)
    se = math.sqrt(1 - p_bg) / p_bg / math.sqrt(bursts.size)
    assert abs(bursts.mean() - 1 / p_bg) <= SIGMAS * se, (bursts.mean(), se, bursts.size)
    pi_b = p_gb / (p_gb + p_bg)
    assert ch.stationary_loss == pytest.approx(pi_b)
    # the good-state sojourns between bursts are geometric too, mean 1 / p_gb
    gaps = _runs(~lost)[1:]
    assert abs(gaps.mean() - 1 / p_gb) <= SIGMAS * math.sqrt(1 - p_gb) / p_gb / math.sqrt(
        gaps.size)


def test_gilbert_elliott_is_seeded_and_described() -> None:
    """The same seed gives the same losses and delays, another seed others; describe() states
    every setting."""
    kw = {"delay": (0.01, 0.05), "loss_model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.3,
          "loss_good": 0.05, "loss_bad": 0.9}
    runs = [[ch.transmit(0.1 * k) for k in range(2000)]
            for ch in (Channel(seed=7, **kw), Channel(seed=7, **kw), Channel(seed=8, **kw))]
    assert runs[0] == runs[1] != runs[2]
    desc = Channel(seed=7, **kw).describe()
    assert desc == {"delay": [0.01, 0.05], "loss_model": "gilbert-elliott", "p_gb": 0.1,
                    "p_bg": 0.3, "loss_good": 0.05, "loss_bad": 0.9,
                    "stationary_loss": pytest.approx(0.25 * 0.9 + 0.75 * 0.05),
                    "mean_burst_length": pytest.approx(1 / 0.3), "seed": 7, "reorder": True,
                    "compute_delay": 0.0}


def test_is_ideal_and_the_worst_delay() -> None:
    """is_ideal needs no delay, no computation delay and no possible loss; delay_max (which
    bounds the default timeout and tau_d) includes a numeric computation delay, a measured
    one is unknown in advance (delay_bounded False)."""
    assert Channel().is_ideal
    assert Channel(loss_model="gilbert-elliott", p_gb=0.0, p_bg=0.5).is_ideal  # never bad
    assert not Channel(loss_model="gilbert-elliott", p_gb=0.01, p_bg=0.5).is_ideal
    assert not Channel(compute_delay=0.1).is_ideal
    assert not Channel(compute_delay="measured").is_ideal
    down = Channel(delay=(0.01, 0.05), compute_delay=0.2)
    assert down.delay_max == pytest.approx(0.25) and down.delay_min == pytest.approx(0.21)
    assert down.transit_max == 0.05 and down.delay_bounded
    assert default_timeout(Channel(delay=0.1), down, 0.2) == pytest.approx(2 * 0.35)
    measured = Channel(delay=0.1, compute_delay="measured", compute_scale=3.0)
    assert not measured.delay_bounded and measured.delay_max == 0.1
    assert measured.departure(1.0, 0.5) == 2.5 and down.departure(1.0, 0.5) == 1.2


def test_the_default_channel_draws_as_before() -> None:
    """Channel(delay, loss, seed) keeps its random stream: one uniform for the loss (when loss
    > 0), then one for the delay (when it is random), as before issue 15."""
    ch = Channel(delay=(0.01, 0.05), loss=0.2, seed=1)
    rng = np.random.default_rng(1)
    for k in range(3000):
        lost = rng.uniform() < 0.2
        d = float(rng.uniform(0.01, 0.05))
        assert ch.transmit(0.1 * k) == (None if lost else 0.1 * k + d)
    assert Channel(delay=0.02, loss=0.1, seed=3).describe() == {
        "delay": 0.02, "loss_model": "bernoulli", "loss": 0.1, "seed": 3, "reorder": True,
        "compute_delay": 0.0}


# --- traces ---------------------------------------------------------------------------------

TRACE = """\
time,delay,lost
0.0,0.02,0
0.35,0.25,false
0.5,,1
0.8,0.013,true
1.1,0.0,0
"""


def test_trace_replays_exactly(tmp_path: Path) -> None:
    """A message sent at t takes the row with the largest time <= t (before the first row the
    first row); its delay and loss apply exactly."""
    path = tmp_path / "trace.csv"
    path.write_text(TRACE)
    ch = Channel(trace=path)
    rows = [(0.0, 0.02, False), (0.35, 0.25, False), (0.5, math.nan, True),
            (0.8, 0.013, True), (1.1, 0.0, False)]
    sends = [-1.0, 0.0, 0.1, 0.3499, 0.35, 0.4, 0.5, 0.79, 0.8, 1.0, 1.1, 7.0]
    row_of = [0, 0, 0, 0, 1, 1, 2, 2, 3, 3, 4, 4]
    for t, i in zip(sends, row_of, strict=True):
        _, d, lost = rows[i]
        assert ch.transmit(t) == (None if lost else t + d), (t, i)
    assert ch.delay_max == 0.25 and ch.delay_min == 0.0 and not ch.is_ideal
    desc = ch.describe()
    assert desc["trace"] == str(path) and desc["trace_rows"] == 5
    assert len(desc["trace_sha256"]) == 64
    # the same rows given in Python, columns in another order in a file
    assert Channel(trace=[r for r in rows if not r[2]]).transmit(0.4) == 0.4 + 0.25
    other = tmp_path / "other.csv"
    other.write_text("lost, time, delay\n0, 0, 0.1\n1, 1, 0.1\n")
    ch = Channel(trace=other)
    assert ch.transmit(0.5) == 0.6 and ch.transmit(1.5) is None


def test_a_scenario_trace_replays_in_the_closed_loop(tmp_path: Path) -> None:
    """A scenario's trace path is relative to the scenario file; in the closed loop every
    report reaches the controller exactly its row's delay after it was sent, and the reports
    sent in lost rows are never answered."""
    rows = [(0.1 * j, 0.01 + 0.004 * (j % 7), j % 9 == 4) for j in range(60)]
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "up.csv").write_text(
        "time,delay,lost\n" + "".join(f"{t!r},{d!r},{int(lo)}\n" for t, d, lo in rows))
    data = {**_example("spring-mass-damper-periodic"),
            "channel": {"uplink": {"trace": "up.csv"}}}
    data["simulation"] = {**data["simulation"], "duration": 5.0}
    sc = scenario_from_dict(data, source="s.toml", base=tmp_path / "sub")
    assert isinstance(sc.uplink.loss, TraceModel) and sc.uplink.delay is sc.uplink.loss
    assert isinstance(sc.downlink.loss, Bernoulli)
    assert sc.uplink.describe()["trace"] == str(tmp_path / "sub" / "up.csv")
    res = sc.run()
    assert res.completed and res.ledger.balanced()
    times = np.array([r[0] for r in rows])
    answered = set()
    for d in res.decisions:
        i = int(np.searchsorted(times, d["t"] + 1e-10, side="right")) - 1
        assert not rows[i][2]
        assert d["received_at"] == pytest.approx(d["t"] + rows[i][1], abs=1e-9)
        answered.add(d["t"])
    lost_sends = [t for t in res.report_times if rows[int(np.searchsorted(
        times, t + 1e-10, side="right")) - 1][2]]
    assert lost_sends and not answered & set(lost_sends)
    assert res.ledger.reports_lost == len(lost_sends)


# --- reordering -----------------------------------------------------------------------------

def test_reorder_false_never_overtakes() -> None:
    """With reorder = False the arrivals keep the sending order: they are exactly the running
    maximum of the arrivals of the same channel with reordering (same seed, same draws);
    with reorder = True a heavy random delay does reorder."""
    kw = {"delay": (0.0, 1.0), "loss": 0.1, "seed": 5}
    a, b = Channel(**kw), Channel(reorder=False, **kw)
    free = [a.transmit(0.01 * k) for k in range(5000)]
    kept = [b.transmit(0.01 * k) for k in range(5000)]
    assert [a is None for a in free] == [a is None for a in kept]
    free_a = np.array([a for a in free if a is not None])
    kept_a = np.array([a for a in kept if a is not None])
    assert np.any(np.diff(free_a) < 0)                   # reordered
    assert np.all(np.diff(kept_a) >= 0)                  # never overtakes
    assert np.array_equal(kept_a, np.maximum.accumulate(free_a))
    sends = 0.01 * np.array([k for k, a in enumerate(kept) if a is not None])
    assert np.all(kept_a - sends <= 1.0 + 1e-12)         # still within delay_max


def test_reordering_never_applies_an_older_packet_over_a_newer_one(monkeypatch) -> None:
    """A closed loop over a heavy random delay (0 to 0.8 s each way, retries every 0.05 s)
    reorders packets; the plant drops the stale ones (ledger.packets_stale > 0) and every
    packet it applies answers a newer report, has a newer sequence number and a newer
    measurement time than the one applied before."""
    received: list[tuple[int, bool]] = []
    applied: list[tuple[int, int, float, float]] = []
    receive, activate = PlantNode.receive, PlantNode._activate

    def logged_receive(self, packet, t):
        ok = receive(self, packet, t)
        received.append((packet.reply_to, ok))
        return ok

    def logged_activate(self, packet, t):
        applied.append((packet.reply_to, packet.seq, packet.t, t))
        activate(self, packet, t)

    monkeypatch.setattr(PlantNode, "receive", logged_receive)
    monkeypatch.setattr(PlantNode, "_activate", logged_activate)
    sc = apmpc.load_scenario("example:spring-mass-damper-periodic")
    sc.duration = 8.0
    sc.uplink = Channel(delay=(0.0, 0.8), seed=11)
    sc.downlink = Channel(delay=(0.0, 0.8), seed=12)
    sc.timeout = 0.05
    res = sc.run()
    assert res.completed and res.ledger.balanced()
    replies = [r for r, _ in received]
    assert any(b < a for a, b in itertools.pairwise(replies))   # reordered
    assert res.ledger.packets_stale > 0
    assert res.ledger.packets_stale == sum(not ok for _, ok in received)
    assert len(applied) >= 10
    for before, after in itertools.pairwise(applied):
        assert after[0] > before[0] and after[1] > before[1] and after[2] > before[2]
        assert after[3] >= before[3]
    newest = -1
    for reply, ok in received:                   # dropped exactly when not newer
        assert ok == (reply > newest)
        if ok:
            newest = reply


# --- computation delay ----------------------------------------------------------------------

def _example(name: str) -> dict:
    return tomllib.loads((EXAMPLES_DIR / f"{name}.toml").read_text())


def _departures(sc) -> list[float]:
    sent: list[float] = []
    transmit = sc.downlink.transmit

    def logged(t):
        sent.append(t)
        return transmit(t)

    sc.downlink.transmit = logged
    return sent


def test_a_fixed_compute_delay_delays_every_departure() -> None:
    """[channel] compute_delay = 0.03 (a downlink setting): every packet leaves exactly 0.03
    after its report reached the controller; the uplink is not delayed; the timeout covers
    the round trip."""
    data = {**_example("spring-mass-damper-periodic"), "channel": {"compute_delay": 0.03}}
    data["simulation"] = {**data["simulation"], "duration": 6.0}
    sc = scenario_from_dict(data)
    assert sc.uplink.compute_delay == 0.0 and sc.downlink.compute_delay == 0.03
    sent = _departures(sc)
    res = sc.run()
    assert res.completed and res.ledger.balanced()
    assert len(sent) == len(res.decisions) == res.ledger.packets_sent > 20
    for t, d in zip(sent, res.decisions, strict=True):
        assert t == d["received_at"] + 0.03
        assert d["received_at"] == d["t"]            # the uplink is ideal
    assert res.settings["timeout"] >= 2 * 0.03
    assert res.settings["downlink"]["compute_delay"] == 0.03


def test_a_measured_compute_delay_is_the_scaled_decision_time() -> None:
    """compute_delay = "measured", compute_scale = 20: departure - arrival is 20 times the
    decision's wall time, for every packet."""
    data = {**_example("spring-mass-damper-periodic"),
            "channel": {"downlink": {"compute_delay": "measured", "compute_scale": 20.0}}}
    data["simulation"] = {**data["simulation"], "duration": 4.0}
    sc = scenario_from_dict(data)
    sent = _departures(sc)
    res = sc.run()
    assert res.completed and res.ledger.balanced()
    assert len(sent) == len(res.decisions) > 10
    for t, d in zip(sent, res.decisions, strict=True):
        assert d["decision_time"] > 0
        assert t == d["received_at"] + 20.0 * d["decision_time"]
    assert res.settings["downlink"]["compute_scale"] == 20.0


def test_channel_keys_apply_per_direction() -> None:
    """[channel] keys set both directions (compute_delay the downlink only), the direction
    tables override them key by key, and the downlink's seed is the uplink's plus one."""
    up, down, _ = build_channels({"loss_model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.5,
                                  "reorder": False, "compute_delay": 0.01, "seed": 4,
                                  "uplink": {"p_bg": 0.25}})
    assert isinstance(up.loss, GilbertElliott) and isinstance(down.loss, GilbertElliott)
    assert (up.loss.p_bg, down.loss.p_bg, up.loss.p_gb, down.loss.p_gb) == (0.25, 0.5, 0.1, 0.1)
    assert not up.reorder and not down.reorder
    assert (up.compute_delay, down.compute_delay) == (0.0, 0.01)
    assert (up.seed, down.seed) == (4, 5)


def test_the_bursty_example_runs() -> None:
    """examples/spring-mass-damper-bursty.toml: Gilbert-Elliott loss, no reordering, 20 ms of
    computation; its settings are recorded."""
    sc = apmpc.load_scenario("example:spring-mass-damper-bursty")
    sc.duration = 10.0
    res = sc.run()
    assert res.completed and not res.failures and res.ledger.balanced()
    down = res.settings["downlink"]
    assert down["loss_model"] == "gilbert-elliott" and down["compute_delay"] == 0.02
    assert res.settings["uplink"]["compute_delay"] == 0.0
    assert down["stationary_loss"] == pytest.approx(0.03 / 0.28 * 0.6 + 0.25 / 0.28 * 0.01)


# --- one class per loss model and per delay model, on a registry ---------------------------

def test_every_built_in_model_is_a_registry_entry_whose_keys_the_schema_lists() -> None:
    """The built-in loss and delay models are entries of CHANNELS (registered as a plug-in's
    are), each key they take is a [channel] and a direction-table key of the schema, with a
    type, a default and a meaning."""
    builtin = {r.entry.name: r.entry for r in CHANNELS.registered() if r.origin == BUILT_IN}
    assert builtin.keys() == {"bernoulli", "gilbert-elliott", "trace", "constant", "uniform"}
    assert {n for n, e in builtin.items() if "loss" in e.roles} == {
        "bernoulli", "gilbert-elliott", "trace"}
    assert {n for n, e in builtin.items() if "delay" in e.roles} == {
        "constant", "uniform", "trace"}
    for entry in builtin.values():
        for key, spec in entry.keys.items():
            assert key in schema.keys("channel") and key in schema.keys("channel.uplink"), key
            assert spec.type and spec.default and spec.meaning, key
    assert {"loss_model", "delay_model"} <= set(schema.keys("channel.uplink"))


def test_a_channel_of_model_objects_draws_as_the_named_models() -> None:
    """Channel(loss=GilbertElliott(...), delay=UniformDelay(...)) is the channel that
    loss_model = "gilbert-elliott" and delay = [d_min, d_max] name: per message the loss model
    draws first (the transition, then the loss), then the delay model, on one stream."""
    named = Channel(delay=(0.01, 0.05), loss_model="gilbert-elliott", p_gb=0.2, p_bg=0.4,
                    loss_good=0.1, loss_bad=0.8, seed=9)
    composed = Channel(delay=UniformDelay((0.01, 0.05)), seed=9,
                       loss=GilbertElliott(p_gb=0.2, p_bg=0.4, loss_good=0.1, loss_bad=0.8))
    assert composed.describe() == named.describe()
    rng, bad = np.random.default_rng(9), False
    for k in range(3000):
        t = 0.01 * k
        bad = bad != (rng.random() < (0.4 if bad else 0.2))
        lost = rng.random() < (0.8 if bad else 0.1)
        d = float(rng.uniform(0.01, 0.05))
        expected = None if lost else t + d
        assert named.transmit(t) == composed.transmit(t) == expected
    with pytest.raises(InputError) as info:
        Channel(loss=Bernoulli(0.1), loss_model="bernoulli")
    assert info.value.key == "loss_model"


def test_delay_model_names_the_delay_model(tmp_path: Path) -> None:
    """delay_model is inferred from delay (a number: constant, a pair: uniform, a trace:
    trace) or named; a named model takes only its own keys, and a trace's losses go with a
    constant delay when delay_model says so."""
    up, down, _ = build_channels({"delay_model": "uniform", "delay": [0.02, 0.02],
                                  "downlink": {"delay_model": "constant", "delay": 0.03}})
    assert isinstance(up.delay, UniformDelay) and up.transit_max == 0.02
    assert isinstance(down.delay, ConstantDelay) and down.transit_max == 0.03
    for table, key, fragment in (
            ({"delay_model": "uniform", "delay": 0.01}, "[channel] delay", "[d_min, d_max]"),
            ({"delay_model": "uniform", "delay": [0.0, 0.1], "downlink": {"delay": 0.01}},
             "[channel.downlink] delay", "[d_min, d_max]"),
            ({"delay_model": "normal"}, "[channel] delay_model",
             "unknown delay model 'normal'; valid: trace, constant, uniform"),
            ({"delay_model": "bernoulli"}, "[channel] delay_model", "unknown delay model"),
            ({"loss_model": "constant"}, "[channel] loss_model", "unknown loss model"),
            ({"delay_model": "uniform"}, "[channel] delay", "is required by delay_model")):
        with pytest.raises(InputError) as info:
            build_channels(table)
        assert info.value.key == key and fragment in info.value.message, info.value
    rows = [(0.0, 0.5, False), (1.0, 0.5, True), (2.0, 0.5, False)]
    ch = Channel(loss_model="trace", delay_model="constant", trace=rows, delay=0.01)
    assert isinstance(ch.delay, ConstantDelay) and ch.transit_max == 0.01
    assert [ch.transmit(t) for t in (0.5, 1.5, 2.5)] == [0.51, None, 2.51]


# --- bad input ------------------------------------------------------------------------------

GOOD = """
name = "smd"

[plant]
model = "spring-mass-damper"

[cost]
Q = [[1, 0], [0, 1]]
R = [[0.1]]

[controller]
strategy = "periodic"
horizon = 5.0
delta = 0.2

[channel]
delay = 0.01

[simulation]
x0 = [1.0, 0.0]
duration = 1.0
"""

BAD_CHANNELS = [
    # (description, [channel] lines replacing "delay = 0.01", trace text, fragments)
    ("unknown loss model", 'loss_model = "markov"', None,
     ["[channel] loss_model", "valid: bernoulli, gilbert-elliott, trace", "'markov'"]),
    ("p_gb above 1", 'loss_model = "gilbert-elliott"\np_gb = 1.5\np_bg = 0.2', None,
     ["[channel] p_gb", "[0, 1]", "1.5"]),
    ("p_bg missing", 'loss_model = "gilbert-elliott"\np_gb = 0.1', None,
     ["[channel] p_bg", "is required"]),
    ("loss with gilbert-elliott", 'loss = 0.1\nloss_model = "gilbert-elliott"\np_gb = 0.1\n'
     'p_bg = 0.2', None, ["[channel] loss", "loss_model = 'bernoulli'",
                          "takes p_gb, p_bg, loss_good, loss_bad"]),
    ("never leaves the bad state", 'loss_model = "gilbert-elliott"\np_gb = 0.1\np_bg = 0',
     None, ["[channel] p_bg", "stay in the bad state"]),
    ("p_gb with bernoulli", "p_gb = 0.1", None, ["[channel] p_gb", "gilbert-elliott"]),
    ("missing trace file", 'trace = "nope.csv"', None,
     ["[channel] trace", "nope.csv", "not found"]),
    ("bad trace row", 'trace = "t.csv"', "time,delay,lost\n0,0.01,0\n0.5,fast,0\n",
     ["[channel] trace", "t.csv", "row 2 (line 3)", "column 'delay'", "'fast'"]),
    ("bad lost flag", 'trace = "t.csv"', "time,delay,lost\n0,0.01,maybe\n",
     ["[channel] trace", "t.csv", "row 1 (line 2)", "column 'lost'", "0, 1, true or false"]),
    ("trace without header", 'trace = "t.csv"', "0,0.01,0\n",
     ["[channel] trace", "t.csv", "line 1", "header"]),
    ("trace times not increasing", 'trace = "t.csv"', "time,delay,lost\n0,0.01,0\n0,0.02,0\n",
     ["[channel] trace", "row 2", "column 'time'", "increase strictly"]),
    ("negative trace delay", 'trace = "t.csv"', "time,delay,lost\n0,-0.01,0\n",
     ["[channel] trace", "row 1", "column 'delay'", ">= 0"]),
    ("trace with a delay", 'delay = 0.01\ntrace = "t.csv"', "time,delay,lost\n0,0.01,0\n",
     ["[channel] delay", "delay_model = 'constant' or 'uniform'",
      "the delay model is 'trace'"]),
    ("compute delay in the uplink", "[channel.uplink]\ncompute_delay = 0.01", None,
     ["[channel.uplink] compute_delay", "belongs to the downlink", "[channel.downlink]"]),
    ("compute delay text", 'compute_delay = "slow"', None,
     ["[channel] compute_delay", '"measured"', "'slow'"]),
    ("compute scale without measured", "compute_scale = 2.0", None,
     ["[channel] compute_scale", "measured"]),
    ("reorder not a boolean", "reorder = 1", None, ["[channel] reorder", "true or false"]),
]


@pytest.mark.parametrize(("what", "lines", "trace", "fragments"), BAD_CHANNELS,
                         ids=[b[0] for b in BAD_CHANNELS])
def test_bad_channel_input_exit_2(tmp_path: Path, what: str, lines: str, trace: str | None,
                                  fragments: list[str]) -> None:
    """Each bad channel entry gives exit 2 and one line naming the file and the key (and for a
    trace its file, row and column)."""
    text = textwrap.dedent(GOOD).replace("delay = 0.01", lines, 1)
    path = tmp_path / "scenario.toml"
    path.write_text(text)
    if trace is not None:
        (tmp_path / "t.csv").write_text(trace)
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2, (what, res.output, res.exception)
    message = res.output.strip()
    assert "\n" not in message.replace("\r", ""), message
    assert "Traceback" not in message and str(path) in message
    for frag in fragments:
        assert frag in message, (frag, message)


def test_the_python_constructor_checks_its_arguments(tmp_path: Path) -> None:
    """InputError keys are the parameter names."""
    cases = [({"loss_model": "gilbert-elliott", "p_gb": -0.1, "p_bg": 0.1}, "p_gb"),
             ({"loss_model": "gilbert-elliott", "p_gb": 0.1, "p_bg": 0.1, "loss_good": 1.0},
              "loss_good"),
             ({"trace": tmp_path / "none.csv"}, "trace"),
             ({"trace": [(0.0, 0.1, True)]}, "trace"),
             ({"reorder": "no"}, "reorder"),
             ({"compute_delay": -1.0}, "compute_delay"),
             ({"compute_delay": "measured", "compute_scale": 0.0}, "compute_scale")]
    for kwargs, key in cases:
        with pytest.raises(InputError) as info:
            Channel(**kwargs)
        assert info.value.key == key, kwargs


def test_a_channel_reused_for_several_runs_gives_each_the_same_losses() -> None:
    """simulate() resets its channels to their seeds: the second run on a channel does not
    depend on how many messages the first one sent."""
    from apmpc.models import cart_pendulum
    plant = cart_pendulum(m=1.0, M=5.0, l=2.0)
    limits = apmpc.Constraints(plant.n, plant.m, u_min=-10, u_max=10)

    def mpc() -> apmpc.PeriodicLinearMPC:
        return apmpc.PeriodicLinearMPC(plant, Q=np.eye(4), R=[[0.1]], horizon=5.0, delta=0.1,
                                       constraints=limits)

    lossy = Channel(loss=0.3, delay=(0.0, 0.02), seed=5)
    first = apmpc.simulate(plant, mpc(), [0.5, 0, 0, 0], 3.0, uplink=lossy)
    apmpc.simulate(plant, mpc(), [0.5, 0, 0, 0], 7.0, uplink=lossy)     # draws more
    again = apmpc.simulate(plant, mpc(), [0.5, 0, 0, 0], 3.0, uplink=lossy)
    assert first.ledger.reports_lost > 0
    assert again.ledger.as_dict() == first.ledger.as_dict()
    assert again.report_times == first.report_times
