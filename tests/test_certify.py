"""Tests of the interval extension (apmpc.numerics.intervals) and the sound certification of the
terminal-region decrease condition (apmpc.numerics.certify, (2.11), (4.9), (5.6))."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy import linalg
from scipy.optimize import brentq

from apmpc.numerics.certify import (
    CertifyResult,
    DecreaseCondition,
    certify_decrease,
    largest_certified_level,
)
from apmpc.numerics.intervals import interval_eval

RHO, C = 1.0, 0.5  # Lemma 5.1: P from A_K'P + P A_K = -Q*, decrease -1/2 x'Q*x (5.6)


# --- helpers ----------------------------------------------------------------------------------

def _terminal(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, rho: float = RHO):
    """LQR gain of the linearisation (u = K x) and P with A_K'P + P A_K = -rho Q*."""
    P_are = linalg.solve_continuous_are(A, B, Q, R)
    K = -np.linalg.solve(R, B.T @ P_are)
    A_K = A + B @ K
    Q_star = Q + K.T @ R @ K
    P = linalg.solve_continuous_lyapunov(A_K.T, -rho * Q_star)
    return K, 0.5 * (P + P.T), Q_star


def _pendulum():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("pendulum", [x, u], [ca.vertcat(x[1], ca.sin(x[0]) - 0.1 * x[1] + u)])
    A = np.array([[0.0, 1.0], [1.0, -0.1]])
    B = np.array([[0.0], [1.0]])
    return f, *_terminal(A, B, np.eye(2), np.eye(1))


def _three_state():
    """A 3-state plant whose closed-loop Jacobian uses sin, cos, exp, mul, div and pow."""
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
    xdot = ca.vertcat(
        x[1] + 0.5 * x[0] * x[2],
        ca.sin(x[0]) + ca.exp(x[2]) - 1 + u / (1 + x[1] ** 2),
        -x[2] + x[0] ** 2 - 0.2 * x[1] ** 3 + (1 + x[0] ** 2) ** 1.5 - 1,
    )
    f = ca.Function("three", [x, u], [xdot])
    A = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 1.0], [0.0, 0.0, -1.0]])
    B = np.array([[0.0], [1.0], [0.0]])
    return f, *_terminal(A, B, np.eye(3), np.eye(1))


def _in_ellipsoid(P: np.ndarray, level: float, count: int, rng: np.random.Generator):
    """Random points of {x'Px <= level} (uniform in volume) plus points on its boundary."""
    n = P.shape[0]
    L = np.linalg.cholesky(np.linalg.inv(P))  # x = sqrt(level) L y, |y| <= 1
    y = rng.standard_normal((count, n))
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    radius = np.concatenate([rng.random(count // 2) ** (1 / n), np.ones(count - count // 2)])
    return np.sqrt(level) * (y * radius[:, None]) @ L.T


def _lambda_max_T(f, K, P, Q_star, z: np.ndarray) -> np.ndarray:
    """lambda_max(T(z)) independent of apmpc.numerics.certify (scipy sqrtm, casadi jacobian)."""
    n = P.shape[0]
    xs = ca.SX.sym("xs", n)
    J = ca.Function("J", [xs], [ca.jacobian(f(xs, ca.DM(K) @ xs), xs)])
    A_K = np.asarray(J(np.zeros(n)))
    P_half = np.real(linalg.sqrtm(P))
    P_mhalf = np.linalg.inv(P_half)
    Qhat = P_mhalf @ Q_star @ P_mhalf
    Qhat_mhalf = np.linalg.inv(np.real(linalg.sqrtm(Qhat)))
    G, H = Qhat_mhalf @ P_half, P_mhalf @ Qhat_mhalf
    out = []
    for zk in z:
        M = G @ (np.asarray(J(zk)) - A_K) @ H
        out.append(np.linalg.eigvalsh(M + M.T)[-1])
    return np.array(out)


def _decrease(f, K, P, Q_star, x: np.ndarray, c: float = C) -> np.ndarray:
    """2 x'P f(x, Kx) + c x'Q*x for rows x (must be <= 0)."""
    fx = np.asarray(f(x.T, (x @ K.T).T)).T
    return 2 * np.sum((x @ P) * fx, axis=1) + c * np.sum((x @ Q_star) * x, axis=1)


# --- intervals --------------------------------------------------------------------------------

def _test_function():
    x = ca.SX.sym("x", 2)
    exprs = ca.vertcat(
        ca.sin(3 * x[0]) * ca.cos(x[1]),
        ca.sin(x[0] + x[1]),
        ca.cos(x[0] * x[1]),
        x[0] ** 2 - x[0] * x[1],
        x[0] / (2 + x[1] ** 2),
        x[0] / x[1],
        ca.exp(x[0] - x[1] ** 2),
        x[0] ** 3 + x[1] ** -2,
        ca.fabs(x[0]) ** 2.5 + ca.sqrt(x[1] ** 2 + 1),
        ca.tanh(x[0]) * ca.atan(x[1]),
        ca.log(1 + x[0] ** 2) - ca.tan(0.3 * x[1]),
        x[0] ** x[1],
    )
    return ca.Function("g", [x], [exprs])


@pytest.mark.parametrize("width", [0.01, 0.5, 3.0, 20.0])
def test_interval_enclosure_on_random_boxes(width):
    rng = np.random.default_rng(1)
    g = _test_function()
    nb, ns = 200, 60
    centre = rng.uniform(-5, 5, (nb, 2))
    half = width * rng.random((nb, 2))
    lo, hi = centre - half, centre + half
    out_lo, out_hi = interval_eval(g, lo, hi)
    assert out_lo.shape == out_hi.shape == (nb, g.numel_out(0))
    assert np.all(out_lo <= out_hi)
    pts = lo[:, None, :] + rng.random((nb, ns, 2)) * (hi - lo)[:, None, :]
    pts[:, 0, :], pts[:, 1, :] = lo, hi  # the corners are in the box too
    with np.errstate(all="ignore"):
        vals = np.asarray(g(pts.reshape(-1, 2).T)).T.reshape(nb, ns, -1)
    defined = np.isfinite(vals)
    assert defined.mean() > 0.8
    inside = (vals >= out_lo[:, None, :]) & (vals <= out_hi[:, None, :])
    assert np.all(inside | ~defined)


def test_interval_exact_ranges():
    x = ca.SX.sym("x", 2)
    g = ca.Function("g", [x], [ca.vertcat(
        ca.sin(x[0]), ca.cos(x[0]), x[0] ** 2, x[0] * x[1], 1 / x[1], ca.exp(x[0]),
        x[0] ** 2.5, ca.sqrt(x[1]), ca.tan(x[0]))])
    # box, exact ranges (row order as in g); x**2.5 is undefined for x < 0, hence [-inf, inf]
    cases = [
        ([0.0, 2.0], [np.pi, 4.0],
         [(0, 1), (-1, 1), (0, np.pi**2), (0, 4 * np.pi), (0.25, 0.5), (1, np.exp(np.pi)),
          (0, np.pi**2.5), (np.sqrt(2), 2), (-np.inf, np.inf)]),
        ([-2.0, 1.0], [1.0, 3.0],
         [(-1, np.sin(1)), (np.cos(2), 1), (0, 4), (-6, 3), (1 / 3, 1), (np.exp(-2), np.e),
          (-np.inf, np.inf), (1, np.sqrt(3)), (-np.inf, np.inf)]),
        ([0.1, -1.0], [1.2, 4.0],
         [(np.sin(0.1), np.sin(1.2)), (np.cos(1.2), np.cos(0.1)), (0.01, 1.44), (-1.2, 4.8),
          (-np.inf, np.inf), (np.exp(0.1), np.exp(1.2)), (0.1**2.5, 1.2**2.5), (-np.inf, np.inf),
          (np.tan(0.1), np.tan(1.2))]),
        ([-50.0, 1.0], [50.0, 1.0],
         [(-1, 1), (-1, 1), (0, 2500), (-50, 50), (1, 1), (np.exp(-50), np.exp(50)),
          (-np.inf, np.inf), (1, 1), (-np.inf, np.inf)]),
    ]
    for lo, hi, expected in cases:
        out_lo, out_hi = interval_eval(g, np.array([lo]), np.array([hi]))
        for k, (a, b) in enumerate(expected):
            assert out_lo[0, k] <= a and out_hi[0, k] >= b, (lo, hi, k)
            # tight: only a few ulps wider than the exact range
            np.testing.assert_allclose([out_lo[0, k], out_hi[0, k]], [a, b],
                                       rtol=1e-14, atol=1e-300)


def test_interval_column_major_output_and_errors():
    x = ca.SX.sym("x", 2)
    g = ca.Function("g", [x], [ca.vertcat(ca.horzcat(x[0], 2 * x[1]), ca.horzcat(3.0, 0))])
    lo, hi = interval_eval(g, np.array([[1.0, 1.0]]), np.array([[1.0, 1.0]]))
    np.testing.assert_allclose(lo[0], [1, 3, 2, 0])  # column-major: (0,0) (1,0) (0,1) (1,1)
    np.testing.assert_allclose(hi[0], [1, 3, 2, 0])
    erf = ca.Function("e", [x], [ca.erf(x[0])])
    with pytest.raises(NotImplementedError, match="OP_ERF"):
        interval_eval(erf, np.zeros((1, 2)), np.ones((1, 2)))
    with pytest.raises(ValueError):
        interval_eval(g, np.zeros((1, 3)), np.ones((1, 3)))


# --- certification ----------------------------------------------------------------------------

def test_lti_plant_certifies_any_level():
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, -2.0, 0.5]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    K, P, Q_star = _terminal(A, B, np.eye(3), 0.5 * np.eye(2))
    x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 2)
    f = ca.Function("lti", [x, u], [ca.DM(A) @ x + ca.DM(B) @ u])
    for level in [1e-6, 1.0, 1e8]:
        res = certify_decrease(f, K, P, Q_star, RHO, C, level)
        assert res.ok and res.boxes == 1 and res.level == level
        assert res.bound <= 1e-9
    res = largest_certified_level(f, K, P, Q_star, RHO, C, 1e6)
    assert res.ok and res.level == 1e6
    assert set(res.as_dict()) == {"ok", "level", "bound", "target", "boxes", "reason",
                                  "counterexample"}


def test_pendulum_largest_level_is_sound_and_tight():
    f, K, P, Q_star = _pendulum()
    res = largest_certified_level(f, K, P, Q_star, RHO, C, 100.0, rel_tol=1e-3)
    assert isinstance(res, CertifyResult)
    assert res.ok and res.level > 0 and res.target == RHO - C
    # Here E(z) depends on z1 only (cos z1 - 1), so (*) fails exactly beyond the level
    # level* = s*^2 / (P^{-1})_11, s* solving lambda_max(T((s, 0))) = rho - c.
    p11 = np.linalg.inv(P)[0, 0]
    s_star = brentq(lambda s: _lambda_max_T(f, K, P, Q_star, np.array([[s, 0.0]]))[0]
                    - (RHO - C), 1e-3, np.pi)
    level_star = s_star**2 / p11
    assert res.level <= level_star  # a sound method cannot certify more
    assert res.level >= level_star * (1 - 3e-3)  # rel_tol = 1e-3: bisection bracket

    # the decrease inequality (5.6) really holds on thousands of points of Phi_level
    rng = np.random.default_rng(0)
    pts = _in_ellipsoid(P, res.level, 6000, rng)
    assert np.max(_decrease(f, K, P, Q_star, pts)) <= 0
    # and the certified bound dominates the sampled lambda_max(T(z)) over the ellipsoid
    lam = _lambda_max_T(f, K, P, Q_star, pts[::10])
    assert res.bound >= np.max(lam) and res.bound <= RHO - C


def test_pendulum_fails_where_x1_reaches_pi():
    f, K, P, Q_star = _pendulum()
    level = np.pi**2 / np.linalg.inv(P)[0, 0]  # Phi_level just reaches x1 = pi
    res = certify_decrease(f, K, P, Q_star, RHO, C, level)
    assert not res.ok and res.counterexample is not None
    z = np.array(res.counterexample)
    assert z @ P @ z <= level
    lam = _lambda_max_T(f, K, P, Q_star, z[None, :])[0]
    assert lam > RHO - C
    np.testing.assert_allclose(res.bound, lam, rtol=1e-10)
    # a tiny budget is honest about being inconclusive
    near = certify_decrease(f, K, P, Q_star, RHO, C, 0.99 * 2.5, max_boxes=3)
    assert not near.ok and near.reason.startswith("inconclusive")


def test_box_bounds_dominate_sampled_lambda_max():
    f, K, P, Q_star = _three_state()
    cond = DecreaseCondition(f, K, P, Q_star, RHO, C)
    rng = np.random.default_rng(2)
    nb, ns = 300, 40
    centre = rng.uniform(-0.8, 0.8, (nb, 3))
    half = rng.uniform(0.0, 0.4, (nb, 3))
    lo, hi = centre - half, centre + half
    bound = cond.box_bound(lo, hi)
    pts = lo[:, None, :] + rng.random((nb, ns, 3)) * (hi - lo)[:, None, :]
    lam = cond.lambda_max(pts.reshape(-1, 3)).reshape(nb, ns)
    assert np.all(bound >= lam.max(axis=1))
    # the certifier's T agrees with an independent implementation
    np.testing.assert_allclose(lam[:3].ravel(),
                               _lambda_max_T(f, K, P, Q_star, pts[:3].reshape(-1, 3)),
                               atol=1e-9)
    # point boxes: the bound is the value itself up to rounding
    z = pts[:, 0, :]
    np.testing.assert_allclose(cond.box_bound(z, z), cond.lambda_max(z), atol=1e-9)


def test_three_state_plant_certified_region_really_decreases():
    f, K, P, Q_star = _three_state()
    res = largest_certified_level(f, K, P, Q_star, RHO, C, 10.0, rel_tol=1e-2)
    assert res.ok and res.level > 0
    rng = np.random.default_rng(3)
    pts = _in_ellipsoid(P, res.level, 4000, rng)
    assert np.max(_decrease(f, K, P, Q_star, pts)) <= 0
    lam = _lambda_max_T(f, K, P, Q_star, pts[::8])
    assert np.max(lam) <= res.bound <= RHO - C
    # a larger level is not certified (a counterexample caps the search)
    bigger = certify_decrease(f, K, P, Q_star, RHO, C, 1.1 * res.level * (1 + 1e-2))
    assert not bigger.ok


def test_nonsmooth_plant_certifies_no_level():
    # |x1| has Jacobian sign(x1): E(z) does not vanish as z -> 0, so (*) fails at every level
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    f = ca.Function("kink", [x, u], [ca.vertcat(x[1], u + 3 * ca.fabs(x[0]))])
    K, P, Q_star = _terminal(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]),
                             np.eye(2), np.eye(1))
    res = largest_certified_level(f, K, P, Q_star, RHO, C, 1.0)
    assert not res.ok and res.level == 0.0
    assert res.reason.startswith("no level")


def test_input_validation():
    f, K, P, Q_star = _pendulum()
    with pytest.raises(ValueError):
        certify_decrease(f, K, P, Q_star, RHO, 1.5, 1.0)  # c >= rho
    with pytest.raises(ValueError):
        certify_decrease(f, K, 0.5 * P, Q_star, RHO, C, 1.0)  # P does not solve (Lyapunov)
    with pytest.raises(ValueError):
        certify_decrease(f, K, 2 * P, Q_star, RHO, C, 1.0)
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    g = ca.Function("g", [x, u], [ca.vertcat(x[1] + 1, u)])
    with pytest.raises(ValueError, match="equilibrium"):
        certify_decrease(g, K, P, Q_star, RHO, C, 1.0)
