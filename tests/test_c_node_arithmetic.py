"""The plant node's arithmetic (apmpc.numerics.estimation, the section "the node's
arithmetic"): the fixed order of IEEE operations that the Python and the generated C node share
so that their estimates are the same bits (tests/test_c_node_estimator.py compares them).  Here,
without a C compiler, that this arithmetic computes what it stands for: e^F against scipy's
``expm`` (both sides of the scaling threshold), the LTI prediction against the exact
propagation of apmpc.loop.propagation, the update and the Kalman step against numpy."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg as sla

from apmpc.models import LinearModel
from apmpc.models.measurement import MeasurementNoise, Sensor
from apmpc.numerics.discretization import van_loan
from apmpc.numerics.estimation import KalmanFilter
from apmpc.numerics.node_arithmetic import node_expm

A = np.array([[0.0, 1.0], [-4.0, -0.6]])
B = np.array([[0.0], [2.0]])


@pytest.mark.parametrize("norm", [0.01, 1.0, 5.0, 40.0, 900.0])
def test_the_node_exponential_is_the_matrix_exponential(norm):
    """[13/13] Pade with scaling and squaring: within 1e-14 ||F|| of scipy's expm (relative
    to its largest entry; the exponential's own condition), for generators below and far above
    the scaling threshold 5.37."""
    rng = np.random.default_rng(int(norm * 100))
    for q in (1, 3, 6):
        F = rng.normal(size=(q, q))
        F *= norm / np.abs(F).sum(axis=0).max()
        F -= np.eye(q) * norm                   # |lambda + norm| <= norm: Re lambda <= 0
        E = np.array(node_expm(F.ravel().tolist(), q)).reshape(q, q)
        ref = sla.expm(F)
        assert np.max(np.abs(E - ref)) <= 1e-14 * max(1.0, 2 * norm) * max(
            1.0, np.abs(ref).max()), (q, norm)


@pytest.mark.parametrize("slope", [None, [0.7]])
def test_the_estimator_prediction_is_the_exact_propagation(slope):
    """x^(tau) under a hold or a ramp: the lifted e^{F tau} z of the node, against Van Loan's
    exponential of the same lifted system (scipy), to 1e-13."""
    kf = KalmanFilter(LinearModel(A, B, C=[[1.0, 0.0]]),
                      Sensor([[1.0, 0.0]], 0.02, MeasurementNoise("uniform", 1, 0.01)))
    x, u = np.array([0.3, -1.2]), np.array([0.4])
    for tau in (1e-4, 0.013, 0.02, 0.5):
        F = np.zeros((4, 4))
        F[:2, :2], F[:2, 2:3] = A, B
        if slope is not None:
            F[2, 3] = 1.0
        z = np.concatenate([x, u, slope if slope is not None else [0.0]])
        ref = (van_loan(F, np.zeros((4, 4)), tau)[0] @ z)[:2]
        got = kf.predict(x, tau, u, None if slope is None else np.array(slope))
        np.testing.assert_allclose(got, ref, rtol=1e-13, atol=1e-15)
        assert kf.predict(x, tau, u, None if slope is None else np.array(slope)).tobytes() \
            == got.tobytes()                      # kept per tau: the same bits again


def test_the_time_varying_kalman_step_is_the_covariance_recursion():
    """L = P^- C' (C P^- C' + V)^{-1}, the Joseph form and x^ = x^- + L (y - C x^- - D u),
    in the node's arithmetic, against numpy to 1e-13, over 50 samples with a feedthrough."""
    sensor = Sensor([[1.0, 0.5], [0.0, 1.0]], 0.05, MeasurementNoise("gaussian", 2, 0.05),
                    D=[[0.1], [0.0]])
    kf = KalmanFilter(LinearModel(A, B, C=sensor.C), sensor, time_varying=True,
                      P0=np.diag([0.3, 2.0]))
    C, D, V, Ah, Wh = sensor.C, sensor.D, kf.V, kf.A_h, kf.W_h
    rng = np.random.default_rng(1)
    P, x = kf.P0.copy(), np.zeros(2)
    for j in range(50):
        y, u = rng.normal(size=2), rng.normal(size=1)
        P_prior = P if j == 0 else Ah @ P @ Ah.T + Wh
        L = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + V)
        G = np.eye(2) - L @ C
        P = G @ P_prior @ G.T + L @ V @ L.T
        ref = x + L @ (y - C @ x - D @ u)
        x = kf.correct(j, x, u, y)
        np.testing.assert_allclose(x, ref, rtol=1e-13, atol=1e-14)
        np.testing.assert_allclose(kf.P, P, rtol=1e-12, atol=1e-15)
