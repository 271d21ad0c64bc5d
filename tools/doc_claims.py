"""The numbers the README and the user guide state about runs, generated from reproducible runs.

    .venv/bin/python tools/doc_claims.py --write [--quick] [--only NAME ...]
    .venv/bin/python tools/doc_claims.py --check [--quick] [--only NAME ...]
    .venv/bin/python tools/doc_claims.py --list

Every count of transmissions, reports, packets or loops, and every measured figure that
README.md, docs/index.md or docs/guide/*.md states about a run of apmpc, is written after an
invisible marker naming its claim::

    <!-- claim: dc-motor.alg31.metrics.transmissions -->13

and the claim's value is in ``docs/measurements/claims.json``, written by this script from the
sources below.  A **source** is a deterministic function (seeded scenarios, the Python API) that
runs apmpc and returns a flat dict of named values; its claims are ``SOURCE.NAME``.  A source is
``quick`` (seconds: tests/test_doc_claims.py re-runs it), ``slow`` (re-run by this script, and by
the test only with ``APMPC_DOC_CLAIMS_SLOW=1``) or ``file`` (a JSON file another generator
checked in, read only: ``tools/capacity_figure.py`` writes docs/figures/loops-that-fit.json).

``--write`` re-runs the selected sources (all by default) and rewrites their claims and their
provenance (command, machine, date, wall time) in claims.json; ``--check`` re-runs them and
compares with claims.json, then checks every marker of the documents against claims.json (exit 1
on a difference, naming it).  After a change that moves a number: ``--write``, then correct the
documents where ``--check`` (or the test) names a marker.

A marker's value is compared at the precision it is written: ``0.455`` matches 0.45516, an
integer matches exactly, a string claim must be the text that follows.  A marker followed by a
code span or a fenced block checks the code: a string claim token by token (numbers at their
written precision), otherwise the code is JSON (or a ``"key": {...}`` fragment of it) whose
every leaf at path P is the claim ``NAME.P``; ``<!-- claim: NAME; unchecked: a, b -->`` leaves
the leaves under ``a`` and ``b`` (wall-clock times) unchecked.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import math
import numbers
import os
import platform
import re
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CLAIMS = ROOT / "docs" / "measurements" / "claims.json"
#: The documents whose markers are checked and whose counts are scanned.
DOCUMENTS = ("README.md", "docs/index.md", "docs/guide/*.md")

Value = int | float | str | bool | None
#: Keys of a run's metrics that are wall-clock times (machine-dependent: never claims).
WALL_CLOCK = frozenset({"decision_time", "solve_time"})
#: Significant digits a float claim keeps.
DIGITS = 6


@dataclass(frozen=True)
class Source:
    """One generator of claims: ``compute()`` returns its flat dict of named values."""

    name: str
    speed: str                  # "quick" | "slow" | "file"
    command: str                # how a person reproduces the values
    compute: Callable[[], dict[str, Value]]
    machine: str | None = None  # a file source: where its generator ran, if known
    path: Path | None = None    # a file source: the checked-in JSON it reads


SOURCES: dict[str, Source] = {}


def source(name: str, speed: str, command: str
           ) -> Callable[[Callable[[], dict[str, Value]]], Callable[[], dict[str, Value]]]:
    """Register ``compute`` as the source ``name`` (``speed`` "quick" or "slow")."""
    def register(compute: Callable[[], dict[str, Value]]) -> Callable[[], dict[str, Value]]:
        SOURCES[name] = Source(name, speed, command, compute)
        return compute
    return register


def file_source(name: str, path: str, command: str, *, machine: str | None = None,
                derive: Callable[[Any], dict[str, Value]] | None = None) -> None:
    """Register the checked-in JSON file ``path`` (relative to the repository) as the source
    ``name``, read only: its claims are ``derive(document)``, or the document itself when it
    is a flat dict.  ``command`` is the generator that writes the file."""
    file = ROOT / path

    def compute() -> dict[str, Value]:
        doc = json.loads(file.read_text())
        return derive(doc) if derive is not None else flat(doc)
    SOURCES[name] = Source(name, "file", command, compute, machine, file)


# ---- values ---------------------------------------------------------------------------------
def _value(v: Any) -> Value:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, numbers.Integral):
        return int(v)
    f = float(v)
    if not math.isfinite(f):
        return None
    return float(f"{f:.{DIGITS}g}")


def flat(obj: Any, prefix: str = "", skip: frozenset[str] = frozenset(),
         longest: int = 8, raw: bool = False) -> dict[str, Any]:
    """A nested dict (lists of at most ``longest`` items by index) as ``{"a.b.0": value}``;
    keys in ``skip`` and longer lists (per-sample arrays) are left out; ``raw`` keeps the
    leaves as they are (else floats are rounded to ``DIGITS``)."""
    out: dict[str, Value] = {}

    def walk(o: Any, path: str) -> None:
        if isinstance(o, dict):
            for k, v in o.items():
                if k not in skip:
                    walk(v, f"{path}.{k}" if path else str(k))
        elif isinstance(o, list | tuple):
            if len(o) <= longest:
                for i, v in enumerate(o):
                    walk(v, f"{path}.{i}")
        else:
            out[path] = o if raw else _value(o)
    walk(obj, prefix)
    return out


def run_example(name: str, overrides: dict[str, Any] | None = None) -> Any:
    """Run a shipped example (``example:NAME``) with dotted-key overrides, as ``apmpc run``."""
    from apmpc.scenario import load_scenario
    return load_scenario(f"example:{name}", overrides=overrides or {}).run()


def run_claims(label: str, result: Any) -> dict[str, Value]:
    """A run's metrics and ledger (no wall-clock times, no per-sample arrays) under ``label``:
    ``LABEL.metrics.transmissions``, ``LABEL.ledger.reports_lost``, ..."""
    doc = result.to_dict()
    return flat({"metrics": doc["metrics"], "ledger": doc["ledger"]}, label, WALL_CLOCK)


def examples(runs: dict[str, tuple[str, dict[str, Any]]]
             ) -> tuple[dict[str, Value], dict[str, Any]]:
    """Run each ``label: (example, overrides)``; the claims of every run, and the results."""
    results = {label: run_example(name, ov) for label, (name, ov) in runs.items()}
    claims: dict[str, Value] = {}
    for label, result in results.items():
        claims.update(run_claims(label, result))
    return claims, results


def percent_more(a: float, b: float) -> float:
    """How much larger ``a`` is than ``b``, in per cent."""
    return 100.0 * (a / b - 1.0)


def mpc_decisions(result: Any) -> list[dict[str, Any]]:
    return [d["certificate"] for d in result.decisions if d["mode"] == "mpc"]


def a_priori_claims(result: Any) -> dict[str, Value]:
    """Algorithm 4.2's checks before sending: how many MPC decisions, how many verified, the
    solves per decision and the verified interval against the (4.26) one."""
    certs = mpc_decisions(result)
    checks = [c["a_priori"] for c in certs]
    ratios = [a["verified_interval"] / a["condition_interval"] for a in checks
              if a["verified_before_sending"] and a["condition_interval"]]
    return {"mpc_decisions": len(certs),
            "verified_before_sending": sum(bool(a["verified_before_sending"]) for a in checks),
            "candidates_min": min(a["candidates"] for a in checks),
            "candidates_max": max(a["candidates"] for a in checks),
            "verified_over_condition_min": _value(min(ratios)) if ratios else None,
            "verified_over_condition_max": _value(max(ratios)) if ratios else None}


# ---- quick sources --------------------------------------------------------------------------
@source("dc-motor", "quick", "apmpc run example:dc-motor --json - [--set "
        "controller.strategy=periodic | --set controller.strategy=contractive-set --set "
        "controller.lambda=0.95]")
def _dc_motor() -> dict[str, Value]:
    claims, r = examples({
        "alg31": ("dc-motor", {}),
        "periodic": ("dc-motor", {"controller.strategy": "periodic"}),
        "contractive-set": ("dc-motor", {"controller.strategy": "contractive-set",
                                         "controller.lambda": 0.95})})
    claims.update(flat(r["alg31"].to_dict()["decisions"][1], "alg31.decisions.1", WALL_CLOCK))
    claims["alg31.extra_cost_percent"] = _value(percent_more(
        r["alg31"].metrics["cost"], r["periodic"].metrics["cost"]))
    return claims


@source("dc-motor-encoder", "quick", "apmpc run example:dc-motor-encoder --json - [--set "
        "controller.strategy=periodic]")
def _dc_motor_encoder() -> dict[str, Value]:
    claims, r = examples({"alg31": ("dc-motor-encoder", {}),
                          "periodic": ("dc-motor-encoder", {"controller.strategy": "periodic"})})
    claims["one_step_growth"] = _value(one_step_growth(
        r["alg31"].metrics["estimation"]["error_bound"]["steady"]))
    return claims


def one_step_growth(bound: float, directions: int = 20001) -> float:
    """How far one sample of the encoder example's filter can take an error of norm ``bound``
    (its steady bound), in units of ``bound``: the largest ||M e - L v|| over ``directions``
    directions of e on the sphere ||e|| = bound and v = +-v_max (the example has no
    disturbance), e_j = M e_{j-1} - L v_j being the error at a sample (apmpc.numerics.estimation).
    Above 1: the bound holds per sample, it is not a set the error stays in."""
    import numpy as np

    from apmpc.scenario import load_scenario
    est = load_scenario("example:dc-motor-encoder").estimator
    v_max = float(np.max(est.sensor.noise.level))
    angle = np.linspace(0.0, 2.0 * np.pi, directions)
    e = bound * np.stack([np.cos(angle), np.sin(angle)])
    step = max(float(np.max(np.linalg.norm(est.M @ e - sign * v_max * est.gain, axis=0)))
               for sign in (1.0, -1.0))
    return step / bound


@source("cart-pendulum-periodic", "quick", "apmpc run example:cart-pendulum-periodic --json -")
def _cart_pendulum_periodic() -> dict[str, Value]:
    return examples({"periodic": ("cart-pendulum-periodic", {})})[0]


@source("spring-mass-damper", "quick", "apmpc run example:spring-mass-damper-event-triggered "
        "--json -; apmpc run example:spring-mass-damper-periodic --set simulation.duration=30 "
        "--json -")
def _spring_mass_damper() -> dict[str, Value]:
    return examples({
        "event-triggered": ("spring-mass-damper-event-triggered", {}),
        "periodic": ("spring-mass-damper-periodic", {"simulation.duration": 30.0})})[0]


@source("unstable-contractive-set", "quick",
        "apmpc run example:unstable-contractive-set --json -")
def _unstable_contractive_set() -> dict[str, Value]:
    return examples({"alg32": ("unstable-contractive-set", {})})[0]


@source("pendulum-adaptive-samples", "quick", "apmpc run example:pendulum-adaptive-samples "
        "--json - [--set controller.strategy=periodic]")
def _pendulum() -> dict[str, Value]:
    claims, r = examples({
        "alg42": ("pendulum-adaptive-samples", {}),
        "periodic": ("pendulum-adaptive-samples", {"controller.strategy": "periodic"})})
    claims.update(flat(a_priori_claims(r["alg42"]), "alg42.a_priori"))
    return claims


@source("hover-operating-point", "quick", "apmpc run example:hover-operating-point --json -")
def _hover() -> dict[str, Value]:
    return examples({"alg42": ("hover-operating-point", {})})[0]


@source("vanderpol", "quick", "apmpc run example:vanderpol-intermittent-event --json -; apmpc "
        "run example:vanderpol-variable-horizon --json - [--set controller.period=0.1]")
def _vanderpol() -> dict[str, Value]:
    claims, r = examples({
        "alg51": ("vanderpol-intermittent-event", {}),
        "alg52": ("vanderpol-variable-horizon", {}),
        "periodic": ("vanderpol-variable-horizon", {"controller.period": 0.1})})
    for label, result in r.items():
        claims[f"{label}.w_tilde_max"] = _value(result.constants["w_tilde_max"])
    claims["alg51.terminal.reason"] = r["alg51"].terminal["certificate"]["decrease_check"][
        "reason"]
    return claims


@source("three-state-multiple-discretizations", "quick",
        "apmpc run example:three-state-multiple-discretizations --json -")
def _three_state() -> dict[str, Value]:
    return examples({"alg31": ("three-state-multiple-discretizations", {})})[0]


@source("two-zone-setpoints", "quick", "apmpc run example:two-zone-setpoints --json - [--set "
        "controller.strategy=periodic]")
def _two_zone() -> dict[str, Value]:
    return examples({"alg31": ("two-zone-setpoints", {}),
                     "periodic": ("two-zone-setpoints", {"controller.strategy": "periodic"})})[0]


@source("cart-wall-soft", "quick", "apmpc run example:cart-wall-soft --json -")
def _cart_wall() -> dict[str, Value]:
    return examples({"alg31": ("cart-wall-soft", {})})[0]


@source("unicycle-periodic", "quick", "apmpc run example:unicycle-periodic --json -")
def _unicycle() -> dict[str, Value]:
    return examples({"periodic": ("unicycle-periodic", {})})[0]


# ---- slow sources ---------------------------------------------------------------------------
@source("cart-pendulum-self-triggered", "slow",
        "apmpc run example:cart-pendulum-self-triggered --json -")
def _cart_pendulum_self_triggered() -> dict[str, Value]:
    claims, r = examples({"alg31": ("cart-pendulum-self-triggered", {})})
    claims["alg31.transmissions_first_30s"] = sum(
        1 for t in r["alg31"].report_times if t <= 30.0)
    return claims


@source("cart-pendulum-lossy", "slow", "apmpc run example:cart-pendulum-lossy --json -")
def _cart_pendulum_lossy() -> dict[str, Value]:
    return examples({"periodic": ("cart-pendulum-lossy", {})})[0]


@source("spring-mass-damper-self-triggered", "slow",
        "apmpc run example:spring-mass-damper-self-triggered --json -")
def _spring_mass_damper_self_triggered() -> dict[str, Value]:
    return examples({"self-triggered": ("spring-mass-damper-self-triggered", {})})[0]


@source("unstable-self-triggered", "slow", "apmpc run example:unstable-self-triggered --json -")
def _unstable_self_triggered() -> dict[str, Value]:
    return examples({"self-triggered": ("unstable-self-triggered", {})})[0]


@source("cartpole-adaptive-samples", "slow",
        "apmpc run example:cartpole-adaptive-samples --json -")
def _cartpole() -> dict[str, Value]:
    claims, r = examples({"alg42": ("cartpole-adaptive-samples", {})})
    result = r["alg42"]
    claims.update(flat(a_priori_claims(result), "alg42.a_priori"))
    claims["alg42.terminal.level"] = _value(result.terminal["level"])
    claims["alg42.terminal.boxes"] = result.terminal["certificate"]["decrease_check"]["boxes"]
    return claims


def snippet(document: str, heading: str) -> str:
    """The first ```python block after ``heading`` in ``document``."""
    text = (ROOT / document).read_text()
    start = text.index(heading)
    match = re.compile(r"^```python\n(.*?)^```", re.S | re.M).search(text, start)
    if match is None:
        raise ValueError(f"{document}: no python block after {heading!r}")
    return match.group(1)


@source("index-ten-lines", "slow", "the Python block of docs/index.md, \"Ten lines\"")
def _index_ten_lines() -> dict[str, Value]:
    out, namespace = io.StringIO(), {}
    with contextlib.redirect_stdout(out):
        exec(compile(snippet("docs/index.md", "## Ten lines"), "docs/index.md", "exec"),
             namespace)
    printed = out.getvalue().strip()
    last = namespace["result"]              # the loop's last run: Algorithm 3.1
    claims: dict[str, Value] = {"output": printed, **flat(
        last.metrics["theorem_checks"], f"{last.strategy}.theorem_checks")}
    for line in printed.splitlines():
        name, transmissions, convergence = line.split()
        claims[f"{name}.transmissions"] = int(transmissions)
        claims[f"{name}.convergence_time"] = _value(float(convergence))
    return claims


def ultimate_bound(strategy: Any) -> dict[str, Value]:
    """The ultimate bound of Chapter 2's mixed rule with the estimation error (the output
    feedback guide): dV/dt < 0 outside the ball of radius
    r = 2 ||PBK|| (eps + e_max) / ((1 - sigma) lambda_min(Q_V) - 2 ||PBK|| sigma), so
    ultimately ||x|| <= sqrt(lambda_max(P) / lambda_min(P)) r."""
    import numpy as np
    pbk = float(np.linalg.norm(strategy.P @ strategy.model.B @ strategy.K, 2))
    q = float(np.linalg.eigvalsh(strategy.Q_V)[0])
    e_max = float(strategy.state_error)
    r = 2 * pbk * (strategy.absolute_term + e_max) / ((1 - strategy.sigma) * q
                                                       - 2 * pbk * strategy.sigma)
    p = np.linalg.eigvalsh(strategy.P)
    return {"e_max": _value(e_max), "epsilon": _value(strategy.absolute_term),
            "ball_radius": _value(r), "ultimate_norm": _value(math.sqrt(p[-1] / p[0]) * r)}


@source("output-feedback", "slow", "the runs of tests/test_output_feedback.py (the DC motor, "
        "angle only, Kalman filter, Gaussian noise seed 4, 8 s; the pendulum with an EKF under "
        "Algorithm 5.1, bounded noise seed 2, 6 s)")
def _output_feedback() -> dict[str, Value]:
    import copy
    import tomllib

    import numpy as np

    import apmpc
    from apmpc.models.measurement import MeasurementNoise, Sensor
    from apmpc.numerics.estimation import KalmanFilter
    from apmpc.scenario.loading import EXAMPLES_DIR

    A, B = [[0.0, 1.0], [0.0, -2.0]], [[0.0], [4.0]]
    Q, R, x0 = np.diag([1.0, 0.05]), [[0.05]], [1.0, 0.0]
    plant = apmpc.LinearModel(A, B, C=[[1.0, 0.0]], name="dc-motor")
    lim = apmpc.Constraints(2, 1, u_min=-5.0, u_max=5.0, x_min=[-2.0, -4.0], x_max=[2.0, 4.0])

    def strategy(name: str, **kw: Any) -> apmpc.Strategy:
        if name == "periodic":
            return apmpc.PeriodicLinearMPC(plant, Q=Q, R=R, horizon=2.0, delta=0.05,
                                           constraints=lim)
        if name == "alg31":
            return apmpc.MultipleDiscretizations(plant, Q, R, horizon=2.0, delta=0.05, M=10,
                                                 constraints=lim)
        return apmpc.EventTriggeredFeedback(plant, Q, R, check_period=0.01, max_interval=1.0,
                                            **kw)

    def run(s: apmpc.Strategy, std: float) -> apmpc.Result:
        sensor = Sensor(plant.C, 0.01, MeasurementNoise("gaussian", 1, std, seed=4))
        kf = KalmanFilter(plant, sensor, initial_error=0.0, use_chance_bound=True)
        return apmpc.simulate(plant, s, x0, 8.0, estimator=kf, x_hat0=x0,
                              convergence_radius=0.05)

    def tail(r: apmpc.Result) -> float:
        return float(np.max(np.linalg.norm(r.x[r.t >= r.t[-1] - 3.0], axis=1)))

    claims: dict[str, Value] = {}
    for std in (0.001, 0.01, 0.04):
        for name in ("periodic", "alg31", "event-triggered"):
            s = strategy(name)
            r = run(s, std)
            claims[f"std-{std:g}.{name}.transmissions"] = r.metrics["transmissions"]
            claims[f"std-{std:g}.{name}.largest_norm_last_3s"] = _value(tail(r))
            if name == "event-triggered" and std == 0.01:
                claims.update(flat(ultimate_bound(s), "std-0.01.event-triggered"))
    relative = run(strategy("event-triggered", epsilon=0.0), 0.01)
    claims["std-0.01.relative-rule.transmissions"] = relative.metrics["transmissions"]

    d = tomllib.loads((EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text())
    d["controller"] = {"strategy": "intermittent-event", "T0": 2.0, "delta": 0.05,
                       "alpha": 0.5, "gamma": 0.5,
                       "region": {"x_min": [-1.5, -4.0], "x_max": [1.5, 4.0]}}
    d["constraints"].pop("du_max")
    d["terminal"] = {}
    d["plant"]["C"] = [[1.0, 0.0]]
    d["measurement"] = {"period": 0.01, "noise": {"kind": "uniform", "bound": 0.002,
                                                  "seed": 2}}
    d["estimator"] = {"kind": "ekf", "x0": [1.0, 0.0]}
    d["simulation"]["duration"] = 6.0
    periodic = copy.deepcopy(d)
    periodic["controller"] = {"strategy": "periodic", "horizon": 2.0, "delta": 0.05}
    for label, table in (("pendulum-ekf.alg51", d), ("pendulum-ekf.periodic", periodic)):
        r = apmpc.scenario_from_dict(table, base=EXAMPLES_DIR).run()
        claims[f"{label}.transmissions"] = r.metrics["transmissions"]
        claims[f"{label}.terminal_entry_time"] = _value(r.metrics["terminal_entry_time"])
    return claims


# ---- file sources ---------------------------------------------------------------------------
CAPACITY_LABELS = {"periodic": "periodic", "event-triggered-feedback": "event-triggered",
                   "multiple-discretizations": "alg31", "contractive-set": "alg32"}


def _capacity(doc: dict[str, Any]) -> dict[str, Value]:
    """The numbers of the capacity search (README, docs/guide/many-loops.md)."""
    strategies = doc["strategies"]
    runs = [run for r in strategies.values() for run in r["runs"]]
    claims: dict[str, Value] = {
        "violated_no_fault_total": sum(r["theorem_checks"]["violated_no_fault"]
                                       for r in strategies.values()
                                       if r["theorem_checks"] is not None),
        "late_total": sum(run["late"] or 0 for run in runs),
        "deadline_misses_total": sum(run["deadline_misses"] or 0 for run in runs)}
    base = strategies["periodic"]["fits"]
    slot = doc["channel"]["slot"]
    for name, res in strategies.items():
        key = CAPACITY_LABELS.get(name, name)
        claims[f"{key}.fits"] = res["fits"]
        if res["fits"] and name != "periodic":
            claims[f"{key}.fits_over_periodic"] = _value(res["fits"] / base)
        if res["theorem_checks"] is not None:
            claims.update(flat(res["theorem_checks"], f"{key}.theorem_checks"))
        fit = res["at_fit"]
        if fit is not None:
            claims[f"{key}.at_fit.convergence_ratio"] = _value(fit["convergence_ratio"])
            claims[f"{key}.at_fit.cost_ratio"] = _value(fit["cost_ratio"])
            claims[f"{key}.at_fit.fallback_percent"] = _value(100 * fit["fallback_share"])
            claims[f"{key}.at_fit.utilisation_percent"] = _value(100 * fit["utilisation"])
            claims[f"{key}.at_fit.transmissions_per_loop"] = _value(
                fit["transmissions"] / fit["count"])
            claims.update(flat(fit["theorem_checks"], f"{key}.at_fit.theorem_checks"))
        first = res["first_failure"]
        if first is None:
            continue
        count = first["count"]
        claims[f"{key}.first_failure.count"] = count
        # a TDMA frame is one slot per loop: the round trip 2 (F + s), the timeout twice that
        claims[f"{key}.first_failure.retry_timeout"] = _value(4 * (count * slot + slot))
        run = next(r for r in res["runs"] if r["count"] == count)
        claims[f"{key}.first_failure.loop_runs"] = count * len(run["cells"])
        for reason in first["broke"]:
            refused = re.search(r"tau_d = ([\d.]+) s is not below tau_min = ([\d.]+) s", reason)
            if refused:
                claims[f"{key}.first_failure.tau_d_ms"] = _value(1e3 * float(refused[1]))
                claims[f"{key}.first_failure.tau_min_ms"] = _value(1e3 * float(refused[2]))
            loop = re.match(r"seed (\d+): (\S+): on the fallback", reason)
            if loop:
                cell = next(c for c in run["cells"] if c["seed"] == int(loop[1]))
                row = next(x for x in cell["loops"] if x["loop"] == loop[2])
                claims[f"{key}.first_failure.seed"] = int(loop[1])
                claims[f"{key}.first_failure.lost"] = row["lost"]
                claims[f"{key}.first_failure.fallback_time"] = _value(row["fallback_time"])
                claims[f"{key}.first_failure.fallback_percent"] = _value(
                    100 * row["fallback_share"])
    return claims


file_source("capacity", "docs/figures/loops-that-fit.json", "python tools/capacity_figure.py "
            "(apmpc capacity example:ten-motors --loops 1:60 --seeds 3)",
            machine="the 2-core development container (docs/guide/many-loops.md)",
            derive=_capacity)


def _monte_carlo(doc: dict[str, Any]) -> dict[str, Value]:
    """The closed-loop Monte Carlo's figures as written, with its fractions also in per cent."""
    claims = flat(doc)
    for key in ("fraction_exceeding", "ci_low", "ci_high", "probability"):
        claims[f"gaussian.{key}_percent"] = _value(100 * doc[f"gaussian.{key}"])
    return claims


file_source("output-feedback-monte-carlo", "docs/measurements/output-feedback-monte-carlo.json",
            "python tools/output_feedback_monte_carlo.py --runs 2000 --workers 2",
            derive=_monte_carlo)



# ---- running, writing and checking the sources -----------------------------------------------
def machine() -> str:
    """The machine a source ran on: architecture, cores, OS, Python."""
    return (f"{platform.machine()}, {os.cpu_count()} cores, {platform.system()} "
            f"{platform.release()}, Python {platform.python_version()}")


def _git_date(path: Path) -> str | None:
    """The date of the last commit of ``path`` (read only), None outside git."""
    try:
        out = subprocess.run(["git", "log", "-1", "--format=%cI", "--", str(path)], cwd=ROOT,
                             capture_output=True, text=True, check=False, timeout=30)
    except OSError:
        return None
    return out.stdout.strip() or None


def compute(src: Source) -> tuple[dict[str, Value], dict[str, Any]]:
    """Run one source: its claims (``SOURCE.NAME``) and its provenance."""
    t0 = time.perf_counter()
    values = src.compute()
    seconds = time.perf_counter() - t0
    claims = {f"{src.name}.{k}": _value(v) for k, v in values.items()}
    if src.path is not None:                 # where the generator says it ran, if it does
        doc = json.loads(src.path.read_text())
        said = doc if isinstance(doc, dict) else {}
        provenance = {"command": src.command, "speed": src.speed,
                      "file": str(src.path.relative_to(ROOT)),
                      "machine": said.get("machine") or src.machine
                      or "not recorded by its generator",
                      "date": said.get("date_utc") or said.get("date") or _git_date(src.path)
                      or "not committed"}
    else:
        provenance = {"command": src.command, "speed": src.speed, "machine": machine(),
                      "date": datetime.now(UTC).strftime("%Y-%m-%d"),
                      "seconds": round(seconds, 1)}
    return claims, provenance


def load() -> dict[str, Any]:
    """The checked-in claims.json: ``{"sources": {...}, "claims": {...}}``."""
    if not CLAIMS.exists():
        return {"sources": {}, "claims": {}}
    return json.loads(CLAIMS.read_text())


def same_value(a: Value, b: Value) -> bool:
    """Two claim values agree (floats to the digits a claim keeps)."""
    if isinstance(a, float) or isinstance(b, float):
        if not isinstance(a, int | float) or not isinstance(b, int | float) or \
                isinstance(a, bool) or isinstance(b, bool):
            return False
        return math.isclose(a, b, rel_tol=10.0 ** (1 - DIGITS), abs_tol=1e-12)
    return a == b


def differences(name: str, fresh: dict[str, Value], stored: dict[str, Value]) -> list[str]:
    """What differs between a source's fresh claims and the checked-in ones."""
    prefix = f"{name}."
    old = {k: v for k, v in stored.items() if k.startswith(prefix)}
    out = [f"{k}: {old[k]!r} checked in, {fresh[k]!r} now" for k in sorted(fresh.keys() & old)
           if not same_value(fresh[k], old[k])]
    out += [f"{k}: new ({fresh[k]!r}), not checked in" for k in sorted(fresh.keys() - old)]
    out += [f"{k}: checked in ({old[k]!r}), no longer produced" for k in sorted(old.keys()
                                                                               - fresh)]
    return out


def write(selected: list[Source]) -> None:
    """Re-run ``selected`` and rewrite their claims in claims.json, one source at a time (the
    others are kept; a source that fails leaves the ones before it written)."""
    for src in selected:
        print(f"{src.name} ({src.speed}) ...", file=sys.stderr, flush=True)
        claims, provenance = compute(src)
        doc = load()
        doc["claims"] = {k: v for k, v in doc["claims"].items()
                         if not k.startswith(f"{src.name}.")} | claims
        doc["sources"][src.name] = provenance
        doc["sources"] = {k: v for k, v in doc["sources"].items() if k in SOURCES}
        doc["claims"] = {k: v for k, v in doc["claims"].items() if k.split(".")[0] in SOURCES}
        CLAIMS.parent.mkdir(parents=True, exist_ok=True)
        CLAIMS.write_text(json.dumps(doc, indent=1, sort_keys=True, ensure_ascii=False) + "\n")


# ---- markers in the documents -----------------------------------------------------------------
MARKER = re.compile(r"<!-- claim: (?P<name>[^\s;]+)(?:; unchecked: (?P<skip>[^>]*?))? -->")
NUMBER = re.compile("[-\u2212]?" r"\d+(?:[ \u2009]\d{3})*(?:\.\d+)?(?:e[-+]?\d+)?")
FENCE = re.compile(r"\n?(?P<fence>```|~~~)[^\n]*\n(?P<body>.*?)\n(?P=fence)", re.S)


@dataclass(frozen=True)
class Marker:
    """A marker in a document: the claim it names, what follows it, where."""

    document: str
    line: int
    name: str
    kind: str          # "value" | "code"
    text: str          # the written value, or the code's text
    unchecked: tuple[str, ...]

    def where(self) -> str:
        return f"{self.document}:{self.line}: {self.name}"


def documents() -> list[Path]:
    out: list[Path] = []
    for pattern in DOCUMENTS:
        out += sorted(ROOT.glob(pattern))
    return out


def markers(path: Path) -> Iterator[Marker]:
    """Every marker of a document, with the value or the code that follows it."""
    text = path.read_text()
    rel = str(path.relative_to(ROOT))
    for m in MARKER.finditer(text):
        line = text.count("\n", 0, m.start()) + 1
        skip = tuple(s.strip() for s in (m["skip"] or "").split(",") if s.strip())
        rest = text[m.end():]
        fence = FENCE.match(rest)
        if fence:
            yield Marker(rel, line, m["name"], "code", fence["body"], skip)
        elif rest.startswith("`"):
            end = rest.index("`", 1)
            yield Marker(rel, line, m["name"], "code", " ".join(rest[1:end].split()), skip)
        else:
            yield Marker(rel, line, m["name"], "value", rest[:200], skip)


def written_matches(written: str, value: Value) -> bool:
    """A number as written (``0.455``, ``19 987``, ``−1.18``) is ``value`` at its precision."""
    if isinstance(value, bool) or value is None or isinstance(value, str):
        return written == json.dumps(value) or written == value
    w = written.replace("\u2212", "-").replace(" ", "").replace("\u2009", "")
    if "e" in w:
        digits = len(w.split("e")[0].replace("-", "").replace(".", "").lstrip("0"))
        return float(f"{value:.{max(digits, 1) - 1}e}") == float(w)
    decimals = len(w.split(".")[1]) if "." in w else 0
    formatted = f"{value:.{decimals}f}"
    return formatted == w or (formatted.lstrip("-") == w and float(formatted) == 0)


def _tokens_match(written: str, claim: str) -> bool:
    a, b = written.split(), claim.split()
    return len(a) == len(b) and all(
        x == y or (NUMBER.fullmatch(x) is not None and NUMBER.fullmatch(y) is not None
                   and written_matches(x, float(y))) for x, y in zip(a, b, strict=True))


class _Written(str):
    """A JSON number kept as written."""


def _json_leaves(code: str) -> dict[str, str | Value] | None:
    """The leaves of a JSON text or ``"key": {...}`` fragment, numbers as written."""
    for text in (code, "{" + code + "}"):
        try:
            doc = json.loads(text, parse_float=_Written, parse_int=_Written)
        except json.JSONDecodeError:
            continue
        return flat(doc, longest=sys.maxsize, raw=True)
    return None


def check_marker(marker: Marker, claims: dict[str, Value]) -> list[str]:
    """What is wrong with one marker: an unknown claim, or a written value that is not the
    claim's."""
    value = claims.get(marker.name)
    if marker.kind == "value":
        if marker.name not in claims:
            return [f"{marker.where()}: no such claim in {CLAIMS.relative_to(ROOT)}"]
        if isinstance(value, str):
            ok = marker.text.startswith(value)
            written = marker.text[:len(value)]
        else:
            m = NUMBER.match(marker.text) or re.match(r"true|false|null", marker.text)
            written = m.group(0) if m else marker.text[:20]
            ok = m is not None and written_matches(written, value)
        return [] if ok else [f"{marker.where()}: the document says {written!r}, the claim "
                              f"is {value!r}"]
    if isinstance(value, str):
        with contextlib.suppress(json.JSONDecodeError):
            quoted = json.loads(marker.text)        # a quoted string: its text
            if isinstance(quoted, str):
                return [] if quoted == value else [
                    f"{marker.where()}: the code is not the claim's text {value!r}"]
        return [] if _tokens_match(marker.text, value) else [
            f"{marker.where()}: the code is not the claim's text {value!r}"]
    leaves = _json_leaves(marker.text)
    if leaves is None:
        return [f"{marker.where()}: neither a string claim nor JSON to compare"]
    problems = []
    for path, written in leaves.items():
        if any(path == s or path.startswith(f"{s}.") for s in marker.unchecked):
            continue
        key = f"{marker.name}.{path}"
        if key not in claims:
            problems.append(f"{marker.where()}: {path}: no such claim {key}")
        elif isinstance(written, _Written):
            if not written_matches(str(written), claims[key]):
                problems.append(f"{marker.where()}: {path} is {written}, the claim is "
                                f"{claims[key]!r}")
        elif not same_value(written, claims[key]):
            problems.append(f"{marker.where()}: {path} is {written!r}, the claim is "
                            f"{claims[key]!r}")
    return problems


def check_documents(claims: dict[str, Value]) -> list[str]:
    """Every marker of every document against ``claims``."""
    return [p for path in documents() for m in markers(path) for p in check_marker(m, claims)]


# ---- unmarked counts --------------------------------------------------------------------------
COUNT_WORDS = (r"(?:transmissions?|transmits|transmitted|packets?|reports?|loops?|messages?|"
               r"retries|sends|sent|decisions|checks|solves)")
#: Not a count: a number with a unit ("0.1 s", "20 %").
_UNIT = r"(?!\d|\.\d|\s*(?:%|(?:s|ms|kB|B|rad|m|V|x|Hz)\b))"
#: A number up to two words before a count word ("13 reports", "2907 plant-side checks"), or
#: after a verb of sending or a comparison ("needs 121", "against periodic MPC's 161").
UNMARKED = (re.compile(r"(?<![\w.,-])(\d+(?:\.\d+)?)" + _UNIT + r"\s+(?:[\w'\u2019-]+\s+){0,2}?"
                       + COUNT_WORDS + r"\b"),
            re.compile(r"\b(?:transmits|sends|sent|needs|fits|against|where)\s+"
                       r"(?:[A-Za-z'\u2019.-]+\s+){0,3}?(\d+(?:\.\d+)?)\b" + _UNIT))
#: References to the thesis's numbered items, which are not counts.
REFERENCE = re.compile(r"\b(?:Algorithms?|Chapters?|Remarks?|Tables?|Examples?|Problems?|"
                       r"Theorems?|Lemmas?|Figs?\.|Assumptions?|Sections?|eq\.)\s+"
                       r"\d+(?:\.\d+)*(?:(?:,| and| to|\u2013)\s*\d+(?:\.\d+)*)*|\(\d+\.\d+\)")


def prose(text: str) -> str:
    """A document without code blocks, code spans, and marked values."""
    text = FENCE.sub(lambda m: "\n" * m.group(0).count("\n"), text)
    text = MARKER.sub("", re.sub(MARKER.pattern + r"(?:\s*`[^`]*`|" + NUMBER.pattern
                                 + r")", "⟨claim⟩", text))
    text = REFERENCE.sub("⟨ref⟩", text)
    return re.sub(r"`[^`\n]*`", "⟨code⟩", text)


def unmarked(text: str, allowed: tuple[str, ...] = ()) -> list[tuple[int, str]]:
    """The counts of a Markdown text next to a count word that no marker generates, as (line,
    phrase); a count inside one of the ``allowed`` phrases may stay unmarked."""
    text = prose(text)
    hits = []
    for pattern in UNMARKED:
        for m in pattern.finditer(text):
            phrase = " ".join(m.group(0).split())
            context = " ".join(text[max(0, m.start() - 120):m.end() + 120].split())
            if not any(phrase in a and a in context for a in allowed):
                hits.append((text.count("\n", 0, m.start()) + 1, phrase))
    return sorted(hits)


def unmarked_counts(allowed: dict[str, tuple[str, ...]]) -> list[str]:
    """:func:`unmarked` over every document; ``allowed`` maps a document to the phrases that
    may stay unmarked (the thesis's numbers, protocol constants)."""
    out = []
    for path in documents():
        rel = str(path.relative_to(ROOT))
        out += [f"{rel}:{line}: unmarked count {phrase!r}"
                for line, phrase in unmarked(path.read_text(), allowed.get(rel, ()))]
    return out


# ---- the command line -----------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    action = parser.add_mutually_exclusive_group(required=True)
    action.add_argument("--write", action="store_true", help="re-run and rewrite claims.json")
    action.add_argument("--check", action="store_true",
                        help="re-run, compare with claims.json, check the documents' markers")
    action.add_argument("--list", action="store_true", help="the sources and their speed")
    parser.add_argument("--quick", action="store_true", help="only the quick and file sources")
    parser.add_argument("--only", nargs="+", default=None, metavar="NAME",
                        help="only these sources")
    args = parser.parse_args(argv)
    if args.list:
        for src in SOURCES.values():
            print(f"{src.name:40} {src.speed:6} {src.command}")
        return 0
    unknown = set(args.only or ()) - SOURCES.keys()
    if unknown:
        parser.error(f"no such source: {', '.join(sorted(unknown))}; see --list")
    selected = [s for s in SOURCES.values() if (args.only is None or s.name in args.only)
                and (not args.quick or s.speed != "slow")]
    if args.write:
        write(selected)
        return 0
    stored = load()["claims"]
    problems = []
    for src in selected:
        print(f"{src.name} ({src.speed}) ...", file=sys.stderr, flush=True)
        problems += differences(src.name, compute(src)[0], stored)
    problems += check_documents(stored)
    for p in problems:
        print(p)
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
