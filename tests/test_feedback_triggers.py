"""Chapter 2: event-triggered (2.3) and self-triggered (2.4) state feedback."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.signal import cont2discrete

from apmpc.errors import InputError
from apmpc.loop.simulation import simulate
from apmpc.models import LinearModel, spring_mass_damper
from apmpc.strategies.feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback

DURATION = 10.0
PLANTS = {
    "spring-mass-damper": (spring_mass_damper(), np.array([2.5, 2.0])),
    "unstable": (LinearModel([[0.0, 1.0], [-2.0, 3.0]], [[0.0], [1.0]], name="unstable"),
                 np.array([1.0, -1.0])),
}
STRATEGIES = {"event": EventTriggeredFeedback, "self": SelfTriggeredFeedback}


def _exact_error(model, K, x, s):
    """||x(t_k + s) - x(t_k)|| under u = K x(t_k), by scipy's ZOH (independent of apmpc)."""
    n, m = model.B.shape
    Ad, Bd, *_ = cont2discrete((model.A, model.B, np.eye(n), np.zeros((n, m))), s,
                               method="zoh")
    return float(np.linalg.norm((Ad + Bd @ K - np.eye(n)) @ x))


_RUNS: dict = {}


def _run(plant, kind, sigma_factor=None):
    key = (plant, kind, sigma_factor)
    if key not in _RUNS:
        model, x0 = PLANTS[plant]
        cls = STRATEGIES[kind]
        strategy = cls(model, np.eye(2), 0.1)
        if sigma_factor is not None:
            strategy = cls(model, np.eye(2), 0.1, sigma=sigma_factor * strategy.sigma_max)
        _RUNS[key] = (strategy, simulate(model, strategy, x0, DURATION))
    return _RUNS[key]


@pytest.mark.parametrize("kind", list(STRATEGIES))
@pytest.mark.parametrize("plant", list(PLANTS))
def test_lyapunov_function_is_non_increasing(plant, kind):
    """With 0 < sigma < sigma_max, V(x) = x'Px decreases along the sampled closed loop."""
    strategy, res = _run(plant, kind)
    assert res.completed and res.failures == []
    assert 0 < strategy.sigma < strategy.sigma_max
    V = strategy.lyapunov(res.x)
    assert np.all(np.diff(V) <= 1e-12 * V[0])
    assert V[-1] < 1e-4 * V[0]


@pytest.mark.parametrize("kind", list(STRATEGIES))
@pytest.mark.parametrize("plant", list(PLANTS))
def test_fewer_transmissions_than_periodic_sampling_and_convergence(plant, kind):
    """The triggers transmit less often than sampling every check period would
    (duration / check_period + 1 instants), and the state converges."""
    strategy, res = _run(plant, kind)
    periodic = round(DURATION / strategy.check_period) + 1
    assert res.metrics["transmissions"] < periodic
    assert res.metrics["convergence_time"] is not None
    assert np.linalg.norm(res.x[-1]) <= 1e-3
    assert res.ledger.balanced()
    if kind == "self":
        assert res.metrics["measurements"] == 0         # nothing is measured between reports
    else:
        assert res.metrics["measurements"] > 0          # the plant checks (2.3) itself


@pytest.mark.parametrize("plant", list(PLANTS))
def test_event_trigger_fires_exactly_when_23_fails_at_a_check(plant):
    """Between two reports (2.3) holds at every check time, and each event report is the first
    check at which it fails."""
    strategy, res = _run(plant, "event")
    times = np.array(res.report_times)
    xk = {round(d["t"], 9): np.array(d["x"]) for d in res.decisions}
    for a, b in itertools.pairwise(times):
        x_ref = xk[round(a, 9)]
        inside = (res.t > a + 1e-9) & (res.t < b - 1e-9)
        err = np.linalg.norm(res.x[inside] - x_ref, axis=1)
        assert np.all(err <= strategy.sigma * np.linalg.norm(x_ref) * (1 + 1e-12))
        xb = res.x[np.argmin(np.abs(res.t - b))]
        if b - a < strategy.max_interval - 1e-9:
            assert np.linalg.norm(xb - x_ref) > strategy.sigma * np.linalg.norm(x_ref)


@pytest.mark.parametrize("plant", list(PLANTS))
def test_self_triggered_interval_is_first_crossing_of_23(plant):
    """Gamma(x) is where ||x(t) - x_k|| = sigma ||x_k|| along the exact prediction: below the
    threshold on all of (0, Gamma) and above it just after Gamma."""
    model, x0 = PLANTS[plant]
    strategy = SelfTriggeredFeedback(model, np.eye(2), 0.1)
    rng = np.random.default_rng(5)
    states = [x0, *rng.normal(size=(6, 2))]
    K, sigma = strategy.K, strategy.sigma
    for x in states:
        gamma = strategy.interval(x)
        bound = sigma * np.linalg.norm(x)
        assert 0 < gamma < strategy.max_interval
        assert _exact_error(model, K, x, gamma) == pytest.approx(bound, rel=1e-6)
        assert _exact_error(model, K, x, gamma - 1e-6) < bound
        assert _exact_error(model, K, x, gamma + 1e-6) > bound
        for s in np.linspace(0.0, gamma, 400)[1:-1]:
            assert _exact_error(model, K, x, s) < bound


@pytest.mark.parametrize("plant", list(PLANTS))
def test_self_triggered_run_uses_its_predicted_intervals(plant):
    """Each self-triggered report comes exactly Gamma(x_k) after the previous one."""
    _, res = _run(plant, "self")
    times = np.array(res.report_times)
    gaps = np.diff(times)
    predicted = [d["certificate"]["interval"] for d in res.decisions[:-1]]
    assert gaps == pytest.approx(predicted, abs=1e-9)


@pytest.mark.parametrize("kind", list(STRATEGIES))
@pytest.mark.parametrize("plant", list(PLANTS))
def test_sigma_at_or_above_sigma_max_is_refused(plant, kind):
    """sigma >= sigma_max does not guarantee the decrease of V: InputError naming sigma."""
    model, _ = PLANTS[plant]
    cls = STRATEGIES[kind]
    sigma_max = cls(model, np.eye(2), 0.1).sigma_max
    for sigma in (sigma_max, min(0.99, 1.2 * sigma_max)):
        with pytest.raises(InputError, match="sigma"):
            cls(model, np.eye(2), 0.1, sigma=sigma)


@pytest.mark.parametrize("plant", list(PLANTS))
def test_self_triggered_near_sigma_max_still_decreases(plant):
    """The bound is sufficient up to sigma_max: with sigma = 0.99 sigma_max V still decreases and
    the intervals get longer than with the default 0.9 sigma_max."""
    strategy, res = _run(plant, "self", 0.99)
    V = strategy.lyapunov(res.x)
    assert np.all(np.diff(V) <= 1e-12 * V[0])
    _, default = _run(plant, "self")
    assert res.metrics["transmissions"] <= default.metrics["transmissions"]


def test_self_triggered_floor_is_applied_recorded_and_warned_once():
    """With a floor above Gamma(x) the interval is the floor, the certificate keeps what (2.4)
    asked for, the run warns once; the default floor (check_period) leaves these runs alone."""
    model, x0 = PLANTS["unstable"]
    plain = SelfTriggeredFeedback(model, np.eye(2), 0.1)
    assert plain.min_interval == plain.check_period
    first = plain.interval(x0)
    floored = SelfTriggeredFeedback(model, np.eye(2), 0.1, min_interval=2 * first)
    res = simulate(model, floored, x0, 1.0)
    cert = res.decisions[0]["certificate"]
    assert cert["interval"] == pytest.approx(2 * first)
    assert cert["floor"] == {"requested": pytest.approx(first), "applied": pytest.approx(2 * first)}
    assert len(res.warnings) == 1 and "floor" in res.warnings[0]
    _, default = _run("unstable", "self")
    assert not default.warnings
    assert all("floor" not in d["certificate"] for d in default.decisions)
