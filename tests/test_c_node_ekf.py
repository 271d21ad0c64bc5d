"""The generated C plant node with the extended Kalman filter, in lockstep with the Python
plant node (issue 31): the pendulum (pendulum-adaptive-samples.toml, Algorithm 4.2) measures
its angle only, y = theta + v, every h = 0.01 s, and the node keeps the EKF's estimate
(:class:`~apmpc.numerics.estimation.ExtendedKalmanFilter`): between samples x^ follows
x' = f(x^, u), at a sample the covariance is propagated with F_j = e^{A h} and W_h(A) of the
Jacobian A = df/dx at the last estimate and x^ corrected (Joseph form).

Python propagates x^ with CVODES (:data:`apmpc.loop.propagation.NONLINEAR_TOLERANCES`:
reltol 1e-9, abstol 1e-10, adaptive), the C node with CasADi-generated classical Runge-Kutta
steps (16 per period) and the Jacobian of CasADi-generated C (``apmpc_ekf.c``).  Adaptive and
fixed-step integrators cannot agree bit for bit; they agree to the integrators' errors, so here
the estimate, the reports' states and the applied inputs agree to ``RTOL`` relative to the
estimate's norm (everything else -- envelopes, sequence numbers, times, reasons, wake-ups, the
fate of every datagram, the books -- is compared exactly, as in tests/test_c_node_estimator.py).

``RTOL`` = 1e-5.  Measured over this 1.5 s run (151 samples): the largest relative difference of
the estimates is 1.5e-7, and it is CVODES's: it does not move with the C node's RK4 steps (4,
16 or 64 per period: 1.5e-7 each) and falls with Python's tolerances (reltol = abstol = 1e-12:
7e-10; 1e-13: 7e-11, with 4 RK4 steps as with 16).  The global error of an adaptive integrator
is not its local tolerance; the EKF's error dynamics contract, so the difference does not build
up (reached in the first 0.3 s, the same over 3 s).  ``RTOL`` leaves a factor of about 60 above
it for other CVODES step sequences (other SUNDIALS builds, other intervals), and is far below
what a wrong Jacobian, a wrong W_h or a missed correction does (reading the Jacobian's nonzeros
as the dense A moved the estimate by 8.6e-3 at the first sample after the prior's).  The rules
this strategy sends are ReportAt (times set by the controller), so no decision at the node
turns on the estimate's last digits.

Also: the EKF of an LTI model, generated as the time-varying Kalman filter, to 1e-12; and the
compiled POSIX node with the EKF against ``apmpc controller`` over UDP, counting the
simulated run's transmissions.  Skipped, with the reason, without a C compiler.
"""

from __future__ import annotations

import shutil
import subprocess
import tomllib

import pytest
import test_c_node_estimator as estimator_lockstep
from test_c_node_lockstep import check_books
from test_c_node_udp import Controller, events

from apmpc.net import new_key_file, summarize
from apmpc.nodegen import generate_node, node_spec
from apmpc.nodegen.host import build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario, scenario_from_dict

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

RTOL = 1e-5


def pendulum_ekf() -> dict:
    """pendulum-adaptive-samples.toml measuring its angle only, with an EKF (the variant of
    docs/guide/output-feedback.md)."""
    data = tomllib.loads((EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text())
    data["plant"]["C"] = [[1.0, 0.0]]
    data["measurement"] = {"period": 0.01, "noise": {"kind": "uniform", "bound": 0.002,
                                                     "seed": 2}}
    data["estimator"] = {"kind": "ekf", "x0": [1.0, 0.0]}
    return data


def test_c_ekf_is_the_python_ekf(tmp_path, monkeypatch):
    """The EKF's estimate, the reports and the inputs of the C node are the Python node's to
    ``RTOL``; the same sensor samples, transmissions and drops."""
    sc = scenario_from_dict(pendulum_ekf(), source="pendulum-ekf", base=EXAMPLES_DIR)
    monkeypatch.setattr(estimator_lockstep, "RTOL", RTOL)
    cled, fates, py, drive, worst, steps = estimator_lockstep.lockstep(
        sc, tmp_path, duration=1.5, seed=31)
    check_books(cled, fates, py)
    samples = len(drive.log.t)
    assert samples >= 150 and cled["sensor_samples"] == py.ledger.sensor_samples == samples
    assert steps >= samples and cled["reports_sent"] >= 3
    assert fates["unauthenticated"] > 0 and fates["replayed"] > 0
    print(f"pendulum-ekf: {steps} steps, {samples} samples, largest relative difference of "
          f"the estimates {worst:.3g}")


def test_c_ekf_of_an_lti_model_is_the_time_varying_kalman_filter(tmp_path, monkeypatch):
    """On an LTI model the EKF's F_j = e^{A h} does not depend on the estimate: the node is the
    time-varying Kalman filter's (F and W_h computed once, by Van Loan's block exponential),
    and agrees with Python's EKF to rounding (1e-12 relative, as tests/test_c_node_estimator.py
    requires of the Kalman filters)."""
    data = estimator_lockstep.encoder(**{"estimator.kind": "ekf",
                                         "estimator.initial_error": None})
    sc = scenario_from_dict(data, source="dc-motor-ekf", base=EXAMPLES_DIR)
    assert node_spec(sc).estimator.kind == "kalman"
    monkeypatch.setattr(estimator_lockstep, "RTOL", 1e-12)
    cled, fates, py, drive, worst, steps = estimator_lockstep.lockstep(
        sc, tmp_path, duration=1.0, seed=31)
    check_books(cled, fates, py)
    assert cled["sensor_samples"] == py.ledger.sensor_samples == len(drive.log.t) >= 100
    print(f"dc-motor-ekf: {steps} steps, largest relative difference of the estimates "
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
    assert res.completed and not res.failures, res.failures
    # With tau_d = 0.08 scenario s (800 ms of wall time here) every packet starts 0.08 s after
    # its report, in the simulation as at the node, as long as it arrives by then (Remark 4.4's
    # assumption): the counts are then equal.  A packet later than its start is the machine's
    # stall, outside that assumption: only then is the comparison skipped, with the figures.
    lateness = max((p["t"] - p["start"] for p in events(plog) if p["event"] == "packet"),
                   default=0.0)
    if res.ledger.report_retries or lateness > 1e-9:
        pytest.skip(f"the machine stalled the loop: {res.ledger.report_retries} retries, "
                    f"an answer {lateness:.3f} scenario s after its start")
    assert res.ledger.reports_sent == sim.ledger.reports_sent
    assert res.ledger.packets_received == sim.ledger.packets_received
    assert res.metrics["transmissions"] == sim.metrics["transmissions"]
