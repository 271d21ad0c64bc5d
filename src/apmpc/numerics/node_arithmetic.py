"""The node's arithmetic (:mod:`apmpc.numerics.estimation`'s prediction and correction).

What the plant node computes at run time -- the prediction of x^ between samples and the
correction at a sample -- is computed here in one fixed order of IEEE double operations,
the order of the generated C node (src/apmpc/nodegen/c/apmpc_node.c, compiled with
-ffp-contract=off): scalar loops over row-major lists, a sum accumulated from 0.0 in index
order, no BLAS (whose kernels fuse and reorder).  So the Python plant node and the C node
hold the same estimate, bit for bit, and send the same reports.  What depends on the
scenario only (A_h, W_h, the gains) is computed once, here with numpy and scipy, and handed
to the C node as exact literals.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

EKF_STEPS = 16
"""The EKF's classical Runge-Kutta (RK4) steps per sensor period h between samples (an
interval tau takes ceil(16 tau / h) steps): the local error (h/16)^5 ||f^(5)|| / 120 is far
below the sensor noise for the examples' sampling (tests/test_c_node_ekf.py)."""

_PADE13 = (64764752532480000.0, 32382376266240000.0, 7771770303897600.0, 1187353796428800.0,
           129060195264000.0, 10559470521600.0, 670442572800.0, 33522128640.0, 1323241920.0,
           40840800.0, 960960.0, 16380.0, 182.0, 1.0)
_THETA13 = 5.371920351148152


def flat(a: ArrayLike) -> list[float]:
    """A matrix or vector as the row-major list of Python floats the node's loops read."""
    return [float(v) for v in np.asarray(a, float).ravel()]


def mat_mul(a: list[float], b: list[float], rows: int, inner: int, cols: int, *,
            b_transposed: bool = False) -> list[float]:
    """A B of a rows x inner A and an inner x cols B (``b_transposed``: B given as its
    transpose, cols x inner, so that A B' is ``mat_mul(a, b', ...)`` without forming it),
    row-major; each entry summed from 0.0 in index order, as the C node's loops."""
    c = [0.0] * (rows * cols)
    for i in range(rows):
        row = i * inner
        for j in range(cols):
            s = 0.0
            if b_transposed:
                col = j * inner
                for k in range(inner):
                    s += a[row + k] * b[col + k]
            else:
                for k in range(inner):
                    s += a[row + k] * b[k * cols + j]
            c[i * cols + j] = s
    return c


def lu_solve(a: list[float], b: list[float], q: int, r: int) -> None:
    """A X = B in place (A q x q, overwritten by its LU factors; B q x r, by X): Gaussian
    elimination with partial pivoting, as LAPACK's dgesv."""
    for k in range(q):
        piv = k
        for i in range(k + 1, q):
            if abs(a[i * q + k]) > abs(a[piv * q + k]):
                piv = i
        if piv != k:
            for j in range(q):
                a[k * q + j], a[piv * q + j] = a[piv * q + j], a[k * q + j]
            for j in range(r):
                b[k * r + j], b[piv * r + j] = b[piv * r + j], b[k * r + j]
        for i in range(k + 1, q):
            f = a[i * q + k] / a[k * q + k]
            a[i * q + k] = f
            for j in range(k + 1, q):
                a[i * q + j] -= f * a[k * q + j]
            for j in range(r):
                b[i * r + j] -= f * b[k * r + j]
    for k in range(q - 1, -1, -1):
        for j in range(r):
            s = b[k * r + j]
            for i in range(k + 1, q):
                s -= a[k * q + i] * b[i * r + j]
            b[k * r + j] = s / a[k * q + k]


def node_expm(F: list[float], q: int) -> list[float]:
    """e^F of a q x q row-major matrix: scaling and squaring with the [13/13] Pade
    approximant (Higham 2005), in the C node's order of operations (the same exponential as
    scipy's ``expm`` to rounding, and the C node's bit for bit)."""
    b = _PADE13
    A = list(F)
    norm, scale, s, qq = 0.0, 1.0, 0, q * q
    for j in range(q):                       # the 1-norm: the largest column sum
        c = 0.0
        for i in range(q):
            c += abs(A[i * q + j])
        norm = c if c > norm else norm
    while norm * scale > _THETA13:
        scale *= 0.5
        s += 1
    A = [v * scale for v in A]
    A2 = mat_mul(A, A, q, q, q)
    A4 = mat_mul(A2, A2, q, q, q)
    A6 = mat_mul(A4, A2, q, q, q)
    T = [b[13] * A6[i] + b[11] * A4[i] + b[9] * A2[i] for i in range(qq)]
    V = [b[12] * A6[i] + b[10] * A4[i] + b[8] * A2[i] for i in range(qq)]
    U = mat_mul(A6, T, q, q, q)
    T = mat_mul(A6, V, q, q, q)
    for i in range(qq):
        d = i % (q + 1) == 0
        U[i] += b[7] * A6[i] + b[5] * A4[i] + b[3] * A2[i] + (b[1] if d else 0.0)
        V[i] = T[i] + b[6] * A6[i] + b[4] * A4[i] + b[2] * A2[i] + (b[0] if d else 0.0)
    T = mat_mul(A, U, q, q, q)              # U = A (...)
    P = [V[i] - T[i] for i in range(qq)]     # (V - U) R = V + U
    R = [V[i] + T[i] for i in range(qq)]
    lu_solve(P, R, q, q)
    for _ in range(s):                       # R^(2^s)
        R = mat_mul(R, R, q, q, q)
    return R


def lti_generator(A: list[float], B: list[float], n: int, m: int, tau: float, ramp: bool
                   ) -> tuple[list[float], int]:
    """(F tau, q): the lifted generator of z = [x; u] under a hold (q = n + m) or
    z = [x; u; du/dt] under a ramp (q = n + 2 m), times tau."""
    q = n + (2 if ramp else 1) * m
    F = [0.0] * (q * q)
    for i in range(n):
        for k in range(n):
            F[i * q + k] = A[i * n + k] * tau
        for k in range(m):
            F[i * q + n + k] = B[i * m + k] * tau
    if ramp:
        for k in range(m):
            F[(n + k) * q + n + m + k] = tau
    return F, q


def kalman_step(P_prior: list[float], C: list[float], V: list[float], n: int, p: int
                 ) -> tuple[list[float], list[float]]:
    """(L, P) at a sample from P^-: L = P^- C' (C P^- C' + V)^{-1} (L n x p) and the Joseph
    form P = (I - L C) P^- (I - L C)' + L V L'."""
    CP = mat_mul(C, P_prior, p, n, n)                           # C P^-
    CPC = mat_mul(CP, C, p, n, p, b_transposed=True)
    S = [CPC[i] + V[i] for i in range(p * p)]                   # S = C P^- C' + V
    lu_solve(S, CP, p, n)                   # L' = S^{-1} C P^-
    L = [CP[j * n + i] for i in range(n) for j in range(p)]
    LC = mat_mul(L, C, n, p, n)
    G = [(1.0 if i % (n + 1) == 0 else 0.0) - LC[i] for i in range(n * n)]   # G = I - L C
    T = mat_mul(G, P_prior, n, n, n)
    TG = mat_mul(T, G, n, n, n, b_transposed=True)             # (I - L C) P^- (I - L C)'
    LVL = mat_mul(mat_mul(L, V, n, p, p), L, n, p, n, b_transposed=True)      # L V L'
    P = [TG[i] + LVL[i] for i in range(n * n)]
    return L, P


def covariance_prior(F: list[float], P: list[float], W_h: list[float], n: int
                      ) -> list[float]:
    """P^- = F P F' + W_h."""
    FPF = mat_mul(mat_mul(F, P, n, n, n), F, n, n, n, b_transposed=True)
    return [FPF[i] + W_h[i] for i in range(n * n)]
