"""Terminal ingredients: the local controller kappa(x) = K x, the terminal weight P and the size
of the terminal region Phi, for the discrete setting of Chapter 3 and the continuous settings of
Chapters 2, 4 and 5.

One convention for the size of Phi: its **level**, Phi = {x : x' P x <= level}, for every
strategy (``[terminal] level`` and ``level_f`` in a scenario).  The thesis's chapters write it
two ways (docs/thesis-notes.md), and ``epsilon`` keeps each chapter's form:

* Chapters 3 and 4 write Phi = {x : x' P x <= epsilon} ("x'Px <= epsilon": level = epsilon);
* Chapters 2 and 5 write Phi = {x : x' P x <= epsilon^2} ("x'Px <= epsilon^2": level =
  epsilon^2).

:class:`TerminalIngredients` stores ``level`` and reports ``epsilon`` in the convention it was
built for.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import eigh

from .._validation import Array, instance, positive_scalar, symmetric_psd
from ..errors import InputError
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..models.interop import as_model
from .discretization import SampledData
from .lqr import dlqr, lqr, lyap, optimal_gain, require_stabilizable, riccati_residual

Convention = Literal["x'Px <= epsilon", "x'Px <= epsilon^2"]


@dataclass
class TerminalIngredients:
    """K, P and the terminal region Phi = {x : x'Px <= level} (and Phi_f when defined).

    Attributes
    ----------
    P : ndarray
        Terminal weight P_f (V_f(x) = x'Px).
    K : ndarray or None
        Local gain, kappa(x) = K x (None for a non-linear local controller given elsewhere).
    level : float
        Phi = {x : x'Px <= level}.
    level_f : float or None
        Phi_f = {x : x'Px <= level_f} (Chapters 4-5), None in Chapter 3.
    convention : str
        How ``epsilon`` relates to ``level``.
    certificate : dict
        How the ingredients were obtained and verified.
    """

    P: Array
    K: Array | None
    level: float
    level_f: float | None = None
    convention: Convention = "x'Px <= epsilon"
    certificate: dict[str, Any] = field(default_factory=dict)

    def _from_level(self, level: float | None) -> float | None:
        if level is None:
            return None
        return level if self.convention == "x'Px <= epsilon" else math.sqrt(level)

    @property
    def epsilon(self) -> float:
        """epsilon in this chapter's convention."""
        return self._from_level(self.level)  # type: ignore[return-value]

    @property
    def epsilon_f(self) -> float | None:
        return self._from_level(self.level_f)

    def value(self, x: ArrayLike) -> Array:
        """V_f(x) = x'Px for one state (n,) or many (N, n)."""
        x = np.asarray(x, float)
        return np.einsum("...i,ij,...j->...", x, self.P, x)

    def contains(self, x: ArrayLike) -> NDArray[np.bool_]:
        """x in Phi, for one state or many."""
        return self.value(x) <= self.level * (1 + 1e-9)

    def with_phi_f(self) -> TerminalIngredients:
        """These ingredients with Phi_f inside Phi, as Chapters 4 and 5 need it: epsilon_f
        defaults to epsilon / 2 (in this chapter's convention).

        Raises
        ------
        InputError
            When a given epsilon_f is not below epsilon (the message gives epsilon, which may
            have been computed)."""
        how = "given" if self.certificate.get("kind") == "given" else "computed"
        if self.level_f is None:
            eps_f = 0.5 * self.epsilon
            level_f = eps_f if self.convention == "x'Px <= epsilon" else eps_f * eps_f
            return dataclasses.replace(self, level_f=level_f, certificate={
                **self.certificate, "epsilon_f": "default epsilon / 2"})
        if not self.level_f < self.level:
            raise InputError(f"Phi_f must lie inside Phi: expected epsilon_f < epsilon = "
                             f"{self.epsilon:.6g} ({how}), got {self.epsilon_f:.6g}",
                             key="epsilon_f")
        return self

    def as_dict(self) -> dict[str, Any]:
        """The ingredients as the run result records them: ``level`` and ``level_f`` (Phi =
        {x'Px <= level} for every strategy) next to the chapter's ``epsilon``, ``epsilon_f``
        and its ``convention``."""
        return {"P": self.P.tolist(), "K": None if self.K is None else self.K.tolist(),
                "level": self.level, "level_f": self.level_f,
                "epsilon": self.epsilon, "epsilon_f": self.epsilon_f,
                "convention": self.convention, "certificate": self.certificate}


def _level_for_constraints(K: Array | None, P: Array, constraints: Constraints | None
                           ) -> tuple[float, str]:
    """Largest c with K x in U and x in X for all x'Px <= c (closed form per row:
    max_{x'Px<=c} a'x = sqrt(c a'P^{-1}a))."""
    best, why = math.inf, "no input or state constraint"
    if constraints is None:
        return best, why
    Pinv = np.linalg.inv(P)
    rows: list[tuple[Array, float, str]] = []
    if K is not None:
        H, h = constraints.input_polytope()
        rows += [(H[i] @ K, h[i], f"input constraint row {i + 1}") for i in range(h.size)]
    Hx, hx = constraints.state_polytope()
    rows += [(Hx[i], hx[i], f"state constraint row {i + 1}") for i in range(hx.size)]
    for a, b, name in rows:
        q = float(a @ Pinv @ a)
        if b <= 0:
            raise InputError(f"the {name} excludes the origin; X and U must contain it in their "
                             "interiors", key="constraints")
        if q > 0 and b * b / q < best:
            best, why = float(b * b / q), name
    return best, why


def discrete_terminal(model: LinearModel, Q: ArrayLike, R: ArrayLike, delta: float,
                      constraints: Constraints | None = None, *, P: ArrayLike | None = None,
                      K: ArrayLike | None = None, epsilon: float | None = None,
                      verify: bool = True) -> TerminalIngredients:
    """Terminal ingredients of Assumption 3.1 for the sampled-data cost with hold delta.

    K and P default to the sampled-data LQR (the DARE of (A_delta, B_delta) with the blocks of
    Gamma(delta) as weights), for which (3.10) holds with equality on all of R^n.  A given P
    (and K, default the best gain for that P) is checked: (3.10) must hold on R^n, i.e. the
    residual of :func:`apmpc.numerics.lqr.riccati_residual` must be negative semi-definite.
    epsilon defaults to the largest value with K x in U (and x in X) on
    Phi = {x'P x <= epsilon}, computed in closed form; a given epsilon may not exceed it.

    ``verify=False`` accepts a given P that violates (3.10) (to reproduce a printed P_f); the
    violation is recorded in the certificate (``assumption_3_1`` False), and Theorem 3.1's
    guarantees then do not hold.
    """
    plant = as_model(model, who="discrete_terminal")
    if not isinstance(plant, LinearModel):
        raise InputError("the discrete terminal ingredients of Chapter 3 need a linear plant",
                         key="model")
    model = plant
    n = model.n
    Q = symmetric_psd(Q, "Q", n, definite=False)
    R = symmetric_psd(R, "R", model.m, definite=True)
    delta = positive_scalar(delta, "delta")
    require_stabilizable(model.A, model.B)
    sd = SampledData(model.A, model.B, Q, R)
    Ad, Bd, G = sd(delta)
    Qd, Rd, Nd = G[:n, :n], G[n:, n:], G[:n, n:]
    cert: dict[str, Any] = {"kind": "discrete (Assumption 3.1)", "delta": delta}
    if P is None:
        Kd, Pd = dlqr(Ad, Bd, Qd, Rd, Nd)
        if K is not None:
            raise InputError("give P together with K (or neither)", key="K")
        cert["P"] = "sampled-data LQR (DARE of A_delta, B_delta, Gamma(delta))"
    else:
        Pd = symmetric_psd(P, "P", n, definite=True)
        Kd = (optimal_gain(Pd, Ad, Bd, Rd, Nd) if K is None
              else np.atleast_2d(np.asarray(K, float)))
        cert["P"] = "given"
    res = riccati_residual(Pd, Ad, Bd, Qd, Rd, Nd, Kd)
    worst = float(np.linalg.eigvalsh(res)[-1])
    tol = 1e-8 * max(1.0, float(np.abs(Pd).max()))
    cert["assumption_3_1"] = worst <= tol
    if worst > tol and (verify or P is None):
        raise InputError(f"P does not satisfy Assumption 3.1: (3.10) fails for the local gain K "
                         f"(largest eigenvalue of the decrease residual {worst:.3g} > 0); omit "
                         "P to compute one that does", key="P")
    cert["decrease_residual_max_eig"] = worst
    level_max, why = _level_for_constraints(Kd, Pd, constraints)
    if epsilon is None:
        if not math.isfinite(level_max):
            raise InputError("with no input or state constraint the terminal set is unbounded; "
                             "give epsilon", key="epsilon")
        level = level_max
        cert["epsilon"] = f"largest with K x in U and x in X on Phi (limited by the {why})"
    else:
        level = positive_scalar(epsilon, "epsilon")
        if level > level_max * (1 + 1e-9):
            raise InputError(f"epsilon = {level:g} is too large: K x leaves the constraints on "
                             f"Phi beyond epsilon = {level_max:.4g} ({why})", key="epsilon")
        cert["epsilon"] = f"given (largest admissible {level_max:.6g})"
    cert["epsilon_max"] = level_max if math.isfinite(level_max) else None
    return TerminalIngredients(P=Pd, K=Kd, level=level, certificate=cert)


def continuous_terminal(model: LinearModel | NonlinearModel, Q: ArrayLike, R: ArrayLike,
                        constraints: Constraints | None = None, *, decrease: float = 0.5,
                        K: ArrayLike | None = None, P: ArrayLike | None = None,
                        level: float | None = None, level_f: float | None = None,
                        convention: Convention = "x'Px <= epsilon^2",
                        max_boxes: int = 20000) -> TerminalIngredients:
    """Terminal ingredients of Assumption 2.2 / 4.2 and Lemma 5.1 (continuous time).

    K defaults to the LQR gain of the linearisation (A_f, B_f) (eq. (5.3)) and P to the solution
    of the Lyapunov equation A_K' P + P A_K = -rho (Q + K'RK), A_K = A_f + B_f K, with
    rho = 2 * decrease: then V = x'Px decreases along the linearisation at twice the rate
    required.  The region Phi = {x'Px <= level} is the largest for which

    * dV/dt = 2 x'P f(x, Kx) <= -decrease * x'(Q + K'RK)x  (decrease = 1/2: Lemma 5.1 (5.6);
      decrease = 1: Assumption 2.2 (2.11) / 4.2 (4.9)), certified for the nonlinear plant by
      interval arithmetic over the region (:mod:`apmpc.numerics.certify`), and
    * K x in U, x in X (closed form).

    For an LTI plant the first condition holds everywhere.  A given ``level`` is checked.

    The defaults (decrease 1/2, ``convention`` "x'Px <= epsilon^2") are Lemma 5.1's, for
    Algorithms 5.1 and 5.2.  Algorithm 4.2 and periodic nonlinear MPC need Assumption 4.2's,
    ``decrease=1.0, convention="x'Px <= epsilon"``, which they build themselves when given no
    terminal ingredients.  ``model`` may be a continuous-time python-control ``StateSpace``
    (:func:`apmpc.from_control`).
    """
    model = as_model(model, who="continuous_terminal")
    n = model.n
    Qm = symmetric_psd(Q, "Q", n, definite=False)
    Rm = symmetric_psd(R, "R", model.m, definite=True)
    Af, Bf = model.linearization()
    cert: dict[str, Any] = {"kind": "continuous (Assumption 2.2 / 4.2, Lemma 5.1)",
                            "decrease": decrease}
    if K is None:
        if isinstance(model, LinearModel):
            require_stabilizable(Af, Bf)
        else:
            require_stabilizable(Af, Bf, key="model.linearization",
                                 what="the linearisation (A_f, B_f) at the origin")
        Kc, _ = lqr(Af, Bf, Qm, Rm)
        cert["K"] = "LQR of the linearisation"
    else:
        Kc = np.atleast_2d(np.asarray(K, float))
        cert["K"] = "given"
    Qstar = Qm + Kc.T @ Rm @ Kc
    rho = 2.0 * decrease
    if P is None:
        Pc = lyap(Af + Bf @ Kc, rho * Qstar)
        cert["P"] = f"Lyapunov equation A_K'P + P A_K = -{rho:g} (Q + K'RK)"
    else:
        Pc = symmetric_psd(P, "P", n, definite=True)
        # largest rho with -(A_K'P + P A_K) >= rho (Q + K'RK): the margin the certificate uses
        M = -((Af + Bf @ Kc).T @ Pc + Pc @ (Af + Bf @ Kc))
        rho = float(eigh(0.5 * (M + M.T), Qstar, eigvals_only=True)[0])
        if rho <= decrease:
            raise InputError(f"P gives too little decrease along the linearisation: "
                             f"-(A_K'P + P A_K) >= rho (Q + K'RK) only for rho = {rho:.3g}, "
                             f"which must exceed {decrease:g}", key="P")
        cert["P"] = "given"
    cap, why = _level_for_constraints(Kc, Pc, constraints)
    cert["epsilon_max_constraints"] = cap if math.isfinite(cap) else None
    target = cap if level is None else positive_scalar(level, "level")
    if level is not None and level > cap * (1 + 1e-9):
        raise InputError(f"the terminal region is too large: K x leaves the constraints beyond "
                         f"x'Px = {cap:.4g} ({why})", key="level")
    if isinstance(model, LinearModel):
        if not math.isfinite(target):
            raise InputError("with no input or state constraint the terminal set is unbounded; "
                             "give its level", key="level")
        final = target
        cert["decrease_check"] = "exact: LTI plant, the Lyapunov equation gives the decrease"
    else:
        from .certify import certify_decrease, largest_certified_level
        if level is None:
            res = largest_certified_level(model.casadi_function, Kc, Pc, Qstar, rho, decrease,
                                          target if math.isfinite(target) else 1e6,
                                          max_boxes=max_boxes)
        else:
            res = certify_decrease(model.casadi_function, Kc, Pc, Qstar, rho, decrease, target,
                                   max_boxes=max_boxes)
        if not res.ok or res.level <= 0:
            raise InputError(f"the decrease condition could not be certified on Phi "
                             f"({res.reason}); give a smaller terminal region", key="level")
        final = res.level
        cert["decrease_check"] = {"method": "interval arithmetic, branch and bound over Phi",
                                  **res.as_dict()}
    ingredients = TerminalIngredients(P=Pc, K=Kc, level=final, level_f=level_f,
                                      convention=convention, certificate=cert)
    if level_f is not None and not 0 < level_f < final:
        how = "given" if level is not None else "computed"
        raise InputError(f"epsilon_f must satisfy 0 < epsilon_f < epsilon = "
                         f"{ingredients.epsilon:.6g} ({how}; Phi_f inside Phi), got "
                         f"{ingredients.epsilon_f:.6g}", key="level_f")
    return ingredients


def w_hat_max(terminal: TerminalIngredients, Q: ArrayLike, R: ArrayLike) -> float:
    """The disturbance bound (5.7) under which Phi is positively invariant with kappa:
    ||w||_P <= epsilon lambda_min(Qhat_P) / 4, Qhat_P = P^{-1/2}(Q + K'RK)P^{-1/2}, with the
    proof's lambda_min (docs/thesis-notes.md; (5.7) prints lambda_max) and epsilon the P-norm
    radius of Phi (Phi = {x'Px <= epsilon^2})."""
    instance(terminal, "terminal", TerminalIngredients, "apmpc.TerminalIngredients")
    if terminal.K is None:
        raise InputError("w_hat_max needs a linear local gain K", key="terminal.K")
    m, n = terminal.K.shape
    Qs = (symmetric_psd(Q, "Q", n, definite=False)
          + terminal.K.T @ symmetric_psd(R, "R", m, definite=True) @ terminal.K)
    lam, V = np.linalg.eigh(terminal.P)
    Pmh = (V / np.sqrt(lam)) @ V.T
    lam_min = float(np.linalg.eigvalsh(Pmh @ Qs @ Pmh)[0])
    return math.sqrt(terminal.level) * lam_min / 4.0
