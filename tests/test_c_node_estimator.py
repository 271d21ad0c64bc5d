"""The generated C plant node with output feedback, in lockstep with the Python plant node
(issue 31): the sensor samples y_j = C x(t_j) + D u(t_j) + v_j every h, the node keeps the
estimate x^ of :mod:`apmpc.numerics.estimation` -- the steady-state and the time-varying
Kalman filter, a Luenberger observer -- propagated exactly between samples
(:mod:`apmpc.loop.sensing`), and reports and acts on it.

The C node is given the measurements the Python :class:`~apmpc.loop.sensing.ObservedDrive`
corrects with (NaN away from the sensor instants: it must find them itself), the same
datagrams on the same clock.  Both compute the estimate in one order of IEEE operations (the
section "the node's arithmetic" of :mod:`apmpc.numerics.estimation`; apmpc_node.c compiled
with ``-ffp-contract=off``): e^{F tau} of the lifted generator by the same [13/13] Pade
approximant over intervals set at run time by the packets' arrivals, the gains and A_h, W_h
from the configuration's exact literals.  So, checked at every step:

* the estimate is the Python node's bit for bit, and every sealed report (the estimate is its
  state) is the Python node's datagram, byte for byte;
* the applied inputs (a sampled local law acts on x^) agree to ``RTOL`` relative;
* the wake-ups (the sensor instants among them), the fate of every datagram and the books
  (sensor samples included) are the same.

``RTOL`` = 1e-12, what the state-feedback lockstep allows the inputs (the difference measured
is 0).  Skipped, with the reason, without a C compiler.
"""

from __future__ import annotations

import math
import random
import tomllib
from collections import Counter

import numpy as np
import pytest
from test_c_node_lockstep import EPOCH, KEY, Network, PythonPlant, bad_datagrams, check_books

from apmpc.loop.engine import ModelDrive
from apmpc.loop.sensing import ObservedDrive
from apmpc.nodegen import generate_node, node_spec
from apmpc.nodegen.host import CNode, build, c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, scenario_from_dict

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

RTOL = 1e-12
_EPS = 1e-10


def encoder(**changes) -> dict:
    """dc-motor-encoder.toml with ``changes`` ({"table.key": value}; None deletes)."""
    data = tomllib.loads((EXAMPLES_DIR / "dc-motor-encoder.toml").read_text())
    for dotted, value in changes.items():
        table, key = dotted.split(".")
        if value is None:
            data[table].pop(key, None)
        else:
            data.setdefault(table, {})[key] = value
    return data


VARIANTS = {
    # the example: the steady-state Kalman filter, Algorithm 3.1 (multiple discretizations)
    "steady-kalman": encoder(),
    # the covariance recursion from P0, with a feedthrough D u
    "time-varying-kalman": encoder(**{"estimator.time_varying": True,
                                      "estimator.P0": [[0.01, 0.0], [0.0, 0.04]],
                                      "plant.D": [[0.02]]}),
    # a Luenberger observer (its poles placed), periodic MPC: GridTrajectory ramps between
    # samples, the sampled local law on the estimate as fallback
    "luenberger-periodic": encoder(**{"estimator.kind": "luenberger",
                                      "estimator.poles": [0.5, 0.6],
                                      "plant.process_noise": None,
                                      "controller.strategy": "periodic",
                                      "controller.M": None, "controller.delta": 0.1,
                                      "controller.ocp": "continuous",
                                      "controller.parametrization": "linear",
                                      "controller.apply": "trajectory"}),
    # no estimator: the node reports its measurement y = x + v (C = I) and samples its local
    # law every h: bit-identical reports
    "measured-state": encoder(**{"plant.C": [[1.0, 0.0], [0.0, 1.0]],
                                 "plant.process_noise": None, "estimator.kind": "none",
                                 "estimator.x0": None, "estimator.initial_error": None,
                                 "measurement.noise": {"kind": "uniform", "bound": 0.001,
                                                       "seed": 2}}),
    # event-triggered feedback: the RelativeErrorRule (2.3) checked on the estimate
    "kalman-event-triggered": encoder(**{"controller.strategy": "event-triggered-feedback",
                                         "controller.M": None, "controller.horizon": None,
                                         "controller.delta": None,
                                         "controller.check_period": 0.02}),
}


def lockstep(sc, tmp, *, duration: float, seed: int, loss: float = 0.1
             ) -> tuple[dict, Counter, PythonPlant, ObservedDrive, float, int]:
    """Both nodes over ``duration``; returns the C books, the Python fates, the Python plant,
    its observed drive, the largest relative difference of the inputs and the steps."""
    spec = node_spec(sc)
    generate_node(sc, tmp, spec=spec)
    lib = build(tmp, "shared")
    est = sc.estimator
    sensor = sc.sensor if est is None else est.sensor
    n, m, p = sc.model.n, sc.model.m, sensor.p
    py = PythonPlant(sc, spec, None, session=0x5EED)
    c = CNode(lib, n, m, KEY, p=None if est is None else p, session=0x5EED, wall=EPOCH)
    net = Network(sc, None, seed, loss)
    strategy = sc.strategy
    measured: list[np.ndarray] = []
    if est is not None:
        correct = est.correct

        def recording(j, x_prior, u, y):            # the y ObservedDrive corrects with
            measured.append(np.array(y, float))
            return correct(j, x_prior, u, y)

        est.correct = recording
    truth = ModelDrive(sc.model, sc.x0, np.asarray(strategy.Q, float),
                       np.asarray(strategy.R, float), sc.output_step, sc.disturbance, {},
                       sc.reltol, targets=strategy.target_schedule())
    drive = ObservedDrive(truth, sensor, est, py.ledger, m=m, x_hat0=sc.x_hat0)
    rng = random.Random(seed + 1)
    bad_times = sorted(rng.uniform(0.1, duration) for _ in range(3))
    t, worst, steps, used = 0.0, 0.0, 0, 0
    while True:
        for datagram in net.due(t):
            assert c.on_datagram(datagram, t, EPOCH + t) == py.on_datagram(datagram, t), t
        while bad_times and bad_times[0] <= t + _EPS:
            bad_times.pop(0)
            for name, datagram in bad_datagrams(net, py, None, t, rng):
                assert c.on_datagram(datagram, t, EPOCH + t) == py.on_datagram(datagram, t), \
                    (name, t)
        x_hat = drive.x
        y = measured[used] if len(measured) > used else np.full(p, math.nan)
        used = len(measured)
        u_py, t_py, reports = py.step(t, x_hat)
        u_c, t_c = c.step(t, y if est is not None else x_hat)
        scale = max(1.0, float(np.linalg.norm(x_hat)))
        if est is not None:
            assert c.estimate.tobytes() == x_hat.tobytes(), (t, c.estimate, x_hat)
        worst = max(worst, float(np.max(np.abs(u_c - u_py), initial=0.0)) / scale)
        np.testing.assert_allclose(u_c, u_py, rtol=RTOL, atol=RTOL * scale, err_msg=f"t = {t}")
        t_py = max(min(t_py, drive.next_wake(t)), t)
        assert t_c == pytest.approx(t_py, rel=1e-12, abs=1e-12), t
        for report in reports:
            sealed_c, sealed_py = c.poll(EPOCH + t), py.seal(report, t)
            assert sealed_c == sealed_py, (t, report)
            net.send(report)
        assert c.poll(EPOCH + t) is None
        steps += 1
        if t >= duration - _EPS:
            break
        t_next = min(t_py, net.next_arrival(), bad_times[0] if bad_times else math.inf,
                     duration)
        drive.set_law(t, py.law)
        drive.advance(t_next)
        t = max(t, t_next)
    return c.ledger(), Counter(py.fates), py, drive, worst, steps


@pytest.mark.parametrize("variant", list(VARIANTS))
def test_c_estimator_is_the_python_estimator(variant, tmp_path):
    """The estimate and the reports of the C node are the Python node's bit for bit, its inputs
    to ``RTOL``; the same sensor samples, transmissions and drops."""
    sc = scenario_from_dict(VARIANTS[variant], source=variant, base=EXAMPLES_DIR)
    cled, fates, py, drive, worst, steps = lockstep(sc, tmp_path, duration=1.5, seed=31)
    check_books(cled, fates, py)
    samples = len(drive.log.t)            # corrections, or reads of y = x + v
    assert samples >= (100 if sc.estimator is not None else 10)
    if sc.estimator is not None:
        assert cled["sensor_samples"] == py.ledger.sensor_samples == samples
    assert steps >= samples and cled["reports_sent"] >= 3
    assert fates["unauthenticated"] > 0 and fates["replayed"] > 0
    print(f"{variant}: {steps} steps, {samples} samples, {cled['reports_sent']} reports "
          f"bit-identical, largest relative difference of the inputs {worst:.3g}")
