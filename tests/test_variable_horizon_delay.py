"""Algorithms 5.1 and 5.2 over a delayed channel: the packet answering the report of t_k starts
at s_k = t_k + tau_d, decided from the nominal prediction of x(s_k) under the rest of the
previous u*, and the disturbance's growth over tau_d enters the margins by the chapter's own
bounds (src/apmpc/strategies/variable_horizon.py, module docstring): (5.16) with
T_0* + tau_d, (5.19)/(5.24) with T_k* + tau_d, (5.25) with tau_d, delta_k* = gamma
(Delta_k^min - tau_d).

The loops run on the forced Van der Pol plant of src/apmpc/examples/vanderpol-*.toml under the
constant worst-case disturbance of Theorem 5.2's bound ("auto"), over channels whose round
trip lies between half a sampling period and a whole one: 0.08 (the OCP grid delta = 0.1) and
0.13 (Algorithm 5.1's check period delta_k* = 0.195 at t_0).  With tau_d = the round trip no
packet is late, the state reaches Phi within twice its ideal-channel time and within
T_0*/alpha + tau_d, no constraint is violated, and every theorem check holds; with tau_d = 0
on the same channel packets are late and Theorem 5.1's check fails (under the fault).
"""

from __future__ import annotations

import functools
import itertools
import math
from typing import Any

import casadi as ca
import numpy as np
import pytest

import apmpc
from apmpc.errors import InputError
from apmpc.loop.protocol import ControlPacket, GridTrajectory, PredictionErrorRule, Ramp
from apmpc.numerics.feasibility_thresholds import delta_min

STRATEGIES = ("intermittent-event", "variable-horizon")
WORST = {"kind": "constant", "bound": "auto", "norm": "P"}
ROUND_TRIPS = (0.08, 0.13)
TIGHT = {"abstol": 1e-13, "reltol": 1e-12}


def _scenario(strategy: str, round_trip: float | None, **controller: Any) -> apmpc.Scenario:
    overrides: dict[str, Any] = {"simulation.duration": 4.0, "disturbance": WORST,
                                 **{f"controller.{k}": v for k, v in controller.items()}}
    if round_trip:
        overrides |= {"channel.uplink": {"delay": round_trip / 2},
                      "channel.downlink": {"delay": round_trip / 2}}
    return apmpc.load_scenario(f"example:vanderpol-{strategy}", overrides=overrides)


@functools.cache
def _run(strategy: str, round_trip: float | None, tau_d: float | None = None
         ) -> tuple[apmpc.Scenario, apmpc.Result, list[ControlPacket]]:
    """A closed loop (tau_d None: the channel's round trip, the scenario's default) and every
    packet its strategy produced."""
    sc = _scenario(strategy, round_trip, **({} if tau_d is None else {"tau_d": tau_d}))
    packets: list[ControlPacket] = []
    decide = sc.strategy.decide

    def recording(t: float, x: np.ndarray) -> ControlPacket:
        packets.append(decide(t, x))
        return packets[-1]

    sc.strategy.decide = recording  # type: ignore[method-assign]
    res = sc.run()
    assert len(packets) == len(res.decisions)
    return sc, res, packets


def _late(res: apmpc.Result) -> int:
    return sum("late_packet" in d["certificate"]["faults"] for d in res.decisions)


def _mpc(res: apmpc.Result) -> list[dict[str, Any]]:
    return [d for d in res.decisions if d["mode"] == "mpc"]


@pytest.mark.parametrize(("strategy", "round_trip"),
                         list(itertools.product(STRATEGIES, ROUND_TRIPS)))
def test_delay_compensated_loop_keeps_theorems_5_1_and_5_2(strategy: str,
                                                          round_trip: float) -> None:
    """tau_d = the channel's round trip (the default): every packet starts at t_k + tau_d and
    none arrives after its start; Theorem 5.1's check (5.13)-(5.14) holds at every decision
    after the first, with no fault; the state enters Phi within 2x its ideal-channel time and
    before T_0*/alpha + tau_d (Theorem 5.2 with the delay); |u| <= 3 throughout."""
    sc, res, _ = _run(strategy, round_trip)
    s = sc.strategy
    assert s.tau_d == pytest.approx(round_trip, rel=1e-12)
    assert not res.failures
    if strategy == "intermittent-event":         # a delay of half to one check period
        first = res.decisions[0]["certificate"]
        assert first["case"] == "a"
        assert first["check_period"] == pytest.approx(s.gamma * (first["delta_min"] - s.tau_d))
        if round_trip > 0.1:
            assert first["check_period"] / 2 <= s.tau_d <= first["check_period"]
    else:                                        # a delay of half to one OCP grid interval
        assert round_trip > 0.1 or s.delta / 2 <= s.tau_d <= s.delta
    assert _late(res) == 0
    for d in res.decisions:
        assert d["certificate"]["start"] == pytest.approx(d["t"] + s.tau_d, abs=1e-12)
        assert not d["certificate"]["faults"]
    mpc = _mpc(res)
    assert len(mpc) >= 2
    checks = [d["certificate"]["theorem"] for d in mpc]
    assert checks[0]["holds"] is None and checks[0]["name"].startswith("Theorem 5.1")
    assert all(c["holds"] is True and c["value"] <= c["bound"] for c in checks[1:])
    counts = res.metrics["theorem_checks"]
    assert counts["held"] == len(mpc) - 1 and counts["violated_no_fault"] == 0
    assert counts["violated_under_fault"] == 0
    assert res.metrics["max_constraint_violation"] == 0.0
    assert np.all(np.abs(res.u) <= 3.0 + 1e-9)
    entry = res.metrics["terminal_entry_time"]
    ideal = _run(strategy, None)[1].metrics["terminal_entry_time"]
    assert entry is not None and ideal is not None
    assert entry <= 2 * ideal
    assert entry <= res.constants["convergence_bound"]
    assert res.constants["convergence_bound"] == pytest.approx(
        res.constants["T0_star"] / s.alpha + s.tau_d, rel=1e-12)


def test_algorithm_5_1_checks_from_the_packets_start_and_leaves_tau_d() -> None:
    """Algorithm 5.1 with tau_d: case (a) when T_k* + tau_d >= Delta_k^min, checks every
    delta_k* = gamma (Delta_k^min - tau_d) from the packet's start s_k, M = floor((T_k* -
    tau_d) / delta_k*) of them ((5.25) with tau_d: the last report leaves tau_d of u* for the
    next packet), against x*_k(s_k + m delta_k*) and the threshold (5.24) read at
    T_k* + tau_d; case (b) (T_k* + tau_d < Delta_k^min) reports at t_k + T_k*, tau_d before u*
    ends (at its end if T_k* < tau_d), and the next decision hands over to kappa, which starts
    with the state in Phi.  Both cases occur over the two channels."""
    cases = set()
    for round_trip in ROUND_TRIPS:
        _check_algorithm_5_1(*_run("intermittent-event", round_trip), cases)
    assert cases == {"a", "b"}


def _check_algorithm_5_1(sc: apmpc.Scenario, res: apmpc.Result, packets: list[ControlPacket],
                         cases: set[str]) -> None:
    s = sc.strategy
    for k, (d, packet) in enumerate(zip(res.decisions, packets, strict=True)):
        if d["mode"] != "mpc":
            continue
        cert, start = d["certificate"], packet.schedule_start
        T_star, D_min = cert["time_to_terminal"], cert["delta_min"]
        t_next = res.decisions[k + 1]["t"]
        cases.add(cert["case"])
        if cert["case"] == "b":
            assert T_star + s.tau_d < D_min
            end = start + T_star - (s.tau_d if T_star >= s.tau_d else 0.0)
            assert t_next == pytest.approx(end, abs=1e-9)
            assert res.decisions[k + 1]["mode"] == "local"
            assert packets[k + 1].schedule_start == pytest.approx(t_next + s.tau_d, abs=1e-12)
            assert s.terminal.contains(_state_at(res, packets[k + 1].schedule_start))
            continue
        assert T_star + s.tau_d >= D_min
        rule = packet.next_report
        assert isinstance(rule, PredictionErrorRule)
        delta = rule.check_period
        assert delta == pytest.approx(s.gamma * (D_min - s.tau_d), rel=1e-12)
        M = len(rule.predicted)
        assert M * delta + s.tau_d <= T_star * (1 + 1e-12) < (M + 1) * delta + s.tau_d
        assert rule.threshold == pytest.approx(
            s.feasibility_threshold(T_star + s.tau_d + delta)
            - s.w_tilde_max * -math.expm1(-s.L_phi * delta), rel=1e-12)
        m = (t_next - start) / delta
        assert m == pytest.approx(round(m), abs=1e-9) and 1 <= round(m) <= M


@pytest.mark.parametrize(("strategy", "round_trip"),
                         list(itertools.product(STRATEGIES, ROUND_TRIPS)))
def test_without_compensation_the_same_channel_makes_packets_late(strategy: str,
                                                                 round_trip: float) -> None:
    """tau_d = 0 on the same channel: the packets start at t_k and arrive a round trip later,
    the plant applies u* shifted by the delay, and Theorem 5.1's check fails -- only at
    decisions whose certificate names the fault."""
    _, res, _ = _run(strategy, round_trip, 0.0)
    assert _late(res) >= 2
    counts = res.metrics["theorem_checks"]
    assert counts["violated_under_fault"] >= 1 and counts["violated_no_fault"] == 0


class Nominal:
    """x' = phi(x, u(t)) under a schedule's pieces, by CVODES at 1e-13 / 1e-12."""

    def __init__(self, model: Any):
        x, u0, slope, h, s = (ca.SX.sym(k, d) for k, d in
                              (("x", model.n), ("u0", model.m), ("slope", model.m),
                               ("h", 1), ("s", 1)))
        dae = {"x": x, "t": s, "p": ca.vertcat(u0, slope, h),
               "ode": h * model.casadi_function(x, u0 + slope * h * s)}
        self.step = ca.integrator("nominal", "cvodes", dae, 0.0, 1.0, TIGHT)
        self.m = model.m

    def advance(self, schedule: GridTrajectory, x: Any, a: float, b: float) -> np.ndarray:
        """x(b) from x(a) = x (times relative to the schedule's start, b <= its length)."""
        x = np.asarray(x, float)
        for ta, tb, law in schedule.pieces(0.0):
            lo, hi = max(ta, a), min(tb, b)
            if hi - lo <= 1e-12:
                continue
            slope = law.slope if isinstance(law, Ramp) else np.zeros(self.m)
            p = np.concatenate([law.value(lo, x), slope, [hi - lo]])
            x = np.asarray(self.step(x0=x, p=p)["xf"]).ravel()
        return x


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_prediction_over_tau_d_and_the_disturbance_growth(strategy: str) -> None:
    """At every decision after the first, the certificate's predicted_state is the nominal
    state at t_k + tau_d from the reported x(t_k) under the rest of the previous packet's u*
    (recomputed independently), and the true state there lies within the Gronwall bound of
    (5.21) over tau_d, (w / L_phi)(e^{L_phi tau_d} - 1), of the prediction: the deviation the
    margins account for.  Each report leaves tau_d of the previous u* ((5.20) with tau_d), and
    the disturbance is Theorem 5.2's bound with w~_max(tau_d), (5.16) with T_0* + tau_d."""
    sc, res, packets = _run(strategy, ROUND_TRIPS[1])
    s, c = sc.strategy, res.constants
    nominal = Nominal(sc.model)
    w = sc.disturbance.bound
    assert w == pytest.approx(min(c["w_hat_max"], c["w_tilde_max"]), rel=1e-12)
    assert c["w_tilde_max"] == pytest.approx(
        c["lambda_min"] * (1 - s.alpha) * s.eps_f
        / (4 * math.exp(c["L_phi"] * (c["T0_star"] + s.tau_d))), rel=1e-12)
    growth = w / c["L_phi"] * math.expm1(c["L_phi"] * s.tau_d)
    used, checked = 0.0, 0
    mpc = [k for k, d in enumerate(res.decisions) if d["mode"] == "mpc"]
    for j, k in itertools.pairwise(mpc):
        prev, cur = res.decisions[j], res.decisions[k]
        offset = cur["t"] - packets[j].schedule_start
        assert offset >= 0 and offset + s.tau_d <= packets[j].schedule.length + 1e-9
        predicted = nominal.advance(packets[j].schedule, cur["x"], offset, offset + s.tau_d)
        # the strategy's CVODES runs at the plant's 1e-10 / 1e-9
        assert np.allclose(cur["certificate"]["predicted_state"], predicted, rtol=0,
                           atol=1e-7), cur["t"]
        e = _state_at(res, packets[k].schedule_start) - predicted
        deviation = math.sqrt(float(e @ s.terminal.P @ e))
        assert deviation <= growth * (1 + 1e-6) + 1e-10, (cur["t"], deviation, growth)
        used = max(used, deviation / growth)
        checked += 1
        assert prev["certificate"]["time_to_terminal"] == packets[j].schedule.length
    assert checked >= 1
    assert used >= 0.5                      # the constant worst case uses the bound


def _state_at(res: apmpc.Result, t: float) -> np.ndarray:
    i = int(np.argmin(np.abs(res.t - t)))
    assert abs(res.t[i] - t) < 1e-9, t
    return res.x[i]


def test_5_24_and_5_22_with_tau_d_keep_the_next_ocp_feasible() -> None:
    """The margins' arithmetic (module docstring): an error just below the delayed (5.24)
    threshold at a check, grown over delta_k* by (5.23) with w~_max(tau_d) and then over
    tau_d by the prediction (e^{L_phi tau_d}), stays below (5.13)'s (eps - eps_f)
    e^{-L_phi T_k*} at the next OCP; the same holds for the first check, delta_k* + tau_d <=
    Delta_k^min; the threshold is e^{-L_phi tau_d} times the one without delay, and
    w~_max(tau_d) = w~_max e^{-L_phi tau_d}."""
    s0 = _scenario("intermittent-event", None).strategy
    s = _scenario("intermittent-event", None, tau_d=0.13).strategy
    L, tau = s.L_phi, s.tau_d
    s0.T0_star = s.T0_star                      # the same T_0*: compare the margins alone
    w = s.w_tilde_max
    assert w == pytest.approx(s0.w_tilde_max * math.exp(-L * tau), rel=1e-12)
    for T_star in (0.3, 0.8, 1.5, float(s.T0_star)):
        D_min = s.Delta_min(T_star)
        assert D_min == pytest.approx(s0.Delta_min(T_star), rel=1e-12)
        for gamma in (0.25, 0.5, 1.0):
            check = gamma * (D_min - tau)
            e0 = s.event_threshold(T_star, check)
            assert e0 == pytest.approx(math.exp(-L * tau) * s0.event_threshold(T_star, check),
                                       rel=1e-9)
            grown = math.exp(L * check) * e0 + w / L * math.expm1(L * check)
            assert math.exp(L * tau) * grown <= s.feasibility_threshold(T_star) * (1 + 1e-12)
            first = w / L * math.expm1(L * (check + tau))            # (5.21) with tau_d
            assert math.exp(L * tau) * first <= s.feasibility_threshold(T_star)


def test_refuses_a_delay_bound_the_scheme_cannot_absorb() -> None:
    """2 tau_d <= Delta^min at T_k* = T_0* (the smallest of a run) or no report could leave
    tau_d of u*: loading refuses a larger tau_d in one line that names the key and gives the
    largest it takes, which loads; Algorithm 5.2's fixed period must exceed tau_d."""
    s = _scenario("intermittent-event", None).strategy
    largest = delta_min(s.L_phi, s.eps, s.eps_f, s.lambda_min, s.alpha, 0.0, 0.0) / 2
    assert _scenario("intermittent-event", None, tau_d=largest).strategy.tau_d == largest
    for strategy in STRATEGIES:
        with pytest.raises(InputError) as err:
            _scenario(strategy, None, tau_d=1.01 * largest)
        message = str(err.value)
        assert "\n" not in message and "[controller] tau_d" in message
        assert f"largest tau_d it takes is {largest:.4g}" in message
    with pytest.raises(InputError) as err:
        _scenario("variable-horizon", None, tau_d=0.1, period=0.1)
    assert "[controller] tau_d" in str(err.value) and "period" in str(err.value)


@pytest.mark.parametrize("strategy", STRATEGIES)
def test_a_horizon_shorter_than_tau_d_ends_u_star_in_phi(strategy: str) -> None:
    """When T_k* < tau_d no report can leave tau_d of u*: the plant reports at the end of u*,
    s_k + T_k*, where the state is in Phi (its error to x*_k(s_k + T_k*) on the boundary of
    Phi_f is within (w / L_phi)(e^{L_phi (T_k* + tau_d)} - 1)); it runs its fallback kappa until
    the local packet starts tau_d later, and x stays in Phi (Lemma 5.1).  From x0 just outside
    Phi (||x0||_{P_f} = 1.125 eps) with tau_d = 0.25, under the constant worst case."""
    P = _scenario(strategy, None).strategy.terminal.P
    v = np.array([1.0, -1.0])
    x0 = 0.45 * v / math.sqrt(float(v @ P @ v))
    sc = apmpc.load_scenario(f"example:vanderpol-{strategy}", overrides={
        "simulation.duration": 1.5, "simulation.x0": x0.tolist(), "disturbance": WORST,
        "channel.uplink": {"delay": 0.125}, "channel.downlink": {"delay": 0.125}})
    s, res = sc.strategy, sc.run()
    assert s.tau_d == 0.25
    first, local = res.decisions
    T_star = first["certificate"]["time_to_terminal"]
    assert first["mode"] == "mpc" and 0 < T_star < s.tau_d
    assert local["mode"] == "local"
    assert local["t"] == pytest.approx(s.tau_d + T_star, abs=1e-9)        # the end of u*
    assert s.terminal.contains(np.asarray(local["x"]))
    after = res.t >= local["certificate"]["start"] - 1e-12
    assert np.all(s.terminal.contains(res.x[after]))
    assert _late(res) == 0 and res.metrics["max_constraint_violation"] == 0.0
    assert res.metrics["terminal_entry_time"] <= res.constants["convergence_bound"]
