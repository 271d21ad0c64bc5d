"""Algorithm 4.2 verified before sending: Theorem 4.1's decrease
J*(x(t_{k+1})) <= J*(x(t_k)) - (1 - sigma) int F evaluated at the state predicted under the
samples about to be sent, before the packet leaves (apmpc.strategies.adaptive_samples).

Transmission counts of the runs before the check (the same examples, the same defaults except
the floor, measured on this tree before the change): Table 4.2's Algorithm 4.2 8 until the
entry into Phi, the pendulum 11, the cart-pole 36 transmissions.
"""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from apmpc.numerics.sample_selection import longest_verified
from apmpc.numerics.value_bounds import SafetyFactor
from apmpc.scenario.loading import load_scenario, scenario_from_dict
from apmpc.scenario.thesis_examples import ALG_4_2_EX_4_1, ALG_4_2_EX_4_2, example
from apmpc.thesis.common import transmissions_until

# ---------------------------------------------------------------------------------------------
# The interval search


def test_search_keeps_the_longest_passing_interval_in_either_direction() -> None:
    """A passing first candidate is lengthened (upper first, then bisection), a failing one
    shortened down to the lower end; with nothing passing the result is None; every result
    passed the predicate, even a non-monotone one."""
    def up_to(limit: float):
        return lambda T: limit >= T

    longer = longest_verified(0.2, 0.05, 0.4, up_to(0.33), steps=2)
    assert longer.found_by == "longer" and longer.total == pytest.approx(0.3)
    assert [T for T, _ in longer.tried] == pytest.approx([0.2, 0.4, 0.3, 0.35])
    assert longest_verified(0.2, 0.05, 0.4, up_to(1.0)).total == pytest.approx(0.4)
    assert longest_verified(0.2, 0.05, 0.4, up_to(0.21), steps=2).found_by == "condition"
    shorter = longest_verified(0.5, 0.1, 1.0, up_to(0.32), steps=2)
    assert shorter.found_by == "shorter" and shorter.total == pytest.approx(0.3)
    assert longest_verified(0.5, 0.1, 1.0, up_to(0.1), steps=2).total == pytest.approx(0.1)
    none = longest_verified(0.5, 0.1, 1.0, up_to(0.01), steps=2)
    assert none.total is None and none.tried[-1] == (0.1, False)
    odd = longest_verified(0.5, 0.1, 1.0, lambda T: 0.2 < T < 0.26 or T == 0.1, steps=3)
    assert odd.total is not None and dict(odd.tried)[odd.total]


def test_safety_factor_doubles_after_a_violation_and_relaxes_with_a_margin() -> None:
    """The monitor's adaptation of an estimated L_J (kept after the check before sending)."""
    f = SafetyFactor(1.0)
    f.update({"holds": False})
    assert f.value == 2.0
    f.update({"holds": True, "ratio": 5.0})
    assert f.value == pytest.approx(2.0 ** 0.5)
    f.update({"holds": True, "ratio": 1.1})
    assert f.value == pytest.approx(2.0 ** 0.5)


# ---------------------------------------------------------------------------------------------
# Table 4.2 and the Chapter 4 examples

BEFORE = {"table-4.2": 8, "pendulum": 11, "cart-pole": 36}


def _scenario(case: str):
    if case == "table-4.2":
        return scenario_from_dict(example("example-4.2", ALG_4_2_EX_4_2), source="<ex-4.2>")
    name = {"pendulum": "pendulum-adaptive-samples", "cart-pole": "cartpole-adaptive-samples"}
    return load_scenario(f"example:{name[case]}")


@pytest.mark.parametrize("case", list(BEFORE))
def test_every_decision_is_verified_before_sending_and_the_monitor_agrees(case: str) -> None:
    """Every MPC decision is verified before sending, the after-the-fact monitor never fails,
    the J* the next decision finds at the realised state is the one predicted before sending
    (the plant is the model), and there are no more transmissions than before the check."""
    sc = _scenario(case)
    res = sc.run()
    assert res.completed and not res.failures
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    assert len(mpc) >= 3
    for c in mpc:
        ap = c["a_priori"]
        assert ap["verified_before_sending"], ap
        assert ap["interval_bound"] != "floor" and "floor" not in c
        assert ap["predicted_cost"] <= ap["required"] + 1e-6 * c["cost"] + 1e-9
        assert ap["margin"] == 0.0 and ap["candidates"] == len(ap["tried"]) >= 1
        assert ap["verified_interval"] == pytest.approx(sum(c["intervals"]))
        assert dict((T, ok) for T, ok in ap["tried"])[ap["verified_interval"]]
    checks = res.metrics["theorem_checks"]
    assert checks["violated_no_fault"] == 0 and checks["violated_under_fault"] == 0
    assert checks["held"] == len(mpc)
    for prev, nxt in itertools.pairwise(mpc):
        assert nxt["cost"] == pytest.approx(prev["a_priori"]["predicted_cost"], rel=1e-5)
    if case == "table-4.2":
        count = transmissions_until(res, res.metrics["terminal_entry_time"])
    else:
        count = res.metrics["transmissions"]
        assert res.metrics["convergence_time"] is not None
    assert count is not None and count <= BEFORE[case], count


# ---------------------------------------------------------------------------------------------
# An optimistic L_J on a plant outside the thesis

PLANT = '''
import casadi as ca

def plant(x, u):
    """An open-loop unstable plant with a quadratic drift and a state-dependent input gain."""
    return ca.vertcat(x[0] + x[1] + 0.5 * x[0] ** 2, -x[1] + (1 + x[0] ** 2) * u[0])
'''


def _plant_table(path: Path, **controller) -> dict:
    return {"name": "unstable-quadratic",
            "plant": {"kind": "nonlinear", "dynamics": f"{path}:plant", "state_dim": 2,
                      "input_dim": 1, "input_affine": True},
            "constraints": {"u_min": [-5.0], "u_max": [5.0], "du_max": 20.0},
            "cost": {"Q": [[1, 0], [0, 0.1]], "R": [[0.1]]},
            "controller": {"strategy": "adaptive-samples", "horizon": 2.0, "delta": 0.05,
                           "sigma": 0.1, "region": {"x_min": [-2.0, -4.0],
                                                    "x_max": [2.0, 4.0]}, **controller},
            "simulation": {"x0": [1.0, 0.0], "duration": 3.0}}


def test_an_optimistic_L_J_is_rejected_before_sending(tmp_path: Path) -> None:
    """x1' = x1 + x2 + x1^2 / 2, x2' = -x2 + (1 + x1^2) u with sigma = 0.1 and L_J = 1e-4, an
    estimate far below ||grad J*||: the first interval of (4.26) fails the direct check
    (confirmed here by an independent integration and a cold solve), a shorter one is sent,
    verified, and the monitor holds at every report."""
    path = tmp_path / "quadratic_plant.py"
    path.write_text(PLANT)
    sc = scenario_from_dict(_plant_table(path, L_J=1e-4), source="<quadratic>")
    s = sc.strategy
    packet = s.decide(0.0, np.asarray(sc.x0, float))
    ap = packet.certificate["a_priori"]
    first = ap["condition_interval"]
    assert ap["tried"][0] == [first, False]
    assert ap["interval_bound"] == "bisection: shorter" and ap["verified_before_sending"]
    assert sum(packet.certificate["intervals"]) < first
    # the rejected interval, replayed independently: u*(0) held for it, J* solved cold there
    sol = s.last_solution
    u0 = sol.input_at(0.0)

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        return np.asarray(s.model.casadi_function(x, u0), float).ravel()

    x_end = solve_ivp(rhs, (0.0, first), np.asarray(sc.x0, float), rtol=1e-11,
                      atol=1e-12).y[:, -1]
    s.ocp.reset()
    required = sol.cost - (1 - s.sigma) * float(sol.running_cost(first))
    assert s.ocp.solve(x_end).cost > required
    res = scenario_from_dict(_plant_table(path, L_J=1e-4), source="<quadratic>").run()
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    assert all(c["a_priori"]["verified_before_sending"] for c in mpc)
    assert any(c["a_priori"]["interval_bound"] == "bisection: shorter" for c in mpc)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0


# ---------------------------------------------------------------------------------------------
# The floor, the disturbance margin, retries


def test_a_floor_above_the_verified_interval_is_applied_but_not_called_verified() -> None:
    """min_interval = 0.5 on the pendulum (verified intervals about 0.15): the floor is applied,
    recorded, warned about once, and no floored decision claims to be verified."""
    sc = load_scenario("example:pendulum-adaptive-samples",
                       overrides={"controller.min_interval": 0.5, "simulation.duration": 2.0})
    res = sc.run()
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    floored = [c for c in mpc if "floor" in c]
    assert floored
    for c in floored:
        ap = c["a_priori"]
        assert not ap["verified_before_sending"] and ap["interval_bound"] == "floor"
        assert sum(c["intervals"]) == pytest.approx(0.5)
        assert ap["verified_interval"] is None or ap["verified_interval"] < 0.5
        assert ap["predicted_cost"] is None
    assert sum("min_interval" in w for w in res.warnings) == 1
    assert sum("could not be verified before sending" in w for w in res.warnings) == 1


def test_the_disturbance_margin_is_the_sound_L_J_times_the_gronwall_bound() -> None:
    """With w_max = 0.002 on Example 4.1 and margin = "sound" the margin is L_J of (4.17) times
    (w_max / L_phi)(e^{L_phi Delta} - 1); with L_J ~ 1e20 no interval can be verified, and each
    decision says so and names its fallback.  By default (margin = "local") the margin takes
    the decision's own L_J instead, is far smaller, and says it is an estimate."""
    disturbed = {**ALG_4_2_EX_4_1, "disturbance.bound": 0.002, "disturbance.norm": "2",
                 "disturbance.seed": 3, "simulation.duration": 1.0}
    table = example("example-4.1", {**disturbed, "controller.margin": "sound"})
    sc = scenario_from_dict(table, source="<ex-4.1 disturbed>")
    s = sc.strategy
    packet = s.decide(0.0, np.asarray(sc.x0, float))
    ap = packet.certificate["a_priori"]
    total = sum(packet.certificate["intervals"])
    L_phi = s.lipschitz["L_phi"]
    assert ap["margin"] == pytest.approx(s.sound_L_J * 0.002 / L_phi * math.expm1(L_phi * total))
    assert ap["margin_kind"] == "sound L_J (4.17)"
    assert not ap["verified_before_sending"]
    assert ap["interval_bound"] in ("sound L_J (4.17)", "delta")
    assert ap["verified_interval"] is None and ap["candidates"] >= 2
    assert s.disturbance_bound("2") == pytest.approx(0.002)     # the disturbance is covered
    local = scenario_from_dict(example("example-4.1", disturbed), source="<ex-4.1 disturbed>")
    ap_local = local.strategy.decide(0.0, np.asarray(local.x0, float)).certificate["a_priori"]
    assert "estimate" in ap_local["margin_kind"]
    assert 0.0 < ap_local["margin"] < 1e-6 * ap["margin"]


def test_decisions_after_a_retry_are_verified_before_sending() -> None:
    """10 % loss on both links (the seeds of tests/test_guarantees_under_loss.py): the decisions
    answering a repeated report (fault "retry") are verified before sending like every other;
    the monitor cannot compare them (holds None) but the check before sending did."""
    sc = load_scenario("example:pendulum-adaptive-samples", overrides={
        "simulation.duration": 4.0, "channel.uplink": {"loss": 0.3, "seed": 11},
        "channel.downlink": {"loss": 0.3, "seed": 12}})
    res = sc.run()
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    retried = [c for c in mpc if "retry" in c["faults"]]
    assert retried
    assert all(c["a_priori"]["verified_before_sending"] for c in mpc)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0


def test_with_a_delay_the_prediction_starts_from_the_predicted_start_state() -> None:
    """Remark 4.4 (channel delay 0.02 each way, tau_d = 0.04): the packet starts at t_k + tau_d
    from the predicted state, its last sample is held tau_d longer, and the check before
    sending predicts x(t_{k+1} + tau_d) as the next decision will: every decision is verified,
    the J* the next decision finds is the predicted one, and the monitor never fails."""
    table = example("example-4.1", {**ALG_4_2_EX_4_1, "channel.delay": 0.02,
                                     "simulation.duration": 6.0})
    sc = scenario_from_dict(table, source="<ex-4.1 delayed>")
    assert sc.strategy.tau_d == pytest.approx(0.04)
    res = sc.run()
    assert not res.failures
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    assert len(mpc) >= 3
    assert all(c["a_priori"]["verified_before_sending"] for c in mpc)
    assert all(sum(c["intervals"]) < 10.0 - 0.04 for c in mpc)
    for prev, nxt in itertools.pairwise(mpc):
        assert nxt["cost"] == pytest.approx(prev["a_priori"]["predicted_cost"], rel=1e-5)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
