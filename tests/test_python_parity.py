"""A scheme built from Python takes the defaults of the same scheme built from a scenario file:
the constants Algorithm 4.2 bounds soundly when they are not given, over the region the file
would use (given, or a box around x0 and the target), Assumption 4.2's terminal ingredients;
Algorithms 5.1 and 5.2's L_phi (5.8) bounded the same way, Lemma 5.1's terminal ingredients
and alpha; and the defaults of the linear schemes.  The two runs of one scenario make the same
decisions and the same transmissions."""

from __future__ import annotations

import tomllib
from typing import Any

import casadi as ca
import numpy as np
import pytest

import apmpc
from apmpc import Constraints, InputError
from apmpc.scenario.loading import EXAMPLES_DIR

# the pendulum of example:pendulum-adaptive-samples (examples/pendulum.py), as f(x) + g(x) u
M, L, G, B = 1.0, 1.0, 9.81, 0.1
PENDULUM = {"state_names": ["theta", "omega"], "input_names": ["torque"]}
Q_P, R_P = np.diag([1.0, 0.1]), [[0.1]]
LIMITS = Constraints(2, 1, u_min=-10.0, u_max=10.0, du_max=20.0)
OPTIONS = {"horizon": 2.0, "delta": 0.05, "N": 2, "sigma": 0.9}


def _pendulum() -> apmpc.InputAffineModel:
    return apmpc.InputAffineModel(
        lambda x: ca.vertcat(x[1], G / L * ca.sin(x[0]) - B / (M * L**2) * x[1]),
        lambda x: ca.vertcat(0.0, 1.0 / (M * L**2)), 2, 1, **PENDULUM)


def _same_run(py: apmpc.Result, file: apmpc.Result) -> None:
    """Same decisions (times, intervals, modes, samples sent), same transmissions, same
    trajectory and the same constants, stated the same way."""
    assert py.metrics["transmissions"] == file.metrics["transmissions"]
    assert len(py.decisions) == len(file.decisions)
    for a, b in zip(py.decisions, file.decisions, strict=True):
        assert a["mode"] == b["mode"] and (a["interval"] is None) == (b["interval"] is None)
        np.testing.assert_allclose([a["t"], a["interval"] or 0.0], [b["t"], b["interval"] or 0.0],
                                   rtol=1e-9, atol=1e-12)
        for key in ("intervals", "pattern", "cost", "horizon", "time_to_terminal", "delta_min",
                    "threshold", "checks"):
            if key in b["certificate"]:
                np.testing.assert_allclose(a["certificate"][key], b["certificate"][key],
                                           rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(py.report_times, file.report_times, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(py.x, file.x, rtol=1e-7, atol=1e-9)
    assert py.constants.keys() == file.constants.keys()
    assert py.constants.get("how", {}).get("region") == file.constants.get("how", {}).get(
        "region")


def _example(name: str) -> dict[str, Any]:
    return tomllib.loads((EXAMPLES_DIR / f"{name}.toml").read_text(encoding="utf-8"))


def test_algorithm_4_2_from_python_with_no_constants_equals_the_scenario_file() -> None:
    """example:pendulum-adaptive-samples (its region, its certified epsilon = 0.34) and the
    same problem from Python with no constants: L_phi, L_G, L_F, L_Vf are bounded over the
    region in both, and the runs are the same."""
    file = apmpc.load_scenario("example:pendulum-adaptive-samples").run()
    plant = _pendulum()
    terminal = apmpc.continuous_terminal(plant, Q_P, R_P, LIMITS, decrease=1.0,
                                         convention="x'Px <= epsilon", level=0.34,
                                         level_f=0.17)
    strategy = apmpc.AdaptiveSamples(plant, Q_P, R_P, constraints=LIMITS, terminal=terminal,
                                     region={"x_min": [-1.5, -4.0], "x_max": [1.5, 4.0]},
                                     **OPTIONS)
    py = apmpc.simulate(plant, strategy, [1.0, 0.0], 6.0)
    _same_run(py, file)
    assert py.constants["how"]["given"] == [] and py.constants["how"]["region"] == "given"
    assert py.constants["L_phi"] == pytest.approx(9.81, rel=1e-3)


def test_algorithm_4_2_defaults_are_the_files_defaults() -> None:
    """Without [terminal] and region (a pendulum has no state bounds) the file and Python
    both certify Assumption 4.2's terminal region (decrease 1, Phi = {x'Px <= epsilon}) and
    bound the constants over a box around x0 and the target, which the result states; the
    trajectory stays in it."""
    data = _example("pendulum-adaptive-samples")
    del data["terminal"], data["controller"]["region"]
    file = apmpc.scenario_from_dict(data, source="pendulum.toml", base=EXAMPLES_DIR).run()
    plant = _pendulum()
    py = apmpc.simulate(plant, apmpc.AdaptiveSamples(plant, Q_P, R_P, constraints=LIMITS,
                                                     **OPTIONS), [1.0, 0.0], 6.0)
    _same_run(py, file)
    assert py.terminal["convention"] == "x'Px <= epsilon"
    assert py.terminal["certificate"]["decrease"] == 1.0
    how = py.constants["how"]
    assert how["region"].startswith("a box around x0 = [1.0, 0.0] and the target")
    box = how["computed"]["region"]
    assert np.all(np.array(box["x_min"]) <= py.x.min(axis=0))
    assert np.all(py.x.max(axis=0) <= np.array(box["x_max"]))
    assert not any(d["certificate"].get("outside_constants_region") for d in py.decisions)


def test_algorithm_4_2_refuses_what_its_theorem_does_not_cover() -> None:
    """A plant not known to be input-affine is refused naming InputAffineModel; terminal
    ingredients certified for Lemma 5.1's half decrease are refused (Assumption 4.2 needs
    dV_f/dt <= -F); a given region must hold x0."""
    f = apmpc.NonlinearModel(lambda x, u: ca.vertcat(x[1], ca.sin(x[0]) + u[0]), 2, 1)
    with pytest.raises(InputError, match="InputAffineModel") as info:
        apmpc.AdaptiveSamples(f, Q_P, R_P, constraints=LIMITS, **OPTIONS)
    assert info.value.key == "model.is_input_affine"
    plant = _pendulum()
    half = apmpc.continuous_terminal(plant, Q_P, R_P, LIMITS)        # Lemma 5.1's default
    with pytest.raises(InputError, match=r"decrease=1\.0") as info:
        apmpc.AdaptiveSamples(plant, Q_P, R_P, constraints=LIMITS, terminal=half, **OPTIONS)
    assert info.value.key == "terminal"
    strategy = apmpc.AdaptiveSamples(plant, Q_P, R_P, constraints=LIMITS, constants={
        "L_phi": 9.82, "L_G": 1.0, "L_F": 4.0, "L_Vf": 80.0},
        region={"x_min": [-0.5, -1.0], "x_max": [0.5, 1.0]}, **OPTIONS)
    assert not strategy.pending and strategy.constants()["how"]["given"] == [
        "L_F", "L_G", "L_Vf", "L_phi"]
    with pytest.raises(InputError, match="outside the region") as info:
        strategy.calibrate([1.0, 0.0])
    assert info.value.key == "region"


def test_a_linear_scheme_from_python_equals_the_scenario_file() -> None:
    """example:three-state-multiple-discretizations (Algorithm 3.1, terminal ingredients and
    Remark 3.3's constant left to their defaults) and the same problem from Python."""
    data = _example("three-state-multiple-discretizations")
    file = apmpc.load_scenario("example:three-state-multiple-discretizations",
                               overrides={"simulation.duration": 10.0}).run()
    p, c = data["plant"], data["constraints"]
    plant = apmpc.LinearModel(p["A"], p["B"], state_names=p["state_names"],
                              input_names=p["input_names"])
    strategy = apmpc.MultipleDiscretizations(
        plant, data["cost"]["Q"], data["cost"]["R"], horizon=8.0, delta=0.1, M=25, beta=0.5,
        gamma=0.5, constraints=Constraints(3, 2, **c))
    py = apmpc.simulate(plant, strategy, data["simulation"]["x0"], 10.0)
    _same_run(py, file)
    assert py.terminal == file.terminal


def test_chapter_2_from_python_equals_the_scenario_file() -> None:
    """example:unstable-self-triggered (K, Q_V, check_period and max_interval at their
    defaults) and SelfTriggeredFeedback with the same defaults."""
    data = _example("unstable-self-triggered")
    file = apmpc.load_scenario("example:unstable-self-triggered").run()
    plant = apmpc.LinearModel(data["plant"]["A"], data["plant"]["B"])
    strategy = apmpc.SelfTriggeredFeedback(plant, data["cost"]["Q"], data["cost"]["R"],
                                           sigma=0.2)
    py = apmpc.simulate(plant, strategy, data["simulation"]["x0"],
                        data["simulation"]["duration"])
    _same_run(py, file)
    assert py.settings["strategy"] == file.settings["strategy"]


# --- Algorithms 5.1 and 5.2 -------------------------------------------------------------------

# the forced Van der Pol of example:vanderpol-intermittent-event and -variable-horizon
VDP = {"state_names": ["x1", "x2"], "input_names": ["u"]}
Q_V, R_V, X0_V = np.eye(2), [[0.1]], [1.5, 0.0]
U_V = Constraints(2, 1, u_min=-3.0, u_max=3.0)
CHAPTER_5 = {"intermittent-event": (apmpc.IntermittentEventMPC, {"gamma": 0.5}),
             "variable-horizon": (apmpc.SelfTriggeredVariableHorizonMPC, {})}


def _vanderpol() -> apmpc.NonlinearModel:
    return apmpc.NonlinearModel(
        lambda x, u: ca.vertcat(x[1], -x[0] + 0.5 * (1 - x[0] ** 2) * x[1] + u[0]), 2, 1, **VDP)


def _chapter_5_run(name: str, **given: Any) -> tuple[apmpc.Result, Any]:
    """The example's problem from Python (T0 = 3, delta = 0.1 and the rule's keys; the rest
    ``given`` or left out), calibrated at x0 and disturbed as the file is: uniformly in the
    P_f-ball of Theorem 5.2's bound, seed 0."""
    cls, rule = CHAPTER_5[name]
    plant = _vanderpol()
    strategy = cls(plant, Q_V, R_V, T0=3.0, delta=0.1, constraints=U_V, **rule, **given)
    strategy.calibrate(X0_V)
    w = apmpc.UniformDisturbance(2, strategy.disturbance_bound("P"), "P", P=strategy.terminal.P,
                                 seed=0)
    return apmpc.simulate(plant, strategy, X0_V, 8.0, disturbance=w), strategy


@pytest.mark.parametrize("name", sorted(CHAPTER_5))
def test_algorithms_5_1_and_5_2_from_python_with_no_L_phi_equal_the_scenario_file(
        name: str) -> None:
    """example:vanderpol-<name> as shipped (its region, epsilon = 0.4, epsilon_f = 0.32,
    alpha = 0.5) and the same problem from Python with no L_phi: (5.8) is bounded over the
    region in both, and the runs are the same."""
    file = apmpc.load_scenario(f"example:vanderpol-{name}").run()
    terminal = apmpc.continuous_terminal(_vanderpol(), Q_V, R_V, U_V, level=0.16,
                                         level_f=0.1024)
    py, _ = _chapter_5_run(name, terminal=terminal, alpha=0.5,
                           region={"x_min": [-1.7, -1.7], "x_max": [1.7, 1.7]})
    _same_run(py, file)
    assert py.constants == file.constants
    assert py.constants["how"]["given"] == [] and py.constants["how"]["region"] == "given"
    assert py.constants["L_phi"] == pytest.approx(2.39, rel=1e-2)


@pytest.mark.parametrize("name", sorted(CHAPTER_5))
def test_algorithms_5_1_and_5_2_defaults_are_the_files_defaults(name: str) -> None:
    """Without [terminal], alpha and region (the oscillator has no state bounds) the file and
    Python both certify Lemma 5.1's terminal region (decrease 1/2, Phi = {x'Px <= epsilon^2}),
    take alpha = 0.8 and bound L_phi over a box around x0 and the target, which the result
    states; the same decisions, the same transmissions, and the trajectory stays in the box."""
    data = _example(f"vanderpol-{name}")
    del data["terminal"], data["controller"]["alpha"], data["controller"]["region"]
    file = apmpc.scenario_from_dict(data, source="vanderpol.toml", base=EXAMPLES_DIR).run()
    py, strategy = _chapter_5_run(name)
    _same_run(py, file)
    assert py.constants == file.constants and py.terminal == file.terminal
    assert strategy.alpha == 0.8 and py.settings["strategy"]["alpha"] == 0.8
    assert py.terminal["convention"] == "x'Px <= epsilon^2"
    assert py.terminal["certificate"]["decrease"] == 0.5
    how = py.constants["how"]
    assert how["region"].startswith("a box around x0 = [1.5, 0.0] and the target")
    box = how["computed"]["region"]
    assert box["x_min"] == [-3.0, -3.0] and box["x_max"] == [3.0, 3.0]    # 2 ||x0||_inf
    assert np.all(np.array(box["x_min"]) <= py.x.min(axis=0))
    assert np.all(py.x.max(axis=0) <= np.array(box["x_max"]))
    assert how["computed"]["L_phi_lower"] <= py.constants["L_phi"]
    assert not any(d["certificate"].get("outside_constants_region") for d in py.decisions)


def test_without_calibrate_the_first_decision_fixes_the_region() -> None:
    """Algorithm 5.2 from Python with nothing but the problem, never calibrated: L_phi waits
    for the initial state (stated as pending), the first decision bounds it over the box around
    its state, and the run is the file's (no disturbance, whose bound needs T_0*)."""
    data = _example("vanderpol-variable-horizon")
    del data["terminal"], data["controller"]["alpha"], data["controller"]["region"]
    del data["disturbance"]
    file = apmpc.scenario_from_dict(data, source="vanderpol.toml", base=EXAMPLES_DIR).run()
    plant = _vanderpol()
    strategy = apmpc.SelfTriggeredVariableHorizonMPC(plant, Q_V, R_V, T0=3.0, delta=0.1,
                                                     constraints=U_V)
    assert strategy.pending and strategy.constants()["L_phi"] is None
    assert strategy.constants()["how"]["region"].startswith("pending")
    py = apmpc.simulate(plant, strategy, X0_V, 8.0)
    assert py.metrics["transmissions"] == file.metrics["transmissions"]
    np.testing.assert_allclose(py.report_times, file.report_times, rtol=1e-9, atol=1e-12)
    assert py.constants["L_phi"] == file.constants["L_phi"]
    assert py.constants["how"]["computed"] == file.constants["how"]["computed"]


def test_chapter_5_needs_no_region_for_an_LTI_plant_and_checks_the_delay_once_L_phi_is_known(
        ) -> None:
    """An LTI plant's L_phi is ||A||_(P_f) on all of R^n: bounded at construction, no region.
    A nonlinear plant's waits for x0, and with it the check of tau_d (2 tau_d <= Delta^min at
    T_k* = T_0*, (5.22)), which calibrate(x0) then makes; a given region must hold x0."""
    lti = apmpc.LinearModel([[0.0, 1.0], [-1.0, -0.2]], [[0.0], [1.0]])
    s = apmpc.SelfTriggeredVariableHorizonMPC(lti, np.eye(2), [[0.1]], T0=3.0, delta=0.1,
                                              constraints=U_V)
    how = s.constants()["how"]
    assert not s.pending and how["computed"]["region"] is None
    assert how["region"].startswith("not needed")
    P = s.terminal.P
    S = np.linalg.cholesky(P).T                                 # P = S'S
    assert s.L_phi >= np.linalg.norm(S @ lti.A @ np.linalg.inv(S), 2) * (1 - 1e-12)
    late = apmpc.IntermittentEventMPC(_vanderpol(), Q_V, R_V, T0=3.0, delta=0.1,
                                      constraints=U_V, tau_d=1.0)
    assert late.pending
    with pytest.raises(InputError, match="2 tau_d <= Delta") as info:
        late.calibrate(X0_V)
    assert info.value.key == "tau_d"
    boxed = apmpc.IntermittentEventMPC(_vanderpol(), Q_V, R_V, T0=3.0, delta=0.1,
                                       constraints=U_V, L_phi=2.5,
                                       region={"x_min": [-1.0, -1.0], "x_max": [1.0, 1.0]})
    assert boxed.constants()["how"] == {"given": ["L_phi"]}
    with pytest.raises(InputError, match="outside the region") as info:
        boxed.calibrate(X0_V)
    assert info.value.key == "region"



def test_a_decision_outside_the_region_of_L_phi_is_marked() -> None:
    """(5.8) is bounded over the region only: a given box that holds x0 but not the
    trajectory (|x2| <= 0.3, the oscillator swings to x2 = -0.9) marks the decisions taken
    outside it, and the run says so once."""
    plant = _vanderpol()
    strategy = apmpc.SelfTriggeredVariableHorizonMPC(
        plant, Q_V, R_V, T0=3.0, delta=0.1, constraints=U_V,
        region={"x_min": [-1.6, -0.3], "x_max": [1.6, 0.3]})
    py = apmpc.simulate(plant, strategy, X0_V, 8.0)
    lo, hi = np.array([-1.6, -0.3]), np.array([1.6, 0.3])
    mpc = [d for d in py.decisions if "time_to_terminal" in d["certificate"]]
    marks = [bool(d["certificate"].get("outside_constants_region")) for d in mpc]
    assert marks == [bool(np.any((np.array(d["x"]) < lo) | (np.array(d["x"]) > hi)))
                     for d in mpc]
    assert any(marks) and not all(marks)
    assert sum("left the region of L_phi" in w for w in py.warnings) == 1
