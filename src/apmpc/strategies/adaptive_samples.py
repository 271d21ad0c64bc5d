"""Algorithm 4.2: self-triggered nonlinear MPC with adaptively selected control samples
(Chapter 4).

At t_k, outside Phi = {x : V_f(x) <= epsilon}, the controller solves Problem 4.1 (the
continuous-time OCP with the slope bound ||du/dt|| <= K_u and V_f(x(T_p)) <= epsilon_f), picks
the hold intervals delta_1*, ..., delta_N* by Algorithm 4.1 (:mod:`apmpc.sample_selection`)
so that the self-triggered condition (4.26)

    E_x(delta_1, ..., delta_N) < sigma / L_J int_{t_k}^{t_k + Delta_N} F(x*, u*) ds

holds up to t_{k+1} = t_k + Delta_N, and sends the N samples u*(t_k), u*(t_k + delta_1*), ...
(4.34).  Inside Phi it switches to the local controller kappa (dual mode), in one of the two
ways of Remark 4.1: ``local_mode = "network"`` sends kappa(x(t_k)) to be held for delta_l and
asks for a report after delta_l; ``"plant"`` hands the loop to kappa running at the plant, with
no further communication.

Options: Remark 4.3's K_u*(t_k) = max ||du*/dt|| over the horizon in place of K_u
(``adaptive_K_u``); Remark 4.5's disturbance bound w_max (the error bound becomes E_x-hat).

**Delay (Remark 4.4).**  With a delay bound tau_d the packet answering the report of t_k starts
at t_k + tau_d: the controller predicts x(t_k + tau_d) with the model (CVODES) under the last
sample, which the plant keeps holding meanwhile (the last sample of every packet is held
tau_d longer), solves Problem 4.1 from the prediction, and caps Delta_N < T_p - tau_d (4.35).
"""

from __future__ import annotations

import math
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_int, positive_scalar, symmetric_psd
from ..constraints import Constraints
from ..errors import InputError, SolverFailure
from ..models import LinearModel, NonlinearModel
from ..ocp.nonlinear import ContinuousOCP, OCPSolution
from ..propagation import NONLINEAR_TOLERANCES
from ..protocol import ControlPacket, ReportAt, SampleAndHold
from ..sample_selection import choose_intervals
from ..terminal import TerminalIngredients
from .dual_mode import DualMode, DualModeStrategy

CONSTANT_NAMES = ("L_phi", "L_G", "L_F", "L_Vf", "L_J")


class AdaptiveSamples(DualModeStrategy):
    """Algorithm 4.2 (self-triggered strategy via adaptive control samples selection).

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        An input-affine plant (4.1).
    Q, R : array_like
        Stage cost F = x'Qx + u'Ru (4.3).
    horizon : float
        T_p.
    delta : float
        Grid of the OCP's shooting intervals (the input is linear between grid points).
    constraints : Constraints
        Input bounds and the slope bound du_max = K_u of (4.7).
    terminal : TerminalIngredients
        V_f = x'Px, Phi = {V_f <= level} (epsilon) and Phi_f = {V_f <= level_f} (epsilon_f),
        and the local controller: the gain K, or ``local_law`` (a casadi Function x -> u).
    constants : dict
        L_phi, L_G, L_F, L_Vf and L_J of Assumption 4.1, Lemma 4.1 and (4.17); L_J defaults to
        (4.17) from the others.
    N : int
        Number of samples per packet.
    sigma : float
        The margin of (4.26), 0 < sigma < 1.
    local_mode : {"plant", "network"}
        Remark 4.1's two ways of running kappa inside Phi.
    delta_l : float
        Sample-and-hold period of kappa over the network (``local_mode = "network"``).
    tau_d : float
        Delay bound of Remark 4.4.
    w_max : float
        Disturbance bound of Remark 4.5 (2-norm).
    adaptive_K_u : bool
        Use Remark 4.3's K_u*(t_k).
    local_law : casadi.Function, optional
        A nonlinear local controller kappa (installed at the plant as ``"kappa"``).
    grid : float
        Resolution of the search for each tau_n (refined by bisection).
    ocp_options : dict
        Passed to :class:`apmpc.ocp.nonlinear.ContinuousOCP` (substeps, solver,
        solver_options).
    """

    name = "adaptive-samples"

    def __init__(self, model: LinearModel | NonlinearModel, Q: ArrayLike, R: ArrayLike, *,
                 horizon: float, delta: float, constraints: Constraints,
                 terminal: TerminalIngredients, constants: dict[str, float], N: int = 1,
                 sigma: float = 0.9, local_mode: str = "plant", delta_l: float | None = None,
                 tau_d: float = 0.0, w_max: float = 0.0, adaptive_K_u: bool = False,
                 local_law: Any = None, grid: float = 1e-3,
                 ocp_options: dict[str, Any] | None = None):
        super().__init__()
        if not model.is_input_affine:
            raise InputError("Algorithm 4.2 needs an input-affine plant x' = f(x) + g(x) u "
                             "(4.1)", key="[plant] input_affine")
        self.model = model
        self.Q = symmetric_psd(Q, "[cost] Q", model.n, definite=False)
        self.R = symmetric_psd(R, "[cost] R", model.m, definite=True)
        self.horizon = positive_scalar(horizon, "[controller] horizon")
        self.delta = positive_scalar(delta, "[controller] delta")
        self.constraints = constraints
        if constraints.du_max is None:
            raise InputError("Algorithm 4.2 needs the slope bound K_u of (4.7)",
                             key="[constraints] du_max")
        self.K_u = constraints.du_max
        if terminal.level_f is None or not terminal.level_f < terminal.level:
            raise InputError("Phi_f must lie inside Phi: give epsilon_f < epsilon",
                             key="[terminal] epsilon_f")
        self.terminal = terminal
        self.dual = DualMode(terminal, local_mode,
                             delta_l if delta_l is not None else self.delta, local_law)
        self.N = positive_int(N, "[controller] N")
        self.sigma = in_interval(sigma, "[controller] sigma", 0.0, 1.0, closed="()")
        self.tau_d = positive_scalar(tau_d, "[controller] tau_d", allow_zero=True)
        if self.tau_d >= self.horizon:
            raise InputError("(4.35) needs tau_d < T_p", key="[controller] tau_d")
        self.w_max = positive_scalar(w_max, "[controller] w_max", allow_zero=True)
        self.adaptive_K_u = bool(adaptive_K_u)
        self.grid = positive_scalar(grid, "[controller] grid")
        self.lipschitz = self._check_constants(constants)
        self.base_interval = self.delta
        intervals = round(self.horizon / self.delta)
        opts = dict(ocp_options or {})
        self.ocp = ContinuousOCP(model, self.Q, self.R, terminal.P, horizon=self.horizon,
                                 intervals=intervals, constraints=constraints,
                                 terminal_level=terminal.level_f, parametrization="linear",
                                 **opts)
        self._previous: tuple[float, OCPSolution] | None = None
        self._predict = self._hold_integrator() if self.tau_d > 0 else None
        self.constants_record: dict[str, Any] = {"given": sorted(constants)}

    def _hold_integrator(self) -> Any:
        """x(tau_d) from x(0) under a held input u (the forward prediction of Remark 4.4)."""
        n, m = self.model.n, self.model.m
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        dae = {"x": x, "p": u, "ode": self.model.casadi_function(x, u)}
        return ca.integrator("delay_prediction", "cvodes", dae, 0.0, self.tau_d,
                             NONLINEAR_TOLERANCES)

    def _check_constants(self, c: dict[str, float]) -> dict[str, float]:
        out: dict[str, float] = {}
        for key in ("L_phi", "L_G", "L_F", "L_Vf"):
            if key not in c:
                raise InputError("is required (a sound bound, see apmpc.lipschitz)",
                                 key=f"[controller] {key}")
            out[key] = positive_scalar(c[key], f"[controller] {key}", allow_zero=True)
        if c.get("L_J") == "estimate":
            out["L_J"] = math.nan          # estimated at the first decision
        elif "L_J" in c and c["L_J"] is not None:
            if isinstance(c["L_J"], str):
                raise InputError(f"expected a positive number or \"estimate\", got "
                                 f"{c['L_J']!r}", key="[controller] L_J")
            out["L_J"] = positive_scalar(c["L_J"], "[controller] L_J")
        else:
            L_phi, L_F, L_Vf = out["L_phi"], out["L_F"], out["L_Vf"]
            out["L_J"] = (L_F * self.horizon + L_Vf if L_phi * self.horizon < 1e-12 else
                          (L_F / L_phi + L_Vf) * math.exp(L_phi * self.horizon) - L_F / L_phi)
        if not out["L_J"] > 0 and not math.isnan(out["L_J"]):
            raise InputError("must be positive", key="[controller] L_J")
        return out

    def estimate_L_J(self, sol: OCPSolution, points: int = 21) -> float:
        """An *estimate* of L_J (not a bound): the largest ||grad J*(x)|| over ``points``
        states of the optimal prediction x*(t), 0 <= t <= T_p, from ``sol``.

        grad J*(x) is the multiplier of the initial-state constraint of Problem 4.1 (the
        sensitivity of the optimal cost to x(t_k)).  J* is locally Lipschitz with this
        constant near the states the loop visits, which is what (4.26) compares; the sound
        (4.17) is usually many orders of magnitude larger (e^{L_phi T_p})."""
        best = 0.0
        for t in np.linspace(0.0, sol.horizon, points):
            x = sol.state_at(t)
            if bool(self.terminal.contains(x)):
                continue
            self.ocp.reset()
            best = max(best, float(np.linalg.norm(self.ocp.solve(x).value_gradient)))
        self.ocp.reset()
        if not best > 0:
            raise SolverFailure("cannot estimate L_J: grad J* vanishes along the prediction")
        return best

    def reset(self) -> None:
        super().reset()
        self.ocp.reset()
        self._previous = None

    @property
    def last_solution(self) -> OCPSolution | None:
        """The optimum of Problem 4.1 at the latest decision outside Phi (times relative to
        that decision), for inspection and plots of the prediction."""
        return None if self._previous is None else self._previous[1]

    def decide(self, t: float, x: Array) -> ControlPacket:
        local = self.local_packet(t, x)
        if local is not None:
            return local
        start = t + self.tau_d
        if self._predict is not None:
            held = self._last_u if self._last_u is not None else np.zeros(self.model.m)
            x = np.asarray(self._predict(x0=x, p=held)["xf"], float).ravel()
        if self._previous is not None:
            self.ocp.warm_start(self._previous[1], start - self._previous[0])
        with self.solves.timed():
            sol = self.ocp.solve(x)
        if math.isnan(self.lipschitz["L_J"]):
            self.lipschitz["L_J"] = self.estimate_L_J(sol)
            self.constants_record["L_J"] = (
                f"estimated at t = {t:g}: max ||grad J*|| along the optimal prediction")
        self._previous = (start, sol)
        c = self.lipschitz
        K_u = self.K_u
        if self.adaptive_K_u:
            slopes = np.linalg.norm(np.diff(sol.u, axis=0), axis=1) / np.diff(sol.nodes)
            K_u = float(min(self.K_u, max(float(np.max(slopes, initial=0.0)), 1e-12)))
        scale = self.sigma / c["L_J"]

        def rhs(s: np.ndarray) -> np.ndarray:
            return scale * sol.running_cost(s)

        iv = choose_intervals(self.N, rhs, K_u, c["L_G"], c["L_phi"],
                              self.horizon - self.tau_d, w_max=self.w_max, grid=self.grid)
        if not iv.deltas or iv.total <= 0.0:
            raise SolverFailure(f"(4.26) admits no positive interval at t = {t:g}: the optimal "
                                f"stage cost vanishes at x = {np.array2string(x, precision=4)}")
        starts = np.concatenate([[0.0], np.cumsum(iv.deltas)[:-1]])
        samples = sol.input_at(starts)
        self._last_u = samples[-1]
        cert = {"cost": sol.cost, "intervals": iv.deltas, "error_bound": iv.error_bound,
                "rhs": iv.rhs, "taus": iv.taus, "K_u": K_u, "capped": iv.capped,
                "status": sol.status, "iterations": sol.iterations}
        durations = list(iv.deltas)
        if self.tau_d > 0:
            cert["predicted_state"] = x
            durations[-1] += self.tau_d       # held until the next packet starts
        return ControlPacket(t=t, start=start if self.tau_d > 0 else None,
                             schedule=SampleAndHold(samples, durations),
                             next_report=ReportAt(start + iv.total), fallback=self.fallback(),
                             certificate=cert)

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta, "N": self.N,
                "sigma": self.sigma, "K_u": self.K_u, **self.dual.settings(),
                "tau_d": self.tau_d, "w_max": self.w_max,
                "adaptive_K_u": self.adaptive_K_u, "grid": self.grid,
                "solver": self.ocp.solver_name, "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        """L_phi, L_G, L_F, L_Vf and L_J as used by (4.26), and how they were obtained."""
        return {**self.lipschitz, "how": self.constants_record}
