"""Algorithm 3.2 with the delay compensation of Remark 3.2 (Problem 3.2 solved at the state
predicted at the packet's start) and its per-decision check of Theorem 3.2 (ii): eight unstable
loops on one TDMA channel, fault-free delayed channels, the decision itself, and the tau_d
that cannot keep the guarantee."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from apmpc import Constraints, ContractiveSetMPC, LinearModel, load_scenario, scenario_from_dict
from apmpc.errors import InfeasibleProblem, InputError
from apmpc.numerics.discretization import zoh
from apmpc.scenario.network_file import load_network

EXAMPLE = "example:unstable-contractive-set"


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("APMPC_CACHE_DIR", str(tmp_path / "cache"))


def _unstable(tau_d: float = 0.0, **kw) -> ContractiveSetMPC:
    sc = load_scenario(EXAMPLE)
    st = sc.strategy
    return ContractiveSetMPC(st.model, st.Q, st.R, delta=st.delta, M=kw.pop("M", st.M),
                             lam=st.lam, beta2=st.beta2, gamma2=st.gamma2,
                             constraints=st.constraints, contractive=st.cset, tau_d=tau_d, **kw)


def _eight_loops(tmp_path: Path, tau_d: str) -> object:
    """Eight copies of the unstable loop (x0 jittered by 30 %) on one 20 kB/s TDMA channel:
    5 ms slots, a 40 ms frame, 2 % loss."""
    path = tmp_path / f"eight-{tau_d}.toml"
    path.write_text(f"""
name = "eight-unstable"
duration = 20.0
[channel]
capacity = 20000
mac = "tdma"
slot = 0.005
tau_d = {tau_d}
loss = 0.02
seed = 1
[[loop]]
scenario = "{EXAMPLE}"
count = 8
jitter = 0.3
""")
    return load_network(path).run()


def _single_loop_time(x0: list[float]) -> float:
    """The loop's convergence time alone on an ideal channel (no delay compensation)."""
    data = copy.deepcopy(load_scenario(EXAMPLE).data)
    data["simulation"]["x0"] = x0
    t = scenario_from_dict(data).run().metrics["convergence_time"]
    assert t is not None
    return t


def test_eight_loops_on_one_tdma_channel_converge_within_twice_their_single_loop_time(
        tmp_path: Path) -> None:
    """With tau_d = 2 (F + s) = 90 ms (d = 1), every loop converges within 2x its single-loop
    time, keeps X and U and gets at most 10 % of its packets late; a violated check of
    Theorem 3.2 (ii) only ever follows a fault (a lost message).  Without the compensation
    almost every packet is late, and more loops fail to converge or converge later."""
    run = _eight_loops(tmp_path, '"mac"')
    bare = _eight_loops(tmp_path, "0")
    for res, row, res0, row0 in zip(run.results, run.channel["per_loop"], bare.results,
                                    bare.channel["per_loop"], strict=True):
        x0 = res.decisions[0]["x"]
        assert res.settings["strategy"]["tau_d"] == pytest.approx(0.09)
        assert res.settings["strategy"]["delay_steps"] == 1
        assert res.completed and not res.failures
        m = res.metrics
        assert m["convergence_time"] is not None
        assert m["convergence_time"] <= 2.0 * _single_loop_time(x0)
        assert m["max_constraint_violation"] <= 1e-6
        packets = len(res.decisions)
        assert row["late"] <= 0.1 * packets
        checks = m["theorem_checks"]
        assert checks["violated_no_fault"] == 0
        assert checks["held"] >= 0.8 * (packets - 1)
        # without compensation: a packet starts at its report's time, so every delayed one
        # is late and its plant runs the fallback (the clipped LQR law, which Theorem 3.2
        # does not cover) meanwhile: whatever the loop then does, the local law does it
        assert row0["late"] >= 0.5 * len(res0.decisions)
        assert row0["fallbacks"] >= 0.5 * len(res0.decisions)
        assert row["late"] < row0["late"]
        assert res0.metrics["fallback_time"] > 2.0 * m["fallback_time"]


@pytest.mark.parametrize("delay", [0.04, [0.0, 0.05]])
def test_theorem_3_2_holds_at_every_decision_on_a_fault_free_delayed_channel(delay) -> None:
    """A channel of constant or random delay within tau_d (its round trip, the default tau_d)
    and no loss: no fault, every decision's check of Theorem 3.2 (ii) holds (the first has
    nothing to check), the packets start d delta after their report and the next report
    comes (i_k + d) delta after it."""
    data = copy.deepcopy(load_scenario(EXAMPLE).data)
    data["channel"] = {"delay": delay, "seed": 3}
    sc = scenario_from_dict(data)
    st = sc.strategy
    assert st.tau_d == pytest.approx(2 * np.max(delay)) and st.d == 1
    res = sc.run()
    assert res.metrics["convergence_time"] is not None and not res.failures
    assert res.metrics["max_constraint_violation"] <= 1e-9
    checks = [d["certificate"]["theorem"] for d in res.decisions]
    assert checks[0]["holds"] is None
    assert all(c["holds"] for c in checks[1:]) and len(checks) > 5
    assert all(c["value"] <= c["bound"] * (1 + 1e-6) for c in checks[1:])
    assert all(not d["certificate"]["faults"] for d in res.decisions)
    assert res.metrics["theorem_checks"]["held"] == len(checks) - 1
    for a, b in zip(res.decisions, res.decisions[1:], strict=False):
        assert b["t"] == pytest.approx(a["t"] + (a["certificate"]["pattern"] + 1) * st.delta)
        # the value checked is the gauge at the predicted start, Psi_S(x_s,k) <= 1
        assert b["certificate"]["gauge_start"] == b["certificate"]["theorem"]["value"] <= 1


def test_the_delayed_decision_is_problem_3_2_at_the_predicted_start() -> None:
    """The packet starts at t + d delta and holds u*_{i+d}(x_s) of Problem 3.2 at the state
    predicted under the held input, x_s = A_{d delta} x + B_{d delta} u_held, for (i + d) delta;
    the patterns are capped at i + d <= M, and (3.43) compares eps_{i+d} with
    (eps_{1+d})^((i+d)/(1+d))."""
    d, tau_d = 3, 0.25
    st, plain = _unstable(tau_d), _unstable()
    assert st.d == d
    x = np.array([1.0, -0.5])
    first = st.decide(0.0, x)                 # the plant rests at u = 0 until it starts
    x = np.array([0.4, 0.3])
    u_held = st.last_input
    packet = st.decide(2.0, x)
    A_d, B_d = zoh(st.model.A, st.model.B, d * st.delta)
    x_s = A_d @ x + B_d @ u_held
    inputs, eps = plain.problem_3_2(x_s)
    cert = packet.certificate
    i_k = cert["pattern"]
    assert 1 <= i_k <= st.M - d
    assert set(cert["epsilons"]) == {str(i) for i in range(1, st.M - d + 1)
                                      if i + d in eps}
    for i, e in cert["epsilons"].items():
        assert e == pytest.approx(eps[int(i) + d], abs=1e-9)
    e1 = eps[1 + d]
    admissible = [i for i in range(1, st.M - d + 1) if i + d in eps
                  and eps[i + d] <= st.beta2 * e1 ** ((i + d) / (1 + d)) + 1e-9
                  and eps[i + d] <= st.gamma2 + 1e-12]
    assert i_k == max(admissible)
    assert packet.start == pytest.approx(2.0 + d * st.delta)
    assert packet.schedule.last_input() == pytest.approx(inputs[i_k + d], abs=1e-9)
    assert packet.interval() == pytest.approx((i_k + d) * st.delta)
    assert packet.next_report.report_time(2.0) == pytest.approx(2.0 + (i_k + d) * st.delta)
    assert cert["gauge_start"] == pytest.approx(float(st.S.gauge(x_s)))
    assert cert["theorem"]["bound"] == pytest.approx(
        first.certificate["epsilons"][str(first.certificate["pattern"])]
        * first.certificate["gauge_start"])


def test_tau_d_zero_sends_the_packets_of_algorithm_3_2() -> None:
    """tau_d = 0: no prediction, no start time, the hold i_k delta and the report at
    t + i_k delta; the certificate has no delay fields."""
    st = _unstable(0.0)
    packet = st.decide(0.0, np.array([1.0, -0.5]))
    inputs, _ = _unstable().problem_3_2(np.array([1.0, -0.5]))
    i_k = packet.certificate["pattern"]
    assert packet.start is None and st.d == 0
    assert packet.interval() == i_k * st.delta
    assert np.array_equal(packet.schedule.last_input(), inputs[i_k])
    assert "gauge_start" not in packet.certificate
    assert packet.certificate["theorem"]["holds"] is None


def test_a_first_prediction_outside_s_refuses_x0() -> None:
    """S promises nothing about the input held before the first packet (u = 0): a state of S
    whose prediction leaves S is refused with a message that says so."""
    st = _unstable(0.25)
    A_d, _ = zoh(st.model.A, st.model.B, st.d * st.delta)
    V = 0.999 * st.S.vertices
    x0 = V[np.argmax(st.S.gauge(V @ A_d.T))]
    assert st.S.gauge(x0) < 1 < st.S.gauge(A_d @ x0)
    with pytest.raises(InfeasibleProblem, match="predicted at the first packet's start"):
        st.decide(0.0, x0)


def test_a_tau_d_without_a_pattern_is_refused() -> None:
    """i + ceil(tau_d/delta) <= M leaves no pattern for tau_d >= M delta: refused, naming the
    largest tau_d that fits."""
    with pytest.raises(InputError, match=r"tau_d <= 0\.9 fits") as exc:
        _unstable(1.0, M=10)
    assert exc.value.key == "tau_d"


def test_a_tau_d_under_which_s_does_not_contract_is_refused() -> None:
    """An undamped oscillator with a weak input: S is 0.95-contractive for delta = 0.5, but
    no input held for 2.5 (a hold of d + 1 = 5 steps) brings every vertex of S back into
    0.95 S, so Lemma 3.4 fails under the compensation of tau_d = 2: refused, naming the
    largest tau_d under which it holds (1: a hold of 1.5)."""
    model = LinearModel([[0.0, 1.0], [-1.0, 0.0]], [[0.0], [1.0]])
    cons = Constraints(2, 1, u_min=-0.3, u_max=0.3, x_min=[-1.0, -1.0], x_max=[1.0, 1.0])
    kw = {"delta": 0.5, "M": 10, "lam": 0.95, "constraints": cons}
    st = ContractiveSetMPC(model, np.eye(2), [[0.1]], **kw)
    assert ContractiveSetMPC(model, np.eye(2), [[0.1]], contractive=st.cset, tau_d=1.0,
                             **kw).d == 2
    with pytest.raises(InputError, match=r"infeasible at a vertex of S.*tau_d <= 1 keeps") as exc:
        ContractiveSetMPC(model, np.eye(2), [[0.1]], contractive=st.cset, tau_d=2.0, **kw)
    assert exc.value.key == "tau_d"
