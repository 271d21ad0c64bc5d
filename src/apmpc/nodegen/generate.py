"""Generate the C plant node of a scenario: configuration, model and sources.

What the node needs from the scenario is gathered in a :class:`NodeSpec` (:func:`node_spec`):
the dimensions n and m, the plans and rules the strategy can emit, the retry policy of
:func:`apmpc.loop.engine.retry_timeout` (back-off 2, at most 8 times, as ``apmpc plant``), the
actuator's box U (the saturation of the local law run as fallback), the strategy's local gain
K (its fallback u = u_s + K (x - x_s)), the largest packet the node must hold, with output
feedback the sensor and the estimator (:class:`EstimatorSpec`: the steady-state or
time-varying Kalman filter, a Luenberger observer, the extended Kalman filter, or none), and
what the POSIX twin of ``apmpc plant`` writes at the start of its log and compares in its
assumption watch.  A scenario whose node cannot be generated yet (named nonlinear local
controllers) is refused with one line naming what is missing (:class:`InputError`).

The node's estimate is the Python node's bit for bit: both compute it in one order of IEEE
operations (the section "the node's arithmetic" of :mod:`apmpc.numerics.estimation`, and
``apmpc_node.c`` compiled with ``-ffp-contract=off``), from what the configuration states as
literals that read back exactly (the gains, A_h, W_h).  The EKF's node (:func:`ekf_functions`,
CasADi-generated ``apmpc_ekf.c``) propagates x^ between samples with
:data:`~apmpc.numerics.node_arithmetic.EKF_STEPS` classical Runge-Kutta steps per sensor period and
its covariance with the Jacobian A = df/dx at the last estimate, F = e^{A h} and W_h of Van
Loan's block exponential: the CasADi Functions of
:class:`~apmpc.numerics.estimation.ExtendedKalmanFilter`, which Python evaluates with CasADi's
virtual machine and the node runs as their generated C (the same operations).
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .._json import json_default, sanitize
from ..errors import InputError
from ..loop.engine import retry_timeout
from ..loop.metrics import SoftRows
from ..loop.protocol import LocalFeedback
from ..loop.wire import VERSION as WIRE_VERSION
from ..loop.wire import encode
from ..models import LinearModel
from ..net.secure import MAX_DATAGRAM, VERSION, VERSION_PLANT
from ..numerics.estimation import ConstantGain, ExtendedKalmanFilter, KalmanFilter
from ..numerics.node_arithmetic import EKF_STEPS
from ..scenario.loading import Scenario

SOURCES = ("apmpc_node.h", "apmpc_node.c", "sha256.h", "sha256.c", "node_posix.c",
           "node_board.c", "apmpc_adapter.h", "Makefile")
"""The fixed sources copied into the output directory (package data under ``c/``)."""

PLANS = {"sample-and-hold": 1, "grid": 2, "local-feedback": 4, "hold-last": 8}
RULES = {"report-at": 1, "no-report": 2, "relative-error": 4, "prediction-error": 8}
_BASE_PLANS = ("sample-and-hold", "local-feedback", "hold-last")
_BASE_RULES = ("report-at", "no-report")
# what each strategy emits beyond SampleAndHold, LocalFeedback, HoldLast, ReportAt and
# NoReport (its decisions, its failure packet and the capped rules of a setpoint change)
_EXTRA: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "periodic": (("grid",), ()),
    "multiple-discretizations": ((), ()),
    "adaptive-samples": ((), ()),
    "contractive-set": ((), ()),
    "self-triggered-feedback": ((), ()),
    "event-triggered-feedback": ((), ("relative-error",)),
    "intermittent-event": (("grid",), ("prediction-error",)),
    "variable-horizon": (("grid",), ("prediction-error",)),
}
MIN_PAYLOAD = 1024
"""The smallest packet buffer (bytes of a packet's wire encoding) a node is generated with."""
BACKOFF, MAX_BACKOFF = 2.0, 8.0
MAX_SESSIONS = 8
"""Controller sessions whose replay state the node remembers (the Python plant: 64)."""
QUEUE = 4
"""Reports the node holds until they are polled."""


@dataclass(frozen=True)
class NodeSpec:
    """Everything the generated configuration states (see the module docstring).

    Attributes
    ----------
    n, m : int
        States and inputs.
    plans, rules : tuple of str
        The input plans and next-report rules the node accepts (keys of :data:`PLANS`,
        :data:`RULES`).
    timeout : float
        Retry timeout of an unanswered report (scenario seconds; inf: never).
    u_min, u_max : ndarray or None
        The actuator's box U (None: no input bound).
    K, x_ref, u_ref : ndarray or None
        The strategy's local law u = u_ref + K (x - x_ref) (None: it has none).
    max_payload : int
        The largest packet the node holds (bytes of its wire encoding).
    standing_faults : int
        Fault bits named in every report ("disturbance": bit 4).
    start : dict
        The scenario's part of the ``start`` event of the node's log.
    estimator : EstimatorSpec or None
        Output feedback: the sensor and the estimator (None: the state is measured).
    """

    n: int
    m: int
    plans: tuple[str, ...]
    rules: tuple[str, ...]
    timeout: float
    u_min: np.ndarray | None
    u_max: np.ndarray | None
    K: np.ndarray | None
    x_ref: np.ndarray | None
    u_ref: np.ndarray | None
    max_payload: int
    standing_faults: int
    start: dict[str, Any] = field(repr=False)
    estimator: EstimatorSpec | None = None


@dataclass(frozen=True)
class EstimatorSpec:
    """The node's estimator (output feedback: :mod:`apmpc.loop.sensing`).

    Attributes
    ----------
    kind : {"none", "constant", "kalman", "ekf"}
        The measurement y = x + v is the state; a constant gain L (the steady-state Kalman
        filter, a Luenberger observer); the time-varying Kalman filter (an EKF on an LTI model
        is one); the extended Kalman filter of a nonlinear model.
    period : float
        The sensor's period h (samples at t_j = j h).
    C, D : ndarray
        y = C x + D u + v (D None: no feedthrough).
    gain : ndarray or None
        L (n x p): the constant gain (the time-varying filter: its steady-state gain; None:
        an EKF, whose gain is computed at every sample).
    x_hat0 : ndarray or None
        The prior x^-_0.
    A, B : ndarray or None
        The estimator's model, propagated exactly between samples (None: the EKF's nonlinear
        model).
    A_h, W_h : ndarray or None
        The time-varying filter's e^{A h} and process noise of one period (the EKF: None,
        W_h(A) is computed at every sample from W).
    V_P0 : tuple of ndarray or None
        The time-varying filter's (and the EKF's) V and P0.
    noise : MeasurementNoise or None
        The sensor's noise (simulated by node_posix.c).
    W : ndarray or None
        The EKF's process-noise intensity W ([plant] process_noise).
    """

    kind: str
    period: float
    C: np.ndarray
    D: np.ndarray | None
    gain: np.ndarray | None
    x_hat0: np.ndarray | None
    A: np.ndarray | None
    B: np.ndarray | None
    A_h: np.ndarray | None
    W_h: np.ndarray | None
    V_P0: tuple[np.ndarray, np.ndarray] | None
    noise: Any = None
    W: np.ndarray | None = None


def _refuse(what: str, key: str) -> InputError:
    return InputError(f"the C plant node cannot be generated yet: {what}", key=key)


def node_spec(sc: Scenario, *, max_payload: int | None = None) -> NodeSpec:
    """The node of scenario ``sc``; raises :class:`InputError` (one line naming what is
    missing) for a scenario whose node cannot be generated yet.

    Parameters
    ----------
    sc : Scenario
        The loaded scenario.
    max_payload : int, optional
        The packet buffer in bytes (default: 4 times the scenario's first packet, at least
        :data:`MIN_PAYLOAD`; the first decision is computed for it).
    """
    strategy = sc.strategy
    estimator = _estimator(sc)
    if strategy.local_laws():
        raise _refuse("named nonlinear local controllers at the plant ("
                      + ", ".join(sorted(strategy.local_laws())) + ")", "controller.strategy")
    if strategy.name not in _EXTRA:
        raise _refuse(f"the strategy {strategy.name!r} has no list of the plans and rules it "
                      "emits", "controller.strategy")
    extra_plans, extra_rules = _EXTRA[strategy.name]
    model = sc.model
    box = strategy.plant_constraints.input_box()
    fb = strategy.fallback()
    K = x_ref = u_ref = None
    if isinstance(fb, LocalFeedback) and fb.K is not None:
        K, x_ref, u_ref = fb.K, fb.x_ref, fb.u_ref
    if max_payload is None:
        first = strategy.decide(0.0, np.asarray(sc.x0, float))
        strategy.restart()
        max_payload = max(MIN_PAYLOAD, -(-4 * len(encode(first)) // 64) * 64)
    limit = MAX_DATAGRAM - 36 - 32
    if not 64 <= max_payload <= limit:
        raise InputError(f"expected a packet buffer of 64 to {limit} bytes, got {max_payload}",
                         key="--max-payload")
    timeout = (sc.timeout if sc.timeout is not None
               else retry_timeout(sc.uplink, sc.downlink, strategy))
    standing = 0 if sc.disturbance is None or strategy.covers_disturbance(sc.disturbance) \
        else 16
    targets, cons = strategy.target_schedule(), strategy.plant_constraints
    terminal = strategy.terminal if targets is None else None
    start = {"scenario": sc.name, "source": sc.source, "strategy": strategy.name,
             "n": model.n, "m": model.m, "x0": sc.x0, "duration": sc.duration,
             "state_names": list(model.state_names), "input_names": list(model.input_names),
             "state_units": model.state_units, "input_units": model.input_units,
             "output_step": sc.output_step, "convergence_radius": sc.convergence_radius,
             "Q": np.asarray(strategy.Q, float), "R": np.asarray(strategy.R, float),
             "bounds": cons.bounds(), "targets": targets,
             "soft": None if (soft := SoftRows.of(cons)) is None else soft.as_dict(),
             "terminal": ({"P": terminal.P, "level": terminal.level}
                          if terminal is not None else None),
             "timeout": timeout, "drive": "model", "node": "c"}
    if estimator is not None:           # as ObservedDrive.settings() states them
        sensor = sc.sensor if sc.estimator is None else sc.estimator.sensor
        assert sensor is not None
        start["measurement"] = sensor.describe()
        start["estimator"] = ({"kind": "none"} if sc.estimator is None
                              else sc.estimator.describe())
    return NodeSpec(model.n, model.m, _BASE_PLANS + extra_plans, _BASE_RULES + extra_rules,
                    float(timeout), None if box is None else np.asarray(box[0], float),
                    None if box is None else np.asarray(box[1], float),
                    K, x_ref, u_ref, int(max_payload), standing, start, estimator)


def _estimator(sc: Scenario) -> EstimatorSpec | None:
    """The estimator of an output-feedback scenario (None: the state is measured)."""
    est = sc.estimator
    sensor = sc.sensor if est is None else est.sensor
    if sensor is None:
        return None
    if est is None:                  # y = x + v reported as the state, sampled local laws
        return EstimatorSpec("none", float(sensor.period), np.eye(sc.model.n), None, None,
                             None, None, None, None, None, None, sensor.noise)
    n = est.model.n
    prior = np.zeros(n) if sc.x_hat0 is None else np.asarray(sc.x_hat0, float)
    C = np.asarray(sensor.C, float)
    D = None if sensor.D is None else np.asarray(sensor.D, float)
    if isinstance(est, ExtendedKalmanFilter):
        h = float(sensor.period)
        if not isinstance(est.model, LinearModel):
            return EstimatorSpec("ekf", h, C, D, None, prior, None, None, None, None,
                                 (est.V, est.P0), sensor.noise, est.W)
        # on an LTI model the EKF's F_j = e^{A h} is constant: the time-varying filter
        assert est.A_h is not None and est.W_h is not None
        return EstimatorSpec("kalman", h, C, D, None, prior, np.asarray(est.model.A, float),
                             np.asarray(est.model.B, float), est.A_h, est.W_h,
                             (est.V, est.P0), sensor.noise)
    assert isinstance(est, ConstantGain) and isinstance(est.model, LinearModel)  # LTI only
    A, B = np.asarray(est.model.A, float), np.asarray(est.model.B, float)
    if isinstance(est, KalmanFilter) and est.time_varying:
        return EstimatorSpec("kalman", float(sensor.period), C, D,
                             np.asarray(est.steady_gain, float), prior, A, B,
                             np.asarray(est.A_h, float), np.asarray(est.W_h, float),
                             (np.asarray(est.V, float), np.asarray(est.P0, float)),
                             sensor.noise)
    return EstimatorSpec("constant", float(sensor.period), C, D, np.asarray(est.gain, float),
                         prior, A, B, None, None, None, sensor.noise)


def _c(v: float) -> str:
    """A double as a C literal that reads back bit for bit."""
    v = float(v)
    if math.isnan(v):
        return "NAN"
    if math.isinf(v):
        return "INFINITY" if v > 0 else "(-INFINITY)"
    return repr(v)


def _array(a: Any) -> str:
    return "{" + ", ".join(_c(v) for v in np.asarray(a, float).ravel()) + "}"


def config_header(spec: NodeSpec, *, plant_id: int = 0, key_slot: int = 0) -> str:
    """The text of ``apmpc_config.h``."""
    mask = lambda names, table: " | ".join(  # noqa: E731
        f"APMPC_{table}_{name.upper().replace('-', '_')}" for name in names)
    lines = [
        "/* Generated by `apmpc codegen-node`: the configuration of this scenario's node. */",
        "#ifndef APMPC_CONFIG_H", "#define APMPC_CONFIG_H", "", "#include <math.h>", "",
        f"/* scenario {spec.start['scenario']!s}, strategy {spec.start['strategy']} */",
        f"#define APMPC_N {spec.n}", f"#define APMPC_M {spec.m}",
        "/* the plans and rules this strategy emits (others are invalid for this node) */",
        f"#define APMPC_PLANS ({mask(spec.plans, 'PLAN')})",
        f"#define APMPC_RULES ({mask(spec.rules, 'RULE')})",
        "/* protocol: wire version (apmpc.loop.wire), envelopes (apmpc.net.secure) */",
        f"#define APMPC_WIRE_VERSION {WIRE_VERSION}",
        f"#define APMPC_ENVELOPE_VERSION {VERSION}",
        f"#define APMPC_ENVELOPE_VERSION_PLANT {VERSION_PLANT}",
        f"#define APMPC_MAX_DATAGRAM {MAX_DATAGRAM}",
        "#define APMPC_WINDOW 30.0", "#define APMPC_MAX_SKEW 2.0",
        f"#define APMPC_MAX_SESSIONS {MAX_SESSIONS}",
        "/* the largest packet held (bytes of its wire encoding; three are held) */",
        f"#define APMPC_MAX_PAYLOAD {spec.max_payload}",
        f"#define APMPC_QUEUE {QUEUE}",
        "/* retries of an unanswered report (apmpc.loop.engine.retry_timeout) */",
        f"#define APMPC_TIMEOUT {_c(spec.timeout)}",
        f"#define APMPC_BACKOFF {_c(BACKOFF)}", f"#define APMPC_MAX_BACKOFF {_c(MAX_BACKOFF)}",
        *_estimator_lines(spec.estimator),
        f"#define APMPC_STANDING_FAULTS {spec.standing_faults}u",
        "/* the actuator's box U: the saturation of a sampled local law */",
        f"#define APMPC_HAS_INPUT_BOX {0 if spec.u_min is None else 1}",
    ]
    if spec.u_min is not None:
        lines += [f"#define APMPC_U_MIN {_array(spec.u_min)}",
                  f"#define APMPC_U_MAX {_array(spec.u_max)}"]
    lines += ["/* the strategy's local (fallback) law u = u_ref + K (x - x_ref), for the "
              "application", " * (the node applies the one each packet carries) */",
              f"#define APMPC_HAS_LOCAL_GAIN {0 if spec.K is None else 1}"]
    if spec.K is not None:
        lines.append(f"#define APMPC_LOCAL_GAIN {_array(spec.K)}")
        for name, v, size in (("X_REF", spec.x_ref, spec.n), ("U_REF", spec.u_ref, spec.m)):
            lines.append(f"#define APMPC_LOCAL_{name} "
                         f"{_array(np.zeros(size) if v is None else v)}")
    lines += ["/* identity: the default plant id (0: none, the shared key) and the key slot of "
              "a board */", f"#define APMPC_PLANT_ID {int(plant_id)}u",
              f"#define APMPC_KEY_SLOT {int(key_slot)}", "", "#endif", ""]
    return "\n".join(lines)


def _estimator_lines(est: EstimatorSpec | None) -> list[str]:
    """The output-feedback part of ``apmpc_config.h``."""
    lines = ["/* output feedback: the sensor's period h (NAN: the state is measured) and the "
             "estimator", " * (APMPC_EST_*: none, a constant gain, the time-varying Kalman "
             "filter, the EKF) */"]
    if est is None:
        return [*lines, "#define APMPC_OUTPUT_FEEDBACK 0", "#define APMPC_SAMPLE_PERIOD NAN",
                "#define APMPC_ESTIMATOR 0"]
    lines += ["#define APMPC_OUTPUT_FEEDBACK 1", f"#define APMPC_SAMPLE_PERIOD {_c(est.period)}",
              f"#define APMPC_ESTIMATOR {_EST_KINDS[est.kind]}"]
    if est.kind == "none":
        return lines
    assert est.x_hat0 is not None
    lines += [f"#define APMPC_P {est.C.shape[0]}",
              "/* y = C x + D u + v; the prior x^-_0 */",
              f"#define APMPC_EST_C {_array(est.C)}",
              f"#define APMPC_EST_HAS_D {0 if est.D is None else 1}"]
    if est.D is not None:
        lines.append(f"#define APMPC_EST_D {_array(est.D)}")
    lines.append(f"#define APMPC_EST_X0 {_array(est.x_hat0)}")
    if est.kind == "ekf":
        assert est.V_P0 is not None and est.W is not None
        return [*lines,
                "/* the EKF: the model x' = f(x, u) and A = df/dx of apmpc_ekf.c, RK4 steps "
                "per period, W, V, P0 */",
                f"#define APMPC_EKF_STEPS {EKF_STEPS}",
                f"#define APMPC_EST_W {_array(est.W)}",
                f"#define APMPC_EST_V {_array(est.V_P0[0])}",
                f"#define APMPC_EST_P0 {_array(est.V_P0[1])}"]
    assert est.A is not None and est.B is not None
    lines += ["/* the estimator's model x' = A x + B u */",
              f"#define APMPC_EST_A {_array(est.A)}", f"#define APMPC_EST_B {_array(est.B)}"]
    if est.gain is not None:
        lines += ["/* the gain L (n x p; the time-varying filter: its steady-state gain) */",
                  f"#define APMPC_EST_GAIN {_array(est.gain)}"]
    if est.kind == "kalman":
        assert est.V_P0 is not None
        lines += ["/* the covariance recursion: A_h = e^{A h}, W_h, V, P0 */",
                  f"#define APMPC_EST_A_H {_array(est.A_h)}",
                  f"#define APMPC_EST_W_H {_array(est.W_h)}",
                  f"#define APMPC_EST_V {_array(est.V_P0[0])}",
                  f"#define APMPC_EST_P0 {_array(est.V_P0[1])}"]
    return lines


_EST_KINDS = {"none": 0, "constant": 1, "kalman": 2, "ekf": 3}


def model_function(sc: Scenario) -> ca.Function:
    """The plant's right-hand side x' = f(x, u) as a CasADi Function ``apmpc_model_f``."""
    model = sc.model
    x, u = ca.SX.sym("x", model.n), ca.SX.sym("u", model.m)
    if isinstance(model, LinearModel):
        xdot = ca.mtimes(ca.DM(model.A), x) + ca.mtimes(ca.DM(model.B), u)
    else:
        xdot = model.casadi_function(x, u)
    return ca.Function("apmpc_model_f", [x, u], [xdot], ["x", "u"], ["xdot"])


def ekf_functions(sc: Scenario) -> tuple[ca.Function, ca.Function]:
    """The EKF's CasADi Functions, those the Python node evaluates
    (:class:`~apmpc.numerics.estimation.ExtendedKalmanFilter`): ``apmpc_ekf_step``
    (x, u, s, dt) -> x+, one classical Runge-Kutta step of x' = f(x, u + s t) (the input's
    ramp slope s; 0 for a hold), and ``apmpc_ekf_jac`` (x, u) -> A = df/dx (dense)."""
    est = sc.estimator
    assert isinstance(est, ExtendedKalmanFilter)
    assert est.step_function is not None and est.jacobian_function is not None
    return est.step_function, est.jacobian_function


def sim_header(sc: Scenario, spec: NodeSpec, f: ca.Function) -> str:
    """The text of ``apmpc_sim.h``: what node_posix.c simulates and logs."""
    start = json.dumps(sanitize(spec.start), default=json_default, allow_nan=False)
    disturbed = sc.disturbance is not None and not sc.disturbance.is_zero
    strategy = sc.strategy
    targets = strategy.target_schedule() or [{"t": 0.0, "x_s": np.zeros(sc.model.n)}]
    H, h = strategy.plant_constraints.hard_state_polytope()
    lines = [
        "/* Generated by `apmpc codegen-node`: the simulated plant of node_posix.c. */",
        "#ifndef APMPC_SIM_H", "#define APMPC_SIM_H", "",
        f"#define APMPC_X0 {_array(sc.x0)}",
        f"#define APMPC_DURATION {_c(sc.duration)}",
        f"#define APMPC_OUTPUT_STEP {_c(sc.output_step)}",
        "/* 1: the scenario's [disturbance] acts on the plant; node_posix.c does not simulate it "
        "and runs only on an adapter */",
        f"#define APMPC_SIM_DISTURBED {int(disturbed)}",
        f"#define APMPC_SZ_ARG {f.sz_arg()}", f"#define APMPC_SZ_RES {f.sz_res()}",
        f"#define APMPC_SZ_IW {f.sz_iw()}", f"#define APMPC_SZ_W {f.sz_w()}",
        "/* the assumption watch (apmpc.loop.watch): tau_d, the channels' loss, the setpoints "
        "(start times, x_s),", " * the convergence radius and the hard state rows H x <= h */",
        f"#define APMPC_TAU_D {_c(strategy.tau_d)}",
        f"#define APMPC_LOSS_UP {_c(sc.uplink.stationary_loss or 0.0)}",
        f"#define APMPC_LOSS_DOWN {_c(sc.downlink.stationary_loss or 0.0)}",
        f"#define APMPC_TARGETS {len(targets)}",
        f"#define APMPC_TARGET_T {_array([float(seg['t']) for seg in targets])}",
        f"#define APMPC_TARGET_X {_array(np.array([seg['x_s'] for seg in targets], float))}",
        f"#define APMPC_RADIUS {_c(sc.convergence_radius)}",
        f"#define APMPC_STATE_ROWS {h.size}"]
    if h.size:
        lines += [f"#define APMPC_STATE_H {_array(H)}", f"#define APMPC_STATE_HB {_array(h)}"]
    lines += _sensor_lines(spec.estimator)
    return "\n".join([
        *lines, "/* the scenario's fields of the log's start event */",
        "#define APMPC_START_FIELDS " + json.dumps(start[1:-1]), "", "#endif", ""])


def _sensor_lines(est: EstimatorSpec | None) -> list[str]:
    """The simulated sensor of node_posix.c: y = C x + D u + v, v of the scenario's kind and
    level (its own random sequence, not numpy's)."""
    if est is None:
        return []
    noise = est.noise
    kinds = {"none": 0, "uniform": 1, "gaussian": 2}
    return ["/* the simulated sensor: v uniform on [-level, level] or Gaussian with std level "
            "(0: none) */",
            f"#define APMPC_NOISE_KIND {kinds[noise.kind]}",
            f"#define APMPC_NOISE_LEVEL {_array(noise.level)}",
            f"#define APMPC_NOISE_SEED {int(noise.seed)}u"]


def generate_node(sc: Scenario, out: str | Path, *, max_payload: int | None = None,
                  spec: NodeSpec | None = None) -> NodeSpec:
    """Write the C node of ``sc`` into the directory ``out`` (created; files overwritten).

    Returns
    -------
    NodeSpec
        What the configuration states.

    Raises
    ------
    InputError
        The node of this scenario cannot be generated yet (see :func:`node_spec`).
    """
    spec = spec or node_spec(sc, max_payload=max_payload)
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True)
    src = resources.files(__package__) / "c"
    for name in SOURCES:
        with resources.as_file(src / name) as p:
            shutil.copyfile(p, d / name)
    (d / "apmpc_config.h").write_text(config_header(spec), encoding="utf-8")
    f = model_function(sc)
    (d / "apmpc_sim.h").write_text(sim_header(sc, spec, f), encoding="utf-8")
    options: dict[str, Any] = {"with_header": True, "casadi_real": "double",
                               "casadi_int": "long long int"}
    gen = ca.CodeGenerator("apmpc_model.c", options)
    gen.add(f)
    gen.generate(str(d) + "/")
    for name in ("apmpc_ekf.c", "apmpc_ekf.h", "apmpc_ekf_work.h"):
        (d / name).unlink(missing_ok=True)   # the Makefile links apmpc_ekf.c when it is there
    if spec.estimator is not None and spec.estimator.kind == "ekf":
        gen = ca.CodeGenerator("apmpc_ekf.c", {**options, "prefix": "apmpc_ekf_"})
        step, jac = ekf_functions(sc)
        for fn in (step, jac):
            gen.add(fn)
        gen.generate(str(d) + "/")
        work = [max(fn.sz_arg() for fn in (step, jac)), max(fn.sz_res() for fn in (step, jac)),
                max(fn.sz_iw() for fn in (step, jac)), max(fn.sz_w() for fn in (step, jac))]
        (d / "apmpc_ekf_work.h").write_text(
            "/* Generated by `apmpc codegen-node`: the work arrays of apmpc_ekf.c. */\n"
            "#ifndef APMPC_EKF_WORK_H\n#define APMPC_EKF_WORK_H\n"
            + "".join(f"#define APMPC_EKF_SZ_{name} {max(v, 1)}\n"
                      for name, v in zip(("ARG", "RES", "IW", "W"), work, strict=True))
            + "#endif\n", encoding="utf-8")
    return spec
