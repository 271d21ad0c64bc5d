"""The generated C plant node with the extended Kalman filter, in lockstep with the Python
plant node (issue 31): the pendulum (pendulum-adaptive-samples.toml, Algorithm 4.2) measures
its angle only, y = theta + v, every h = 0.01 s, and the node keeps the EKF's estimate
(:class:`~apmpc.numerics.estimation.ExtendedKalmanFilter`): between samples x^ follows
x' = f(x^, u) by 16 classical Runge-Kutta steps per period, at a sample the covariance is
propagated with F_j = e^{A h} and W_h(A) of the Jacobian A = df/dx at the last estimate and x^
corrected (Joseph form).

Both nodes run the same CasADi Functions (the RK4 step and the Jacobian): Python evaluates them
with CasADi's virtual machine, the C node runs their generated C (``apmpc_ekf.c``), the same
operations in the same order; the rest (Van Loan's exponential, the gain, the update) is the
node's arithmetic of :mod:`apmpc.numerics.estimation`.  So the estimate is the Python node's
bit for bit and every report is the Python node's datagram byte for byte
(tests/test_c_node_estimator.py's lockstep), inputs to 1e-12.

Also: the EKF under a threshold rule -- the Van der Pol oscillator under Algorithm 5.1 measuring
x1 only, whose PredictionErrorRule is checked on the estimate, so a last-digit difference of
the estimate could decide a crossing differently -- the EKF of an LTI model, generated as the
time-varying Kalman filter; and the compiled POSIX node with the EKF against ``apmpc
controller`` over UDP, counting the simulated run's transmissions.  Skipped, with the reason,
without a C compiler.
"""

from __future__ import annotations

import shutil
import subprocess
import tomllib
from collections import Counter

import pytest
import test_c_node_estimator as estimator_lockstep
from test_c_node_lockstep import check_books
from test_c_node_udp import Controller, events

from apmpc.net import new_key_file, summarize
from apmpc.nodegen import generate_node, node_spec
from apmpc.nodegen.host import build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario, scenario_from_dict

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

def pendulum_ekf() -> dict:
    """pendulum-adaptive-samples.toml measuring its angle only, with an EKF (the variant of
    docs/guide/output-feedback.md)."""
    data = tomllib.loads((EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text())
    data["plant"]["C"] = [[1.0, 0.0]]
    data["measurement"] = {"period": 0.01, "noise": {"kind": "uniform", "bound": 0.002,
                                                     "seed": 2}}
    data["estimator"] = {"kind": "ekf", "x0": [1.0, 0.0]}
    return data


def test_c_ekf_is_the_python_ekf(tmp_path):
    """The EKF's estimate and the reports of the C node are the Python node's bit for bit, the
    inputs to 1e-12; the same sensor samples, transmissions and drops."""
    sc = scenario_from_dict(pendulum_ekf(), source="pendulum-ekf", base=EXAMPLES_DIR)
    cled, fates, py, drive, worst, steps = estimator_lockstep.lockstep(
        sc, tmp_path, duration=1.5, seed=31)
    check_books(cled, fates, py)
    samples = len(drive.log.t)
    assert samples >= 150 and cled["sensor_samples"] == py.ledger.sensor_samples == samples
    assert steps >= samples and cled["reports_sent"] >= 3
    assert fates["unauthenticated"] > 0 and fates["replayed"] > 0
    print(f"pendulum-ekf: {steps} steps, {samples} samples, {cled['reports_sent']} reports "
          f"bit-identical, largest relative difference of the inputs {worst:.3g}")


def vanderpol_ekf() -> dict:
    """vanderpol-intermittent-event.toml (Algorithm 5.1, PredictionErrorRule, ramps between
    grid values) measuring x1 only every 0.02 s, with an EKF."""
    data = tomllib.loads((EXAMPLES_DIR / "vanderpol-intermittent-event.toml").read_text())
    data["plant"]["C"] = [[1.0, 0.0]]
    data["measurement"] = {"period": 0.02, "noise": {"kind": "uniform", "bound": 0.002,
                                                     "seed": 2}}
    data["estimator"] = {"kind": "ekf", "x0": [1.5, 0.0]}
    return data


def test_c_ekf_under_a_threshold_rule_decides_as_the_python_ekf(tmp_path):
    """Algorithm 5.1's PredictionErrorRule checked on the EKF's estimate: the rule fires at
    the same checks at both nodes (the estimate bit for bit), so the same event reports, the
    same datagrams, the same books."""
    sc = scenario_from_dict(vanderpol_ekf(), source="vanderpol-ekf", base=EXAMPLES_DIR)
    cled, fates, py, drive, worst, steps = estimator_lockstep.lockstep(
        sc, tmp_path, duration=1.5, seed=31)
    check_books(cled, fates, py)
    reasons = Counter(r.reason for r in py.node.reports)
    assert reasons["event"] >= 2, reasons          # the rule fired, on the estimate
    assert cled["sensor_samples"] == py.ledger.sensor_samples == len(drive.log.t) >= 75
    print(f"vanderpol-ekf: {steps} steps, reports {dict(reasons)}, largest relative "
          f"difference of the inputs {worst:.3g}")


def test_c_ekf_of_an_lti_model_is_the_time_varying_kalman_filter(tmp_path):
    """On an LTI model the EKF's F_j = e^{A h} does not depend on the estimate: the node is the
    time-varying Kalman filter's (F and W_h computed once, by Van Loan's block exponential),
    bit for bit the Python EKF's."""
    data = estimator_lockstep.encoder(**{"estimator.kind": "ekf",
                                         "estimator.initial_error": None})
    sc = scenario_from_dict(data, source="dc-motor-ekf", base=EXAMPLES_DIR)
    assert node_spec(sc).estimator.kind == "kalman"
    cled, fates, py, drive, worst, steps = estimator_lockstep.lockstep(
        sc, tmp_path, duration=1.0, seed=31)
    check_books(cled, fates, py)
    assert cled["sensor_samples"] == py.ledger.sensor_samples == len(drive.log.t) >= 100
    print(f"dc-motor-ekf: {steps} steps, largest relative difference of the inputs "
          f"{worst:.3g}")


def test_compiled_ekf_node_against_apmpc_controller_counts_the_simulated_transmissions(
        tmp_path):
    """``apmpc-node`` with the EKF (2 s of the pendulum, angle only) against ``apmpc
    controller`` over UDP sends and receives what the simulated run does.  At a tenth of real
    time: the controller's NLP of Algorithm 4.2 takes longer than the plant waits at full
    speed.  The sensor is noise-free: the node draws its own noise sequence, not numpy's, so
    only then can the counts be compared (the EKF with noise is the lockstep test above)."""
    text = (EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text(encoding="utf-8")
    text = (text.replace("[plant]\n", "[plant]\nC = [[1.0, 0.0]]\n")
            .replace("[controller]\n", "[controller]\ntau_d = 0.08\n")
            .replace("duration = 6.0", "duration = 2.0")
            + '\n[measurement]\nperiod = 0.01\nnoise = {kind = "uniform", bound = 0.0, '
              'seed = 2}\n\n[estimator]\nkind = "ekf"\nx0 = [1.0, 0.0]\n')
    shutil.copy(EXAMPLES_DIR / "pendulum.py", tmp_path / "pendulum.py")
    scenario = tmp_path / "pendulum-ekf.toml"
    scenario.write_text(text, encoding="utf-8")
    sc = load_scenario(scenario)
    sim = sc.run()
    generate_node(sc, tmp_path / "node")
    exe = build(tmp_path / "node", "apmpc-node")
    key = new_key_file(tmp_path / "key")
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = Controller(scenario, ["--key-file", str(key)], clog)
    try:
        run = subprocess.run([str(exe), "--controller", f"127.0.0.1:{ctrl.port}", "--key-file",
                              str(key), "--time-scale", "0.1", "--log", str(plog)],
                             capture_output=True, text=True, timeout=80)
    finally:
        ctrl.stop()
    assert run.returncode == 0, run.stderr
    res = summarize(plog, clog)
    # With tau_d = 0.08 scenario s (800 ms of wall time here) every packet starts 0.08 s after
    # its report, in the simulation as at the node, as long as it arrives by then (Remark 4.4's
    # assumption): the counts are then equal.  A packet later than its start is the machine's
    # stall, outside that assumption (the input held meanwhile may take the pendulum where the
    # next OCP is infeasible): only then is the comparison skipped, with the figures.
    lateness = max((p["t"] - p["start"] for p in events(plog) if p["event"] == "packet"),
                   default=0.0)
    if res.ledger.report_retries or lateness > 1e-9:
        pytest.skip(f"the machine stalled the loop: {res.ledger.report_retries} retries, "
                    f"an answer {lateness:.3f} scenario s after its start; failures "
                    f"{[f['reason'][:40] for f in res.failures]}")
    assert res.completed and not res.failures, res.failures
    assert res.ledger.reports_sent == sim.ledger.reports_sent
    assert res.ledger.packets_received == sim.ledger.packets_received
    assert res.metrics["transmissions"] == sim.metrics["transmissions"]
