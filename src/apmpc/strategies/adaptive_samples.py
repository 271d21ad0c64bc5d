"""Algorithm 4.2: self-triggered nonlinear MPC with adaptively selected control samples
(Chapter 4).

At t_k, outside Phi = {x : V_f(x) <= epsilon}, the controller solves Problem 4.1 (the
continuous-time OCP with the slope bound ||du/dt|| <= K_u and V_f(x(T_p)) <= epsilon_f), picks
the hold intervals delta_1*, ..., delta_N* by Algorithm 4.1 (:mod:`apmpc.numerics.sample_selection`)
so that the self-triggered condition (4.26)

    E_x(delta_1, ..., delta_N) < sigma / L_J int_{t_k}^{t_k + Delta_N} F(x*, u*) ds

holds up to t_{k+1} = t_k + Delta_N, and sends the N samples u*(t_k), u*(t_k + delta_1*), ...
(4.34).  Inside Phi it switches to the local controller kappa (dual mode), in one of the two
ways of Remark 4.1: ``local_mode = "network"`` sends kappa(x(t_k)) to be held for delta_l and
asks for a report after delta_l; ``"plant"`` hands the loop to kappa running at the plant, with
no further communication.

**L_J** (:mod:`apmpc.numerics.value_bounds`).  ``"local"`` (the default): at every decision, the
Lipschitz constant of J* on the ball of radius E_x around the predicted x*(t_{k+1}), from the
OCP's costates, times an adaptive safety factor gamma_k.  ``"estimate"``: one global estimate,
the largest ||grad J*|| along the first prediction.  ``"sound"``: Lemma 4.2's bound (4.17),
which grows like e^{L_phi T_p}.  A number is used as given.  Every decision records the L_J it
used and how it was obtained.

**Verified before sending.**  L_J enters only through Theorem 4.1's decrease

    J*(x(t_{k+1})) <= J*(x(t_k)) - (1 - sigma) int_0^Delta F(x*, u*) ds,

and that inequality is evaluated directly before a packet is sent, as Algorithm 3.1 evaluates
its patterns: the controller predicts x(t_{k+1}) under the samples it is about to send, held as
the plant will hold them (the model integrated by CVODES at the plant's tolerances
:data:`~apmpc.loop.propagation.NONLINEAR_TOLERANCES`, from the packet's start), solves Problem
4.1 there (warm-started from the current optimum shifted) and accepts the interval only if the
decrease holds (to the tolerance of :class:`~apmpc.numerics.value_bounds.DecreaseCheck`).  The
candidates (:func:`~apmpc.numerics.sample_selection.longest_verified`): the interval of (4.26)
first; if it passes, longer ones by ``bisections`` bisection steps up to ``stretch`` times it
(default 2, at least delta, at most T_p - tau_d; the N intervals scaled proportionally and
sampled afresh from u*); if it fails, shorter ones down to delta.  The solves of the check
have an iteration budget (:data:`CHECK_ITERATIONS`): a candidate whose solve does not converge
within it is rejected.  If none passes, the decision falls back to what the proof of Theorem
4.1 covers: the interval of (4.26) with the sound L_J of (4.17) when L_F and L_Vf are known
(itself checked directly), else delta.  With
a disturbance bound w_max the prediction is nominal and the check adds the margin
L_J (w_max / L_phi)(e^{L_phi (Delta + tau_d)} - 1) e^{L_phi tau_d}, the change of J* over the
states the disturbance can reach (Gronwall; the last factor covers the next decision's own
forward prediction): with ``margin = "sound"`` L_J is (4.17) and the margin a bound -- so
large in practice (1e7 to 1e20 on the thesis's examples) that nothing verifies and every
interval is the proof's fallback (Table 5.3's Algorithm 4.2 then transmits as often as
periodic MPC); by default (``margin = "local"``) L_J is the decision's own estimate, the one
(4.26) uses, and the margin is as good as that estimate, which the check after the fact
monitors (``a_priori.margin_kind`` says which).  Every decision's certificate carries the record
``a_priori``: ``verified_before_sending``, ``interval_bound`` (which bound gave the interval:
"(4.26) local L_J" (or the estimate, sound, given L_J), "bisection: longer", "bisection:
shorter", "sound L_J (4.17)", "delta", "floor"), ``predicted_cost`` (J* at the predicted
state, None when not evaluated), ``required`` (J*(x(t_k)) - (1 - sigma) int F), ``margin``,
``candidates`` (how many were checked), ``tried`` ([interval, passed] in order),
``condition_interval`` (the interval of (4.26)) and ``verified_interval`` (the longest that
passed, None if none).  Decisions at unplanned reports (a retry) are verified like every
other.

**The decrease check after the fact.**  At each report after an MPC decision the same decrease
is checked again with the realised state and recorded (``decrease_check`` and ``theorem``), an
independent monitor of the model, the network and the disturbance.  With an estimated L_J a
violation doubles gamma for the next decisions; gamma relaxes towards its initial value only
while the checks keep a margin.

**Floor.**  ``min_interval`` (default 0: none) is a floor of t_{k+1} - t_k.  When it exceeds the
longest verified interval it is applied all the same, the certificate records ``floor`` and
``verified_before_sending = false`` with ``interval_bound = "floor"``, and the run warns once.

Options: Remark 4.3's K_u*(t_k) = max ||du*/dt|| over the horizon in place of K_u
(``adaptive_K_u``, default True: the bound (4.22) holds with the slope of the u* actually
computed); the sharp error bound (half of (4.24), ``error_bound = "sharp"``, default) or the
printed one (``"printed"``); Remark 4.5's disturbance bound w_max (E_x becomes E_x-hat).

**Defaults, from Python as from a scenario file.**  Without ``terminal`` the ingredients are
Assumption 4.2's, certified (decrease 1, Phi = {x'Px <= epsilon}); the constants L_phi, L_G,
L_F, L_Vf not given are bounded soundly (:func:`~apmpc.numerics.lipschitz.chapter4_constants`)
over the region R_x: ``region`` as given, else the state bounds, and on states without finite
bounds a box around x0 and the target (:func:`~apmpc.numerics.lipschitz.constants_region`),
fixed by :meth:`calibrate` (the scenario layer calls it with the scenario's x0) or else at the
first decision from its state.  ``constants()["how"]`` records what was given, what was
computed over which box, and where the box came from; a decision whose state lies outside the
box is marked ``outside_constants_region`` (and the run warns once), since the constants hold
only inside.

**Delay (Remark 4.4).**  With a delay bound tau_d the packet answering the report of t_k starts
at t_k + tau_d: the controller predicts x(t_k + tau_d) with the model (CVODES) under the last
sample, which the plant keeps holding meanwhile (the last sample of every packet is held
tau_d longer), solves Problem 4.1 from the prediction, and caps Delta_N < T_p - tau_d (4.35).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import (
    Array,
    as_vector,
    choice,
    in_interval,
    instance,
    positive_int,
    positive_scalar,
)
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..loop.faults import TheoremCheck
from ..loop.propagation import NONLINEAR_TOLERANCES
from ..loop.protocol import ControlPacket, ReportAt, SampleAndHold
from ..loop.strategy import DelayMixin, FloorMixin, Problem, options_of
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.lipschitz import (
    chapter4_constants,
    constants_region,
    lipschitz_value_function,
)
from ..numerics.nlp_solvers import DEFAULT_NLP_SOLVER, nlp_backend
from ..numerics.sample_selection import (
    ERROR_BOUNDS,
    RHS,
    Intervals,
    choose_intervals,
    disturbance_term,
    longest_verified,
    scaled_intervals,
)
from ..numerics.terminal import TerminalIngredients, continuous_terminal
from ..numerics.value_bounds import L_J_METHODS, DecreaseCheck, LocalValueLipschitz, SafetyFactor
from ..ocp.nonlinear import ContinuousOCP, OCPSolution
from .dual_mode import DualMode, DualModeStrategy

CONSTANT_NAMES = ("L_phi", "L_G", "L_F", "L_Vf", "L_J")
#: The constants bounded over the region R_x when not given (:func:`chapter4_constants`).
BOUNDED = ("L_phi", "L_G", "L_F", "L_Vf")
#: IPOPT's iteration budget for a solve of the check before sending (warm-started solves that
#: converge need 2-30; an infeasible candidate would otherwise cost hundreds).
CHECK_ITERATIONS = 40

L_J_LABELS = {
    "local": "local: gamma_k (max ||grad J*|| along the prediction to t_k+1, from the OCP's "
             "costates, + 2 lambda_max(P) E_x), an estimate checked after the fact",
    "estimate": "global estimate: the largest ||grad J*|| along the first optimal prediction "
                "(not a bound), checked after the fact",
    "sound": "sound: Lemma 4.2's bound (4.17) from L_F, L_Vf, L_phi",
    "given": "given as a number",
}


def _theorem_4_1(check: dict[str, Any] | None) -> dict[str, Any]:
    """The certificate's ``theorem`` record of a decrease check (None: nothing was pending);
    an unchecked one carries the check's reason (a report at an unplanned time)."""
    if check is None or check.get("holds") is None:
        return TheoremCheck(THEOREM_4_1, None,
                            reason=None if check is None else check.get("reason")).as_dict()
    return TheoremCheck(THEOREM_4_1, check["holds"], check["cost"],
                        check["cost_k"] - check["required_decrease"]).as_dict()


THEOREM_4_1 = "Theorem 4.1: J*(x(t_{k+1})) <= J*(x(t_k)) - (1 - sigma) int F"


def _sample_times(deltas: list[float]) -> Array:
    """The instants, relative to the packet's start, at which its samples of u* are taken
    (4.34): 0, delta_1, delta_1 + delta_2, ..."""
    return np.concatenate([[0.0], np.cumsum(deltas)[:-1]])


@dataclass(frozen=True)
class AdaptiveSamplesOptions:
    """The tuning of Algorithm 4.2 (:class:`AdaptiveSamples`), validated once, when it is
    made: ``AdaptiveSamples(..., N=2, sigma=0.8)`` makes one from its keywords;
    ``AdaptiveSamples(..., options=AdaptiveSamplesOptions(N=2))`` takes one made before.
    The checks that need the horizon (the floor below T_p - tau_d) and the local mode's
    (:class:`~apmpc.strategies.dual_mode.DualMode`) are the strategy's.

    Attributes
    ----------
    N : int
        Number of samples per packet.
    sigma : float
        The margin of (4.26), 0 < sigma < 1.
    local_mode : {"plant", "network"}
        Remark 4.1's two ways of running kappa inside Phi.
    delta_l : float
        Sample-and-hold period of kappa over the network (``local_mode = "network"``).
    w_max : float
        Disturbance bound of Remark 4.5 (2-norm).
    adaptive_K_u : bool
        Use Remark 4.3's K_u*(t_k) (default True).
    local_law : casadi.Function, optional
        A nonlinear local controller kappa (installed at the plant as ``"kappa"``).
    grid : float
        Resolution of the search for each tau_n (refined by bisection).
    min_interval : float
        Floor of t_{k+1} - t_k (default 0: none); a floored interval is not verified before
        sending (see the module docstring).
    bisections : int
        Bisection steps of the check before sending, towards longer or shorter intervals
        (default 2).
    stretch : float
        The longest candidate of the check before sending, as a multiple of the interval of
        (4.26) (default 2; at least delta, at most T_p - tau_d: a large value searches up to
        T_p - tau_d).
    margin : {"local", "sound"}
        With w_max > 0, the L_J of the check's disturbance margin: "local" (default) the
        decision's own L_J, the one (4.26) uses (an estimate, checked after the fact like
        (4.26)); "sound" the L_J of (4.17) (a bound, so large in practice that nothing
        verifies and every interval falls back to what Theorem 4.1's proof covers).
    L_J_factor : float
        gamma_0, the initial and smallest safety factor of an estimated L_J (default 1).
    error_bound : {"sharp", "printed"}
        h_x of (4.24) as its sharp solution (default) or as printed (twice as large).
    ocp_options : dict
        Passed to :class:`apmpc.ocp.nonlinear.ContinuousOCP` (substeps, solver,
        solver_options).
    progress : callable, optional
        ``progress(message)`` before the constants are bounded (interval branch and bound).

    Raises
    ------
    InputError
        A field of the wrong kind or out of range (key: the field).
    """

    N: int = 1
    sigma: float = 0.9
    local_mode: str = "plant"
    delta_l: float | None = None
    w_max: float = 0.0
    adaptive_K_u: bool = True
    local_law: Any = None
    grid: float = 1e-3
    min_interval: float = 0.0
    bisections: int = 2
    stretch: float = 2.0
    margin: str = "local"
    L_J_factor: float = 1.0
    error_bound: str = "sharp"
    ocp_options: dict[str, Any] | None = None
    progress: Callable[[str], None] | None = None

    def __post_init__(self) -> None:
        checked = {
            "N": positive_int(self.N, "N"),
            "sigma": in_interval(self.sigma, "sigma", 0.0, 1.0, closed="()"),
            "w_max": positive_scalar(self.w_max, "w_max", allow_zero=True),
            "adaptive_K_u": bool(self.adaptive_K_u),
            "grid": positive_scalar(self.grid, "grid"),
            "min_interval": positive_scalar(self.min_interval, "min_interval",
                                            allow_zero=True),
            "bisections": positive_int(self.bisections, "bisections", minimum=0),
            "stretch": in_interval(self.stretch, "stretch", 1.0, 1e12),
            "margin": choice(self.margin, "margin", ("local", "sound")),
            "error_bound": choice(self.error_bound, "error_bound", tuple(ERROR_BOUNDS)),
            "L_J_factor": positive_scalar(self.L_J_factor, "L_J_factor"),
            "ocp_options": dict(self.ocp_options or {}),
        }
        for name, value in checked.items():
            object.__setattr__(self, name, value)


class AdaptiveSamples(DelayMixin, FloorMixin, DualModeStrategy):
    """Algorithm 4.2 (self-triggered strategy via adaptive control samples selection).

    Parameters
    ----------
    model : LinearModel, InputAffineModel or control.StateSpace
        An input-affine plant (4.1): a :class:`~apmpc.models.InputAffineModel` (a
        :class:`~apmpc.models.NonlinearModel` f(x, u) is refused), a linear one, or a
        continuous-time python-control ``StateSpace`` (:func:`apmpc.from_control`).
    Q, R : array_like
        Stage cost F = x'Qx + u'Ru (4.3).
    horizon : float
        T_p.
    delta : float
        Grid of the OCP's shooting intervals (the input is linear between grid points).
    constraints : Constraints
        Input bounds and the slope bound du_max = K_u of (4.7).
    terminal : TerminalIngredients, optional
        V_f = x'Px, Phi = {V_f <= level} (epsilon) and Phi_f = {V_f <= level_f} (epsilon_f,
        default epsilon / 2), and the local controller: the gain K, or ``local_law`` (a
        casadi Function x -> u).  Default: Assumption 4.2's, certified
        (:func:`~apmpc.numerics.terminal.continuous_terminal` with decrease 1 and Chapter 4's
        Phi = {x'Px <= epsilon}); ingredients certified for less decrease (Lemma 5.1's 1/2)
        are refused.
    constants : dict, optional
        L_phi and L_G of Assumption 4.1, L_F and L_Vf of Lemma 4.1, and ``L_J``:
        ``"local"`` (default), ``"estimate"``, ``"sound"`` or a positive number (see the
        module docstring).  Those of L_phi, L_G, L_F, L_Vf not given are bounded soundly over
        ``region`` (:func:`~apmpc.numerics.lipschitz.chapter4_constants`), as a scenario file
        does.
    region : dict or (x_min, x_max), optional
        The state box R_x of the bounded constants (error coordinates).  Default
        (:func:`~apmpc.numerics.lipschitz.constants_region`): the state bounds, and on states
        without finite bounds a box around x0 and the target, fixed by :meth:`calibrate` or
        else at the first decision from its state.  ``constants()["how"]`` states the box and
        where it came from; a decision whose state lies outside it is marked
        ``outside_constants_region``.
    tau_d : float
        Delay bound of Remark 4.4.
    options : AdaptiveSamplesOptions, optional
        The tuning of the algorithm, made before (default: all defaults).
    **keywords
        The tuning by name (:class:`AdaptiveSamplesOptions`: ``N``, ``sigma``, ``local_mode``,
        ``delta_l``, ``w_max``, ``adaptive_K_u``, ``local_law``, ``grid``, ``min_interval``,
        ``bisections``, ``stretch``, ``margin``, ``L_J_factor``, ``error_bound``,
        ``ocp_options``, ``progress``), replacing those of ``options``.

    Raises
    ------
    InputError
        Key ``model.is_input_affine`` for a plant that is not input-affine (naming
        :class:`~apmpc.models.InputAffineModel`), ``model`` for a discrete-time
        ``StateSpace``, ``terminal`` for ingredients certified for less than Assumption 4.2's
        decrease, ``region`` for a region that is malformed or does not hold x0.
    """

    name = "adaptive-samples"

    def __init__(self, model: LinearModel | NonlinearModel | Any, Q: ArrayLike, R: ArrayLike,
                 *, horizon: float, delta: float, constraints: Constraints,
                 terminal: TerminalIngredients | None = None,
                 constants: dict[str, Any] | None = None, region: Any = None,
                 tau_d: float = 0.0, options: AdaptiveSamplesOptions | None = None,
                 **keywords: Any):
        super().__init__()
        problem = self._adopt(Problem.build(model, Q, R, constraints, terminal,
                                            who="Algorithm 4.2"))
        model = self.model
        if not model.is_input_affine:
            raise InputError("Algorithm 4.2 needs an input-affine plant x' = f(x) + g(x) u "
                             "(4.1): give it as apmpc.InputAffineModel(f, g, n, m) (a "
                             "NonlinearModel f(x, u) is not known to be affine in u)",
                             key="model.is_input_affine")
        self.horizon = positive_scalar(horizon, "horizon")
        self.delta = positive_scalar(delta, "delta")
        constraints = self.constraints
        if constraints.du_max is None:
            raise InputError("Algorithm 4.2 needs the slope bound K_u of (4.7)",
                             key="constraints.du_max")
        self.K_u = constraints.du_max
        terminal = (problem.terminal or continuous_terminal(
            model, self.Q, self.R, constraints, decrease=1.0, convention="x'Px <= epsilon")
        ).with_phi_f()
        decrease = terminal.certificate.get("decrease")
        if decrease is not None and decrease < 1.0:
            raise InputError(f"these terminal ingredients were certified for the decrease "
                             f"dV_f/dt <= -{decrease:g} F (Lemma 5.1), Assumption 4.2 (4.9) "
                             "needs dV_f/dt <= -F: build them with continuous_terminal(..., "
                             "decrease=1.0, convention=\"x'Px <= epsilon\"), or leave "
                             "terminal out", key="terminal")
        self.terminal = terminal
        o = self.options = options_of(AdaptiveSamplesOptions, options, keywords,
                                      "AdaptiveSamples")
        self.dual = DualMode(terminal, o.local_mode,
                             o.delta_l if o.delta_l is not None else self.delta, o.local_law)
        self.N, self.sigma = o.N, o.sigma
        self._take_delay(tau_d)
        if self.tau_d >= self.horizon:
            raise InputError("(4.35) needs tau_d < T_p", key="tau_d")
        self.w_max, self.adaptive_K_u, self.grid = o.w_max, o.adaptive_K_u, o.grid
        self.min_interval, self.bisections, self.stretch = o.min_interval, o.bisections, \
            o.stretch
        self.margin, self.error_bound = o.margin, o.error_bound
        if self.min_interval >= self.horizon - self.tau_d:
            raise InputError(f"expected a floor below T_p - tau_d = "
                             f"{self.horizon - self.tau_d:g}", key="min_interval")
        self.factor = SafetyFactor(o.L_J_factor)
        constants = {} if constants is None else instance(
            constants, "constants", dict, "a dict of constants (L_phi, L_G, ...)")
        self._given, self.L_J_method = self._check_constants(constants)
        self.constants_record: dict[str, Any] = {
            "given": sorted(k for k in CONSTANT_NAMES if constants.get(k) is not None)}
        self.progress = o.progress
        self.region_given = region
        self.region = None
        self.lipschitz: dict[str, float] = {}
        self.sound_L_J: float | None = None
        if all(k in self._given for k in BOUNDED):
            self._settle(dict(self._given))
        else:
            box = constants_region(constraints, terminal, region=region)
            if box is not None:
                self._bound(box)
        self.base_interval = self.delta
        intervals = round(self.horizon / self.delta)
        opts = dict(o.ocp_options or {})
        self.ocp = ContinuousOCP(model, self.Q, self.R, terminal.P, horizon=self.horizon,
                                 intervals=intervals, constraints=constraints,
                                 terminal_level=terminal.level_f, parametrization="linear",
                                 **opts)
        # the same problem for the check before sending, with an iteration budget: a candidate
        # whose solve does not converge within it is rejected, as an infeasible one is
        check_opts = dict(opts)
        check_limit = nlp_backend(check_opts.get("solver", DEFAULT_NLP_SOLVER)).iteration_limit
        if check_limit:
            check_opts["solver_options"] = {**dict(check_opts.get("solver_options") or {}),
                                            check_limit: CHECK_ITERATIONS}
        self.check_ocp = ContinuousOCP(model, self.Q, self.R, terminal.P, horizon=self.horizon,
                                       intervals=intervals, constraints=constraints,
                                       terminal_level=terminal.level_f,
                                       parametrization="linear", **check_opts)
        self.local_L_J = LocalValueLipschitz(terminal.P)
        self.check = DecreaseCheck(self.sigma)
        self._previous: tuple[float, OCPSolution] | None = None
        # the warm start of the next solve: the optimum at the state predicted for it
        self._guess: tuple[float, OCPSolution] | None = None
        self._global_L_J: float | None = None
        self._hold = self._hold_integrator()

    def _hold_integrator(self) -> Any:
        """x(h) from x(0) under an input u held for h, p = (u, h) (time scaled to [0, 1]): the
        forward prediction of Remark 4.4 and the samples of a packet as the plant holds them."""
        n, m = self.model.n, self.model.m
        x, u, h = ca.SX.sym("x", n), ca.SX.sym("u", m), ca.SX.sym("h")
        dae = {"x": x, "p": ca.vertcat(u, h), "ode": h * self.model.casadi_function(x, u)}
        return ca.integrator("hold_prediction", "cvodes", dae, 0.0, 1.0, NONLINEAR_TOLERANCES)

    def _held(self, x: Array, inputs: Array, durations: list[float]) -> Array:
        """The state after holding each input (error coordinates) for its duration in turn."""
        for u, d in zip(np.atleast_2d(inputs), durations, strict=True):
            if d > 0.0:
                x = np.asarray(self._hold(x0=x, p=np.append(u, d))["xf"], float).ravel()
        return x

    def _check_constants(self, c: dict[str, Any]) -> tuple[dict[str, float], str]:
        """The constants given, as numbers (a given L_J under ``"L_J"``), and how L_J is
        obtained ("local", "estimate", "sound", "given")."""
        out: dict[str, float] = {}
        L_J = c.get("L_J", "local")
        L_J = "local" if L_J is None else L_J
        method = (choice(L_J, "constants.L_J", L_J_METHODS) if isinstance(L_J, str)
                  else "given")
        for key in BOUNDED:
            if c.get(key) is not None:
                out[key] = positive_scalar(c[key], f"constants.{key}", allow_zero=True)
        if method == "given":
            out["L_J"] = positive_scalar(L_J, "constants.L_J")
        return out, method

    def _bound(self, box: dict[str, Any]) -> None:
        """Bound the constants not given over the state box R_x (``box``, from
        :func:`~apmpc.numerics.lipschitz.constants_region`) and settle them."""
        if self.progress is not None:
            self.progress("bounding L_phi and L_G over the region (interval branch and bound)")
        computed = chapter4_constants(self.model, self.Q, self.terminal.P, self.constraints,
                                      self.horizon, (box["x_min"], box["x_max"]))
        self.region = box
        self.constants_record |= {"computed": computed, "region": box["source"]}
        self._settle({**{k: computed[k] for k in BOUNDED}, **self._given})

    def _settle(self, values: dict[str, float]) -> None:
        """The constants (4.26), the check and the fallback use: L_phi, L_G, L_F, L_Vf, the
        sound L_J of (4.17), and L_J itself when given or sound."""
        self.sound_L_J = lipschitz_value_function(values["L_F"], values["L_Vf"],
                                                  values["L_phi"], self.horizon)
        if self.L_J_method == "sound":
            values["L_J"] = self.sound_L_J
        self.lipschitz = values

    @property
    def pending(self) -> bool:
        """The constants wait for the initial state: a box around it is their region
        (:meth:`calibrate`)."""
        return not self.lipschitz

    def calibrate(self, x0: ArrayLike) -> None:
        """Fix the region of the constants not given at the initial plant state ``x0`` (its
        error x0 - x_s once steered) and bound them there, when neither ``region`` nor finite
        state bounds give it (:func:`~apmpc.numerics.lipschitz.constants_region`: a box around
        x0 and the target); a given region is checked to hold x0.  Without this call the
        first decision does it from its own state.  The scenario layer calls it while
        building.

        Raises
        ------
        InputError
            (key ``region``) when a given region does not hold x0, or the constants cannot
            be bounded over the region."""
        e = as_vector(x0, "x0", self.model.n) - self.coords.x_s
        if self.pending:
            self._bound_around(e)
        elif self.region_given is not None:
            constants_region(self.constraints, self.terminal, region=self.region_given, x0=e)

    def _bound_around(self, e: Array) -> None:
        """Bound the pending constants over the box around the error state e and the target."""
        box = constants_region(self.constraints, self.terminal, x0=e)
        assert box is not None           # with x0 known there is always a box
        self._bound(box)

    def estimate_L_J(self, sol: OCPSolution, points: int = 21) -> float:
        """An *estimate* of L_J (not a bound): the largest ||grad J*(x)|| over ``points``
        states of the optimal prediction x*(t), 0 <= t <= T_p, from ``sol`` (``L_J =
        "estimate"``).

        grad J*(x) is the multiplier of the initial-state constraint of Problem 4.1 (the
        sensitivity of the optimal cost to x(t_k))."""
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
        self.check_ocp.reset()
        self.check.reset()
        self.factor.reset()
        self._previous = None
        self._guess = None
        self._global_L_J = None

    @property
    def last_solution(self) -> OCPSolution | None:
        """The optimum of Problem 4.1 at the latest decision outside Phi (times relative to
        that decision), for inspection and plots of the prediction."""
        return None if self._previous is None else self._previous[1]

    def _predicted(self, x: Array, held: Array | None = None) -> Array:
        """x(t_k + tau_d) under the sample ``held`` (Remark 4.4, in error coordinates); by
        default the last sample sent, which the plant keeps holding (zero before the first
        decision)."""
        if self.tau_d <= 0.0:
            return x
        if held is None:
            held = self.held_error_input()
        return self._held(x, held, [self.tau_d])

    def _solve(self, x: Array, start: float) -> OCPSolution:
        """Problem 4.1 at the decision whose packet starts at ``start``, warm-started from the
        optimum the check before sending found for this state (or the previous one shifted)."""
        guess = self._guess if self._guess is not None and start >= self._guess[0] - 1e-12 \
            else self._previous
        if guess is not None:
            self.ocp.warm_start(guess[1], max(start - guess[0], 0.0))
        with self.solves.timed():
            sol = self.ocp.solve(x)
        self._previous, self._guess = (start, sol), None
        return sol

    def _verify(self, t: float, cost: float) -> dict[str, Any] | None:
        """Theorem 4.1's decrease for the previous decision; an estimated L_J adapts."""
        rec = self.check.verify(t, cost)
        if rec is None:
            return None
        if self.L_J_method in ("local", "estimate"):
            self.factor.update(rec)
            rec["factor_next"] = self.factor.value
        if rec["holds"] is False:
            self.warn_once("decrease", f"Theorem 4.1's decrease did not hold at t = {t:g} "
                           f"(decision of t = {rec['t_k']:g}); see the certificates' "
                           "decrease_check")
        return rec

    def _verify_in_phi(self, t: float, x: Array, local: ControlPacket
                       ) -> dict[str, Any] | None:
        """The check of the last MPC decision at the report that entered Phi: one more solve
        of Problem 4.1 (its failure leaves the dual mode untouched and the check open), from
        x(t_k + tau_d) predicted under the input of the dual-mode packet ``local`` when it
        holds one (kappa(x(t_k)) over the network), else under the last sample sent."""
        held = local.schedule.last_input()
        try:
            sol = self._solve(self._predicted(x, None if held is None
                                              else self.coords.error_input(held)), t + self.tau_d)
        except (SolverFailure, InfeasibleProblem) as exc:
            self.check.reset()
            return {"holds": None, "reason": f"J* at the entry into Phi not available: {exc}"}
        return self._verify(t, sol.cost)

    def _rhs(self, t: float, sol: OCPSolution) -> tuple[RHS, dict[str, Any]]:
        """R(s, E) of (4.26) for this decision, and what the certificate records of L_J."""
        gamma = self.factor.value
        if self.L_J_method == "local":
            L_J = self.local_L_J.along(sol.nodes, cast(Array, sol.costates), gamma)
            info: dict[str, Any] = {"L_J_method": "local", "L_J_factor": gamma,
                                    "curvature": self.local_L_J.curvature}
        else:
            if self.L_J_method == "estimate" and self._global_L_J is None:
                self._global_L_J = self.estimate_L_J(sol)
                self.constants_record["L_J"] = (
                    f"estimated at t = {t:g}: max ||grad J*|| along the optimal prediction")
            base = (self._global_L_J if self.L_J_method == "estimate"
                    else self.lipschitz["L_J"])
            scale = gamma if self.L_J_method == "estimate" else 1.0
            value = scale * cast(float, base)

            def L_J(s: Array, E: Array) -> Array:
                return np.full(np.shape(s), value)

            info = {"L_J_method": self.L_J_method}
            if self.L_J_method == "estimate":
                info["L_J_factor"] = gamma
        sigma = self.sigma

        def rhs(s: Array, E: Array) -> Array:
            return sigma * sol.running_cost(s) / L_J(s, E)

        info["L_J_at"] = L_J
        return rhs, info

    def _margin(self, total: float, L_J_at: Any) -> float:
        """The disturbance margin of the check before sending: L_J times the bound
        D = (w_max / L_phi)(e^{L_phi (Delta + tau_d)} - 1) e^{L_phi tau_d} on the distance
        between the state the next decision solves from and its nominal prediction (0 without
        w_max); L_J of (4.17) with ``margin = "sound"``, else the decision's own L_J(Delta, D)
        (``L_J_at``, the one (4.26) uses)."""
        if self.w_max <= 0.0:
            return 0.0
        L_phi = self.lipschitz["L_phi"]
        D = (disturbance_term(total + self.tau_d, self.w_max, L_phi)
             * math.exp(L_phi * self.tau_d))
        if self.margin == "sound":
            return self.sound_L_J * D             # type: ignore[operator]
        return float(np.ravel(L_J_at(np.array(total), np.array(D)))[0]) * D

    def _candidate(self, x: Array, sol: OCPSolution, iv: Intervals, L_J_at: Any
                   ) -> dict[str, Any]:
        """Theorem 4.1's decrease, before sending, for the samples of ``iv`` sent from the
        packet's start state x: x(t_{k+1} + tau_d) predicted under them as the plant holds them
        (the last one tau_d longer), Problem 4.1 solved there, the decrease compared with the
        margin of :meth:`_margin`."""
        total = iv.total
        durations = list(iv.deltas)
        durations[-1] += self.tau_d
        x_next = self._held(x, sol.input_at(_sample_times(iv.deltas)), durations)
        integral = float(sol.running_cost(total))
        rec: dict[str, Any] = {"interval": total, "integral": integral,
                               "required": self.check.required(sol.cost, integral),
                               "margin": self._margin(total, L_J_at), "predicted_cost": None,
                               "holds": False, "solution": None}
        self.check_ocp.warm_start(sol, total + self.tau_d)
        try:
            with self.solves.timed():
                pred = self.check_ocp.solve(x_next)
        except (SolverFailure, InfeasibleProblem) as exc:
            rec["reason"] = f"Problem 4.1 at the predicted state: {exc}"
            return rec
        rec |= {"predicted_cost": pred.cost, "solution": pred,
                "holds": self.check.holds(sol.cost, pred.cost + rec["margin"], integral)}
        return rec

    def _intervals(self, t: float, x: Array, sol: OCPSolution, K_u: float, rhs: RHS,
                   L_J_at: Any) -> tuple[Intervals, dict[str, Any], OCPSolution | None]:
        """The intervals to send, verified before sending (module docstring): the intervals,
        the certificate's ``a_priori`` record, and the optimum at the state predicted for the
        next decision (None when not computed)."""
        c = self.lipschitz
        t_max = self.horizon - self.tau_d
        kw = {"w_max": self.w_max, "factor": ERROR_BOUNDS[self.error_bound]}

        def by_rhs(R: RHS) -> Intervals:
            return choose_intervals(self.N, R, K_u, c["L_G"], c["L_phi"], t_max, grid=self.grid,
                                    **kw)

        iv = by_rhs(rhs)
        first = iv.total if iv.deltas else 0.0
        checked: dict[float, dict[str, Any]] = {}

        def variant(total: float) -> Intervals:
            return iv if total == first else scaled_intervals(iv, total, rhs, K_u, c["L_G"],
                                                              c["L_phi"], t_max, **kw)

        def passes(total: float, ivs: Intervals | None = None) -> bool:
            if total not in checked:
                checked[total] = self._candidate(x, sol, ivs or variant(total), L_J_at)
            return bool(checked[total]["holds"])

        lower = min(self.delta, t_max)
        upper = min(t_max, max(self.stretch * first, lower))
        found = longest_verified(first, lower, upper, passes, self.bisections)
        tried = list(found.tried)
        key = found.total
        if key is not None:
            sent, bound = variant(key), {
                "condition": f"(4.26) {self.L_J_method} L_J", "longer": "bisection: longer",
                "shorter": "bisection: shorter"}[str(found.found_by)]
        else:                 # what Theorem 4.1's proof covers, checked directly as well
            sound_L_J = self.sound_L_J
            sound = iv if self.L_J_method == "sound" else by_rhs(
                lambda s, E: self.sigma * sol.running_cost(s) / cast(float, sound_L_J))
            if sound.deltas and sound.total > 0.0:
                sent, bound, key = sound, "sound L_J (4.17)", sound.total
            else:
                sent, bound, key = variant(lower), "delta", lower
            if key not in checked:
                tried.append((key, passes(key, sent)))
        rec = checked[key]
        verified = bool(rec["holds"])
        longest = key if verified else None
        applied, floor = self.apply_floor(t, sent.total)
        if floor is not None:
            sent = sent.with_floor(applied)
            integral = float(sol.running_cost(applied))
            rec = {"required": self.check.required(sol.cost, integral),
                   "margin": self._margin(applied, L_J_at), "predicted_cost": None,
                   "solution": None}
            verified, bound = False, "floor"
        if not verified:
            self.warn_once("a_priori", f"Theorem 4.1's decrease could not be verified before "
                           f"sending at t = {t:g} (interval {sent.total:.3g} s: {bound}); see "
                           "the certificates' a_priori")
        record = {"verified_before_sending": verified, "interval_bound": bound,
                  "predicted_cost": rec["predicted_cost"], "required": rec["required"],
                  "margin": rec["margin"],
                  "margin_kind": (None if self.w_max <= 0.0 else "sound L_J (4.17)"
                                  if self.margin == "sound" else
                                  f"{self.L_J_method} L_J (an estimate, checked after the fact)"),
                  "candidates": len(tried),
                  "tried": [[v, ok] for v, ok in tried], "condition_interval": first,
                  "verified_interval": longest}
        if floor is not None:
            record["floor"] = floor
        return sent, record, rec["solution"]

    def _decide(self, t: float, x: Array) -> ControlPacket:
        if self.pending:
            self._bound_around(x)
        local = self.local_packet(t, x)
        if local is not None:
            if self.check.pending:        # close the check of the decision that led here
                check = self._verify_in_phi(t, x, local)
                local.certificate["decrease_check"] = check
                local.certificate["theorem"] = _theorem_4_1(check)
            return local
        start = t + self.tau_d
        x = self._predicted(x)
        sol = self._solve(x, start)
        check = self._verify(t, sol.cost)
        K_u = self.K_u
        if self.adaptive_K_u:
            slopes = np.linalg.norm(np.diff(sol.u, axis=0), axis=1) / np.diff(sol.nodes)
            K_u = float(min(self.K_u, max(float(np.max(slopes, initial=0.0)), 1e-12)))
        rhs, info = self._rhs(t, sol)
        L_J_at = info.pop("L_J_at")
        iv, a_priori, predicted = self._intervals(t, x, sol, K_u, rhs, L_J_at)
        total = iv.total
        integral = float(sol.running_cost(total))
        self.check.expect(t, sol.cost, integral, start + total)
        if predicted is not None:
            self._guess = (start + total + self.tau_d, predicted)
        samples = sol.input_at(_sample_times(iv.deltas))
        cert: dict[str, Any] = {
            "cost": sol.cost, "intervals": iv.deltas, "error_bound": iv.error_bound,
            "rhs": iv.rhs, "taus": iv.taus, "K_u": K_u, "capped": iv.capped,
            "L_J": float(np.ravel(L_J_at(np.array(total), np.array(iv.error_bound)))[0]),
            **info, "stage_integral": integral, "a_priori": a_priori,
            "decrease_check": check, "theorem": _theorem_4_1(check),
            "status": sol.status, "iterations": sol.iterations}
        if self.outside_constants_region(t, x, "L_phi, L_G, L_F and L_Vf"):
            cert["outside_constants_region"] = True
        if "floor" in a_priori:
            cert["floor"] = a_priori.pop("floor")     # apply_floor's {requested, applied}
        durations = list(iv.deltas)
        if self.tau_d > 0:
            cert["predicted_state"] = self.coords.plant_state(x)
            durations[-1] += self.tau_d       # held until the next packet starts
        return ControlPacket(t=t, start=start if self.tau_d > 0 else None,
                             schedule=SampleAndHold(self.coords.plant_input(samples),
                                                    np.array(durations)),
                             next_report=ReportAt(start + total), fallback=self.fallback(),
                             certificate=cert)

    def disturbance_bound(self, norm: str) -> float | None:
        """w_max of Remark 4.5 and of the margin of the check before sending, a 2-norm bound
        (as an inf-norm bound: w_max / sqrt(n), since ||w||_2 <= sqrt(n) ||w||_inf)."""
        if norm == "2":
            return self.w_max
        return self.w_max / math.sqrt(self.model.n) if norm == "inf" else None

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta, "N": self.N,
                "sigma": self.sigma, "K_u": self.K_u, **self.dual.settings(),
                "tau_d": self.tau_d, "w_max": self.w_max,
                "adaptive_K_u": self.adaptive_K_u, "grid": self.grid,
                "min_interval": self.min_interval, "bisections": self.bisections,
                "stretch": self.stretch, "margin": self.margin,
                "L_J": self.L_J_method,
                "L_J_factor": self.factor.initial, "error_bound": self.error_bound,
                "solver": self.ocp.solver_name, "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        """L_phi, L_G, L_F, L_Vf and L_J as used by (4.26), and how they were obtained (a
        local L_J is per decision: see the certificates)."""
        L_J: Any = {"local": "per decision (certificate L_J)",
                    "estimate": self._global_L_J}.get(self.L_J_method, self.lipschitz.get("L_J"))
        return {**self.lipschitz, "L_J": L_J,
                "how": {**self.constants_record, "L_J_method": L_J_LABELS[self.L_J_method]}}
