"""Issue 16, output feedback: noisy partial measurements, an estimator at the plant node, and
the event rules on the estimate.

The plant not in the thesis is the DC motor of examples/dc-motor.toml measuring its angle only
(C = [1, 0], rank 1 < n = 2)."""

from __future__ import annotations

import copy
import math
import struct
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla
from typer.testing import CliRunner

import apmpc
from apmpc.cli import app
from apmpc.loop.plant_node import PlantNode
from apmpc.models.measurement import MeasurementNoise, Sensor
from apmpc.numerics.estimation import (
    ExtendedKalmanFilter,
    KalmanFilter,
    Luenberger,
    check_observable,
)
from apmpc.scenario.loading import EXAMPLES_DIR

runner = CliRunner()
A = np.array([[0.0, 1.0], [0.0, -2.0]])
B = np.array([[0.0], [4.0]])
Q, R = np.diag([1.0, 0.05]), np.array([[0.05]])
LIMITS = dict(u_min=-5.0, u_max=5.0, x_min=[-2.0, -4.0], x_max=[2.0, 4.0])
X0 = [1.0, 0.0]


def motor(C: list[list[float]] | None = None) -> apmpc.LinearModel:
    return apmpc.LinearModel(A, B, C=C, name="dc-motor")


def strategies(plant: apmpc.LinearModel) -> dict[str, apmpc.Strategy]:
    lim = apmpc.Constraints(2, 1, **LIMITS)
    return {
        "periodic": apmpc.PeriodicLinearMPC(plant, Q=Q, R=R, horizon=2.0, delta=0.05,
                                            constraints=lim),
        "alg3.1": apmpc.MultipleDiscretizations(plant, Q, R, horizon=2.0, delta=0.05, M=10,
                                                constraints=lim),
        "event-triggered": apmpc.EventTriggeredFeedback(plant, Q, R, check_period=0.01,
                                                        max_interval=1.0),
    }


def run(strategy: apmpc.Strategy, plant: apmpc.LinearModel, std: float, *,
        duration: float = 8.0, seed: int = 4) -> apmpc.Result:
    """A Gaussian-noise run from the true state (initial_error 0), the chance bound opted in
    to (the strategies use it as e_max)."""
    sensor = Sensor(plant.C, 0.01, MeasurementNoise("gaussian", 1, std, seed=seed))
    kf = KalmanFilter(plant, sensor, initial_error=0.0, use_chance_bound=True)
    return apmpc.simulate(plant, strategy, X0, duration, estimator=kf, x_hat0=X0,
                          convergence_radius=0.05)


@pytest.fixture(scope="module")
def noisy_runs() -> dict[tuple[str, float], apmpc.Result]:
    plant = motor([[1.0, 0.0]])
    return {(name, std): run(s, plant, std)
            for std in (0.001, 0.01, 0.04) for name, s in strategies(plant).items()}


# ---- the linear plant under periodic, Algorithm 3.1 and event-triggered feedback -----------
def test_neighbourhood_grows_with_the_noise(noisy_runs) -> None:
    """The state settles into a neighbourhood whose size grows with the noise: the largest
    ||x|| over the last 3 s, for three noise levels, under each scheme."""
    for name in ("periodic", "alg3.1", "event-triggered"):
        sizes = []
        for std in (0.001, 0.01, 0.04):
            r = noisy_runs[(name, std)]
            assert r.completed and not r.failures, (name, std, r.failures)
            tail = r.t >= r.t[-1] - 3.0
            sizes.append(float(np.max(np.linalg.norm(r.x[tail], axis=1))))
        assert sizes[0] < sizes[1] < sizes[2], (name, sizes)
        assert sizes[0] < 0.05, (name, sizes)          # the small noise: close to the origin


def test_aperiodic_schemes_still_transmit_less(noisy_runs) -> None:
    for std in (0.001, 0.01, 0.04):
        periodic = noisy_runs[("periodic", std)].metrics["transmissions"]
        for name in ("alg3.1", "event-triggered"):
            assert noisy_runs[(name, std)].metrics["transmissions"] < periodic, (name, std)


def test_constraints_hold_and_the_sensor_is_counted_apart(noisy_runs) -> None:
    for (name, std), r in noisy_runs.items():
        assert r.metrics["max_constraint_violation"] <= 1e-9, (name, std)
        # 8 s at 0.01 s: 801 samples, none of them a transmission
        assert r.ledger.sensor_samples == 801
        assert r.metrics["estimation"]["samples"] == 801
        assert r.ledger.reports_sent == r.metrics["transmissions"]
        assert r.decisions[0]["certificate"]["estimate"]["kind"] == "kalman"


def test_theorem_3_1_decrease_holds_on_the_estimates(noisy_runs) -> None:
    """Algorithm 3.1 with the filter's (opted-in chance) error bound in Remark 3.3's term:
    (3.18) holds at every decision, along the reported estimates."""
    for std in (0.001, 0.01, 0.04):
        r = noisy_runs[("alg3.1", std)]
        later = [d["certificate"] for d in r.decisions if not d["certificate"]["initial"]]
        assert later
        assert all("theorem_3_1_violation" not in c for c in later)


def test_zero_noise_full_state_equals_todays_run() -> None:
    """C = I and no noise: without an estimator the run is today's run exactly; with a Kalman
    filter it matches to integration accuracy."""
    plant = motor()
    for name in ("periodic", "alg3.1", "event-triggered"):
        today = apmpc.simulate(plant, strategies(plant)[name], X0, 6.0)
        sensor = Sensor(np.eye(2), 0.01)
        plain = apmpc.simulate(plant, strategies(plant)[name], X0, 6.0, sensor=sensor)
        assert plain.report_times == today.report_times, name
        assert np.array_equal(plain.x, today.x) and np.array_equal(plain.u, today.u), name
        assert plain.metrics["transmissions"] == today.metrics["transmissions"]
        kf = KalmanFilter(plant, Sensor(np.eye(2), 0.01), initial_error=0.0)
        filtered = apmpc.simulate(plant, strategies(plant)[name], X0, 6.0, estimator=kf,
                                  x_hat0=X0)
        assert filtered.metrics["transmissions"] == today.metrics["transmissions"], name
        assert np.allclose(filtered.report_times, today.report_times, atol=1e-9)
        assert filtered.metrics["estimation"]["max_error"] < 1e-8


def test_the_mixed_rule_on_the_wire() -> None:
    """The absolute term of the event rule: tag 7, the tag-5 body followed by epsilon; a round
    trip; the thesis's rule (epsilon 0) keeps tag 3; tag 7 with a zero epsilon is refused."""
    from apmpc.loop import wire
    from apmpc.loop.protocol import ControlPacket, RelativeErrorRule, SampleAndHold
    from apmpc.loop.wire import DecodeError
    def packet(rule: RelativeErrorRule) -> ControlPacket:
        return ControlPacket(t=0.5, schedule=SampleAndHold([[1.0]], [0.1]), next_report=rule,
                             reply_to=3, seq=4)

    mixed = RelativeErrorRule([1.0, -0.5], 0.3, 0.01, max_interval=10.0, epsilon=0.02)
    plain = RelativeErrorRule([1.0, -0.5], 0.3, 0.01, max_interval=10.0)
    assert plain.wire_tag == 3 and mixed.wire_tag == 7
    a, b = wire.encode(packet(mixed)), wire.encode(packet(plain))
    # the thesis's body, then no origin (size 0), the deadline (inf) and epsilon
    tail = struct.pack("<H", 0) + struct.pack("<d", math.inf) + struct.pack("<d", 0.02)
    assert mixed.encode() == plain.encode() + tail and len(a) == len(b) + len(tail)
    back = wire.decode(a)
    assert back.next_report.epsilon == 0.02 and wire.encode(back) == a
    ref = np.array([1.0, -0.5])
    r = 0.3 * np.linalg.norm(ref)
    assert not mixed.violated(0.1, 0.0, ref + np.array([r + 0.019, 0.0]))
    assert mixed.violated(0.1, 0.0, ref + np.array([r + 0.021, 0.0]))
    assert plain.violated(0.1, 0.0, ref + np.array([r + 0.001, 0.0]))
    zero = bytearray(a)
    zero[-8:] = struct.pack("<d", 0.0)
    with pytest.raises(DecodeError):
        wire.decode(bytes(zero))


def test_event_triggered_feedback_takes_twice_the_error_bound() -> None:
    plant = motor([[1.0, 0.0]])
    s = strategies(plant)["event-triggered"]
    r = run(s, plant, 0.01, duration=1.0)
    bound = r.metrics["estimation"]["error_bound"]["value"]
    eps = [d["certificate"]["epsilon"] for d in r.decisions]
    assert eps and all(e == pytest.approx(2 * bound) for e in eps)
    full = apmpc.simulate(motor(), strategies(motor())["event-triggered"], X0, 1.0)
    assert {d["certificate"]["epsilon"] for d in full.decisions} == {0.0}


# ---- the estimators against independent computations ---------------------------------------
def test_kalman_gain_is_the_riccati_fixed_point() -> None:
    """The steady-state gain against an independent computation: the covariance recursion
    iterated to its fixed point, and scipy's DARE in the control form of the dual system."""
    plant = motor([[1.0, 0.0]])
    sensor = Sensor(plant.C, 0.02, MeasurementNoise("gaussian", 1, 0.01))
    kf = KalmanFilter(plant, sensor, process_noise=[[0.2, 0.0], [0.0, 1.0]])
    Ah, C, W, V = sla.expm(A * 0.02), plant.C, kf.W_h, kf.V
    P = np.eye(2)
    for _ in range(5000):                                    # P^-_{j+1} from P^-_j
        S = C @ P @ C.T + V
        P = Ah @ (P - P @ C.T @ np.linalg.solve(S, C @ P)) @ Ah.T + W
    L = P @ C.T @ np.linalg.inv(C @ P @ C.T + V)
    assert np.allclose(kf.P_steady, P, rtol=1e-8, atol=1e-14)
    assert np.allclose(kf.gain, L, rtol=1e-8)
    # W_h = int_0^h e^{As} W e^{A's} ds by quadrature
    grid = np.linspace(0.0, 0.02, 2001)
    vals = np.array([sla.expm(A * s) @ kf.W @ sla.expm(A * s).T for s in grid])
    assert np.allclose(W, np.trapezoid(vals, grid, axis=0), rtol=1e-6)


def test_time_varying_kalman_follows_the_covariance_recursion() -> None:
    plant = motor([[1.0, 0.0]])
    sensor = Sensor(plant.C, 0.05, MeasurementNoise("gaussian", 1, 0.02))
    P0 = np.diag([0.5, 2.0])
    kf = KalmanFilter(plant, sensor, time_varying=True, P0=P0)
    Ah, C, W, V = kf.A_h, plant.C, kf.W_h, kf.V
    rng = np.random.default_rng(0)
    P_prior, P, x = P0.copy(), P0.copy(), np.zeros(2)
    for j in range(60):
        y, u = rng.normal(size=1), rng.normal(size=1)
        if j:
            P_prior = Ah @ P @ Ah.T + W
        L = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + V)
        P = (np.eye(2) - L @ C) @ P_prior                  # the standard (non-Joseph) form
        x_ref = x + L @ (y - C @ x)
        x = kf.correct(j, x, u, y)
        assert np.allclose(x, x_ref, atol=1e-12) and np.allclose(kf.P, P, atol=1e-10)
    assert np.allclose(kf.gain, KalmanFilter(plant, sensor).gain, rtol=1e-4)


def test_ekf_on_a_linear_plant_equals_the_kalman_filter() -> None:
    """The EKF's Jacobian of a linear f is A: on the same run it gives the time-varying Kalman
    filter's estimates (same P0; periodic MPC, whose decisions do not use the error bound that
    only the Kalman filter has)."""
    plant = motor([[1.0, 0.0]])
    sensor = Sensor(plant.C, 0.01, MeasurementNoise("gaussian", 1, 0.01, seed=3))
    ekf_model = apmpc.NonlinearModel(lambda x, u: A @ x + B @ u, 2, 1, C=[[1.0, 0.0]])
    P0 = np.diag([0.1, 0.3])
    runs = []
    for est in (KalmanFilter(plant, sensor, time_varying=True, P0=P0),
                ExtendedKalmanFilter(ekf_model, sensor, P0=P0)):
        s = strategies(plant)["periodic"]
        runs.append(apmpc.simulate(plant, s, X0, 4.0, estimator=est, x_hat0=[0.8, 0.1]))
    kf_run, ekf_run = runs
    assert kf_run.report_times == pytest.approx(ekf_run.report_times, abs=1e-9)
    assert np.allclose(kf_run.estimates["x_hat"], ekf_run.estimates["x_hat"], atol=1e-7)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_luenberger_error_bound_holds_along_long_noisy_runs(seed: int) -> None:
    """Bounded (uniform) noise and a bounded disturbance: the deterministic bound holds at every
    sensor sample of a 40 s run (the estimate starts at the true state: initial_error 0), for
    three seeds."""
    plant = motor([[1.0, 0.0]])
    sensor = Sensor(plant.C, 0.02, MeasurementNoise("uniform", 1, 0.01, seed=seed))
    obs = Luenberger(plant, sensor, poles=[0.6, 0.7], initial_error=0.0)
    w = apmpc.UniformDisturbance(2, 0.05, step=0.05, seed=10 + seed)
    s = strategies(plant)["periodic"]
    r = apmpc.simulate(plant, s, X0, 40.0, estimator=obs, x_hat0=X0, disturbance=w)
    est = r.metrics["estimation"]
    bound = est["error_bound"]
    assert bound["kind"] == "deterministic" and bound["initial_error"] == 0.0
    assert est["within_bound"] == 1.0
    assert len(bound["per_sample"]) == est["samples"] == len(r.estimates["t"])
    assert est["max_error"] <= bound["at_samples"]
    # the bound is not vacuous: the error reaches a fair part of it
    assert est["max_error"] > 0.05 * bound["at_samples"]


def test_kalman_chance_bound_is_labelled_with_its_run_probability() -> None:
    """Gaussian noise: the bound is a chance bound over the run's 3001 samples (a union bound,
    failing with probability at most 0.01 over the run), labelled so in every certificate; on
    this run it holds at every sample."""
    plant = motor([[1.0, 0.0]])
    r = run(strategies(plant)["periodic"], plant, 0.02, duration=30.0)
    est = r.metrics["estimation"]
    bound = est["error_bound"]
    assert bound["kind"] == "chance" and bound["probability"] == 0.01
    assert bound["samples"] == est["samples"] == 3001
    assert est["within_bound"] == 1.0
    for d in r.decisions:
        cert = d["certificate"]["estimate"]
        assert cert["bound_kind"] == "chance" and cert["probability"] == 0.01
        assert cert["samples"] == 3001 and cert["state_error"] == bound["value"]


def test_event_rules_see_the_estimate_never_the_true_state(monkeypatch) -> None:
    """Every state the plant node acts on (its event checks included) is the estimate."""
    seen: list[tuple[float, np.ndarray]] = []
    act = PlantNode.act

    def spy(self: PlantNode, t: float, x: np.ndarray):
        seen.append((t, np.array(x)))
        return act(self, t, x)

    monkeypatch.setattr(PlantNode, "act", spy)
    plant = motor([[1.0, 0.0]])
    r = run(strategies(plant)["event-triggered"], plant, 0.01, duration=3.0)
    log = dict(zip(r.estimates["t"].tolist(), r.estimates["x_hat"], strict=True))
    at_samples = [(t, x) for t, x in seen if t in log]
    assert len(at_samples) > 100
    true = {float(t): x for t, x in zip(r.t, r.x, strict=True)}
    differs = 0
    for t, x in at_samples:
        assert np.array_equal(x, log[t])
        if t in true and not np.allclose(x, true[t], atol=1e-6):
            differs += 1
    assert differs > 50                    # the node did not see the true state
    reports = {d["t"]: np.array(d["x"]) for d in r.decisions}
    for t, x in reports.items():           # and reported the estimate
        if t in log:
            assert np.array_equal(x, log[t])


def test_observability_names_the_mode() -> None:
    with pytest.raises(apmpc.InputError, match=r"lambda = -2 .*direction \[-0.5, 1.0\]"):
        check_observable(A, [[2.0, 1.0]])


# ---- nonlinear: the pendulum with an EKF under Algorithm 5.1 --------------------------------
def pendulum_scenario() -> dict:
    d = tomllib.loads((EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text())
    d["controller"] = {"strategy": "intermittent-event", "T0": 2.0, "delta": 0.05,
                       "alpha": 0.5, "gamma": 0.5,
                       "region": {"x_min": [-1.5, -4.0], "x_max": [1.5, 4.0]}}
    d["constraints"].pop("du_max")
    d["terminal"] = {}
    d["plant"]["C"] = [[1.0, 0.0]]                      # the angle only
    d["measurement"] = {"period": 0.01, "noise": {"kind": "uniform", "bound": 0.002,
                                                  "seed": 2}}
    d["estimator"] = {"kind": "ekf", "x0": [1.0, 0.0]}
    d["simulation"]["duration"] = 4.0
    return d


def test_pendulum_with_an_ekf_enters_phi_under_algorithm_5_1() -> None:
    d = pendulum_scenario()
    sc = apmpc.scenario_from_dict(copy.deepcopy(d), base=EXAMPLES_DIR)
    r = sc.run()
    assert r.completed and not r.failures
    assert r.metrics["terminal_entry_time"] is not None
    assert r.metrics["estimation"]["kind"] == "ekf"
    assert r.metrics["estimation"]["final_error"] < 0.01
    # after entering Phi the local controller runs at the plant on the estimate, sampled at
    # the sensor period: the state stays near the origin
    assert np.linalg.norm(r.x[-1]) < 0.05
    periodic = copy.deepcopy(d)
    periodic["controller"] = {"strategy": "periodic", "horizon": 2.0, "delta": 0.05}
    rp = apmpc.scenario_from_dict(periodic, base=EXAMPLES_DIR).run()
    assert r.metrics["transmissions"] < rp.metrics["transmissions"]


# ---- scenario files and bad input -----------------------------------------------------------
def test_the_example_runs_from_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", "example:dc-motor-encoder", "--json", str(out)])
    assert res.exit_code == 0, res.output
    r = apmpc.Result.from_json(out)
    assert r.metrics["estimation"]["kind"] == "kalman"
    assert r.settings["measurement"]["noise"]["kind"] == "uniform"
    assert r.metrics["estimation"]["error_bound"]["kind"] == "deterministic"
    assert r.estimates is not None and r.estimates["x_hat"].shape[1] == 2
    assert "sensor samples" in res.output
    again = apmpc.Result.from_json(out)
    assert again.to_json() == r.to_json()


BASE = (EXAMPLES_DIR / "dc-motor-encoder.toml").read_text()


def _bad(tmp_path: Path, text: str, *needles: str) -> None:
    p = tmp_path / "bad.toml"
    p.write_text(text, encoding="utf-8")
    res = runner.invoke(app, ["run", str(p)])
    assert res.exit_code == 2, (res.output, res.exception)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in res.output, res.output
    for needle in (str(p), *needles):
        assert needle in lines[0], (needle, lines[0])


def test_bad_input_c_of_the_wrong_shape(tmp_path: Path) -> None:
    _bad(tmp_path, BASE.replace("C = [[1.0, 0.0]]", "C = [[1.0, 0.0, 0.0]]"), "[plant] C")


def test_bad_input_unobservable_pair_names_the_mode(tmp_path: Path) -> None:
    # measuring the speed only: the angle's integrator mode lambda = 0 is invisible
    _bad(tmp_path, BASE.replace("C = [[1.0, 0.0]]", "C = [[0.0, 1.0]]"), "[plant] C",
         "not observable", "lambda = 0")


def test_bad_input_negative_noise(tmp_path: Path) -> None:
    _bad(tmp_path, BASE.replace("bound = 0.01", "bound = -0.01"), "[measurement] noise.bound",
         "non-negative")


def test_bad_input_estimator_without_c(tmp_path: Path) -> None:
    _bad(tmp_path, BASE.replace("C = [[1.0, 0.0]]\n", ""), "[plant] C", "needs the measured")


def test_bad_input_no_estimator_with_partial_outputs(tmp_path: Path) -> None:
    text = BASE.replace('kind = "kalman"', 'kind = "none"').replace(
        "x0 = [1.0, 0.0]\ninitial_error = 0.02\n\n[constraints]", "\n[constraints]")
    _bad(tmp_path, text, "[plant] process_noise", "used only with")
    _bad(tmp_path, text.replace("process_noise = 1e-2\n", ""), "[estimator] kind",
         "C must be the identity")


def test_bad_input_unknown_estimator_and_key(tmp_path: Path) -> None:
    _bad(tmp_path, BASE.replace('kind = "kalman"', 'kind = "particle"'), "[estimator] kind")
    _bad(tmp_path, BASE.replace("period = 0.01", "period = 0.01\nrate = 3"),
         "[measurement] rate")
    _bad(tmp_path, BASE.replace('kind = "kalman"', 'kind = "kalman"\npoles = [0.1, 0.2]'),
         "[estimator] poles", "luenberger")


# ---- over a real network (loopback) ---------------------------------------------------------
def test_the_plant_process_estimates_too(tmp_path: Path) -> None:
    """``apmpc plant`` on the encoder scenario: the plant process runs the same sensor and
    filter (its log's start event states them), reports estimates, and the loop converges.
    Only what survives a stall of the machine is asserted (no equality with the simulation)."""
    from test_network import ControllerThread, events, of, run_plant

    from apmpc.net import new_key_file
    from apmpc.net.log import summarize
    key = new_key_file(tmp_path / "key")
    scenario = tmp_path / "enc.toml"
    scenario.write_text(BASE.replace("duration = 6.0", "duration = 3.0"), encoding="utf-8")
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        run_plant(scenario, key, plog, ctrl.port, time_scale=3.0)
    finally:
        ctrl.stop()
    start = of(events(plog), "start")[0]
    assert start["estimator"]["kind"] == "kalman"
    assert start["measurement"]["noise"]["bound"] == [0.01]
    res = summarize(plog, clog)
    assert res.completed and res.decisions
    assert all(d["certificate"]["estimate"]["kind"] == "kalman" for d in res.decisions)
    assert np.linalg.norm(res.x[-1]) < 0.1
    # the summary knows what the simulator's result knows: names, sensor and estimator
    assert res.settings["state_names"] == ["angle", "speed"]
    assert res.settings["estimator"]["kind"] == "kalman"


def test_algorithm_5_1_lowers_its_event_threshold_by_the_error_bound() -> None:
    """Chapter 5: the plant checks (5.24) on its estimate, so the threshold is lowered by the
    estimation error in the P_f-norm; a bound larger than the threshold is said once."""
    sc = apmpc.load_scenario("example:vanderpol-intermittent-event")
    s = sc.strategy
    s.calibrate(sc.x0)
    T, check = 2.0, 0.05
    base = s.event_threshold(T, check)
    e = 0.25 * base / np.sqrt(np.linalg.eigvalsh(s.terminal.P)[-1])
    ocp = s.ocp
    s.set_state_error(e, {"kind": "kalman"})
    assert s.event_threshold(T, check) == pytest.approx(0.75 * base)
    # no state constraints: nothing to tighten, Problem 5.1 and Phi are the same
    assert s.tightening == 0.0 and s.tightened_constraints is None and s.ocp is ocp
    s.set_state_error(10 * e, {"kind": "kalman"})
    assert s.event_threshold(T, check) == 0.0
    assert any("Theorem 5.2 does not cover" in w for w in s.warnings)


def test_bad_input_the_error_bound_keys(tmp_path: Path) -> None:
    _bad(tmp_path, BASE.replace("initial_error = 0.02", "initial_error = -0.02"),
         "[estimator] initial_error")
    _bad(tmp_path, BASE.replace("initial_error = 0.02", "use_chance_bound = 1"),
         "[estimator] use_chance_bound")
    _bad(tmp_path, BASE.replace('kind = "kalman"', 'kind = "ekf"').replace(
        "initial_error = 0.02", "use_chance_bound = true"), "[estimator] use_chance_bound",
         "kalman and luenberger")
    # a bound that leaves nothing of the state constraints once they are tightened by it
    _bad(tmp_path, BASE.replace("initial_error = 0.02", "initial_error = 3.0"),
         "[constraints]", "[estimator]", "empty")


# ---- Algorithm 5.1 keeps its predictions in X tightened by the estimation error -------------
def encoder_under_algorithm_5_1(seed: int, x_hat0: list[float] | None = None,
                                **estimator: float) -> dict:
    """example:dc-motor-encoder under Algorithm 5.1 with its speed bound active (|speed| <= 1.2:
    Problem 5.1's optimal prediction rides it), 1.5 s (Phi is entered at about 0.73 s)."""
    d = tomllib.loads(BASE)
    d["constraints"]["x_min"], d["constraints"]["x_max"] = [-2.0, -1.2], [2.0, 1.2]
    d["controller"] = {"strategy": "intermittent-event", "T0": 2.0, "delta": 0.05,
                       "alpha": 0.5, "gamma": 0.5}
    d["measurement"]["noise"]["seed"] = seed
    d["simulation"]["duration"] = 1.5
    if x_hat0 is not None:
        d["estimator"]["x0"] = x_hat0
    d["estimator"].update(estimator)
    return d


def test_algorithm_5_1_keeps_the_true_state_in_x_with_the_tightened_constraints(
        monkeypatch) -> None:
    """Problem 5.1's state rows are X shrunk by r = e_max g(T_0 + tau_d) (for this LTI plant
    g = e^{max(mu_2(A), 0) tau}, below (5.8)'s sqrt(cond P_f) e^{L_phi tau}); Phi shrinks until
    it lies inside them and T_0* is recomputed there; the true state stays in X at every
    recorded instant of two runs (one from a prior 0.02 off, on the prior ball), which leave X
    without the tightening."""
    runs = [(1, None), (4, [0.986, 0.014])]
    for seed, prior in runs:
        sc = apmpc.scenario_from_dict(encoder_under_algorithm_5_1(seed, prior),
                                      base=EXAMPLES_DIR)
        s = sc.strategy
        mu = float(np.linalg.eigvalsh((A + A.T) / 2.0)[-1])
        assert s.tightening == pytest.approx(s.state_error * math.exp(mu * (s.T0 + s.tau_d)))
        P = s.terminal.P
        lam = np.linalg.eigvalsh(P)
        assert s.tightening < s.state_error * math.sqrt(lam[-1] / lam[0]) * math.exp(
            s.L_phi * s.T0)
        # the OCP's rows are the tightened ones; X itself stays the plant's
        assert s.ocp.constraints is s.tightened_constraints
        assert s.ocp.constraints.x_max[1] == pytest.approx(1.2 - s.tightening)
        assert s.constraints.x_max[1] == 1.2
        # Phi (it touched |speed| <= 1.2) now lies inside the tightened set, Phi_f with it
        reach = s.eps * math.sqrt(np.linalg.inv(P)[1, 1])
        assert reach == pytest.approx(1.2 - s.tightening)
        assert s.ocp.terminal_level == s.terminal.level_f
        assert s.eps_f / s.eps == pytest.approx(0.5)
        assert s.T0_star == pytest.approx(s.calibrate(sc.x0))
        r = sc.run()
        assert r.completed and not r.failures
        assert r.metrics["max_constraint_violation"] == 0.0, seed
        assert r.metrics["estimation"]["within_bound"] == 1.0
        mpc = [d["certificate"] for d in r.decisions if "time_to_terminal" in d["certificate"]]
        assert mpc and all(c["state_tightening"] == s.tightening for c in mpc)
        assert r.settings["strategy"]["state_tightening"] == s.tightening
    monkeypatch.setattr(apmpc.Constraints, "tightened", lambda self, radius: self)
    worst = 0.0
    for seed, prior in runs:
        r = apmpc.scenario_from_dict(encoder_under_algorithm_5_1(seed, prior),
                                     base=EXAMPLES_DIR).run()
        worst = max(worst, r.metrics["max_constraint_violation"])
    assert worst > 0.0


def test_algorithm_5_1_refuses_a_tightening_that_empties_x() -> None:
    d = encoder_under_algorithm_5_1(1, initial_error=1.5)          # |speed| <= 1.2 shrinks away
    with pytest.raises(apmpc.InputError, match=r"\[constraints\].*\[estimator\].*empty") as exc:
        apmpc.scenario_from_dict(d, base=EXAMPLES_DIR)
    assert exc.value.key == "constraints"
