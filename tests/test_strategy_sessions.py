"""Sessions of one scenario share its immutable problem and decide independently.

``Strategy.session()`` (issue 29) returns a strategy for a new plant session that shares the
problem data of the one it is made from -- the condensed matrices of Problem 3.1 (S_x, S_u,
H, A_con and their scaled copies), the contractive set of Algorithm 3.2, the gains and
Lyapunov matrix of Chapter 2 -- and holds its per-session state alone: the last decision of
(3.17)-(3.18), the decrease check, the inputs sent under a delay, the solver workspaces and
warm starts.  A session's decisions are those of a strategy built anew from the scenario's
table, bit for bit, however the sessions' decisions interleave and whatever the strategy it
was made from decided before.
"""

from __future__ import annotations

import copy
import json
from typing import Any

import numpy as np
import pytest

from apmpc._json import json_default
from apmpc.errors import InfeasibleProblem, InputError
from apmpc.loop.protocol import ControlPacket, HoldLast, ReportAt, SampleAndHold
from apmpc.loop.strategy import Strategy
from apmpc.loop.wire import encode
from apmpc.net.controller import fresh_strategy
from apmpc.scenario.loading import load_scenario, scenario_from_dict

# name, overrides, and the scale of x0 for the reports: Example 3.2 from 6 x0, where five
# constraints of Problem 3.1 are active (so DAQP's working set carries over between solves)
SCENARIOS = {
    "algorithm-3.1": ("thesis:example-3.2",
                      {"controller.strategy": "multiple-discretizations", "controller.M": 10},
                      6.0),
    "periodic": ("thesis:example-3.2", {}, 6.0),
    "periodic-delay": ("thesis:example-3.1", {"controller.tau_d": 0.2}, 1.0),
    "algorithm-3.2": ("thesis:example-3.3", {}, 1.0),
    "event-triggered": ("example:spring-mass-damper-event-triggered", {}, 1.0),
    "self-triggered": ("example:spring-mass-damper-self-triggered", {}, 1.0),
    "algorithm-3.1-soft-rows": ("example:cart-wall-soft", {}, 0.5),
    "algorithm-3.1-output-feedback": ("example:dc-motor-encoder", {}, 1.0),
}
DECISIONS = 6


@pytest.fixture(scope="module")
def scenarios() -> dict[str, Any]:
    return {key: load_scenario(name, overrides=dict(overrides))
            for key, (name, overrides, _) in SCENARIOS.items()}


def rebuilt(scenario: Any) -> Strategy:
    """The scenario's strategy built anew from its table (no sharing at all)."""
    return scenario_from_dict(copy.deepcopy(scenario.data), source=scenario.source).strategy


def fingerprint(packet: ControlPacket) -> tuple[bytes, str]:
    """The packet on the wire and its certificate, exactly (floats by their repr)."""
    return encode(packet), json.dumps(packet.certificate, sort_keys=True, default=json_default)


def reports(x0: np.ndarray, scale: float, ratio: float) -> list[np.ndarray]:
    """States scale * ratio^k * x0 (inside the feasible set, which holds 0 and x0)."""
    return [scale * ratio ** k * x0 for k in range(DECISIONS)]


def decide_all(strategies: list[Strategy], states: list[list[np.ndarray]], start: float = 0.0
               ) -> tuple[list[list[tuple[float, np.ndarray, tuple[bytes, str]]]], list[float]]:
    """Decisions of the strategies, interleaved (one of each in turn), each at its own states
    and, from ``start``, at the times its packets ask for: per strategy, the (t, x,
    fingerprint) made, and the next time each asks for."""
    made: list[list[tuple[float, np.ndarray, tuple[bytes, str]]]] = [[] for _ in strategies]
    times = [start] * len(strategies)
    for k in range(DECISIONS):
        for j, strategy in enumerate(strategies):
            t, x = times[j], states[j][k]
            packet = strategy.decide(t, x)
            made[j].append((t, x, fingerprint(packet)))
            interval = packet.interval()
            times[j] = t + (interval if interval is not None else strategy.base_interval)
    return made, times


@pytest.mark.parametrize("key", list(SCENARIOS))
def test_interleaved_sessions_decide_as_strategies_built_anew(scenarios, key) -> None:
    """Two sessions made from a strategy that has decided before, interleaved on different
    states, each answer exactly as a strategy built anew answers its own reports: no warm
    start, last decision or ledger entry passes between them or from the strategy they were
    made from."""
    scenario = scenarios[key]
    template = scenario.strategy
    x0 = SCENARIOS[key][2] * np.asarray(scenario.data["simulation"]["x0"], float)
    template.reset()
    # a used template; the sessions' first reports come when it expects its next one (so that
    # its last decision, were it copied, would count)
    _, (start,) = decide_all([template], [reports(x0, 1.0, 0.7)])
    a, b = template.session(), template.session()
    made, _ = decide_all([a, b, template], [reports(x0, 0.9, 0.97), reports(x0, -0.95, 0.9),
                                            reports(x0, 0.5, 0.95)], start)
    for decisions in made[:2]:
        replay = rebuilt(scenario)
        for t, x, seen in decisions:
            assert fingerprint(replay.decide(t, x)) == seen
    assert [seen for *_, seen in made[0]] != [seen for *_, seen in made[1]]


@pytest.mark.parametrize("key", ["algorithm-3.1", "periodic"])
def test_a_session_warm_start_never_leaks_into_another(scenarios, key) -> None:
    """Problem 3.1 at states where input constraints are active, alternately in two
    sessions: DAQP's working set carries over between the solves of one workspace (at some
    of these states the optimum differs in its last bits after another state's solve), so
    each session's answers equal a strategy built anew only if it has workspaces of its own."""
    strategy = scenarios[key].strategy
    rng = np.random.default_rng(3)
    probe, states = strategy.session().problem.qp(1), []
    while len(states) < 2 * DECISIONS:
        x = rng.uniform(-1.0, 1.0, 4) * [6.0, 1.0, 0.3, 0.3]
        try:
            if np.count_nonzero(probe.solve(x).duals):
                states.append(x)
        except InfeasibleProblem:
            pass
    made, _ = decide_all([strategy.session(), strategy.session()],
                         [states[::2], states[1::2]])
    for decisions in made:
        replay = rebuilt(scenarios[key])
        for t, x, seen in decisions:
            assert fingerprint(replay.decide(t, x)) == seen


def test_sessions_of_algorithm_3_1_share_the_matrices_of_every_pattern(scenarios) -> None:
    """The condensed QPs of Problem 3.1 are one set of arrays for all sessions; the buffers
    a solve writes and the DAQP workspaces (its working set) are each session's own."""
    strategy = scenarios["algorithm-3.1"].strategy
    a, b = strategy.session(), strategy.session()
    for i in range(1, strategy.M + 1):
        qa, qb = a.problem.qp(i), b.problem.qp(i)
        assert qa is not qb
        for name in ("S_x", "S_u", "H", "A_con", "_H_scaled", "_A_scaled", "_G"):
            assert getattr(qa, name) is getattr(qb, name)
            assert np.shares_memory(getattr(qa, name), getattr(strategy.problem.qp(i), name))
        assert not np.shares_memory(qa._y, qb._y)
        assert qa._main_solver() is not qb._main_solver()
    assert a._patterns[1] is a.problem.qp(1 + a.d) and a._patterns[1] is not b._patterns[1]


def test_sessions_share_the_set_and_gains_of_the_other_schemes(scenarios) -> None:
    """Algorithm 3.2 shares S and its steps (its LPs are set up per session); periodic MPC its
    QP's matrices and the model of the delay prediction; the Chapter 2 triggers K, P and the
    ZOH grid."""
    contractive = scenarios["algorithm-3.2"].strategy
    a, b = contractive.session(), contractive.session()
    assert a.S is b.S and a._steps is b._steps and a.lps[0] is not b.lps[0]
    periodic = scenarios["periodic-delay"].strategy
    a, b = periodic.session(), periodic.session()
    assert a.problem.qp(1).S_x is b.problem.qp(1).S_x
    assert a.delay._predict.model is b.delay._predict.model
    assert a.delay.check is not b.delay.check and a.delay._sent is not b.delay._sent
    trigger = scenarios["self-triggered"].strategy
    a, b = trigger.session(), trigger.session()
    assert a.P is b.P and a.K is b.K and a._A_s is b._A_s and a.solves is not b.solves


def test_the_controller_opens_a_session_of_the_scenario_strategy(scenarios) -> None:
    scenario = scenarios["algorithm-3.1"]
    served = fresh_strategy(scenario)
    assert served is not scenario.strategy
    assert served.problem.qp(3).S_x is scenario.strategy.problem.qp(3).S_x


class _Unshared(Strategy):
    """A scheme that does not declare its per-session state."""

    def __init__(self, strategy: Strategy):
        super().__init__()
        self.model, self.base_interval = strategy.model, strategy.base_interval

    def _decide(self, t: float, x: np.ndarray) -> ControlPacket:
        return ControlPacket(t=t, schedule=SampleAndHold(np.zeros((1, self.model.m)), [1.0]),
                             next_report=ReportAt(t + 1.0), fallback=HoldLast())


def test_a_scheme_without_a_declared_session_state_is_not_shared(scenarios) -> None:
    with pytest.raises(InputError) as info:
        _Unshared(scenarios["periodic"].strategy).session()
    assert info.value.key == "strategy"
