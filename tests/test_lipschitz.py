"""Tests of the sound Lipschitz bounds (apmpc.numerics.lipschitz): L_phi of (4.2) / (5.8), L_G of
Assumption 4.1, L_F and L_Vf of Lemma 4.1, L_J of (4.17), and the Chapter 5 formulas (5.16),
(5.22).

Soundness is checked against independent evaluations: Jacobians from
``NonlinearModel.jacobians``, P-norms through the symmetric square root (scipy's ``sqrtm``, not
the Cholesky factor the module uses), difference quotients of ``f`` itself, and vertex
enumeration written out here.
"""

from __future__ import annotations

import itertools
import json
import math

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import sqrtm

from apmpc import Constraints, InputAffineModel, NonlinearModel, cart_pendulum, unicycle
from apmpc.errors import InputError
from apmpc.numerics.feasibility_thresholds import delta_min, w_tilde_max
from apmpc.numerics.lipschitz import (
    Bound,
    bound_input_gain,
    chapter4_constants,
    lipschitz_phi,
    lipschitz_quadratic,
    lipschitz_value_function,
)

# P_f printed in (3.22) / (4.44) for the cart-pendulum
P_F_CART = np.array([[29.9, 38.3, 139, 89.6], [38.3, 85.0, 320, 207],
                     [139, 320, 1600, 959], [89.6, 207, 959, 592]])
UNI_X = (np.array([-10.0, -5.0, -np.pi]), np.array([10.0, 5.0, np.pi]))
UNI_U = (np.array([-2.0, -1.0]), np.array([2.0, 1.0]))  # |v| <= 2, |omega| <= 1 (Ex. 4.2, 5.2)


def _pnorm(M: np.ndarray, P: np.ndarray) -> float:
    """||P^{1/2} M P^{-1/2}||_2 through the symmetric square root."""
    R = np.real(sqrtm(P))
    return float(np.linalg.norm(R @ M @ np.linalg.inv(R), 2))


def _pendulum() -> NonlinearModel:
    return NonlinearModel(lambda x, u: ca.vertcat(x[1], 9.8 * ca.sin(x[0]) - 0.1 * x[1] + u),
                          2, 1, name="pendulum")


def _bilinear() -> NonlinearModel:
    """A plant with x1*x2 terms and an input that multiplies the state."""
    return NonlinearModel(lambda x, u: ca.vertcat(x[0] * x[1] - x[1],
                                                  x[0] - x[0] * x[1] + u * x[0],
                                                  -x[2] + x[0] * x[1]), 3, 1, name="bilinear")


PLANTS = {
    "pendulum": (_pendulum, ([-1.0, -2.0], [1.5, 2.0]), ([-5.0], [5.0]),
                 np.array([[2.0, 0.3], [0.3, 0.5]])),
    "bilinear": (_bilinear, ([-1.0, -1.5, -1.0], [2.0, 1.0, 1.0]), ([-1.0], [1.0]),
                 np.array([[2.0, 0.5, 0.1], [0.5, 1.0, 0.2], [0.1, 0.2, 0.5]])),
}


def _uniform(rng: np.random.Generator, lo, hi, count: int) -> np.ndarray:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return lo + (hi - lo) * rng.uniform(size=(count, lo.size))


# --- LTI plants: closed form ----------------------------------------------------------------

def test_linear_plant_is_exactly_the_matrix_norm():
    plant = cart_pendulum(l=3.0)  # Example 4.1
    A, B = plant.A, plant.B
    phi = lipschitz_phi(plant, -1.0, 1.0)
    gain = bound_input_gain(plant, -1.0, 1.0)
    assert phi.value >= np.linalg.norm(A, 2)
    assert phi.value == pytest.approx(np.linalg.norm(A, 2), rel=1e-12)
    assert gain.value >= np.linalg.norm(B, 2)
    assert gain.value == pytest.approx(np.linalg.norm(B, 2), rel=1e-12)
    assert phi.boxes == 0 and phi.converged
    # thesis-notes: ||B||_2 is about 0.21 for l = 3 (the thesis prints L_G = 0.501)
    assert gain.value == pytest.approx(0.2108, abs=1e-4)
    # the printed L_f = 5.28 (Examples 4.1 and 5.1) is ||A||_2 of the l = 2 pendulum;
    # for l = 3 the norm is 3.81
    assert round(np.linalg.norm(cart_pendulum(l=2.0).A, 2), 2) == 5.28
    assert phi.value == pytest.approx(3.8096, abs=1e-4)
    # the P_f-weighted norm of (5.8)
    phiP = lipschitz_phi(plant, -1.0, 1.0, norm="P", P=P_F_CART)
    ref = _pnorm(A, P_F_CART)
    assert phiP.value >= ref * (1 - 1e-12)
    assert phiP.value == pytest.approx(ref, rel=1e-9)


# --- the unicycle (4.45) ----------------------------------------------------------------------

@pytest.mark.parametrize("box", [
    UNI_X,
    (np.array([-1.0, -1.0, 0.3]), np.array([2.0, 0.5, 0.9])),   # theta away from 0
    (np.array([0.0, 0.0, -4.0]), np.array([1.0, 1.0, 7.0])),    # wider than 2 pi
])
def test_unicycle_lphi_is_vmax(box):
    """d phi/dx = [[0, 0, -v sin th], [0, 0, v cos th], [0, 0, 0]] has norm |v|: L_phi = 2."""
    b = lipschitz_phi(unicycle(), *box, *UNI_U)
    assert b.converged
    assert b.lower == pytest.approx(2.0, rel=1e-12)
    assert 2.0 <= b.value <= 2.0 * 1.05 + 1e-9
    assert abs(b.witness[3]) == pytest.approx(2.0)  # attained at |v| = v_max
    # the P-norm with V_f = chi'chi (P_f = I, Example 5.2) is the same number
    bP = lipschitz_phi(unicycle(), *box, *UNI_U, norm="P", P=np.eye(3))
    assert 2.0 <= bP.value <= 2.0 * 1.05 + 1e-9


def test_unicycle_tighter_tolerance_and_the_thesis_value():
    b = lipschitz_phi(unicycle(), *UNI_X, *UNI_U, rel_tol=0.005)
    assert b.converged and 2.0 <= b.value <= 2.0 * 1.005 + 1e-9
    # one box, no refinement: the interval bound over theta in [-pi, pi] is sqrt(2) v_max,
    # the value the thesis prints in Chapter 4 -- sound, but 41 % above the true constant
    one = lipschitz_phi(unicycle(), *UNI_X, *UNI_U, max_boxes=1)
    assert not one.converged
    assert one.value == pytest.approx(2.0 * math.sqrt(2.0), rel=1e-12)
    assert one.value >= 2.0 * math.sqrt(2.0)


def test_unicycle_input_gain_is_one():
    """g(x) = [[cos th, 0], [sin th, 0], [0, 1]] has orthonormal columns: L_G = 1."""
    b = bound_input_gain(unicycle(), *UNI_X)
    assert b.converged
    assert b.lower == pytest.approx(1.0, rel=1e-12)
    assert 1.0 <= b.value <= 1.05 + 1e-9


# --- soundness on nonlinear plants ----------------------------------------------------------

@pytest.mark.parametrize("name", sorted(PLANTS))
@pytest.mark.parametrize("norm", ["2", "P"])
def test_bound_dominates_sampled_jacobians_and_difference_quotients(name, norm):
    make, (x_lo, x_hi), (u_lo, u_hi), P_w = PLANTS[name]
    plant = make()
    P = P_w if norm == "P" else np.eye(plant.n)
    b = lipschitz_phi(plant, x_lo, x_hi, u_lo, u_hi, norm=norm, P=P_w if norm == "P" else None)
    assert b.converged
    assert b.lower <= b.value <= b.lower * 1.05 + 1e-9
    R = np.real(sqrtm(P))
    Ri = np.linalg.inv(R)
    rng = np.random.default_rng(12345)

    # ||J|| at thousands of random points of R_x x U
    X = _uniform(rng, x_lo, x_hi, 3000)
    U = _uniform(rng, u_lo, u_hi, 3000)
    norms = np.array([np.linalg.norm(R @ plant.jacobians(x, u)[0] @ Ri, 2)
                      for x, u in zip(X, U, strict=True)])
    assert norms.max() <= b.value
    assert norms.max() >= 0.5 * b.value  # the samples are not vacuous

    # difference quotients ||f(x1,u) - f(x2,u)|| / ||x1 - x2|| for random pairs ...
    f = plant.casadi_function
    X1 = _uniform(rng, x_lo, x_hi, 4000)
    X2 = _uniform(rng, x_lo, x_hi, 4000)
    U = _uniform(rng, u_lo, u_hi, 4000)
    dF = np.asarray(f(X1.T, U.T)).T - np.asarray(f(X2.T, U.T)).T
    q = np.linalg.norm(dF @ R.T, axis=1) / np.linalg.norm((X1 - X2) @ R.T, axis=1)
    assert q.max() <= b.value
    # ... and for close pairs along the worst direction at the worst sampled points
    worst = np.argsort(norms)[-50:]
    X0 = np.clip(X[worst], x_lo, x_hi)
    qs = []
    for x, u in zip(X0, _uniform(rng, u_lo, u_hi, 50), strict=True):
        J = R @ plant.jacobians(x, u)[0] @ Ri
        d = Ri @ np.linalg.svd(J)[2][0]  # the direction that J stretches most, in the P metric
        h = 1e-4
        x2 = np.clip(x + h * d / np.linalg.norm(d), x_lo, x_hi)
        if np.linalg.norm(x2 - x) == 0:
            continue
        df = plant.rhs(x2, u) - plant.rhs(x, u)
        qs.append(np.linalg.norm(R @ df) / np.linalg.norm(R @ (x2 - x)))
    assert max(qs) <= b.value
    assert max(qs) >= 0.8 * norms.max()


def test_bound_covers_the_true_supremum_of_the_pendulum():
    """sup over x1 of ||[[0, 1], [9.8 cos x1, -0.1]]|| is at cos x1 = 1 (x1 = 0 in the box)."""
    plant = _pendulum()
    b = lipschitz_phi(plant, [-1.0, -2.0], [1.5, 2.0], -5.0, 5.0, rel_tol=1e-3)
    true = np.linalg.norm(np.array([[0.0, 1.0], [9.8, -0.1]]), 2)
    assert true <= b.value <= true * (1 + 1e-3) + 1e-9
    # a box that excludes x1 = 0: the supremum moves to the end closest to 0
    b2 = lipschitz_phi(plant, [0.5, -2.0], [1.5, 2.0], -5.0, 5.0, rel_tol=1e-3)
    true2 = np.linalg.norm(np.array([[0.0, 1.0], [9.8 * math.cos(0.5), -0.1]]), 2)
    assert true2 <= b2.value <= true2 * (1 + 1e-3) + 1e-9


def test_budget_exhaustion_is_reported_and_still_sound():
    b = lipschitz_phi(unicycle(), *UNI_X, *UNI_U, rel_tol=1e-6, max_boxes=30)
    assert not b.converged and b.boxes <= 30
    assert "NOT converged" in b.method
    assert b.value >= 2.0 and b.lower == pytest.approx(2.0)


def test_input_gain_of_state_dependent_and_non_affine_plants():
    plant = InputAffineModel(lambda x: ca.vertcat(x[1], -ca.sin(x[0])),
                             lambda x: ca.vertcat(1 + 0.5 * ca.sin(x[0]), x[0] * x[1]), 2, 1)
    lo, hi = np.array([-1.0, -0.5]), np.array([2.0, 1.5])
    b = bound_input_gain(plant, lo, hi)
    X = _uniform(np.random.default_rng(7), lo, hi, 5000)
    sampled = max(np.linalg.norm(plant.input_matrix(x), 2) for x in X)
    assert sampled <= b.value <= 1.05 * b.lower + 1e-9
    # not input-affine: the Lipschitz constant in u, sup ||d phi/du|| = sup u^2 over U
    cubic = NonlinearModel(lambda x, u: ca.vertcat(x[1], -x[0] + u**3 / 3), 2, 1)
    with pytest.raises(InputError):
        bound_input_gain(cubic, lo, hi)
    bc = bound_input_gain(cubic, lo, hi, -1.5, 1.0)
    assert 2.25 <= bc.value <= 2.25 * 1.05


def test_region_checks():
    with pytest.raises(InputError):
        lipschitz_phi(unicycle(), *UNI_X, [-np.inf, -1.0], [2.0, 1.0])
    with pytest.raises(InputError):
        lipschitz_phi(unicycle(), *UNI_X)  # the Jacobian depends on v: U is needed
    with pytest.raises(InputError):
        lipschitz_phi(unicycle(), UNI_X[1], UNI_X[0], *UNI_U)  # lo > hi
    with pytest.raises(InputError):
        lipschitz_phi(unicycle(), *UNI_X, *UNI_U, norm="P")  # P missing
    with pytest.raises(InputError):
        lipschitz_phi(unicycle(), *UNI_X, *UNI_U, norm="P", P=-np.eye(3))


# --- quadratic costs (Lemma 4.1) ------------------------------------------------------------

def test_quadratic_is_the_vertex_maximum_and_dominates_samples():
    rng = np.random.default_rng(3)
    G = rng.standard_normal((4, 4))
    W = G @ G.T + np.eye(4)
    lo, hi = np.array([-1.0, 0.5, -3.0, -0.2]), np.array([2.0, 1.5, 1.0, 0.4])
    b = lipschitz_quadratic(W, lo, hi)
    vmax = max(np.linalg.norm(2 * W @ np.where(np.array(s, bool), hi, lo))
               for s in itertools.product((0, 1), repeat=4))
    assert b.value >= vmax
    assert b.value == pytest.approx(vmax, rel=1e-12)
    X = _uniform(rng, lo, hi, 20000)
    assert np.linalg.norm(X @ (2 * W), axis=1).max() <= b.value
    # difference quotients of x'Wx itself
    X2 = _uniform(rng, lo, hi, 20000)
    dq = (np.abs(np.einsum("bi,ij,bj->b", X, W, X) - np.einsum("bi,ij,bj->b", X2, W, X2))
          / np.linalg.norm(X - X2, axis=1))
    assert dq.max() <= b.value


def test_quadratic_in_high_dimension_is_an_upper_bound():
    n = 13
    rng = np.random.default_rng(4)
    G = rng.standard_normal((n, n))
    W = G @ G.T / n
    lo, hi = -rng.uniform(0.5, 1.5, n), rng.uniform(0.5, 1.5, n)
    b = lipschitz_quadratic(W, lo, hi)
    V = np.where(np.array(list(itertools.product((0, 1), repeat=n)), bool), hi, lo)
    vmax = np.linalg.norm(V @ (2 * W), axis=1).max()
    assert b.lower <= vmax * (1 + 1e-12)
    assert b.value >= vmax


# --- formulas -------------------------------------------------------------------------------

def test_value_function_constant_4_17():
    L_F, L_Vf, L_phi, T_p = 2.0, 3.0, 0.5, 2.0
    hand = (L_F / L_phi + L_Vf) * math.exp(L_phi * T_p) - L_F / L_phi  # = 7e - 4
    assert lipschitz_value_function(L_F, L_Vf, L_phi, T_p) == pytest.approx(hand, rel=1e-14)
    assert hand == pytest.approx(7 * math.e - 4)
    # the limit L_phi -> 0 is L_F T_p + L_Vf, reached continuously
    assert lipschitz_value_function(L_F, L_Vf, 0.0, T_p) == L_F * T_p + L_Vf
    assert lipschitz_value_function(L_F, L_Vf, 1e-12, T_p) == pytest.approx(7.0, rel=1e-10)
    assert lipschitz_value_function(L_F, L_Vf, 1e-6, T_p) > 7.0
    with pytest.raises(InputError):
        lipschitz_value_function(-1.0, L_Vf, L_phi, T_p)


def test_chapter5_formulas():
    lam, L, T0, alpha, eps, eps_f = 0.7, 1.3, 4.0, 0.8, 0.08, 0.05
    w = w_tilde_max(lam, L, T0, alpha, eps_f)
    assert w == pytest.approx(lam * (1 - alpha) * eps_f / (4 * math.exp(L * T0)), rel=1e-14)
    Tk = 2.5
    # factor 4: the error bound (5.21) with w = w~_max meets the threshold (5.19) exactly
    d4 = delta_min(L, eps, eps_f, lam, alpha, T0, Tk, factor=4.0)
    assert w / L * math.expm1(L * d4) == pytest.approx((eps - eps_f) * math.exp(-L * Tk),
                                                       rel=1e-12)
    # (5.22) as printed: the same with 2 w~_max, hence shorter
    d2 = delta_min(L, eps, eps_f, lam, alpha, T0, Tk)
    hand = math.log(1 + 2 * L * (eps - eps_f) * math.exp(L * (T0 - Tk))
                    / (lam * (1 - alpha) * eps_f)) / L
    assert d2 == pytest.approx(hand, rel=1e-14)
    assert 0 < d2 < d4
    # L_phi -> 0
    lim = 2 * (eps - eps_f) / (lam * (1 - alpha) * eps_f)
    assert delta_min(0.0, eps, eps_f, lam, alpha, T0, Tk) == pytest.approx(lim)
    assert delta_min(1e-9, eps, eps_f, lam, alpha, T0, Tk) == pytest.approx(lim, rel=1e-6)
    with pytest.raises(InputError):
        delta_min(L, eps_f, eps, lam, alpha, T0, Tk)  # eps_f >= eps


# --- all constants of Chapter 4 -------------------------------------------------------------

def test_chapter4_constants_unicycle():
    cons = Constraints(3, 2, u_min=UNI_U[0], u_max=UNI_U[1])
    c = chapter4_constants(unicycle(), np.eye(3), np.eye(3), cons, 6.0,
                           region={"x_min": UNI_X[0], "x_max": UNI_X[1]})
    assert 2.0 <= c["L_phi"] <= 2.1 + 1e-9
    assert 1.0 <= c["L_G"] <= 1.05 + 1e-9
    corner = np.linalg.norm(np.maximum(np.abs(UNI_X[0]), np.abs(UNI_X[1])))
    assert c["L_F"] == pytest.approx(2 * corner, rel=1e-12) and c["L_F"] >= 2 * corner
    assert c["L_Vf"] == pytest.approx(2 * corner, rel=1e-12)
    assert c["L_J"] >= lipschitz_value_function(c["L_F"], c["L_Vf"], c["L_phi"], 6.0)
    assert c["L_J"] == pytest.approx(
        lipschitz_value_function(c["L_F"], c["L_Vf"], c["L_phi"], 6.0), rel=1e-14)
    assert c["region"]["u_max"] == [2.0, 1.0]
    assert set(c["bounds"]) == {"L_phi", "L_G", "L_F", "L_Vf", "L_J"}
    json.dumps(c)  # JSON-ready


def test_chapter4_constants_cart_pendulum_and_errors():
    plant = cart_pendulum(l=3.0)
    cons = Constraints(4, 1, u_min=-10.0, u_max=10.0, x_min=-2.0, x_max=2.0)
    c = chapter4_constants(plant, np.eye(4), P_F_CART, cons, 10.0)
    assert c["L_phi"] == pytest.approx(np.linalg.norm(plant.A, 2), rel=1e-12)
    assert c["L_G"] == pytest.approx(np.linalg.norm(plant.B, 2), rel=1e-12)
    assert c["region"]["x_min"] == [-2.0] * 4
    json.dumps(c)
    with pytest.raises(InputError):  # no state region anywhere
        chapter4_constants(plant, np.eye(4), P_F_CART, Constraints(4, 1, u_min=-10, u_max=10),
                           10.0)
    with pytest.raises(InputError):  # the unicycle's Jacobian needs a finite U
        chapter4_constants(unicycle(), np.eye(3), np.eye(3), Constraints(3, 2), 6.0,
                           region=UNI_X)


def test_bound_record():
    b = lipschitz_quadratic(np.eye(2), [-1, -1], [1, 2])
    assert isinstance(b, Bound) and float(b) == b.value
    d = b.as_dict()
    assert set(d) >= {"value", "lower", "boxes", "method", "converged", "witness", "rel_gap"}
    json.dumps(d)
