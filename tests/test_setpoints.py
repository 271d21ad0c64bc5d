"""Setpoints and operating points from scenario files (issue 13): every scheme runs in the error
coordinates about the admissible steady state of its segment's reference."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest

from apmpc import scenario_from_dict
from apmpc.errors import InputError
from apmpc.scenario.loading import EXAMPLES_DIR

TWO_ZONE = tomllib.loads((EXAMPLES_DIR / "two-zone-setpoints.toml").read_text())
STEP = 40.0
TARGETS = [(np.array([4.0, 2.0]), 2.0), (np.array([6.0, 3.0]), 3.0)]   # (x_s, u_s) by hand
SCHEMES = {
    "periodic": {"strategy": "periodic", "horizon": 20.0, "delta": 0.5},
    "alg3.1": {"strategy": "multiple-discretizations", "horizon": 20.0, "delta": 0.5, "M": 8},
    "alg3.2": {"strategy": "contractive-set", "delta": 0.5, "M": 8, "lambda": 0.95},
    "event-triggered-feedback": {"strategy": "event-triggered-feedback",
                                 "check_period": 0.05},
}


def two_zone(controller: dict | None = None, **sections: dict) -> dict:
    data = copy.deepcopy(TWO_ZONE)
    if controller is not None:
        data["controller"] = controller
    for name, table in sections.items():
        data[name] = table
    return data


@pytest.fixture(scope="module")
def runs() -> dict:
    out = {}
    for name, ctl in SCHEMES.items():
        sc = scenario_from_dict(two_zone(ctl))
        out[name] = (sc.run(), sc.strategy)
    return out


@pytest.mark.parametrize("name", list(SCHEMES))
def test_each_segment_converges_to_its_steady_state(runs, name: str) -> None:
    """The steady states are those of the target equations (A x_s + B u_s = 0, C x_s = y);
    each segment ends within the convergence radius of its own x_s; the controller asked for a
    report at the step; the applied input ends at u_s."""
    res, strategy = runs[name]
    for seg, (x_s, u_s) in zip(strategy.segments, TARGETS, strict=True):
        assert np.allclose(seg.x_s, x_s, atol=1e-9) and np.allclose(seg.u_s, u_s, atol=1e-9)
    before = np.searchsorted(res.t, STEP - 1e-9) - 1
    assert np.linalg.norm(res.x[before] - TARGETS[0][0]) <= 0.01
    assert np.linalg.norm(res.x[-1] - TARGETS[1][0]) <= 0.01
    assert abs(res.u[-1][0] - TARGETS[1][1]) <= 0.05
    assert any(abs(t - STEP) <= 1e-9 for t in res.report_times)
    assert res.metrics["convergence_time"] is not None and res.metrics["convergence_time"] > STEP
    assert [s["x_s"] for s in res.metrics["segments"]] == [list(x) for x, _ in TARGETS] or \
        np.allclose([s["x_s"] for s in res.metrics["segments"]], [x for x, _ in TARGETS])


@pytest.mark.parametrize("name", ["periodic", "alg3.1", "alg3.2"])
def test_mpc_keeps_the_constraints_about_the_target(runs, name: str) -> None:
    """The MPC schemes keep 0 <= u <= 5 and the state box in plant coordinates (the shifted
    problem has X - x_s and U - u_s).  (Chapter 2's feedback u = u_s + K e has no constraint
    handling: its first input after the step may leave U.)"""
    res, _ = runs[name]
    assert res.metrics["max_constraint_violation"] <= 1e-9
    assert np.all(res.u >= -1e-9) and np.all(res.u <= 5 + 1e-9)


def test_theorem_3_1_holds_in_error_coordinates(runs) -> None:
    """Algorithm 3.1 on the shifted problem: at every decision of a segment the chosen cost of
    the error decreases, J*_{i_k}(e_k) <= J*_{i_{k-1}}(e_{k-1}) - gamma F (Theorem 3.1), and
    pattern 1's cost bounds it, (3.17); a new segment starts the chain again."""
    res, strategy = runs["alg3.1"]
    inner = [s.strategy for s in strategy.segments]
    prev, segment = None, 0
    for d in res.decisions:
        c = d["certificate"]
        k = 0 if d["t"] < STEP - 1e-9 else 1
        if k != segment:
            prev, segment = None, k
        assert "theorem_3_1_violation" not in c
        assert c["cost"] <= c["costs"]["1"] + inner[k].beta + 1e-9 * max(1, c["costs"]["1"])
        if prev is not None:
            assert c["cost"] <= prev["cost"] - inner[k].gamma * prev["stage_cost"] \
                + 1e-9 * max(1.0, prev["cost"])
        prev = c
        assert c["target"]["x_s"] == pytest.approx(list(TARGETS[k][0]))


def test_aperiodic_schemes_need_fewer_transmissions(runs) -> None:
    periodic = runs["periodic"][0].metrics["transmissions"]
    for name in ("alg3.1", "alg3.2", "event-triggered-feedback"):
        assert runs[name][0].metrics["transmissions"] < periodic, name


def _cost_about(res, targets: list[tuple[float, np.ndarray, np.ndarray]], Q, R) -> float:
    """int (x - x_s)'Q(x - x_s) + (u - u_s)'R(u - u_s) by the trapezoidal rule on the
    recorded samples, the input held between them (exact for held inputs)."""
    starts = [t for t, _, _ in targets]
    idx = np.searchsorted(starts, res.t + 1e-9, side="right") - 1
    xs = np.array([targets[i][1] for i in idx])
    us = np.array([targets[i][2] for i in idx])
    ex, eu = res.x - xs, res.u - us
    fx = np.einsum("ij,jk,ik->i", ex, Q, ex)
    fu = np.einsum("ij,jk,ik->i", eu, R, eu)
    dt = np.diff(res.t)
    return float(np.sum(0.5 * (fx[1:] + fx[:-1]) * dt) + np.sum(fu[:-1] * dt))


@pytest.mark.parametrize("name", ["periodic", "alg3.1"])
def test_recorded_cost_is_about_the_target(runs, name: str) -> None:
    """The run's cost integrates the stage cost of the error, (x - x_s)'Q(x - x_s) +
    (u - u_s)'R(u - u_s), about the segment's steady state (exactly, by the lifted propagation):
    it agrees with a quadrature of the recorded trajectory, and it is small, not the cost of
    holding the plant away from the origin (which grows with the run's length)."""
    res, _ = runs[name]
    Q, R = np.array(TWO_ZONE["cost"]["Q"]), np.array(TWO_ZONE["cost"]["R"])
    targets = [(0.0, *TARGETS[0][:1], np.array([TARGETS[0][1]])),
               (STEP, *TARGETS[1][:1], np.array([TARGETS[1][1]]))]
    about = _cost_about(res, targets, Q, R)
    assert res.metrics["cost"] == pytest.approx(about, rel=2e-3)
    origin = _cost_about(res, [(0.0, np.zeros(2), np.zeros(1))], Q, R)
    assert res.metrics["cost"] < origin / 5


def test_a_target_at_the_origin_records_the_regulation_cost() -> None:
    """A reference whose steady state is the origin gives the regulation run's cost and
    trajectory (the lift with a constant changes nothing)."""
    ctl = SCHEMES["alg3.1"]
    plain = two_zone(ctl, simulation={"x0": [1.0, 0.5], "duration": 20.0},
                     constraints={"u_min": [-5.0], "u_max": [5.0], "x_min": [-1.0, -1.0],
                                  "x_max": [10.0, 10.0]})
    plain.pop("reference")
    tracked = copy.deepcopy(plain)
    tracked["reference"] = {"y": [0.0]}
    a, b = scenario_from_dict(plain).run(), scenario_from_dict(tracked).run()
    np.testing.assert_allclose(b.x, a.x, rtol=0, atol=1e-10)
    assert b.metrics["cost"] == pytest.approx(a.metrics["cost"], rel=1e-9)


def test_operating_point_of_a_plant_with_gravity(tmp_path) -> None:
    """A mass lifted against gravity, h'' = u - 9.81: its origin is not an equilibrium
    (f(0, 0) = [0, -9.81]).  Without an operating point it is refused with a message naming
    [plant] x_op and [reference]; with x_op = [1, 0] the target calculator finds u_s = 9.81
    and periodic MPC holds the mass at h = 1."""
    (tmp_path / "lift.py").write_text(
        "import casadi as ca\n\n\ndef lift(x, u):\n    return ca.vertcat(x[1], u[0] - 9.81)\n")
    data = {"name": "lift", "plant": {"kind": "nonlinear", "dynamics": "lift.py:lift",
                                      "state_dim": 2, "input_dim": 1},
            "constraints": {"u_min": [0.0], "u_max": [20.0]},
            "cost": {"Q": [[1, 0], [0, 0.1]], "R": [[0.1]]},
            "controller": {"strategy": "periodic", "horizon": 3.0, "delta": 0.1},
            "simulation": {"x0": [0.0, 0.0], "duration": 8.0}}
    from apmpc.scenario.loading import scenario_from_dict as build
    with pytest.raises(InputError) as err:
        build(copy.deepcopy(data), base=tmp_path)
    assert err.value.key == "[plant] dynamics"
    assert "x_op" in err.value.message and "[reference]" in err.value.message
    data["plant"]["x_op"] = [1.0, 0.0]
    sc = build(data, base=tmp_path)
    assert sc.strategy.target.u[0] == pytest.approx(9.81, rel=1e-9)
    res = sc.run()
    assert np.linalg.norm(res.x[-1] - [1.0, 0.0]) <= 1e-2
    assert np.all(res.u >= -1e-9) and np.all(res.u <= 20 + 1e-9)


def test_pendulum_held_at_30_degrees_under_algorithm_4_2() -> None:
    """The shipped example: Algorithm 4.2 holds the pendulum at 30 degrees from upright with
    u_s = -m g l sin(30 deg), entering Phi about the target, with far fewer transmissions than
    periodic sampling at delta."""
    from apmpc import load_scenario
    sc = load_scenario(EXAMPLES_DIR / "pendulum-30deg.toml")
    assert sc.strategy.target.u[0] == pytest.approx(-9.81 * math.sin(math.pi / 6), rel=1e-8)
    res = sc.run()
    assert res.metrics["terminal_entry_time"] is not None
    assert np.linalg.norm(res.x[-1] - [math.pi / 6, 0.0]) <= 0.05
    assert res.metrics["transmissions"] < res.settings["duration"] / 0.05 / 4
    # the recorded cost (CVODES quadrature) is about (x_s, u_s)
    target = sc.strategy.target
    Q, R = sc.strategy.Q, sc.strategy.R
    about = _cost_about(res, [(0.0, target.x, target.u)], Q, R)
    assert res.metrics["cost"] == pytest.approx(about, rel=2e-3)
    assert res.metrics["cost"] < _cost_about(res, [(0.0, np.zeros(2), np.zeros(1))], Q, R) / 5


@pytest.mark.parametrize(("sections", "key"), [
    ({"reference": {"y": [1.0, 2.0]}}, "[reference] y"),
    ({"reference": {"y": [20.0]}}, "[reference] y"),
    ({"reference": {"y": [2.0], "steps": [{"t": 90.0, "y": [3.0]}]}}, "[reference] steps[0].t"),
    ({"reference": {"y": [2.0], "steps": [{"t": 0.0, "y": [3.0]}]}}, "[reference] steps[0].t"),
    ({"reference": {"y": [2.0], "x": [4.0, 2.0]}}, "[reference]"),
    ({"reference": {"z": [2.0]}}, "[reference] z"),
])
def test_bad_references(sections: dict, key: str) -> None:
    """A reference of the wrong length, an unreachable one (u_s = 20 > u_max), a step outside
    the run, both y and x, an unknown key: bad input naming the key."""
    with pytest.raises(InputError) as err:
        scenario_from_dict(two_zone(**sections))
    assert err.value.key == key, err.value.one_line()


def test_output_matrix_of_the_wrong_shape() -> None:
    data = two_zone()
    data["plant"]["C"] = [[0.0, 1.0, 0.0]]
    with pytest.raises(InputError) as err:
        scenario_from_dict(data)
    assert err.value.key == "[plant] C"


def test_pendulum_held_at_30_degrees_under_algorithm_5_1() -> None:
    """Algorithm 5.1 on the same shifted problem (T0 = 3, gamma = 0.5): it enters Phi_f about
    the target and holds theta = 30 degrees with a handful of transmissions, no failure."""
    data = tomllib.loads((EXAMPLES_DIR / "pendulum-30deg.toml").read_text())
    data["controller"] = {"strategy": "intermittent-event", "T0": 3.0, "delta": 0.05,
                          "gamma": 0.5, "region": {"x_min": [-1.0, -4.0], "x_max": [1.0, 4.0]}}
    del data["constraints"]["du_max"]
    from apmpc.scenario.loading import scenario_from_dict as build
    res = build(data, base=EXAMPLES_DIR).run()
    assert not res.failures
    assert res.metrics["terminal_entry_time"] is not None
    assert np.linalg.norm(res.x[-1] - [math.pi / 6, 0.0]) <= 1e-3
    assert res.metrics["transmissions"] <= 10


def test_vehicle_hovers_at_its_operating_point() -> None:
    """examples/hover-operating-point.toml: a plant whose origin is no equilibrium, run about
    [plant] x_op = (2, 0); the target calculator finds the hover thrust u_op = m g, and
    Algorithm 4.2 lifts the vehicle from the ground into Phi about x_op and to within the
    convergence radius, within the thrust bounds, with a small fraction of the transmissions
    of sampling at delta."""
    from apmpc import load_scenario
    sc = load_scenario(EXAMPLES_DIR / "hover-operating-point.toml")
    target = sc.strategy.target
    assert target.u[0] == pytest.approx(1.5 * 9.81, rel=1e-8)
    np.testing.assert_allclose(target.x, [2.0, 0.0])
    res = sc.run()
    assert res.completed and not res.failures
    assert res.metrics["terminal_entry_time"] is not None
    assert res.metrics["convergence_time"] is not None
    assert np.linalg.norm(res.x[-1] - [2.0, 0.0]) <= 0.01
    assert res.u.min() >= -1e-9 and res.u.max() <= 30.0 + 1e-9
    assert res.metrics["transmissions"] < res.settings["duration"] / 0.05 / 10


def test_a_constant_setpoint_from_python_is_the_scenario_run() -> None:
    """The guide's snippet: ``apmpc.steady_state``, Algorithm 3.1 built on the shifted plant and
    constraints and steered to the target, ``simulate``: the reports, trajectory and metrics of
    the scenario with ``[reference] y = [2]``, whose strategy is the scheme itself, steered."""
    import apmpc
    sc = scenario_from_dict(two_zone(reference={"y": [2.0]}))
    res = sc.run()
    assert isinstance(sc.strategy, apmpc.MultipleDiscretizations)
    np.testing.assert_allclose(sc.strategy.target.x, TARGETS[0][0], atol=1e-9)
    plant = sc.model
    box = apmpc.Constraints(2, 1, u_min=[0.0], u_max=[5.0], x_min=[-1.0, -1.0],
                            x_max=[10.0, 10.0])
    target = apmpc.steady_state(plant, y=[2.0], constraints=box)
    strategy = apmpc.MultipleDiscretizations(
        plant.about(target.x, target.u), TWO_ZONE["cost"]["Q"], TWO_ZONE["cost"]["R"],
        horizon=20.0, delta=0.5, M=8, constraints=box.shifted(target.x, target.u))
    strategy.steer_to(target)
    py = apmpc.simulate(plant, strategy, [0.0, 0.0], 80.0, convergence_radius=0.01)
    assert py.report_times == res.report_times and len(res.report_times) < 80.0 / 0.5 / 4
    np.testing.assert_allclose(py.x, res.x, rtol=0, atol=1e-9)
    for key in ("transmissions", "convergence_time", "terminal_entry_time", "cost"):
        assert py.metrics[key] == pytest.approx(res.metrics[key], rel=1e-9), key
    assert py.settings["targets"][0]["x_s"] == target.x.tolist()
    assert all(d["certificate"]["target"]["u_s"] == pytest.approx([2.0]) for d in py.decisions)
