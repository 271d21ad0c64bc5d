"""Issue 26, the closed-loop Monte Carlo of an output-feedback example
(tools/output_feedback_monte_carlo.py): Algorithm 3.1 on the angle-only DC motor of
example:dc-motor-encoder with its speed bound active.  From any prior error inside the prior
bound and any bounded encoder noise, the true estimation error never exceeds the reported
deterministic bound b_j, and with X tightened by that bound the true state never leaves X
(without the tightening it does); under Gaussian noise the runs that leave the chance bound are
no more frequent than its stated probability.  The short run here is the script's own function;
the checked-in 2000-run measurement is read back."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MEASURED = ROOT / "docs" / "measurements" / "output-feedback-monte-carlo.json"


def _load_tool():
    path = ROOT / "tools" / "output_feedback_monte_carlo.py"
    spec = importlib.util.spec_from_file_location("output_feedback_monte_carlo", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["output_feedback_monte_carlo"] = module
    spec.loader.exec_module(module)
    return module


tool = _load_tool()


@pytest.fixture(scope="module")
def short() -> dict:
    """40 runs of the bounded-noise variant and the same 40 without the tightening."""
    return tool.monte_carlo(40, workers=1, variants=("bounded", "untightened"))


def test_the_deterministic_bound_holds_at_every_sample_of_every_closed_loop_run(short) -> None:
    assert short["bounded.runs"] == 40 and short["bounded.runs_failed"] == 0
    assert short["bounded.samples_checked"] == 40 * 601
    assert short["bounded.exceedances"] == 0 and short["bounded.runs_exceeding"] == 0
    assert short["bounded.max_error_over_bound"] > 0.5          # and it is not vacuous


def test_the_tightened_constraints_keep_the_true_state_in_x(short) -> None:
    """0 of 40 runs leave X with the tightening; the same runs without it do (the QPs then keep
    only the estimate in X)."""
    assert short["bounded.state_tightening"] > short["bounded.e_max"] > 0
    assert short["bounded.true_state_outside_X"] == 0
    assert short["bounded.max_state_violation"] == 0.0
    assert short["bounded.theorem_violations_no_fault"] == 0
    assert short["bounded.untightened.true_state_outside_X"] > 0


def test_the_prior_errors_reach_the_boundary_of_the_prior_bound() -> None:
    import numpy as np
    rng = np.random.default_rng(0)
    radii = [float(np.linalg.norm(tool.prior_error(i, 0.02, rng))) for i in range(400)]
    assert all(r <= 0.02 * (1 + 1e-12) for r in radii)
    assert sum(abs(r - 0.02) < 1e-12 for r in radii) == 200     # half on the sphere
    compass = {tuple(np.round(tool.prior_error(i, 1.0, rng), 6)) for i in range(0, 32, 4)}
    assert len(compass) == 8 and (1.0, 0.0) in compass and (0.0, -1.0) in compass


def test_the_checked_in_measurement_is_2000_runs_with_no_exceedance_and_no_violation() -> None:
    m = json.loads(MEASURED.read_text(encoding="utf-8"))
    assert m["runs"] == m["bounded.runs"] == m["gaussian.runs"] == 2000
    assert m["bounded.untightened.runs"] == 2000
    assert m["bounded.runs_failed"] == m["gaussian.runs_failed"] == 0
    assert m["bounded.samples_checked"] == 2000 * m["samples_per_run"] == 2000 * 601
    assert m["bounded.exceedances"] == 0 and m["bounded.runs_exceeding"] == 0
    assert m["bounded.true_state_outside_X"] == 0
    assert m["bounded.untightened.true_state_outside_X"] > 0
    # the chance bound: its stated probability over the run, and what was observed
    assert m["gaussian.bound_kind"] == "chance" and m["gaussian.probability"] == 0.01
    assert m["gaussian.union_over_samples"] == 601
    k, n = m["gaussian.runs_exceeding"], m["gaussian.runs"]
    assert m["gaussian.fraction_exceeding"] == k / n
    assert (m["gaussian.ci_low"], m["gaussian.ci_high"]) == pytest.approx(
        tool.clopper_pearson(k, n), rel=1e-12)
    # the observed fraction is below the stated probability, and so is its interval
    assert m["gaussian.fraction_exceeding"] <= m["gaussian.ci_high"] < m["gaussian.probability"]
    # the true state can leave X only in a run whose error left the bound
    assert m["gaussian.true_state_outside_X"] <= k
    for key in ("machine", "command", "wall_time_s", "date_utc"):
        assert m[key]


def test_under_delay_and_loss_the_true_state_leaves_x_only_on_a_recorded_fallback() -> None:
    """The same loop over a channel with delays of 5-20 ms (tau_d = 40 ms, compensated) and 10 %
    loss each way.  The estimation bound is the plant's own and still holds at every sample.  X
    is kept by the decisions, not by the fallback: a lost report leaves the plant on its local
    law (clipped to U, blind to X), and the true state may then leave X.  Each excursion outside X
    begins in a stretch that the next decision records as run on the fallback (the decisions
    after it bring the state back), so the loss of the guarantee is never silent."""
    import numpy as np

    import apmpc
    data = tool.scenario_table("bounded")
    left = 0
    for seed in range(6):
        data["channel"] = {"delay": [0.005, 0.02], "loss": 0.1, "seed": seed}
        sc = apmpc.scenario_from_dict(data, source=tool.EXAMPLE, base=tool.EXAMPLES_DIR)
        assert sc.strategy.tau_d > 0 and sc.strategy.tightening > 0
        res = sc.run()
        bound = res.metrics["estimation"]["error_bound"]
        assert res.metrics["estimation"]["within_bound"] == 1.0, seed
        assert bound["kind"] == "deterministic"
        assert res.metrics["theorem_checks"]["violated_no_fault"] == 0, seed
        lo, hi = sc.strategy.plant_constraints.hard_state_box()
        out = ((res.x > hi + 1e-9) | (res.x < lo - 1e-9)).any(axis=1)
        starts = res.t[out & ~np.concatenate(([False], out[:-1]))]   # each excursion's start
        times = np.array([d["t"] for d in res.decisions])
        for t in starts:
            later = np.flatnonzero(times >= t - 1e-9)
            assert later.size, (seed, t)              # an excursion after the last decision
            faults = res.decisions[later[0]]["certificate"].get("faults", [])
            assert "fallback" in faults, (seed, float(t), faults)
        left += bool(starts.size)
    assert left > 0          # the loss does reach the fallback here: the test is not vacuous
