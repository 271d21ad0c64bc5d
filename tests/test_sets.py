"""Tests of apmpc.sets: polytopes, redundancy removal, exact projection, gauge (Section 3.2).

Reference values are either closed forms (boxes, simplices, triangles) or independent
brute-force computations (LP liftability for projections, bisection on mu for the gauge,
qhull's hull of the vertices for the facets).
"""

from __future__ import annotations

import itertools
import math

import matplotlib
import numpy as np
import pytest
from scipy.optimize import linprog
from scipy.spatial import ConvexHull

from apmpc.sets import Polytope

matplotlib.use("Agg")


# ------------------------------------------------------------------------------ helpers

def random_polytope(rng: np.random.Generator, n: int, m: int) -> Polytope:
    """A bounded random polytope: m random unit normals at distances in [1, 1.5] from 0."""
    H = rng.standard_normal((m, n))
    H /= np.linalg.norm(H, axis=1, keepdims=True)
    P = Polytope(H, rng.uniform(1.0, 1.5, m))
    assert P.is_bounded()
    return P


def same_rows(A: np.ndarray, a: np.ndarray, B: np.ndarray, b: np.ndarray,
              tol: float = 1e-7) -> bool:
    """Do {A x <= a} and {B x <= b} have the same rows up to order and row scaling?"""
    def norm(H, h):
        s = np.linalg.norm(H, axis=1)
        return np.hstack([H / s[:, None], (h / s)[:, None]])
    X, Y = norm(A, a), norm(B, b)
    if X.shape != Y.shape:
        return False
    D = np.abs(X[:, None, :] - Y[None, :, :]).max(axis=2)
    return bool(np.all(D.min(axis=1) <= tol) and np.all(D.min(axis=0) <= tol))


def same_points(V: np.ndarray, W: np.ndarray, tol: float = 1e-8) -> bool:
    if V.shape != W.shape:
        return False
    D = np.linalg.norm(V[:, None, :] - W[None, :, :], axis=2)
    return bool(np.all(D.min(axis=1) <= tol) and np.all(D.min(axis=0) <= tol))


def liftable(P: Polytope, dims: list[int], x: np.ndarray) -> bool:
    """Brute force: is there a z in P with z[dims] = x?  (one feasibility LP)"""
    n = P.dim
    A_eq = np.eye(n)[dims]
    res = linprog(np.zeros(n), A_ub=P.H, b_ub=P.h, A_eq=A_eq, b_eq=x,
                  bounds=[(None, None)] * n, method="highs")
    assert res.status in (0, 2)
    return res.status == 0


def with_redundant_rows(rng: np.random.Generator, P: Polytope, k: int) -> Polytope:
    """P plus k strictly redundant rows, k weakly redundant rows (touching P at one vertex)
    and duplicates of existing rows, shuffled."""
    V = P.vertices
    rows, offs = [P.H], [P.h]
    # Strictly redundant: random directions with offset above the support function.
    D = rng.standard_normal((k, P.dim))
    rows.append(D)
    offs.append((V @ D.T).max(axis=0) + rng.uniform(0.01, 1.0, k))
    # Weakly redundant: random direction, offset equal to the support function (touches a vertex).
    D = rng.standard_normal((k, P.dim))
    rows.append(D)
    offs.append((V @ D.T).max(axis=0))
    # Duplicates (scaled) and parallel looser copies of facets.
    idx = rng.integers(0, P.n_facets, k)
    rows.append(P.H[idx] * 3.0)
    offs.append(P.h[idx] * 3.0)
    rows.append(P.H[idx])
    offs.append(P.h[idx] + 0.5)
    H, h = np.vstack(rows), np.concatenate(offs)
    perm = rng.permutation(h.size)
    return Polytope(H[perm], h[perm])


# ------------------------------------------------------------------------------ V-representation

@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_box_vertices_are_the_corners(n):
    lo, up = -np.arange(1, n + 1, dtype=float), np.arange(1, n + 1, dtype=float) * 2
    P = Polytope.from_bounds(lo, up)
    corners = np.array(list(itertools.product(*zip(lo, up, strict=True))))
    assert same_points(P.vertices, corners)
    assert math.isclose(P.volume(), float(np.prod(up - lo)))


@pytest.mark.parametrize("n", [2, 3, 5])
def test_simplex_vertices_and_volume(n):
    # {x >= 0, sum x <= 2}, shifted by t: vertices t and t + 2 e_i, volume 2^n / n!.
    t = np.linspace(-1.0, 1.0, n)
    H = np.vstack([-np.eye(n), np.ones((1, n))])
    h = np.concatenate([-t, [2.0 + t.sum()]])
    P = Polytope(H, h)
    expected = np.vstack([t, t + 2.0 * np.eye(n)])
    assert same_points(P.vertices, expected)
    assert math.isclose(P.volume(), 2.0**n / math.factorial(n), rel_tol=1e-9)


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_from_vertices_round_trip(n):
    rng = np.random.default_rng(10 + n)
    pts = rng.standard_normal((40, n))
    P = Polytope.from_vertices(pts)
    hull = ConvexHull(pts)
    assert same_points(P.vertices, pts[hull.vertices])
    # The H-representation alone gives back the same vertices, and contains every point.
    Q = Polytope(P.H, P.h)
    assert same_points(Q.vertices, pts[hull.vertices], tol=1e-7)
    assert np.all(P.contains(pts))
    assert math.isclose(P.volume(), hull.volume, rel_tol=1e-9)
    # The facets are exactly qhull's facets (triangulated duplicates merged).
    eq = np.unique(np.round(hull.equations, 9), axis=0)
    assert P.n_facets == eq.shape[0]


def test_from_vertices_low_dimensional_and_1d():
    seg = Polytope.from_vertices([[0.0, 0.0], [1.0, 1.0], [0.5, 0.5]])
    assert seg.contains([0.25, 0.25]) and not seg.contains([0.25, 0.3])
    assert not seg.contains([1.1, 1.1])
    assert not seg.is_empty()
    assert abs(seg.chebyshev()[1]) < 1e-8
    with pytest.raises(ValueError, match="full-dimensional"):
        _ = seg.vertices
    pt = Polytope.from_vertices([[1.0, 2.0, 3.0]])
    assert pt.contains([1.0, 2.0, 3.0]) and not pt.contains([1.0, 2.0, 3.1])
    I = Polytope.from_vertices([[3.0], [-1.0], [0.0]])
    assert same_points(I.vertices, np.array([[-1.0], [3.0]]))
    assert math.isclose(I.volume(), 4.0)


# ------------------------------------------------------------------------------ minimal

@pytest.mark.parametrize(("n", "m", "seed"), [(2, 12, 0), (3, 30, 1), (4, 60, 2), (5, 60, 3)])
def test_minimal_keeps_exactly_the_facets(n, m, seed):
    rng = np.random.default_rng(seed)
    P = random_polytope(rng, n, m)
    # Ground truth facets: the hull of the vertices (independent of the redundancy code).
    truth = Polytope.from_vertices(P.vertices)
    Q = with_redundant_rows(rng, P, 15)
    results = {method: Polytope(Q.H, Q.h).minimal(method) for method in ("lp", "qhull", "auto")}
    for method, R in results.items():
        assert same_rows(R.H, R.h, truth.H, truth.h, tol=1e-6), method
        assert R.equals(Q), method
    # minimal() does not change the set: vertices agree too.
    assert same_points(results["lp"].vertices, P.vertices, tol=1e-7)


def test_minimal_special_cases():
    # Unbounded set: qhull not applicable, auto falls back to LP.
    half = Polytope([[1.0, 0.0], [2.0, 0.0], [1.0, 1.0], [0.0, 1.0]], [1.0, 5.0, 10.0, 1.0])
    R = half.minimal()
    assert same_rows(R.H, R.h, np.array([[1.0, 0.0], [0.0, 1.0]]), np.array([1.0, 1.0]))
    with pytest.raises(ValueError):
        half.minimal("qhull")
    # Lower-dimensional set (a segment written with an equality pair).
    seg = Polytope([[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0], [1.0, 1.0]],
                   [0.0, 0.0, 1.0, 1.0, 3.0])
    R = seg.minimal()
    assert R.n_facets == 4 and R.equals(seg)
    # Empty set -> canonical empty polytope; 1-D.
    empty = Polytope([[1.0], [-1.0]], [0.0, -1.0])
    assert empty.is_empty() and empty.minimal().is_empty()
    line = Polytope([[1.0], [2.0], [-1.0], [-3.0]], [1.0, 1.0, 2.0, 3.0]).minimal()
    assert same_rows(line.H, line.h, np.array([[1.0], [-1.0]]), np.array([0.5, 1.0]))
    # Zero rows: 0 x <= 1 is dropped, 0 x <= -1 makes the set empty.
    box = Polytope.from_bounds([-1, -1], [1, 1])
    assert box.intersect(Polytope([[0.0, 0.0]], [1.0])).minimal().n_facets == 4
    assert box.intersect(Polytope([[0.0, 0.0]], [-1.0])).is_empty()


# ------------------------------------------------------------------------------ projection

@pytest.mark.parametrize(("n", "m", "dims", "seed"), [
    (3, 20, [0, 1], 0), (3, 25, [2, 0], 1), (4, 30, [1, 3], 2), (4, 40, [0, 1, 2], 3),
    (5, 40, [0, 4], 4), (5, 50, [0, 2, 3], 5),
])
def test_projection_fourier_motzkin_vs_vertices(n, m, dims, seed):
    rng = np.random.default_rng(100 + seed)
    P = random_polytope(rng, n, m)
    fm = Polytope(P.H, P.h).project(dims)
    vx = Polytope(P.H, P.h).project(dims, method="vertices")
    assert fm.dim == len(dims)
    assert fm.equals(vx, tol=1e-7)
    assert fm.n_facets == vx.n_facets
    if n <= 4:   # pure LP pruning after every elimination gives the same facets
        lp = Polytope(P.H, P.h).project(dims, prune="lp")
        assert same_rows(lp.H, lp.h, fm.H, fm.h, tol=1e-6)


@pytest.mark.parametrize(("n", "m", "dims", "seed"), [
    (3, 20, [0, 1], 7), (4, 30, [2, 0], 8), (5, 40, [1, 2, 4], 9),
])
def test_projection_membership_is_liftability(n, m, dims, seed):
    rng = np.random.default_rng(200 + seed)
    P = random_polytope(rng, n, m)
    Q = P.project(dims)
    Hq = Q.H / np.linalg.norm(Q.H, axis=1, keepdims=True)
    hq = Q.h / np.linalg.norm(Q.H, axis=1)
    X = rng.uniform(-2.0, 2.0, (150, len(dims)))
    dist = (X @ Hq.T - hq).max(axis=1)          # signed distance-like margin to Q
    inside, outside = X[dist < -1e-6], X[dist > 1e-6]
    assert len(inside) > 10 and len(outside) > 10
    assert all(liftable(P, dims, x) for x in inside)
    assert not any(liftable(P, dims, x) for x in outside)


def test_projection_known_cases():
    cube = Polytope.from_bounds([-1, -2, -3], [1, 2, 3])
    sq = cube.project([2, 0])
    assert sq.equals(Polytope.from_bounds([-3, -1], [3, 1]))
    simplex = Polytope(np.vstack([-np.eye(3), np.ones((1, 3))]), [0, 0, 0, 1])
    tri = simplex.project([0, 1])
    assert tri.equals(Polytope(np.vstack([-np.eye(2), np.ones((1, 2))]), [0, 0, 1]))
    assert tri.n_facets == 3
    # A variable unbounded on one side disappears with all its rows: {x >= 0, y <= x} -> x >= 0.
    wedge = Polytope([[-1.0, 0.0], [-1.0, 1.0]], [0.0, 0.0])
    proj = wedge.project([0])
    assert proj.contains([5.0]) and not proj.contains([-0.1])
    # Empty input.
    assert Polytope([[1.0, 0.0], [-1.0, 0.0]], [-1.0, 0.0]).project([1]).is_empty()


def test_one_step_set_of_the_spring_mass_damper():
    """Q_lambda(X) of (3.30) for Example 3.3: its vertices can be steered into lambda X with an
    admissible input (one LP each) and points slightly outside cannot."""
    from scipy.linalg import expm

    A = np.array([[0.0, 1.0], [-1.0, -0.2]])
    B = np.array([[0.0], [1.0]])
    M = np.zeros((3, 3))
    M[:2, :2], M[:2, 2:] = A, B
    E = expm(M * 0.2)
    Ad, Bd = E[:2, :2], E[:2, 2:]
    X = Polytope.from_bounds([-4, -4], [4, 4])
    U = Polytope.from_bounds([-2], [2])
    lam = 0.9
    lifted = Polytope(np.vstack([np.hstack([X.H @ Ad, X.H @ Bd]), np.hstack([X.H, [[0]] * 4]),
                                 np.hstack([[[0, 0]] * 2, U.H])]),
                      np.concatenate([lam * X.h, X.h, U.h]))
    Q = lifted.project([0, 1])

    def steerable(x):
        res = linprog([0.0], A_ub=np.vstack([X.H @ Bd, U.H]),
                      b_ub=np.concatenate([lam * X.h - X.H @ Ad @ x, U.h]),
                      bounds=[(None, None)], method="highs")
        return res.status == 0

    for v in Q.vertices:
        assert steerable(v)
        assert not steerable(1.01 * v)
    assert X.contains_polytope(Q)


# ------------------------------------------------------------------------------ gauge

def test_gauge_matches_bisection_and_is_homogeneous():
    rng = np.random.default_rng(5)
    S = random_polytope(rng, 3, 25).minimal()
    S = Polytope(S.H, S.h + S.H @ np.array([0.2, -0.1, 0.05]))   # 0 still inside, off-centre
    assert S.contains_origin_in_interior()
    X = rng.standard_normal((40, 3)) * 1.5
    psi = S.gauge(X)

    def bisect(x):
        lo, hi = 0.0, 1.0
        while S.contains(x / hi, tol=0.0) is False:
            hi *= 2.0
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if mid > 0 and S.contains(x / mid, tol=0.0):
                hi = mid
            else:
                lo = mid
        return hi

    ref = np.array([bisect(x) for x in X])
    assert np.allclose(psi, ref, rtol=1e-9, atol=1e-12)
    assert np.any(psi < 1) and np.any(psi > 1)
    assert np.array_equal(psi <= 1.0, S.contains(X, tol=0.0))
    for mu in (0.0, 0.3, 2.5):
        assert np.allclose(S.gauge(mu * X), mu * psi)
    assert S.gauge(np.zeros(3)) == 0.0
    assert isinstance(S.gauge(X[0]), float)
    # On the boundary of mu S the gauge is mu, e.g. at the scaled vertices.
    assert np.allclose(S.gauge(0.7 * S.vertices), 0.7)
    with pytest.raises(ValueError):
        Polytope.from_bounds([0, 0], [1, 1]).gauge([0.5, 0.5])


# ------------------------------------------------------------------------------ LP queries

def test_chebyshev_known_cases():
    c, r = Polytope.from_bounds([0, 0], [2, 4]).chebyshev()
    assert math.isclose(r, 1.0, rel_tol=1e-9) and math.isclose(c[0], 1.0, rel_tol=1e-9)
    assert 1.0 - 1e-9 <= c[1] <= 3.0 + 1e-9
    # The 3-4-5 right triangle has inradius 1, incentre (1, 1).
    tri = Polytope.from_vertices([[0, 0], [4, 0], [0, 3]])
    c, r = tri.chebyshev()
    assert np.allclose(c, [1.0, 1.0]) and math.isclose(r, 1.0, rel_tol=1e-9)
    assert Polytope([[1.0, 0.0]], [1.0]).chebyshev()[1] == np.inf
    assert Polytope([[1.0], [-1.0]], [-1.0, -1.0]).chebyshev()[1] < 0


def test_is_empty_and_is_bounded():
    box = Polytope.from_bounds([-1, -1], [1, 1])
    assert not box.is_empty() and box.is_bounded()
    far = box.intersect(Polytope([[1.0, 1.0]], [-3.0]))
    assert far.is_empty() and far.is_bounded()
    touching = box.intersect(Polytope([[1.0, 0.0]], [-1.0]))     # the edge x = -1
    assert not touching.is_empty()
    assert not Polytope([[1.0, 0.0]], [1.0]).is_bounded()                    # half-plane
    assert not Polytope([[1.0, 0.0], [-1.0, 0.0]], [1.0, 1.0]).is_bounded()  # strip
    assert not Polytope(-np.eye(2), [0.0, 0.0]).is_bounded()                 # orthant
    assert Polytope([[1.0, 1.0], [-1.0, 0.0], [0.0, -1.0], [1.0, -1.0]],
                    [1.0, 0.0, 0.0, 5.0]).is_bounded()                       # a triangle
    assert box.contains_origin_in_interior()
    assert not Polytope.from_bounds([0, -1], [1, 1]).contains_origin_in_interior()


def test_contains_polytope_and_equals():
    big = Polytope.from_bounds([-2, -2], [2, 2])
    small = Polytope.from_bounds([-1, -1], [1, 1])
    assert big.contains_polytope(small) and not small.contains_polytope(big)
    assert small.contains_polytope(small.scale(1.0))
    # LP path: a lower-dimensional and an unbounded "other".
    seg = Polytope.from_vertices([[-1.5, 0.0], [1.5, 0.0]])
    assert big.contains_polytope(seg) and not small.contains_polytope(seg)
    assert not big.contains_polytope(Polytope([[1.0, 0.0]], [0.0]))
    assert big.contains_polytope(Polytope.empty(2))
    # Same set, different representations.
    rotated = Polytope.from_vertices([[-1, -1], [1, -1], [1, 1], [-1, 1]])
    assert rotated.equals(small) and not rotated.equals(big)
    with pytest.raises(ValueError):
        big.contains_polytope(Polytope.from_bounds([0], [1]))


def test_contains_is_vectorised():
    P = Polytope.from_bounds([-1, -1], [1, 1])
    X = np.array([[0.0, 0.0], [1.0, 1.0], [1.1, 0.0], [0.0, -1.0 - 1e-12]])
    assert P.contains(X).tolist() == [True, True, False, True]
    assert P.contains([0.5, 0.5]) is True
    assert P.contains(X, tol=-1e-3).tolist() == [True, False, False, False]


# ------------------------------------------------------------------------------ set operations

def test_intersect_preimage_scale():
    a = Polytope.from_bounds([-1, -1], [2, 2])
    b = Polytope.from_bounds([0, -3], [3, 1])
    assert a.intersect(b).equals(Polytope.from_bounds([0, -1], [2, 1]))
    assert a.intersect(b).n_facets == 8                  # stacked, not minimised
    th = 0.3
    # {x : R x in S} is R^{-1} S: rotate the square by -theta.
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    pre = a.preimage(R)
    assert same_points(pre.vertices, a.vertices @ R, tol=1e-9)
    S = Polytope.from_bounds([-1, -2], [3, 1])
    assert same_points(S.scale(0.5).vertices, 0.5 * S.vertices)
    assert S.scale(0.5).equals(Polytope.from_bounds([-0.5, -1], [1.5, 0.5]))
    with pytest.raises(ValueError):
        S.scale(-1.0)
    # Pre-image through a non-square map: {x in R^3 : x0 + x1 in [-1, 2]} is unbounded.
    assert not Polytope.from_bounds([-1], [2]).preimage([[1.0, 1.0, 0.0]]).is_bounded()


def test_linear_map():
    box = Polytope.from_bounds([-1, -1], [1, 1])
    M = np.array([[2.0, 1.0], [0.0, 1.0]])
    img = box.linear_map(M)
    assert same_points(img.vertices, box.vertices @ M.T)
    assert math.isclose(img.volume(), 4.0 * abs(np.linalg.det(M)))
    # Surjective map R^3 -> R^2 equals the projection (also without cached vertices).
    rng = np.random.default_rng(3)
    P = random_polytope(rng, 3, 20)
    assert P.linear_map([[1, 0, 0], [0, 0, 1]]).equals(P.project([0, 2]))
    L = rng.standard_normal((2, 3))
    assert P.linear_map(L).equals(Polytope.from_vertices(P.vertices @ L.T), tol=1e-7)
    # Unbounded P (no vertices): change of variables + Fourier-Motzkin.  The prism
    # |x0| <= 1, |x1| <= 1 (x2 free) under (x0 + x2, x1 - x0) is the strip |y1 + ...|: every
    # y0 is reached, y1 = x1 - x0 in [-2, 2].
    prism = Polytope.from_bounds([-1, -1, -np.inf], [1, 1, np.inf])
    strip = prism.linear_map([[1.0, 0.0, 1.0], [-1.0, 1.0, 0.0]])
    assert not strip.is_bounded()
    assert strip.contains([100.0, 1.9]) and strip.contains([-50.0, -2.0])
    assert not strip.contains([0.0, 2.1])
    # Rank-deficient map: the image of the square under [[1, 1], [1, 1]] is the segment
    # {(t, t) : -2 <= t <= 2}.
    seg = box.linear_map([[1.0, 1.0], [1.0, 1.0]])
    assert seg.contains([1.5, 1.5]) and seg.contains([-2.0, -2.0])
    assert not seg.contains([1.0, 1.2]) and not seg.contains([2.1, 2.1])
    # Injective map R^2 -> R^3: a flat square in R^3.
    flat = box.linear_map([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    assert flat.contains([1.0, -1.0, 0.0]) and not flat.contains([1.0, -1.0, 0.5])


# ------------------------------------------------------------------------------ plotting

def test_plot_makes_a_filled_polygon():
    import matplotlib.pyplot as plt

    P = Polytope.from_vertices([[0, 0], [2, 0], [2, 1], [0, 3]])
    ax = P.plot(color="tab:blue", alpha=0.5)
    assert len(ax.patches) == 1
    xy = ax.patches[0].get_xy()
    assert same_points(np.unique(np.round(xy, 12), axis=0),
                       np.unique(np.round(P.vertices, 12), axis=0))
    _fig, ax2 = plt.subplots()
    assert P.plot(ax=ax2) is ax2
    assert Polytope.empty(2).plot(ax=ax2) is ax2
    with pytest.raises(ValueError):
        Polytope.from_bounds([0, 0, 0], [1, 1, 1]).plot()
    plt.close("all")


def test_repr_and_validation():
    P = Polytope.from_bounds([0, 0], [1, 1])
    assert "dim=2" in repr(P) and "n_facets=4" in repr(P)
    with pytest.raises(ValueError):
        Polytope([1.0, 2.0], [1.0])
    with pytest.raises(ValueError):
        Polytope([[1.0, 2.0]], [1.0, 2.0])
    with pytest.raises(ValueError):
        P.project([0, 0])
    assert not P.H.flags.writeable
