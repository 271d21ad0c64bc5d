"""Chapter 2's feedback on a real network (issue 25): u = sat_U(K x) keeps the input limits, the
region Omega_c = {V <= c} where K x stays in U is reported and real, and the delay compensation
(Remark 3.2's mechanism) keeps every packet on time and (2.3) over the whole time its input is
applied."""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest
from scipy.signal import cont2discrete

import apmpc
from apmpc.errors import InputError
from apmpc.models import spring_mass_damper
from apmpc.scenario.loading import EXAMPLES_DIR
from apmpc.strategies.feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback

SMD = spring_mass_damper()
X0 = np.array([2.5, 2.0])
#: |u| <= 1 N against an LQR gain with |K x0| = 13 N, and a state box
BOX = apmpc.Constraints(2, 1, u_min=[-1.0], u_max=[1.0], x_min=[-4.0, -4.0],
                        x_max=[4.0, 4.0])
#: the plant's sampling period: the event-triggered plant checks (2.3) every H, the
#: self-triggered scheme resolves Gamma on a grid of step H
H = 0.02
KINDS = {"event": EventTriggeredFeedback, "self": SelfTriggeredFeedback}
TWO_ZONE = tomllib.loads((EXAMPLES_DIR / "two-zone-setpoints.toml").read_text())


def _strategy(kind: str, **kwargs) -> EventTriggeredFeedback | SelfTriggeredFeedback:
    return KINDS[kind](SMD, np.eye(2), 0.1, **kwargs)


def _unexplained_violations(res: apmpc.Result) -> list[float]:
    """Times of decisions whose theorem check failed while their certificate names no fault."""
    return [d["t"] for d in res.decisions
            if d["certificate"]["theorem"]["holds"] is False
            and not (d["certificate"]["faults"] or d["certificate"]["outside_region"])]


def _in_box(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    return bool(np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12))


@pytest.mark.parametrize("kind", list(KINDS))
def test_saturated_feedback_keeps_u_in_U_and_reports_the_violation_it_applied(kind):
    """From a state where K x0 is 13 times the limit, the plant applies sat_U(K x(t_k)): every
    input in U, max_constraint_violation is the one recomputed from the trajectory with the
    plant's constraints, and the loop converges.  The decisions outside Omega_c say so, and
    every failed decrease check is one of them."""
    strategy = _strategy(kind, constraints=BOX)
    assert abs((strategy.K @ X0)[0]) > 10 * BOX.u_max[0]
    res = apmpc.simulate(SMD, strategy, X0, 15.0)
    assert res.completed and not res.failures
    assert _in_box(res.u, BOX.u_min, BOX.u_max)
    assert strategy.plant_constraints is strategy.constraints
    assert res.metrics["max_constraint_violation"] == pytest.approx(
        BOX.violation(res.x, res.u), abs=1e-12)
    assert BOX.input_violation(res.u.max(axis=0)) == BOX.input_violation(res.u.min(axis=0)) == 0
    assert res.metrics["convergence_time"] is not None
    first, last = res.decisions[0]["certificate"], res.decisions[-1]["certificate"]
    assert first["saturated"] and first["outside_region"]
    assert not last["saturated"] and not last["outside_region"]
    assert _unexplained_violations(res) == []
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
    assert res.metrics["theorem_checks"]["held"] > len(res.decisions) / 2


def test_the_region_is_the_largest_level_set_on_which_K_x_stays_in_U_and_x_in_X():
    """On the boundary of the reported Omega_c = {x'Px <= c}, K x stays in an asymmetric U and x
    in X, and some boundary point reaches a limit (a larger level would leave them)."""
    box = apmpc.Constraints(2, 1, u_min=[-2.0], u_max=[1.0], x_min=[-0.5, -4.0],
                            x_max=[4.0, 4.0])
    strategy = _strategy("event", constraints=box)
    region = strategy.constants()["region"]
    c, P = region["level"], np.array(region["P"])
    assert c == strategy.region and 0 < c < np.inf
    angles = np.linspace(0.0, 2 * np.pi, 20001)
    z = np.stack([np.cos(angles), np.sin(angles)])
    boundary = (np.sqrt(c) * np.linalg.solve(np.linalg.cholesky(P).T, z)).T   # x'Px = c
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", boundary, P, boundary), c, rtol=1e-9)
    u = boundary @ strategy.K.T
    assert _in_box(u, box.u_min, box.u_max) and _in_box(boundary, box.x_min, box.x_max)
    use = max(np.max(u / box.u_max), np.max(u / box.u_min),
              np.max(boundary / box.x_max), np.max(boundary / box.x_min))
    assert use == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name", ["event-triggered-feedback", "self-triggered-feedback"])
def test_thermal_scenario_keeps_u_in_0_3_about_its_setpoint(name):
    """The two-zone thermal plant with 0 <= u <= 3 at the setpoint y = 2 (u_s = 2): in error
    coordinates U - u_s = [-2, 1]; from x0 = 0 the unsaturated law asks u_s + K e0 = 7.7, the
    plant gets at most 3, and the reported violation is the one recomputed from the trajectory
    with the scenario's own [constraints] (the state box stays kept)."""
    data = copy.deepcopy(TWO_ZONE)
    data["constraints"]["u_max"] = [3.0]
    data["reference"] = {"y": [2.0]}
    data["controller"] = {"strategy": name, "check_period": 0.05}
    data["simulation"]["duration"] = 30.0
    scenario = apmpc.scenario_from_dict(data)
    strategy = scenario.strategy
    np.testing.assert_allclose([strategy.constraints.u_min[0], strategy.constraints.u_max[0]],
                               [-2.0, 1.0])
    e0 = scenario.x0 - strategy.target.x
    assert strategy.coords.plant_input(strategy.K @ e0)[0] > 7.0
    res = scenario.run()
    assert res.completed and not res.failures
    plant = strategy.plant_constraints
    assert _in_box(res.u, np.array([0.0]), np.array([3.0])) and np.max(res.u) == pytest.approx(3.0)
    assert res.metrics["max_constraint_violation"] == pytest.approx(
        plant.violation(res.x, res.u), abs=1e-12)
    assert res.metrics["max_constraint_violation"] == 0.0
    assert res.decisions[0]["certificate"]["outside_region"]
    assert res.constants["region"]["level"] == pytest.approx(strategy.region)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
    assert res.metrics["convergence_time"] is not None


def test_the_channel_delay_reaches_tau_d_and_a_tau_d_beyond_tau_min_is_refused():
    """A scenario's channel delay bound is the default tau_d; a tau_d the guarantee cannot take
    is refused at loading, naming [controller] tau_d and the largest it could take."""
    data = copy.deepcopy(TWO_ZONE)
    data["reference"] = {"y": [2.0]}
    data["controller"] = {"strategy": "self-triggered-feedback", "check_period": 0.05}
    data["channel"] = {"uplink": {"delay": 0.01}, "downlink": {"delay": [0.02, 0.04]}}
    strategy = apmpc.scenario_from_dict(data).strategy
    assert strategy.tau_d == pytest.approx(0.05)
    assert strategy.settings()["tau_d"] == strategy.tau_d
    data["controller"]["tau_d"] = 2.0 * strategy.tau_min
    with pytest.raises(InputError, match="tau_min") as info:
        apmpc.scenario_from_dict(data)
    assert "[controller] tau_d" in str(info.value)


def test_a_delay_the_guarantee_cannot_take_is_refused():
    """Self-triggered: tau_d < tau_min (the shortest Gamma, capped by max_interval); event-
    triggered: tau_d + check_period < tau_min (it checks only every check_period).  A polytopic
    U (sat_U is a box clip) and a steady state outside U are refused too."""
    tau_min = _strategy("self", check_period=H).tau_min
    assert 2 * H < tau_min < 0.1
    with pytest.raises(InputError, match="tau_min") as info:
        _strategy("self", check_period=H, tau_d=tau_min)
    assert info.value.key == "tau_d"
    assert _strategy("self", check_period=H, tau_d=tau_min - H).tau_d == tau_min - H
    with pytest.raises(InputError, match="check_period") as info:
        _strategy("event", check_period=H, tau_d=tau_min - 0.5 * H)
    assert info.value.key == "tau_d"
    event = _strategy("event", check_period=H, tau_d=H)
    assert 0 < event.sigma_check < event.sigma
    short = _strategy("self", check_period=0.01, max_interval=0.03)
    assert short.tau_min == pytest.approx(0.03)
    with pytest.raises(InputError, match="max_interval"):
        _strategy("self", check_period=0.01, max_interval=0.03, tau_d=0.03)
    with pytest.raises(InputError) as info:
        _strategy("self", constraints=apmpc.Constraints(2, 1, U={"H": [[1.0]], "h": [1.0]}))
    assert info.value.key == "U"
    with pytest.raises(InputError) as info:
        _strategy("self", constraints=apmpc.Constraints(2, 1, u_min=[0.5], u_max=[1.0]))
    assert info.value.key == "constraints"


def _exact_state(x, v, s):
    """x(s) from x under the held input v, by scipy's ZOH (independent of apmpc)."""
    Ad, Bd, *_ = cont2discrete((SMD.A, SMD.B, np.eye(2), np.zeros((2, 1))), s, method="zoh")
    return Ad @ x + Bd @ v


def test_self_triggered_interval_is_the_first_crossing_under_the_saturated_input():
    """Outside Omega_c, Gamma(x) is where (2.3) first fails along x(s) = A_s x + B_s sat_U(K x),
    what the plant really applies (not the unsaturated K x)."""
    strategy = _strategy("self", constraints=BOX)
    for x in (X0, np.array([-3.0, 1.0]), np.array([1.0, -3.5])):
        v = np.clip(strategy.K @ x, -1.0, 1.0)
        assert np.any(v != strategy.K @ x)
        gamma, bound = strategy.interval(x), strategy.sigma * np.linalg.norm(x)
        assert 0 < gamma < strategy.max_interval

        def err(s, x=x, v=v):
            return np.linalg.norm(_exact_state(x, v, s) - x)

        assert err(gamma) == pytest.approx(bound, rel=1e-6)
        assert all(err(s) < bound for s in np.linspace(0.0, gamma, 200)[1:-1])
        assert err(gamma + 1e-5) > bound


_DELAYED: dict = {}


def _delayed(kind: str, tau_d: float) -> tuple:
    """(strategy, result) on a downlink delayed uniformly in [H/2, H]."""
    if (kind, tau_d) not in _DELAYED:
        strategy = _strategy(kind, check_period=H, tau_d=tau_d)
        res = apmpc.simulate(SMD, strategy, X0, 12.0,
                             downlink=apmpc.Channel(delay=(0.5 * H, H), seed=3))
        _DELAYED[kind, tau_d] = (strategy, res)
    return _DELAYED[kind, tau_d]


@pytest.mark.parametrize("kind", list(KINDS))
def test_delay_compensation_keeps_packets_on_time_and_V_decreasing(kind):
    """With tau_d = the delay bound, every packet starts on time (no late packet, no fallback, no
    retry), (2.3) about the predicted start x_p holds over the whole time sat(K x_p) is applied
    (from its start to the next packet's), V decreases from the first start on, every theorem
    check holds, and the loop converges within 2x its time on an ideal channel."""
    strategy, res = _delayed(kind, H)
    ideal = apmpc.simulate(SMD, _strategy(kind, check_period=H), X0, 12.0)
    assert res.completed and not res.failures
    assert res.metrics["convergence_time"] is not None
    assert res.metrics["convergence_time"] <= 2 * ideal.metrics["convergence_time"]
    assert all(not d["certificate"]["faults"] for d in res.decisions)
    assert res.ledger.report_retries == 0 and res.ledger.packets_stale == 0
    checks = [d["certificate"]["theorem"]["holds"] for d in res.decisions]
    assert checks[0] is None and all(h is True for h in checks[1:])
    starts = [d["t"] + H for d in res.decisions] + [np.inf]
    for k, d in enumerate(res.decisions):
        x_p = np.array(d["certificate"]["x_start"])
        applied = (res.t >= starts[k] - 1e-12) & (res.t <= starts[k + 1] + 1e-12)
        err = np.linalg.norm(res.x[applied] - x_p, axis=1)
        assert np.all(err <= strategy.sigma * np.linalg.norm(x_p) * (1 + 1e-9) + 1e-15)
    V = strategy.lyapunov(res.x[res.t >= starts[0]])
    assert np.all(np.diff(V) <= 1e-12 * V[0])


@pytest.mark.parametrize("kind", list(KINDS))
def test_without_compensation_the_same_channel_makes_every_packet_late(kind):
    """tau_d = 0 on the same channel: each packet arrives after the instant it was meant to
    start from, and every decision after the first is marked late_packet."""
    _, res = _delayed(kind, 0.0)
    late = [d for d in res.decisions if "late_packet" in d["certificate"]["faults"]]
    assert len(late) == len(res.decisions) - 1 > 10


@pytest.mark.parametrize("kind", list(KINDS))
def test_under_10_percent_loss_the_input_stays_in_U(kind):
    """10 % loss on both links, delays up to H/2 each and tau_d = H: the applied input never
    leaves U, and no decrease check fails unless its certificate names a fault."""
    strategy = _strategy(kind, constraints=BOX, check_period=H, tau_d=H)
    res = apmpc.simulate(SMD, strategy, X0, 12.0,
                         uplink=apmpc.Channel(delay=(0.0, 0.5 * H), loss=0.1, seed=1),
                         downlink=apmpc.Channel(delay=(0.0, 0.5 * H), loss=0.1, seed=11))
    assert res.completed and not res.failures
    assert res.ledger.packets_lost + res.ledger.reports_lost >= 5
    assert _in_box(res.u, BOX.u_min, BOX.u_max)
    assert res.metrics["max_constraint_violation"] == pytest.approx(
        BOX.violation(res.x, res.u), abs=1e-12)
    assert _unexplained_violations(res) == []
    assert res.metrics["convergence_time"] is not None
