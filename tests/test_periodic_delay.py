"""Periodic MPC over a delayed channel (Remarks 3.2 and 4.4): the packet answering the report of
t_k starts d delta later, d = ceil(tau_d / delta), decided from the model's prediction of the
state there; every decision checks the MPC decrease J*(x_{k+1}) <= J*(x_k) - F.

The channels delay a round trip by between half a sampling period and a whole one: with
tau_d = that bound no packet is late, the loop keeps its period and converges within twice its
ideal-channel time, and every decrease check holds; with tau_d = 0 every packet is late.
"""

from __future__ import annotations

import numpy as np
import pytest

import apmpc
from apmpc.errors import InputError
from apmpc.loop.channel import Channel
from apmpc.scenario import registry
from apmpc.strategies.periodic import PeriodicLinearMPC, PeriodicNonlinearMPC

Q4, R = np.eye(4), np.array([[0.1]])
X0 = [1.0, 0.0, 0.0, 0.0]
DELTA = 0.1
UP, DOWN = 0.04, 0.045          # a round trip of 0.085: between delta / 2 and delta


def _cart(cart, cart_constraints, tau_d, horizon=10.0):
    return PeriodicLinearMPC(cart, Q4, R, horizon=horizon, delta=DELTA,
                             constraints=cart_constraints, tau_d=tau_d)


def _delayed():
    return {"uplink": Channel(delay=UP), "downlink": Channel(delay=DOWN)}


def _late(res) -> int:
    """Decisions whose report says a packet was applied after its start."""
    return sum("late_packet" in d["certificate"]["faults"] for d in res.decisions)


def _checks(res) -> list[bool | None]:
    return [d["certificate"]["theorem"]["holds"] for d in res.decisions]


@pytest.fixture(scope="module")
def cart_runs(cart, cart_constraints):
    """Example 3.2 (T_p = 10, delta = 0.1, |u| <= 10) over [0, 20]: ideal channel, and the
    delayed channel with tau_d = UP + DOWN and with tau_d = 0."""
    return {"ideal": simulate_cart(cart, cart_constraints, 0.0, {}),
            "compensated": simulate_cart(cart, cart_constraints, UP + DOWN, _delayed()),
            "uncompensated": simulate_cart(cart, cart_constraints, 0.0, _delayed())}


def simulate_cart(cart, cart_constraints, tau_d, channels):
    return apmpc.simulate(cart, _cart(cart, cart_constraints, tau_d), X0, 20.0, **channels)


def test_linear_decrease_holds_at_every_decision_on_an_ideal_channel(cart_runs):
    """Theorem 3.1 with pattern 1 (periodic MPC): J*(x_{k+1}) <= J*(x_k) - F(x_k, u_k, delta)
    at every decision after the first (Assumption 3.1's terminal ingredients)."""
    checks = _checks(cart_runs["ideal"])
    assert checks[0] is None and all(checks[1:])
    assert cart_runs["ideal"].metrics["theorem_checks"]["violated_no_fault"] == 0


def test_linear_delay_compensation_starts_every_packet_after_its_arrival(cart_runs):
    """d = 1: each packet starts at t_k + delta, after its arrival t_k + UP + DOWN; the plant
    reports every delta; the prediction x(t_k + delta) is the state the plant reports there
    (the nominal prediction is exact for the linear model)."""
    res = cart_runs["compensated"]
    assert res.completed and not res.failures
    assert np.allclose(np.diff(res.report_times), DELTA, atol=1e-9)
    for d in res.decisions:
        arrival = d["received_at"] + DOWN
        assert arrival <= d["certificate"]["start"] + 1e-12
        assert d["certificate"]["start"] == pytest.approx(d["t"] + DELTA)
    assert _late(res) == 0
    for before, after in zip(res.decisions[:-1], res.decisions[1:], strict=True):
        assert np.allclose(before["certificate"]["predicted_state"], after["x"], atol=1e-12)


def test_linear_delay_compensation_keeps_the_guarantee(cart_runs):
    """With tau_d = the channel's round trip: converged within 2x the ideal-channel time, no
    constraint violation, every decrease check holds."""
    ideal, res = cart_runs["ideal"], cart_runs["compensated"]
    assert res.metrics["convergence_time"] <= 2.0 * ideal.metrics["convergence_time"]
    assert res.metrics["max_constraint_violation"] <= 1e-9
    assert np.all(np.abs(res.u) <= 10.0 + 1e-9)
    checks = _checks(res)
    assert checks[0] is None and all(checks[1:])


def test_without_compensation_every_packet_is_late(cart_runs):
    """tau_d = 0 on the same channel: every packet starts at its report's time, so every one
    arrives after its start and the plant runs its fallback in between."""
    res = cart_runs["uncompensated"]
    assert all(d["certificate"].get("start") is None for d in res.decisions)
    assert _late(res) == len(res.decisions) - 1       # every report after the first
    assert sum("fallback" in d["certificate"]["faults"] for d in res.decisions) > 0
    for d, holds in zip(res.decisions, _checks(res), strict=True):
        assert holds is not False or d["certificate"]["faults"]


def test_a_delay_beyond_one_period_sends_d_periods_per_packet(cart, cart_constraints):
    """tau_d = 0.15: d = 2, each packet carries u*_0, u*_1 of the QP at the predicted
    x(t_k + 2 delta), the plant reports every 2 delta, no packet is late, and the decrease
    J*(x_{k+1}) <= J*(x_k) - F(x*_0, u*_0) - F(x*_1, u*_1) holds at every decision."""
    up, down = 0.07, 0.08
    res = apmpc.simulate(cart, _cart(cart, cart_constraints, up + down), X0, 20.0,
                         uplink=Channel(delay=up), downlink=Channel(delay=down))
    assert np.allclose(np.diff(res.report_times), 2 * DELTA, atol=1e-9)
    assert _late(res) == 0
    checks = _checks(res)
    assert checks[0] is None and all(checks[1:])
    assert res.metrics["convergence_time"] <= 20.0


def test_a_delay_bound_the_horizon_cannot_absorb_is_refused(cart, cart_constraints):
    """ceil(tau_d / delta) delta must stay below T_p: the message names the largest tau_d."""
    _cart(cart, cart_constraints, 0.9, horizon=1.0)          # d = 9 < N_p = 10
    with pytest.raises(InputError, match=r"largest delay bound .* 0\.9") as err:
        _cart(cart, cart_constraints, 0.95, horizon=1.0)
    assert err.value.key == "tau_d"


def test_the_periodic_strategy_registers_tau_d():
    """network files' tau_d = "mac" and the channel's default reach periodic MPC."""
    assert "tau_d" in registry.lookup("periodic").keys


# ---- the nonlinear scheme: the pendulum example (T_p = 2, delta = 0.05, |u| <= 10) -----------
PENDULUM = "example:pendulum-adaptive-samples"
NMPC = {"strategy": "periodic", "horizon": 2.0, "delta": 0.05, "apply": "trajectory"}
CHANNEL = {"delay": [0.0125, 0.02], "seed": 4}   # each way: a round trip in [0.025, 0.04]


def _pendulum(controller=None, channel=None):
    overrides = {"controller": {**NMPC, **(controller or {})}, "simulation.duration": 6.0}
    if channel is not None:
        overrides["channel"] = channel
    return apmpc.load_scenario(PENDULUM, overrides=overrides)


@pytest.fixture(scope="module")
def pendulum_runs():
    ideal = _pendulum()
    compensated = _pendulum(channel=CHANNEL)
    uncompensated = _pendulum({"tau_d": 0.0}, CHANNEL)
    return {"ideal": ideal.run(), "compensated": (compensated.strategy, compensated.run()),
            "uncompensated": uncompensated.run()}


def test_nonlinear_delay_compensation_keeps_the_guarantee(pendulum_runs):
    """The channel's worst round trip is the default tau_d; with it: no packet late, a report
    every delta, the CVODES prediction matches the plant, converged within 2x the
    ideal-channel time, no constraint violation, every decrease check holds (to
    DecreaseCheck's tolerance, Assumption 4.2's certified terminal ingredients)."""
    strategy, res = pendulum_runs["compensated"]
    assert isinstance(strategy, PeriodicNonlinearMPC)
    assert strategy.tau_d == pytest.approx(0.04) and strategy.delay.d == 1
    assert res.completed and not res.failures
    assert _late(res) == 0
    assert np.allclose(np.diff(res.report_times), 0.05, atol=1e-9)
    for before, after in zip(res.decisions[:-1], res.decisions[1:], strict=True):
        assert np.allclose(before["certificate"]["predicted_state"], after["x"], atol=1e-6)
    ideal = pendulum_runs["ideal"]
    assert res.metrics["convergence_time"] <= 2.0 * ideal.metrics["convergence_time"]
    assert res.metrics["max_constraint_violation"] <= 1e-7
    for run in (ideal, res):
        checks = _checks(run)
        assert checks[0] is None and all(checks[1:])


def test_nonlinear_without_compensation_every_packet_is_late(pendulum_runs):
    res = pendulum_runs["uncompensated"]
    assert _late(res) == len(res.decisions) - 1
    for d, holds in zip(res.decisions, _checks(res), strict=True):
        assert holds is not False or d["certificate"]["faults"]


def test_the_decrease_is_not_claimed_without_assumption_4_2():
    """The unicycle's terminal region is given without a local controller (Example 4.2): the
    decrease is outside Theorem 2.2's assumptions, so no decision claims or denies it."""
    scenario = apmpc.load_scenario("example:unicycle-periodic",
                                   overrides={"simulation.duration": 1.0})
    res = scenario.run()
    theorems = [d["certificate"]["theorem"] for d in res.decisions[1:]]
    assert theorems and all(t["holds"] is None for t in theorems)
    assert all("Assumption 4.2" in t["reason"] for t in theorems)


def test_the_tdma_round_trip_reaches_periodic_mpc():
    """A network file's tau_d = "mac" (the default for TDMA): four DC motors on the ten-motors
    medium get tau_d = 2 (F + s) = 0.05 = delta, so d = 1; no packet is late, and with 2 %
    loss every violated decrease check names a fault."""
    from apmpc.scenario.network_file import load_network
    network = load_network("example:ten-motors")
    run = network.run(count=4, strategy="periodic")
    assert network.round_trip_bound(4) == pytest.approx(0.05)
    for res, channel in zip(run.results, run.channel["per_loop"], strict=True):
        assert res.settings["strategy"]["tau_d"] == pytest.approx(0.05)
        assert channel["late"] == 0 and _late(res) == 0
        assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
        assert res.metrics["theorem_checks"]["held"] > 0


def test_the_prediction_keeps_a_bounded_cache_of_hold_matrices() -> None:
    """Odd hold lengths (after retries) do not grow the prediction's cache without bound, and
    a length that left the cache is recomputed to the same matrices."""
    from apmpc.loop.protocol import Hold
    from apmpc.strategies.delay import HOLD_CACHE, Prediction
    model = apmpc.LinearModel([[0.0, 1.0], [2.0, -1.0]], [[0.0], [1.0]])
    pred = Prediction(model)
    x, hold = np.array([1.0, 0.0]), Hold(np.array([0.5]))
    first = pred(x, [(0.0, 0.0137, hold)])
    for j in range(3 * HOLD_CACHE):
        pred(x, [(0.0, 0.001 * (j + 1) + 1e-5, hold)])
    assert len(pred._holds) <= HOLD_CACHE
    np.testing.assert_array_equal(pred(x, [(0.0, 0.0137, hold)]), first)
