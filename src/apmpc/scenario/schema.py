"""The keys of a scenario file, one table: for each section, each key's type, default, unit,
meaning and thesis symbol.

Validation reads its key lists from here (:mod:`apmpc.scenario.plant`: ``PLANT_KEYS =
keys("plant")``, ...), and ``tools/scenario_reference.py`` writes docs/reference/scenario.md
from the same table, so a key cannot be accepted without being documented.  The
``[controller]`` keys are the strategies' own: each registry entry
(:class:`~apmpc.scenario.registry.StrategyInfo`) carries its keys as :class:`Key` values, which
validation, the strategy switch of the overrides and the reference read.  The
``[measurement]`` and ``[estimator]`` keys are validated by
:mod:`apmpc.scenario.output_feedback`, and the tests check that its lists equal this table's.
"""

from __future__ import annotations

from .._registry import Key

#: The sections of a scenario file, in the order of the messages that list them.
SECTION_NAMES = ("plant", "constraints", "cost", "terminal", "controller", "disturbance",
                 "channel", "simulation", "reference", "measurement", "estimator")
#: The keys of a scenario file's top level: its name, its description and its sections.
TOP_LEVEL = ("name", "description", *SECTION_NAMES)

#: Every section of a scenario file and its keys, in the order of the reference (the top
#: level's keys under ``""``; ``"reference.steps"`` and ``"measurement.noise"`` are the keys
#: of one entry of those tables; ``"channel.uplink"`` takes the link keys of ``[channel]``).
SECTIONS: dict[str, dict[str, Key]] = {
    "": {
        "name": Key("string", "the file's stem", "the scenario's name in results and figures"),
        "description": Key("string", "none", "free text, recorded in the result"),
    },
    "plant": {
        "kind": Key('"linear" | "nonlinear"', 'inferred: "linear" with A and B, "nonlinear" '
                    "with dynamics", "the kind of plant (recorded in the result's settings)"),
        "model": Key('"cart-pendulum" | "spring-mass-damper" | "unicycle" | ...', "none",
                     "a plant of the thesis, built by the library (apmpc list)"),
        "parameters": Key("table of numbers", "the model's", "the parameters of `model` "
                          "(e.g. { m = 1.0, M = 5.0, l = 2.0 })"),
        "A": Key("n x n matrix", "required (linear)", "state matrix of x' = A x + B u",
                 "", "A (2.1), (3.1)"),
        "B": Key("n x m matrix, not zero", "required (linear)", "input matrix of "
                 "x' = A x + B u", "", "B (2.1), (3.1)"),
        "dynamics": Key('string "file.py:f" or "package.module:f"', "required (nonlinear)",
                        "f(x, u) -> x' (CasADi or numpy operations), resolved relative to the "
                        "scenario file; runs code", "", "phi (4.1)"),
        "state_dim": Key("integer >= 1", "required (nonlinear)", "n, the number of states",
                         "", "n"),
        "input_dim": Key("integer >= 1", "required (nonlinear)", "m, the number of inputs",
                         "", "m"),
        "input_affine": Key("boolean", "false", "f(x, u) = f0(x) + g(x) u, checked "
                            "symbolically (Chapter 4's input-affine plants)", "",
                            "g(x) (4.1)"),
        "state_names": Key("list of n strings", '"x1" .. "xn"', "labels of the states in "
                           "figures and frames"),
        "input_names": Key("list of m strings", '"u1" .. "um"', "labels of the inputs"),
        "state_units": Key("list of n strings", "none", 'units of the states ("" for none)'),
        "input_units": Key("list of m strings", "none", "units of the inputs"),
        "C": Key("p x n matrix", "the identity", "outputs y = C x (setpoints; what the sensor "
                 "measures with [measurement])"),
        "D": Key("p x m matrix", "zero", "feedthrough of the measured output y = C x + D u"),
        "process_noise": Key("number, n numbers or n x n matrix", "1e-2 I", "the Kalman "
                             "filter's design intensity W"),
        "x_op": Key("n numbers", "none", "a nonlinear plant's operating point, without a "
                    "[reference]", "of x", "x_s"),
        "u_op": Key("m numbers", "computed from x_op", "the input that holds x_op", "of u",
                    "u_s"),
    },
    "reference": {
        "y": Key("p numbers", "none", "a constant output setpoint y = C x_s", "of y"),
        "x": Key("n numbers", "none", "a state setpoint, in place of y", "of x", "x_s"),
        "u": Key("m numbers", "computed", "the setpoint's input", "of u", "u_s"),
        "steps": Key("list of tables {t, y | x, u}", "none", "changes of the setpoint during "
                     "the run"),
    },
    "reference.steps": {
        "t": Key("number", "required", "when the step happens", "s"),
        "y": Key("p numbers", "one of y, x", "the new output setpoint", "of y"),
        "x": Key("n numbers", "one of y, x", "the new state setpoint", "of x", "x_s"),
        "u": Key("m numbers", "computed", "the new setpoint's input", "of u", "u_s"),
    },
    "constraints": {
        "u_min": Key("number or m numbers", "none (unbounded)", "lower input bounds, U", "of u",
                     "U"),
        "u_max": Key("number or m numbers", "none (unbounded)", "upper input bounds, U", "of u",
                     "U"),
        "x_min": Key("number or n numbers", "none (unbounded)", "lower state bounds, X", "of x",
                     "X"),
        "x_max": Key("number or n numbers", "none (unbounded)", "upper state bounds, X", "of x",
                     "X"),
        "du_max": Key("number or m numbers", "none", "bound on the input's slope ||du/dt|| "
                      "(one number) or each |du_i/dt| (a list, K_u = ||du_max||_2)",
                      "of u per s", "K_u (4.22)"),
        "X": Key("table {H = [[..]], h = [..]}", "none", "an H-polytope H x <= h added to "
                 "the state bounds", "", "X"),
        "U": Key("table {H = [[..]], h = [..]}", "none", "an H-polytope H u <= h added to "
                 "the input bounds", "", "U"),
        "soft": Key('true or a list of "x_min", "x_max", "X"', "none (all hard)", "state rows "
                    "kept softly, by an exact penalty with a slack per predicted state"),
        "soft_weight": Key("number > 0", "1e4", "the price per unit of violation of a soft "
                           "row (w s + (w / 2) s^2)"),
    },
    "cost": {
        "Q": Key("n x n PSD matrix, n numbers (diagonal) or a number (times I)", "required",
                 "state weight of the stage cost F(x, u) = x'Qx + u'Ru", "", "Q (3.2), (4.3)"),
        "R": Key("m x m PD matrix, m numbers or a number", "required", "input weight of the "
                 "stage cost", "", "R (3.2), (4.3)"),
    },
    "terminal": {
        "P": Key("n x n PD matrix", "computed", "the terminal weight V_f(x) = x'Px (checked "
                 "against Assumption 3.1 / 4.2)", "", "P_f (3.10), P (4.3), (4.9)"),
        "K": Key("m x n matrix", "computed", "the local gain of the terminal region (a P "
                 "without K on a nonlinear plant: a nonlinear local law given elsewhere)", "",
                 "K (2.2), (3.10)"),
        "level": Key("number > 0", "the largest admissible", "the size of Phi = "
                     "{x : x'Px <= level}", "", "Phi (2.10), (3.9), (4.10)"),
        "level_f": Key("number > 0, below level", "Phi_f half the size of Phi",
                       "the size of Phi_f (Chapters 4-5)", "", "Phi_f (4.8)"),
        "epsilon": Key("number > 0", "computed", "the size of Phi in the form of the "
                       "strategy's chapter (converted to level)", "", "epsilon (2.10), (4.10)"),
        "epsilon_f": Key("number > 0, below epsilon", "epsilon / 2 (Chapter 4)", "the size of "
                         "Phi_f in the chapter's form", "", "epsilon_f (4.8)"),
        "verify": Key("boolean", "true", "Chapter 3 only: false accepts a P that fails "
                      "Assumption 3.1 (recorded, not refused)", "", "Assumption 3.1"),
    },
    "controller": {
        "strategy": Key("string: a name or alias of `apmpc list`", "required", "the scheme; "
                        "its keys are listed below"),
    },
    "disturbance": {
        "kind": Key('"uniform" | "constant" | "sinusoid" | "none"', '"uniform"',
                    "the disturbance w(t) added to x'"),
        "bound": Key('number >= 0 or "auto"', "required", "||w|| <= bound; \"auto\": the "
                     "largest the theory allows (Chapter 5)", "of x per s", "w_max"),
        "norm": Key('"2" | "inf" | "P"', '"2"', "the norm of the bound"),
        "seed": Key("integer in [0, 2^63)", "0", "the uniform draw's seed"),
        "step": Key("number > 0", "0.01", "the disturbance is redrawn (held) every step", "s"),
        "direction": Key("n numbers", "the worst case for the local gain K", "the direction "
                         "of a constant or sinusoid disturbance"),
        "frequency": Key("number > 0", "0.5", "a sinusoid's frequency", "Hz"),
        "phase": Key("number", "0", "a sinusoid's phase", "rad"),
    },
    "channel": {
        "delay": Key("number or [d_min, d_max]", "0", "transit delay, drawn uniformly per "
                     "message", "s", "tau"),
        "loss": Key("number in [0, 1)", "0", "Bernoulli loss probability per message", "1"),
        "seed": Key("integer in [0, 2^63)", "0", "the uplink's stream (the downlink's: "
                    "seed + 1)"),
        "loss_model": Key('"bernoulli" | "gilbert-elliott" | "trace" | a plug-in\'s',
                          '"trace" with trace, else "bernoulli"', "the loss model (apmpc list)"),
        "delay_model": Key('"constant" | "uniform" | "trace" | a plug-in\'s',
                           '"trace" with trace, "uniform" for [d_min, d_max], else "constant"',
                           "the delay model (apmpc list)"),
        "p_gb": Key("number in [0, 1]", "required (gilbert-elliott)", "good -> bad "
                    "transition probability per message", "1"),
        "p_bg": Key("number in [0, 1]", "required (gilbert-elliott)", "bad -> good "
                    "transition probability per message", "1"),
        "loss_good": Key("number in [0, 1)", "0", "loss probability in the good state", "1"),
        "loss_bad": Key("number in [0, 1]", "1", "loss probability in the bad state", "1"),
        "trace": Key('string "file.csv"', "none", "replays measured delays and losses "
                     "(columns time, delay, lost), relative to the scenario file"),
        "reorder": Key("boolean", "true", "false: a message never overtakes an earlier one"),
        "compute_delay": Key('number >= 0 or "measured"', "0", "the controller's time between "
                             "a report's arrival and its packet's departure (downlink only)",
                             "s"),
        "compute_scale": Key("number > 0", "1", "scenario seconds per wall second of a "
                             "measured compute delay", "1"),
        "timeout": Key("number > 0", "from the channel's worst round trip", "the plant's "
                       "retry timeout after a report without an answer", "s"),
        "uplink": Key("table of the keys above", "none", "[channel.uplink]: the plant -> "
                      "controller link, key by key"),
        "downlink": Key("table of the keys above", "none", "[channel.downlink]: the "
                        "controller -> plant link, key by key"),
    },
    "simulation": {
        "x0": Key("n numbers", "required", "the initial state", "of x", "x(t_0)"),
        "duration": Key("number > 0", "required", "the simulated time", "s"),
        "convergence_radius": Key("number > 0", "1e-3", "||x - x_s|| <= this counts as "
                                  "converged (convergence_time)", "of x"),
        "output_step": Key("number > 0", "0.01", "the recorded trajectory's step", "s"),
        "reltol": Key("number in [1e-15, 1e-3]", "1e-9", "relative tolerance of the "
                      "nonlinear plant's integrator (CVODES)", "1"),
        "allow_large": Key("boolean", "false", "lifts the size budget of the scenario"),
    },
    "measurement": {
        "period": Key("number > 0", "the strategy's base interval", "the sensor's sample "
                      "period", "s", "h"),
        "noise": Key("table {kind, std | bound, seed}", "none (exact)", "the measurement "
                     "noise v of y = C x + D u + v", "of y", "v"),
    },
    "measurement.noise": {
        "kind": Key('"gaussian" | "uniform"', "required", "the noise's distribution"),
        "std": Key("number or p numbers >= 0", "required (gaussian)", "standard deviation",
                   "of y"),
        "bound": Key("number or p numbers >= 0", "required (uniform)", "|v_i| <= bound",
                     "of y", "v_max"),
        "seed": Key("integer in [0, 2^63)", "0", "the noise's seed"),
    },
    "estimator": {
        "kind": Key('"kalman" | "luenberger" | "ekf" | "none"', '"none"', "the estimator at "
                    "the plant node (none: the node reports its measurement; C = I)"),
        "x0": Key("n numbers", "zero", "the prior at t_0", "of x", "x^_0"),
        "time_varying": Key("boolean", "false", "kalman: the covariance recursion from P0 "
                            "instead of the steady-state gain"),
        "L": Key("n x p matrix", "from poles", "luenberger: the observer gain", "", "L"),
        "poles": Key("n numbers in (0, 1)", "0.3 to 0.4", "luenberger: poles of "
                     "(I - L C) e^{A h}"),
        "P0": Key("n x n PSD matrix", "from initial_error", "kalman, ekf: the prior's "
                  "covariance"),
        "initial_error": Key("number > 0", "the largest over the hard state box",
                             "a bound on ||x(t_0) - x0||_2 (kalman, luenberger)", "of x",
                             "e0_max"),
        "use_chance_bound": Key("boolean", "false", "Gaussian noise: give the strategies the "
                                "chance bound as e_max"),
    },
}
SECTIONS["channel.uplink"] = SECTIONS["channel.downlink"] = {
    k: v for k, v in SECTIONS["channel"].items() if k not in ("timeout", "uplink", "downlink")}

#: The keys of a network file (:mod:`apmpc.scenario.network_file`): its top level (``""``),
#: the medium keys of its ``[channel]`` (besides every ``[channel]`` key of a scenario), and
#: each ``[[loop]]``.
NETWORK: dict[str, dict[str, Key]] = {
    "": {
        "name": Key("string", "the file's stem", "the network's name in results"),
        "description": Key("string", "none", "free text, recorded in the result"),
        "duration": Key("number > 0", "the first loop's scenario duration", "the simulated "
                        "time", "s"),
        "allow_large": Key("boolean", "false", "lifts the size budget of the network (its "
                           "loops, the [[loop]] counts summed)"),
        "channel": Key("table", "required", "the shared medium"),
        "loop": Key("list of tables [[loop]]", "required", "the loops on the medium"),
        "strategies": Key("table of [controller] tables", "none", "[controller] keys for a "
                          "strategy named by `strategy` or `apmpc capacity --strategies`"),
    },
    "channel": {
        "capacity": Key("number > 0", "required", "the medium's capacity", "bytes per s"),
        "mac": Key("string: a MAC of `apmpc list`", '"priority"', "the medium access control"),
        "slot": Key("number > 0", "required (tdma, csma)", "TDMA slot / CSMA contention slot",
                    "s"),
        "window": Key("integer >= 1", "8", "CSMA backoff window", "slots"),
        "tau_d": Key('"mac" | number >= 0', '"mac" for TDMA, else 0', "the strategies' delay "
                     "bound: the MAC's worst-case round trip, or a number", "s",
                     "tau_d (Remark 3.2, 4.4)"),
    },
    "loop": {
        "scenario": Key("string: a scenario file or example:NAME", "required", "the loop's "
                        "scenario, relative to the network file"),
        "count": Key("integer >= 1", "1", "copies of the loop"),
        "strategy": Key("string: a name or alias of `apmpc list`", "the scenario's",
                        "another strategy for these copies"),
        "controller": Key("table", "none", "[controller] keys over the scenario's"),
        "x0": Key("list of count lists of n numbers", "none", "one initial state per copy",
                  "of x", "x(t_0)"),
        "jitter": Key("number in [0, 1]", "0.1", "without x0: x0 * (1 + jitter u), u uniform in "
                      "[-1, 1]^n, seeded", "1"),
        "seed": Key("integer in [0, 2^63)", "the loop's index", "the jitter's seed"),
        "unset": Key("list of dotted keys", "none", "keys (or sections) of the scenario "
                     "removed before the loop's own go over it"),
    },
}


def keys(section: str) -> tuple[str, ...]:
    """The keys of a section, as validation accepts them (``""``: the top level's)."""
    return tuple(SECTIONS[section])


def network_keys(section: str) -> tuple[str, ...]:
    """The keys of a section of a network file (:data:`NETWORK`; ``""``: the top level's)."""
    return tuple(NETWORK[section])
