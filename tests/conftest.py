"""Shared fixtures: the thesis's example plants and independent reference discretisations."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm
from scipy.signal import cont2discrete

from apmpc.models import cart_pendulum, spring_mass_damper
from apmpc.models.constraints import Constraints


def _reference_sampled(A, B, Q, R, tau):
    """(A_tau, B_tau, Gamma(tau)) computed without apmpc: scipy's ZOH and adaptive quadrature
    of the integrand of Section 3.1, [A_s B_s]' Q [A_s B_s] + blkdiag(0, R)."""
    A, B, Q, R = (np.atleast_2d(np.asarray(a, float)) for a in (A, B, Q, R))
    n, m = B.shape
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, m))), tau, method="zoh")
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    Rblk = np.zeros((n + m, n + m))
    Rblk[n:, n:] = R

    def integrand(s):
        E = expm(M * s)[:n, :]          # [A_s, B_s]
        return E.T @ Q @ E + Rblk

    G, _ = quad_vec(integrand, 0.0, tau, epsabs=0.0, epsrel=1e-13)
    return Ad, Bd, 0.5 * (G + G.T)


@pytest.fixture(scope="session")
def reference_sampled():
    """(A, B, Q, R, tau) -> (A_tau, B_tau, Gamma(tau)) by scipy.signal and quad_vec."""
    return _reference_sampled


@pytest.fixture(scope="session")
def smd():
    """Spring-mass-damper (3.19) of Examples 3.1 / 3.3 (m = 1, k = 1, c = 0.2)."""
    return spring_mass_damper()


@pytest.fixture(scope="session")
def cart():
    """Cart-pendulum (3.21) of Example 3.2 (m = 1, M = 5, l = 2, g = 9.8)."""
    return cart_pendulum(l=2.0)


@pytest.fixture(scope="session")
def cart_constraints():
    """|u| <= 10 of Example 3.2."""
    return Constraints(4, 1, u_min=-10.0, u_max=10.0)


@pytest.fixture(scope="session")
def docs_build(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """The site built from mkdocs.yml with ``mkdocs build --strict`` into a temporary directory,
    and the directory of the tutorial notebooks its hook executed (tools/mkdocs_notebooks.py):
    built once per session, for tests/test_docs_site.py and tests/test_notebooks.py."""
    root = Path(__file__).resolve().parents[1]
    mkdocs = Path(sys.executable).with_name("mkdocs")
    assert mkdocs.exists(), (f"no {mkdocs}: the docs tools are part of the test extra, "
                             "pip install -e '.[test]'")
    out = tmp_path_factory.mktemp("site")
    executed = tmp_path_factory.mktemp("executed-notebooks")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1", "APMPC_DOCS_EXECUTE": "true",
           "APMPC_DOCS_EXECUTED": str(executed), "APMPC_DOCS_CELL_TIMEOUT": "300"}
    proc = subprocess.run([str(mkdocs), "build", "--strict", "-f", str(root / "mkdocs.yml"),
                           "-d", str(out)], cwd=root, env=env, capture_output=True, text=True,
                          timeout=1200, check=False)
    problems = [line for line in proc.stderr.splitlines() if "WARNING" in line or "ERROR" in line]
    assert proc.returncode == 0, "mkdocs build --strict failed:\n" + "\n".join(
        problems or proc.stderr.splitlines()[-30:])
    return out, executed
