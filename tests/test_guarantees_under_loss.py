"""Every registered scheme on a lossy channel: what it guarantees, and what it says when a
fault puts a decision outside its theorem's assumptions.

For each strategy of the registry, a scenario whose unconstrained local law would leave the
input set U, run with 10 % loss on both links:

* the input the plant applied stays in U (the schemes optimise inside U, and the plant's
  fallback u = K x is clipped to it), and ``max_constraint_violation`` is the violation
  recomputed from the trajectory with the scenario's own [constraints];
* no decision's theorem check fails unless its certificate names a fault
  (``metrics.theorem_checks.violated_no_fault == 0``).
"""

from __future__ import annotations

import numpy as np
import pytest

import apmpc
from apmpc.loop.metrics import constraint_violation
from apmpc.numerics.lqr import lqr
from apmpc.scenario import registry

#: the loss streams' seeds (uplink, downlink); a scheme that reaches its dual mode after two
#: reports gets seeds that lose one of them
SEEDS = {"intermittent-event": (3, 103)}

#: strategy -> (scenario, overrides): every scheme from a state where K x0 leaves U.
CASES = {
    "periodic": ("example:dc-motor", {"controller": {"strategy": "periodic", "horizon": 2.0,
                                                     "delta": 0.05}}),
    "multiple-discretizations": ("example:dc-motor", {}),
    "event-triggered-feedback": ("example:dc-motor", {
        "controller": {"strategy": "event-triggered-feedback", "check_period": 0.01,
                       "max_interval": 1.0}}),
    "self-triggered-feedback": ("example:dc-motor", {
        "controller": {"strategy": "self-triggered-feedback", "check_period": 0.01,
                       "max_interval": 1.0}}),
    "contractive-set": ("example:unstable-contractive-set", {"simulation.duration": 10.0}),
    "adaptive-samples": ("example:pendulum-adaptive-samples", {"simulation.duration": 4.0}),
    "intermittent-event": ("example:vanderpol-intermittent-event",
                           {"simulation.duration": 5.0}),
    "variable-horizon": ("example:vanderpol-variable-horizon", {"simulation.duration": 5.0}),
}
# the linear examples start where the LQR law exceeds |u| <= 5
START = {"example:dc-motor": {"simulation.x0": [1.9, 0.0], "simulation.duration": 6.0}}


def test_every_registered_strategy_has_a_case():
    assert {info.name for info in registry.available()} == set(CASES)


def test_the_linear_cases_start_where_the_lqr_law_leaves_U():
    """|K x0| > 5 V on the DC motor: an unsaturated local law would leave U."""
    scenario = apmpc.load_scenario("example:dc-motor", overrides=START["example:dc-motor"])
    K, _ = lqr(scenario.model.A, scenario.model.B, scenario.strategy.Q,
                  scenario.strategy.R)
    assert np.max(np.abs(K @ scenario.x0)) > 5.0


def _run(name: str) -> tuple[apmpc.Result, apmpc.Constraints]:
    path, extra = CASES[name]
    up, down = SEEDS.get(name, (11, 12))
    overrides = {**START.get(path, {}), **extra,
                 "channel.uplink": {"loss": 0.1, "seed": up},
                 "channel.downlink": {"loss": 0.1, "seed": down}}
    scenario = apmpc.load_scenario(path, overrides=overrides)
    assert scenario.strategy.name == name
    return scenario.run(), scenario.strategy.plant_constraints


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(CASES))
def test_under_10_percent_loss_the_input_stays_in_U_and_every_violation_names_a_fault(name):
    res, box = _run(name)
    assert res.completed, res.failures
    lo, hi = box.u_min, box.u_max
    assert np.all(res.u >= lo - 1e-9) and np.all(res.u <= hi + 1e-9), \
        f"applied input leaves U: [{res.u.min():.4g}, {res.u.max():.4g}] against [{lo}, {hi}]"
    recomputed = constraint_violation(res.x, res.u, box.bounds())
    assert res.metrics["max_constraint_violation"] == pytest.approx(recomputed, abs=1e-12)
    assert any(d["certificate"]["faults"] for d in res.decisions), \
        "the lossy channel should touch some decisions"
    for d in res.decisions:
        check = d["certificate"].get("theorem")
        if check is not None and check["holds"] is False:
            assert d["certificate"]["faults"], f"violation with no fault at t = {d['t']:g}"
    checks = res.metrics.get("theorem_checks")
    if checks is not None:
        assert checks["violated_no_fault"] == 0
