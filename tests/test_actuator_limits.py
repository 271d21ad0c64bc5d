"""The plant's fallback keeps the input constraints: a local law K x run after lost packets, far
from Phi, is clipped to the actuator's limits (it used to send 6.17 to a motor limited to 5)."""

from __future__ import annotations

import numpy as np

import apmpc
from apmpc.scenario.loading import load_scenario


def test_fallback_after_lost_packets_keeps_the_input_bounds() -> None:
    sc = load_scenario("example:dc-motor", overrides={
        "simulation.x0": [1.9, 0.0], "channel.loss": 0.7, "channel.seed": 3})
    r = sc.run()
    assert r.completed and r.ledger.packets_lost + r.ledger.reports_lost > 10
    assert np.max(np.abs(r.u)) <= 5.0 + 1e-12
    assert r.metrics["max_constraint_violation"] <= 1e-12
    # the clipped fallback still brings the motor home
    assert r.metrics["convergence_time"] is not None


def test_unconstrained_inputs_are_not_clipped() -> None:
    c = apmpc.Constraints(2, 1)
    assert c.input_box() is None
    c = apmpc.Constraints(2, 1, u_max=[1.0])
    lo, hi = c.input_box()
    assert np.isneginf(lo).all() and hi.tolist() == [1.0]
