"""Shared check of the structured NLP derivatives (apmpc.ocp.structured) against CasADi's AD."""

from __future__ import annotations

import casadi as ca
import numpy as np


def assert_structured_equals_ad(fns: dict, wv: np.ndarray, pv: np.ndarray,
                                rng: np.random.Generator) -> None:
    """grad_f, jac_g and the upper triangle of the Lagrangian Hessian of ``fns`` (from
    ``ContinuousOCP._functions(ca.SX)``) at (wv, pv) equal CasADi's AD of its ``_sx`` NLP, for
    a random multiplier vector and sigma = 0.7."""
    w, p, f, g = fns["_sx"]
    sigma, lam = 0.7, rng.normal(size=g.numel())
    grad = ca.Function("g", [w, p], [ca.gradient(f, w)])(wv, pv)
    jac = ca.Function("j", [w, p], [ca.jacobian(g, w)])(wv, pv)
    hess = ca.Function("h", [w, p], [ca.triu(ca.hessian(sigma * f + ca.dot(ca.DM(lam), g),
                                                         w)[0])])(wv, pv)
    assert np.allclose(fns["grad_f"](wv, pv)[1].full(), grad.full(), rtol=1e-12, atol=1e-12)
    assert np.allclose(fns["jac_g"](wv, pv)[1].full(), jac.full(), rtol=1e-12, atol=1e-12)
    assert np.allclose(fns["hess_lag"](wv, pv, sigma, lam).full(), hess.full(), rtol=1e-11,
                       atol=1e-11)
