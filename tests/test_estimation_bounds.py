"""Issue 26, output-feedback bounds that are bounds: the estimation error bound starts from the
prior's error (per sample, b_j), follows the time-varying Kalman filter's gains, is a chance
bound over the whole run under Gaussian noise (used as e_max only when opted in to), and
Algorithm 3.1 keeps its estimate in X shrunk by it, so the true state keeps X.

The plant is the DC motor of examples/dc-motor.toml measuring its angle only (C = [1, 0]); the
Monte Carlo runs iterate the error recursion e_j = (I - L_j C)(A_h e_{j-1} + d_j) - L_j v_j
(vectorised over 2000 runs), with the gains the filter itself computes."""

from __future__ import annotations

import copy
import math
import tomllib

import numpy as np
import pytest
from scipy.stats import beta

import apmpc
from apmpc.models.constraints import Constraints
from apmpc.models.measurement import MeasurementNoise, Sensor
from apmpc.numerics.estimation import KalmanFilter, run_samples
from apmpc.scenario.loading import EXAMPLES_DIR

A = np.array([[0.0, 1.0], [0.0, -2.0]])
B = np.array([[0.0], [4.0]])
BOX = (np.array([-2.0, -4.0]), np.array([2.0, 4.0]))
EXAMPLE = tomllib.loads((EXAMPLES_DIR / "dc-motor-encoder.toml").read_text())
RUNS, SAMPLES = 2000, 601                     # 6 s at the example's 0.01 s
PERIOD = EXAMPLE["measurement"]["period"]
E0_MAX = EXAMPLE["estimator"]["initial_error"]


def motor() -> apmpc.LinearModel:
    return apmpc.LinearModel(A, B, C=[[1.0, 0.0]], name="dc-motor")


def example_filter(noise: MeasurementNoise, **options) -> KalmanFilter:
    """The example's filter (its plant, sensor period and design noise) for ``noise``."""
    sensor = Sensor(motor().C, PERIOD, noise)
    return KalmanFilter(motor(), sensor, process_noise=EXAMPLE["plant"]["process_noise"],
                        initial_error=E0_MAX, **options)


def filter_gains(kf: KalmanFilter, count: int) -> list[np.ndarray]:
    """The gains the filter applies at samples 0 .. count - 1 (read from the filter itself)."""
    kf.reset()
    gains = []
    for j in range(count):
        kf.correct(j, np.zeros(2), np.zeros(1), np.zeros(1))
        gains.append(kf.gain.copy())
    kf.reset()
    return gains


def error_runs(kf: KalmanFilter, e0: np.ndarray, noise: np.ndarray,
               d: np.ndarray | None = None) -> np.ndarray:
    """||e_j|| (runs x samples) of the recursion from the prior errors ``e0`` (runs x 2) under
    the noise v_j (runs x samples) and the disturbance effects d_j (runs x samples x 2)."""
    C, A_h = kf.sensor.C, kf.A_h
    gains = filter_gains(kf, noise.shape[1])
    out = np.empty(noise.shape)
    e = e0
    for j, L in enumerate(gains):
        G = np.eye(2) - L @ C
        prior = e if j == 0 else e @ A_h.T + (0.0 if d is None else d[:, j])
        e = prior @ G.T - noise[:, j:j + 1] @ L.T
        out[:, j] = np.linalg.norm(e, axis=1)
    return out


def in_ball(rng: np.random.Generator, radius: float, count: int, dim: int = 2) -> np.ndarray:
    """Points inside the 2-norm ball, half of them on its sphere (the worst prior errors)."""
    u = rng.normal(size=(count, dim))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    r = radius * np.where(np.arange(count) % 2 == 0, 1.0, np.sqrt(rng.uniform(size=count)))
    return u * r[:, None]


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    a = (1.0 - level) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


# ---- the deterministic bound from the estimator's default prior ----------------------------
def test_deterministic_bound_holds_at_every_sample_from_the_default_prior() -> None:
    """Bounded noise, periodic MPC on the angle-only motor, the estimator's default prior
    (x^-_0 = 0 while x_0 = [1, 0]) and no initial_error: the bound starts from the largest
    ||x - x^-_0|| over the state box, sqrt(2^2 + 4^2), and holds at every one of the 601
    samples (the steady bound alone, from e_0 = 0, is exceeded at the start by a factor of
    more than 10)."""
    plant = motor()
    sensor = Sensor(plant.C, PERIOD, MeasurementNoise("uniform", 1, 0.01, seed=3))
    kf = KalmanFilter(plant, sensor)
    mpc = apmpc.PeriodicLinearMPC(plant, [[1.0, 0.0], [0.0, 0.05]], [[0.05]], horizon=2.0,
                                  delta=0.05, constraints=Constraints(2, 1, u_min=-5, u_max=5,
                                                                      x_min=BOX[0],
                                                                      x_max=BOX[1]))
    r = apmpc.simulate(plant, mpc, [1.0, 0.0], 6.0, estimator=kf)
    est = r.metrics["estimation"]
    bound = est["error_bound"]
    assert bound["kind"] == "deterministic"
    assert bound["initial_error"] == pytest.approx(math.sqrt(20.0))
    assert "state box" in bound["initial_error_source"]
    per_sample = np.array(bound["per_sample"])
    assert per_sample.size == est["samples"] == len(r.estimates["t"]) == SAMPLES
    true = np.array([r.x[np.argmin(np.abs(r.t - t))] for t in r.estimates["t"]])
    assert np.allclose([r.t[np.argmin(np.abs(r.t - t))] for t in r.estimates["t"]],
                       r.estimates["t"], atol=1e-9)
    errors = np.linalg.norm(true - r.estimates["x_hat"], axis=1)
    assert np.all(errors <= per_sample * (1 + 1e-9))
    assert est["within_bound"] == 1.0
    # what the steady bound alone (from e_0 = 0) missed: the first samples, by far
    assert errors[0] > 10 * bound["steady"] and np.any(errors > bound["steady"])
    assert per_sample[-1] < 0.05 * per_sample[0]       # the bound decays with the prior's error
    assert bound["value"] >= bound["at_samples"] >= per_sample.max() * (1 - 1e-12)


def test_the_time_varying_filter_is_bounded_along_its_riccati_gains() -> None:
    """time_varying with P0: the bound follows the recursion's gains L_j (the bound's gains are
    the filter's own), and from an exact prior it is far larger than the steady-state gain's
    in the first samples (the speed is differentiated from two noisy angles)."""
    noise = MeasurementNoise("uniform", 1, 0.01)
    tv = example_filter(noise, time_varying=True, P0=np.eye(2))
    gains = tv.bound_gains(SAMPLES)
    applied = filter_gains(tv, SAMPLES)
    assert all(np.array_equal(a, b) for a, b in zip(gains, applied, strict=False))
    assert np.allclose(applied[len(gains):], gains[-1], rtol=1e-12)
    tv.initial_error = 0.0
    steady = example_filter(noise)
    steady.initial_error = 0.0
    b_tv = tv.error_bound(samples=SAMPLES).per_sample(SAMPLES)
    b_ss = steady.error_bound(samples=SAMPLES).per_sample(SAMPLES)
    assert b_tv[1] > 10 * b_ss[1]
    assert b_tv[-1] == pytest.approx(b_ss[-1], rel=1e-3)


# ---- Monte Carlo over the error recursion ---------------------------------------------------
@pytest.mark.parametrize("time_varying", [False, True])
@pytest.mark.parametrize("w_max", [0.0, 0.05])
def test_bounded_noise_monte_carlo_never_exceeds_the_bound(time_varying: bool,
                                                           w_max: float) -> None:
    """2000 runs of the example's filter error from prior errors inside the prior ball (half on
    its sphere), encoder noise within +-0.01 (half of it at the extremes), a disturbance effect
    of the bound's largest norm d_max: no sample of any run exceeds b_j."""
    rng = np.random.default_rng(7)
    kf = example_filter(MeasurementNoise("uniform", 1, 0.01),
                        **({"time_varying": True, "P0": np.eye(2)} if time_varying else {}))
    bound = kf.error_bound(w_max, samples=SAMPLES)
    b = bound.per_sample(SAMPLES)
    v = rng.uniform(-0.01, 0.01, size=(RUNS, SAMPLES))
    v[::2] = 0.01 * np.sign(v[::2])
    d = None
    if w_max > 0:
        d_max = w_max * math.expm1(_mu() * PERIOD) / _mu()     # w_max int_0^h e^{mu s} ds
        d = in_ball(rng, d_max, RUNS * SAMPLES).reshape(RUNS, SAMPLES, 2)
    errors = error_runs(kf, in_ball(rng, E0_MAX, RUNS), v, d)
    assert np.all(errors <= b * (1 + 1e-12)), float(np.max(errors / b))
    assert np.max(errors / b) > 0.2                  # and it is not vacuous


def _mu() -> float:
    return float(np.linalg.eigvalsh((A + A.T) / 2.0)[-1])


def test_gaussian_monte_carlo_exceeds_the_chance_bound_at_most_at_its_probability() -> None:
    """Gaussian noise (std 0.005): over 2000 runs of 601 samples from prior errors inside the
    prior ball, the fraction of runs that leave the chance bound at some sample is at most its
    probability 0.01 (Clopper-Pearson 95 % interval below it); the per-sample 99 % radius of the
    stationary covariance, the old bound, is left by most runs even from the stationary
    distribution (where it holds at each sample alone)."""
    rng = np.random.default_rng(11)
    kf = example_filter(MeasurementNoise("gaussian", 1, 0.005), use_chance_bound=True)
    bound = kf.error_bound(samples=SAMPLES)
    assert bound.kind == "chance" and bound.probability == 0.01 and bound.samples == SAMPLES
    b = bound.per_sample(SAMPLES)
    v = rng.normal(scale=0.005, size=(RUNS, SAMPLES))
    errors = error_runs(kf, in_ball(rng, E0_MAX, RUNS), v)
    failed = int(np.sum(np.any(errors > b, axis=1)))
    lo, hi = clopper_pearson(failed, RUNS)
    assert failed / RUNS <= bound.probability and lo <= bound.probability, (failed, lo, hi)
    # the old bound: per sample, from e_0 = 0, at the stationary covariance
    kf.initial_error = 0.0
    old = kf.error_bound().steady
    S = np.linalg.cholesky(_stationary(kf) + 1e-300 * np.eye(2))
    start = rng.normal(size=(RUNS, 2)) @ S.T                   # e_0 ~ N(0, Sigma)
    old_errors = error_runs(kf, _prior_for(kf, start), rng.normal(scale=0.005,
                                                                   size=(RUNS, SAMPLES)))
    per_sample_rate = float(np.mean(old_errors > old))
    run_rate = float(np.mean(np.any(old_errors > old, axis=1)))
    assert per_sample_rate <= 0.011 and run_rate > 0.5, (per_sample_rate, run_rate)


def _stationary(kf: KalmanFilter) -> np.ndarray:
    import scipy.linalg as sla
    L = kf.gain
    M = (np.eye(2) - L @ kf.sensor.C) @ kf.A_h
    return sla.solve_discrete_lyapunov(M, L @ kf.sensor.noise.covariance() @ L.T)


def _prior_for(kf: KalmanFilter, posterior: np.ndarray) -> np.ndarray:
    """e^-_0 = A_h e_{-1} for the errors e_{-1} = ``posterior`` of a sample before t_0 (so
    e_0 = M e_{-1} - L v_0 is stationary when e_{-1} is)."""
    return posterior @ kf.A_h.T


# ---- closed loop: the true state keeps X ------------------------------------------------------
def encoder_scenario(seed: int, x_hat0: list[float] | None = None) -> dict:
    """The example with its speed bound made active (|speed| <= 1.2: the unconstrained run
    reaches 1.59)."""
    d = copy.deepcopy(EXAMPLE)
    d["measurement"]["noise"]["seed"] = seed
    d["constraints"]["x_min"] = [-2.0, -1.2]
    d["constraints"]["x_max"] = [2.0, 1.2]
    if x_hat0 is not None:
        d["estimator"]["x0"] = x_hat0
    return d


def test_algorithm_3_1_keeps_the_true_state_in_x_with_the_tightened_constraints(
        monkeypatch) -> None:
    """Algorithm 3.1 on the encoder example: the QPs keep the estimate in X shrunk by
    e_max max ||e^{As}||, and the true state stays in X at every recorded instant of four runs
    (two of them from a prior 0.02 off, on the prior ball); the same runs without the tightening
    leave X."""
    runs = [(1, None), (2, None), (3, [1.0, -0.02]), (4, [0.986, 0.014])]
    for seed, prior in runs:
        sc = apmpc.scenario_from_dict(encoder_scenario(seed, prior), base=EXAMPLES_DIR)
        s = sc.strategy
        assert s.tightening == pytest.approx(
            s.state_error * math.exp(_mu() * (s.M + s.d) * s.delta))
        assert s.tightened_constraints.x_min[1] == pytest.approx(-1.2 + s.tightening)
        r = sc.run()
        assert r.completed and not r.failures
        assert r.metrics["max_constraint_violation"] == 0.0, seed
        assert r.metrics["estimation"]["within_bound"] == 1.0
        assert all(d["certificate"]["state_tightening"] == s.tightening for d in r.decisions)
        assert r.metrics["theorem_checks"]["violated_no_fault"] == 0
    monkeypatch.setattr(Constraints, "tightened", lambda self, radius: self)
    worst = 0.0
    for seed, prior in runs:
        r = apmpc.scenario_from_dict(encoder_scenario(seed, prior), base=EXAMPLES_DIR).run()
        worst = max(worst, r.metrics["max_constraint_violation"])
    assert worst > 0.0


def test_an_empty_tightened_set_or_a_prior_outside_it_is_refused() -> None:
    d = encoder_scenario(1)
    d["estimator"]["initial_error"] = 1.5                       # |speed| <= 1.2 shrinks away
    with pytest.raises(apmpc.InputError, match=r"\[constraints\].*\[estimator\]"):
        apmpc.scenario_from_dict(d, base=EXAMPLES_DIR)
    d = encoder_scenario(1, [1.0, 1.19])                        # inside X, not inside X - E
    with pytest.raises(apmpc.InputError, match=r"\[estimator\] x0"):
        apmpc.scenario_from_dict(d, base=EXAMPLES_DIR)


def test_gaussian_noise_without_opt_in_gives_no_e_max_and_says_so() -> None:
    """Without use_chance_bound the strategies are told 0 and the run warns; with it they are
    told the chance bound, and the certificates say it is one (probability over the run)."""
    base = copy.deepcopy(EXAMPLE)
    base["measurement"]["noise"] = {"kind": "gaussian", "std": 0.005, "seed": 1}
    base["simulation"]["duration"] = 1.0
    r = apmpc.scenario_from_dict(copy.deepcopy(base), base=EXAMPLES_DIR).run()
    cert = r.decisions[0]["certificate"]["estimate"]
    assert cert["state_error"] == 0.0 and cert["bound_kind"] == "chance"
    assert any("no deterministic guarantee covers the estimation error" in w
               for w in r.warnings)
    base["estimator"]["use_chance_bound"] = True
    r = apmpc.scenario_from_dict(base, base=EXAMPLES_DIR).run()
    cert = r.decisions[0]["certificate"]["estimate"]
    assert cert["bound_kind"] == "chance" and cert["probability"] == 0.01
    assert cert["samples"] == run_samples(1.0, PERIOD) == 101
    assert cert["state_error"] == r.metrics["estimation"]["error_bound"]["value"] > 0
    assert not any("no deterministic guarantee" in w for w in r.warnings)


def test_tightened_constraints_are_x_minus_the_ball() -> None:
    """X - E for the 2-norm ball E of radius r: box bounds move inwards by r, a polytope row by
    r ||H_r||; every point of the ball around a state of the tightened set is in X, and a
    state at the tightened set's boundary has a ball point outside X."""
    X = Constraints(2, 1, u_min=-1, u_max=1, x_min=[-2, -1], x_max=[2, 1],
                    X={"H": [[1.0, 1.0]], "h": [2.5]})
    T = X.tightened(0.1)
    assert np.allclose(T.x_min, [-1.9, -0.9]) and np.allclose(T.x_max, [1.9, 0.9])
    assert np.allclose(T.X[1], [2.5 - 0.1 * math.sqrt(2.0)])
    assert np.array_equal(T.u_min, X.u_min) and np.array_equal(T.u_max, X.u_max)
    rng = np.random.default_rng(0)
    inside = rng.uniform([-1.9, -0.9], [1.9, 0.9], size=(400, 2))
    inside = inside[[T.state_violation(x) == 0.0 for x in inside]]
    ring = 0.1 * np.array([[math.cos(a), math.sin(a)] for a in np.linspace(0, 2 * math.pi, 64)])
    assert all(X.state_violation(x + e) <= 1e-12 for x in inside for e in ring)
    edge = np.array([0.0, 0.9])                         # on the tightened x_max[2]
    assert T.state_violation(edge) == 0.0
    assert X.state_violation(edge + np.array([0.0, 0.1 + 1e-9])) > 0
    with pytest.raises(apmpc.InputError, match=r"error bound 1\.5"):
        X.tightened(1.5)
