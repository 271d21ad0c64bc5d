"""The result of a run: metrics, decisions, trajectory, ledger, failures (docs/design.md,
"Run result"), from the simulator or from the logs of a run over a real network."""

from __future__ import annotations

import copy
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar, cast

import numpy as np

from .._json import dumps, sanitize, write_text_atomic
from .._validation import Array, file_path
from ..errors import InputError
from .faults import theorem_counts
from .ledger import Ledger
from .metrics import SoftRows, Target, compute_metrics


@dataclass(repr=False)
class Result:
    """Everything a run produced (docs/design.md, "Run result").

    ``repr(result)`` gives the headline metrics; :meth:`to_pandas` and
    :meth:`decisions_frame` the trajectory and the decisions as pandas frames, and
    :meth:`plot` a figure.

    Attributes
    ----------
    metrics : dict
        transmissions, measurements, ocp_solves, convergence_time, terminal_entry_time, cost,
        max_constraint_violation, mean_interval, decision_time, solve_time; and segments, for a
        run that tracks setpoints (:func:`apmpc.loop.metrics.compute_metrics`).
    decisions : list of dict
        One per controller decision: t, x, interval, mode, certificate, ...
    t, x, u : ndarray
        The sampled trajectory (u[j] is applied from t[j] on).
    report_times : list of float
        Every instant the plant reported.
    ledger : Ledger
        Message, measurement and solve counts.
    failures : list of dict
        Decisions at which the strategy failed and what the loop did instead.
    warnings : list of str
        What the strategy reported once per run (a floor applied to its intervals, ...).
    interrupted : bool
        The run was stopped by Ctrl-C or SIGTERM (KeyboardInterrupt); ``completed`` is False.
    violation : ndarray, optional
        With soft state rows: their violation at every sample of the trajectory
        (:class:`apmpc.loop.metrics.SoftRows`; ``trajectory.violation`` in the JSON).
    estimates : dict, optional
        With output feedback: ``t`` (the sensor samples) and ``x_hat`` (the plant node's
        estimate there, after its correction); ``estimation`` in the JSON.
    """

    scenario: str
    strategy: str
    metrics: dict[str, Any]
    decisions: list[dict[str, Any]]
    t: Array
    x: Array
    u: Array
    report_times: list[float]
    ledger: Ledger
    failures: list[dict[str, Any]]
    terminal: dict[str, Any] | None = None
    constants: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    completed: bool = True
    warnings: list[str] = field(default_factory=list)
    interrupted: bool = False
    violation: Array | None = None
    estimates: dict[str, Array] | None = None

    def __repr__(self) -> str:
        m = self.metrics
        parts = [f"scenario={self.scenario!r}", f"strategy={self.strategy!r}",
                 f"transmissions={m.get('transmissions')}",
                 "convergence_time=" + ("not reached" if m.get("convergence_time") is None
                                        else f"{m['convergence_time']:.4g}"),
                 "cost=" + ("none" if m.get("cost") is None else f"{m['cost']:.4g}")]
        checks = m.get("theorem_checks")
        if checks:
            parts.append(f"{checks['name']}: {checks['held']} held, "
                         f"{checks['violated_no_fault'] + checks['violated_under_fault']} "
                         f"violated, {checks['not_checked']} not checked")
        if self.failures:
            parts.append(f"failures={len(self.failures)}")
        if not self.completed:
            parts.append("interrupted" if self.interrupted else "not completed")
        return f"Result({', '.join(parts)})"

    def names(self) -> tuple[list[str], list[str]]:
        """The names of the states and of the inputs, as the frames' columns: the model's
        (``settings.state_names``, ``input_names``) where they are given, distinct and none
        is taken by another column; else x1, x2, ..., u1, u2, ... (the thesis's indices)."""
        n, m = self.x.shape[1], self.u.shape[1]
        states = _names(self.settings.get("state_names"), n, "x", _FIXED)
        return states, _names(self.settings.get("input_names"), m, "u", {*_FIXED, *states})

    def to_pandas(self) -> Any:
        """The trajectory as a tidy pandas DataFrame, one row per sample.

        Columns: ``t``; one per state and one per input (:meth:`names`; ``u[j]`` is applied
        from ``t[j]`` on); ``transmission`` (True at the samples where the plant reported,
        t_k in ``report_times``); ``mode`` (the mode of the last decision at or before t:
        "mpc", "local", ...; None before the first); and ``violation`` with soft state rows.
        ``frame.attrs`` holds ``scenario``, ``strategy``, ``states``, ``inputs`` and the units
        (``state_units``, ``input_units``) where the model gives them.

        The round trip: the frame is a function of the JSON result, ``Result.from_json(
        r.to_json()).to_pandas()`` equals ``r.to_pandas()`` (values, column types and
        ``attrs``) for every run whose trajectory is finite (a non-finite sample is written as
        null and reads back as NaN); and the frame's columns are the trajectory itself:
        ``frame[states].to_numpy()`` is ``r.x``, ``frame[inputs]`` ``r.u`` and ``frame.t``
        ``r.t``, exactly, so nothing of the trajectory is lost in the frame.  The decisions
        are in :meth:`decisions_frame`; the estimates of output feedback, on their own time
        grid, stay in ``estimates``.
        """
        import pandas as pd
        states, inputs = self.names()
        data: dict[str, Any] = {"t": self.t}
        data |= {name: self.x[:, i] for i, name in enumerate(states)}
        data |= {name: self.u[:, j] for j, name in enumerate(inputs)}
        data["transmission"] = self.transmission_samples()
        data["mode"] = pd.Series(_modes_at(self.t, self.decisions), dtype=object)
        if self.violation is not None:
            data["violation"] = self.violation
        frame = pd.DataFrame(data)
        frame.attrs = {"scenario": self.scenario, "strategy": self.strategy,
                       "states": states, "inputs": inputs,
                       **{k: list(self.settings[k]) for k in ("state_units", "input_units")
                          if isinstance(self.settings.get(k), list)}}
        return frame

    def decisions_frame(self) -> Any:
        """The decisions as a pandas DataFrame, one row per decision.

        Columns: every scalar of the decision (``t``, ``received_at``, ``interval``,
        ``mode``, ``decision_time``, ``ocp_solves``, ``solve_time``, ...; ``failure`` is the
        failure's reason, None when it succeeded); the state the decision used, one column per
        state (:meth:`names`); and every scalar of its certificate under its dotted path,
        ``certificate.V``, ``certificate.theorem.holds``, ``certificate.a_priori
        .condition_interval`` (a value a decision does not carry is NaN / None).  Lists in a
        certificate (predicted states, sample times, ...) are left out: they are in
        ``decisions``.  Like :meth:`to_pandas`, the frame is the same after
        ``Result.from_json(r.to_json())``.
        """
        import pandas as pd
        states, _ = self.names()
        rows = []
        for d in self.decisions:
            row: dict[str, Any] = {k: v for k, v in d.items()
                                   if k not in ("x", "certificate", "failure")
                                   and _is_scalar(v)}
            failure = d.get("failure")
            row["failure"] = failure.get("reason") if isinstance(failure, dict) else failure
            x = d.get("x")
            if isinstance(x, list) and len(x) == len(states):
                row |= dict(zip(states, x, strict=True))
            row |= {f"certificate.{k}": v
                    for k, v in _flat_scalars(d.get("certificate") or {}).items()}
            rows.append(row)
        frame = pd.DataFrame(rows)
        frame.attrs = {"scenario": self.scenario, "strategy": self.strategy, "states": states}
        return frame

    def transmission_samples(self) -> Array:
        """A flag per sample of the trajectory: the plant reported at t[j] (a t_k of
        ``report_times`` within 1e-9 of it)."""
        tk = np.unique(np.asarray(self.report_times, float))
        if not tk.size:
            return np.zeros(self.t.size, bool)
        j = np.searchsorted(tk, self.t)
        above, below = tk[np.minimum(j, tk.size - 1)], tk[np.maximum(j - 1, 0)]
        return np.minimum(np.abs(above - self.t), np.abs(below - self.t)) <= 1e-9

    def certificate_values(self, key: str = "auto") -> tuple[str, Array, Array] | None:
        """The certificate's value at every decision, for a figure: ``(key, t, values)``
        with NaN where a decision does not carry it.  ``key`` "auto" takes the first of
        ``V`` (the Lyapunov function of Chapter 2's triggers), ``gauge`` (Psi_S of
        Algorithm 3.2) and ``cost`` (the optimal cost J*) that some decision carries; None
        when no decision carries it."""
        certs = [d.get("certificate") or {} for d in self.decisions]
        keys = _CERTIFICATE_VALUES if key == "auto" else (key,)
        for k in keys:
            if any(_is_number(c.get(k)) for c in certs):
                t = np.array([float(d["t"]) for d in self.decisions])
                v = np.array([float(c[k]) if _is_number(c.get(k)) else np.nan for c in certs])
                return k, t, v
        return None

    def plot(self, path: str | os.PathLike[str] | None = None, *,
             states: Sequence[int] | None = None, inputs: bool = True,
             certificate: str | None = "auto", title: str | None = None) -> Any:
        """A figure of the run: its states, its inputs, the certificate's value at every
        decision (``certificate``: a key of the certificates, "auto" for the first of V,
        gauge and cost, None for no panel) and the transmission instants in a strip under
        them (:func:`apmpc.plotting.plot_comparison`).

        Returns the matplotlib Figure; with ``path``, written there too (the suffix gives
        the format).  matplotlib is loaded on the first call.
        """
        # the one import upwards, at call time, declared in pyproject.toml's layers contract
        # (ignore_imports): the figure belongs to the plotting layer, the method to the result
        from ..plotting.runs import run_figure as plot_run
        return plot_run(self, path, states=states, inputs=inputs, certificate=certificate,
                        title=title)

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "strategy": self.strategy,
            "metrics": self.metrics,
            "decisions": self.decisions,
            "trajectory": {"t": self.t.tolist(), "x": self.x.tolist(), "u": self.u.tolist(),
                           **({} if self.violation is None
                              else {"violation": self.violation.tolist()})},
            "report_times": self.report_times,
            "ledger": self.ledger.as_dict(),
            "terminal": self.terminal,
            "constants": self.constants,
            "failures": self.failures,
            "settings": self.settings,
            "completed": self.completed,
            "interrupted": self.interrupted,
            "warnings": self.warnings,
            **({} if self.estimates is None else {"estimation": {
                "t": self.estimates["t"].tolist(),
                "x_hat": self.estimates["x_hat"].tolist()}}),
        }

    def to_json(self, path: str | None = None, *, indent: int | None = 1) -> str:
        """The result as JSON (written whole to ``path`` when given); non-finite numbers are
        written as null (docs/design.md, "JSON encoding")."""
        text = dumps(self.to_dict(), indent=indent)
        if path is not None:
            write_text_atomic(path, text)
        return text

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], *, source: str | None = None) -> Result:
        """The run result that :meth:`to_dict` gave ``data`` (or its JSON, parsed): the inverse
        of :meth:`to_dict`.

        The trajectory (``t``, ``x``, ``u`` and, with soft rows, ``violation``) becomes numpy
        float arrays: ``x`` of shape (samples, n) and ``u`` of shape (samples, m), also with 0
        samples (n and m are then taken from ``settings.state_names`` / ``input_names``, else
        ``settings.x0``, the decisions' ``x`` and ``terminal.K``).  The ``ledger`` becomes a
        :class:`~apmpc.loop.ledger.Ledger`.  Everything else is kept as it is: a ``null``
        (None) metric stays None ("not reached / not finite", as :meth:`to_json` wrote it);
        ``null`` in the trajectory reads as NaN (JSON has no inf or NaN: which non-finite
        value it was is not recorded), and is written as ``null`` again.  So
        ``Result.from_dict(json.loads(r.to_json())).to_json() == r.to_json()``, and
        ``.to_dict() == r.to_dict()`` for every run whose trajectory is finite.  The result
        shares no list or table with ``data`` (it is copied).

        ``terminal``, ``constants``, ``settings``, ``failures``, ``warnings``, ``completed``
        and ``interrupted`` may be absent (files of older versions): they take their default
        values, as do ledger counts.  Other top-level keys are ignored.

        Raises
        ------
        InputError
            ``data`` is not a run result: the message names ``source`` (a file name) and the
            missing or malformed key (e.g. ``trajectory.x``).
        """
        if not isinstance(data, Mapping):
            return _result_from_dict(data, "<run result>" if source is None else source)
        # a copy: the tables of a to_dict() are those of the result it came from
        return _result_from_dict(copy.deepcopy(dict(data)),
                                 "<run result>" if source is None else source)

    @classmethod
    def from_json(cls, path_or_text: str | os.PathLike[str]) -> Result:
        """A run result saved by :meth:`to_json` (or ``apmpc run --json``): from a file, or
        from JSON text (a ``str`` that starts with ``{`` or ``[``; a path otherwise).  See
        :meth:`from_dict` for what comes back and how non-finite numbers (written as ``null``)
        read.

        Raises
        ------
        InputError
            The file cannot be read, is not JSON, or is not a run result (one line naming the
            file and the key at fault).
        """
        if isinstance(path_or_text, Mapping):
            raise InputError("expected a file or JSON text, got a dict (a parsed result is read "
                             "by Result.from_dict)", key="path_or_text", source="argument")
        if isinstance(path_or_text, str) and path_or_text.lstrip().startswith(("{", "[")):
            source, text = "<json text>", path_or_text
        else:
            source = file_path(path_or_text, "path_or_text")
            try:
                text = Path(source).read_text(encoding="utf-8")
            except FileNotFoundError:
                raise InputError("no such file", source=source) from None
            except IsADirectoryError:
                raise InputError("is a directory; expected a run result (JSON file)",
                                 source=source) from None
            except UnicodeDecodeError as exc:
                raise InputError(f"not JSON: not UTF-8 text (byte {exc.start})",
                                 source=source) from None
            except OSError as exc:
                raise InputError(f"cannot read: {exc.strerror or exc}", source=source) from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputError(f"not JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})",
                             source=source) from None
        except RecursionError:
            raise InputError("not JSON: nested too deeply", source=source) from None
        return _result_from_dict(data, source)

    def to_control_timeresponse(self) -> Any:
        """The trajectory as a python-control ``TimeResponseData`` (what its simulations
        return): ``time`` t, ``states`` x, ``outputs`` x (the run records the state: y = x),
        ``inputs`` u (u[j] is applied from t[j] on), labelled with the run's state and input
        names (:meth:`names`: a ``control.StateSpace``'s labels when the plant came from one)
        and named after the scenario.  python-control is imported here only.

        Raises
        ------
        InputError
            When python-control is not installed.
        """
        try:
            import control
        except ImportError:
            raise InputError("Result.to_control_timeresponse needs python-control "
                             "(pip install control)", key="control") from None
        states, inputs = self.names()
        return control.TimeResponseData(
            self.t, self.x.T, states=self.x.T, inputs=self.u.T, output_labels=states,
            state_labels=states, input_labels=inputs, sysname=self.scenario,
            title=f"{self.strategy}: {self.scenario}")


@dataclass(frozen=True, eq=False)
class RunRecord:
    """What a run recorded, from which :func:`build_result` makes its :class:`Result`: the
    simulator's loop (:class:`apmpc.loop.simulation.ClosedLoop`), or the logs of a run over a
    real network (:func:`apmpc.net.log.summarize`).

    Attributes
    ----------
    scenario, strategy : str
        The run's and the strategy's names.
    t, x, u : ndarray
        The sampled trajectory (u[j] applied from t[j] on); ``cost`` its recorded cost.
    report_times : list of float
        Every instant the plant reported.
    duration, radius : float
        The run's end and the convergence radius.
    bounds : dict
        ``u_min``, ``u_max``, ``x_min``, ``x_max`` of the constraint-violation metric.
    decisions, solve_times, ledger, failures
        The controller's decisions (as dicts), the OCP solve times, the message counts and the
        failures.
    terminal, inside
        The terminal set about the origin (its dict, its membership test; None: none).
    constants, settings : dict
        The strategy's constants and the run's settings.
    completed, interrupted : bool
        The run reached its end; it was stopped by Ctrl-C or SIGTERM.
    warnings : list of str, optional
        The strategy's warnings.
    target, inside_at : optional
        Measure the convergence metrics against a setpoint x_s(t) and its terminal set
        (:func:`apmpc.loop.metrics.compute_metrics`; None: the origin and ``inside``).
    soft : SoftRows, optional
        Records the violation of soft state rows.
    estimation, estimates : dict, optional
        Output feedback: ``metrics.estimation``, and the estimate at the sensor samples.
    assumptions : dict, optional
        A run over a real network: the plant's :class:`~apmpc.loop.watch.AssumptionWatch`
        summary (``metrics.assumptions``).
    """

    scenario: str
    strategy: str
    t: Array
    x: Array
    u: Array
    cost: float
    report_times: list[float]
    duration: float
    radius: float
    bounds: dict[str, Any]
    decisions: list[dict[str, Any]]
    solve_times: list[float]
    ledger: Ledger
    failures: list[dict[str, Any]]
    terminal: dict[str, Any] | None
    inside: Callable[[Array], Any] | None
    constants: dict[str, Any]
    settings: dict[str, Any]
    completed: bool
    warnings: list[str] | None = None
    interrupted: bool = False
    target: Target | None = None
    inside_at: Callable[[float, Array], bool | None] | None = None
    soft: SoftRows | None = None
    estimation: dict[str, Any] | None = None
    estimates: dict[str, Array] | None = None
    assumptions: dict[str, Any] | None = None


_T = TypeVar("_T")


def _clean(value: _T) -> _T:
    """:func:`~apmpc._json.sanitize`, which keeps the kind of ``value`` (a dict, a list)."""
    return cast(_T, sanitize(value))


def build_result(record: RunRecord) -> Result:
    """A :class:`Result` with its metrics, from what a run recorded (:class:`RunRecord`)."""
    r = record
    decision_times = [d["decision_time"] for d in r.decisions if d.get("failure") is None]
    metrics = compute_metrics(t=r.t, x=r.x, u=r.u, cost=r.cost, report_times=r.report_times,
                              duration=r.duration, radius=r.radius, bounds=r.bounds,
                              decision_times=decision_times, solve_times=r.solve_times,
                              ledger=r.ledger.as_dict(), inside_terminal=r.inside,
                              target=r.target, inside_at=r.inside_at, soft=r.soft)
    checks = theorem_counts(d.get("certificate", {}) for d in r.decisions)
    if checks is not None:
        metrics["theorem_checks"] = checks
    if r.estimation is not None:
        metrics["estimation"] = r.estimation
    if r.assumptions is not None:
        metrics["assumptions"] = r.assumptions
    return Result(
        scenario=r.scenario, strategy=r.strategy, metrics=_clean(metrics),
        decisions=_clean(r.decisions), t=r.t, x=r.x, u=r.u,
        report_times=list(r.report_times), ledger=r.ledger, failures=_clean(r.failures),
        terminal=_clean(r.terminal), constants=_clean(r.constants),
        settings=_clean(r.settings), completed=r.completed, warnings=list(r.warnings or []),
        interrupted=r.interrupted, violation=None if r.soft is None else r.soft.violation(r.x),
        estimates=r.estimates)


#: The frames' columns that a state or input name may not take (:meth:`Result.names`).
_FIXED = frozenset({"t", "transmission", "mode", "violation"})
#: The certificate values :meth:`Result.certificate_values` looks for, in this order.
_CERTIFICATE_VALUES = ("V", "gauge", "cost")


def _names(given: Any, count: int, letter: str, taken: set[str] | frozenset[str]
           ) -> list[str]:
    if (isinstance(given, list) and len(given) == count
            and all(isinstance(g, str) and g for g in given)
            and len(set(given)) == count and not set(given) & taken):
        return list(given)
    return [f"{letter}{i + 1}" for i in range(count)]


def _is_scalar(v: Any) -> bool:
    return v is None or isinstance(v, str | bool | int | float)


def _flat_scalars(table: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """The scalar leaves of a nested table under dotted keys (lists left out)."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, Mapping):
            out |= _flat_scalars(v, f"{prefix}{k}.")
        elif _is_scalar(v):
            out[f"{prefix}{k}"] = v
    return out


def _modes_at(t: Array, decisions: Sequence[Mapping[str, Any]]) -> list[Any]:
    """The mode of the last decision at or before every t (None before the first)."""
    times = np.array([float(d["t"]) for d in decisions])
    modes = [d.get("mode") for d in decisions]
    k = np.searchsorted(times, t + 1e-9, side="right") - 1
    return [modes[j] if j >= 0 else None for j in k]


#: The keys of a run result that :meth:`Result.from_dict` requires; the others default.
_REQUIRED = ("scenario", "strategy", "metrics", "decisions", "trajectory", "report_times",
             "ledger")
_NOT_A_RESULT = "(not a run result: apmpc run --json writes one)"


def _result_from_dict(data: Any, source: str) -> Result:
    def bad(key: str | None, message: str) -> InputError:
        return InputError(message, key=key, source=source)

    if not isinstance(data, Mapping):
        raise bad(None, f"expected a JSON object (a run result), got {_kind(data)}")
    for key in _REQUIRED:
        if key not in data:
            raise bad(key, f"missing {_NOT_A_RESULT}")

    def typed(key: str, kinds: type | tuple[type, ...], what: str, default: Any = None,
              required: bool = False) -> Any:
        if key not in data and not required:
            return default
        value = data[key]
        if not isinstance(value, kinds):
            raise bad(key, f"expected {what}, got {_kind(value)}")
        return value

    scenario = typed("scenario", str, "a string", required=True)
    strategy = typed("strategy", str, "a string", required=True)
    metrics = typed("metrics", dict, "a table of metrics", required=True)
    decisions = typed("decisions", list, "a list of decisions", required=True)
    if not all(isinstance(d, dict) for d in decisions):
        raise bad("decisions", "expected a list of tables (one per decision)")
    report_times = _floats(typed("report_times", list, "a list of times", required=True),
                           "report_times", bad)
    terminal = typed("terminal", (dict, type(None)), "a table or null")
    constants = typed("constants", dict, "a table", {})
    settings = typed("settings", dict, "a table", {})
    failures = typed("failures", list, "a list of failures", [])
    if not all(isinstance(f, dict) for f in failures):
        raise bad("failures", "expected a list of tables (t, reason, fallback)")
    warnings = typed("warnings", list, "a list of strings", [])
    if not all(isinstance(w, str) for w in warnings):
        raise bad("warnings", "expected a list of strings")
    completed = typed("completed", bool, "true or false", True)
    interrupted = typed("interrupted", bool, "true or false", False)
    ledger = _ledger(typed("ledger", dict, "a table of counts", required=True), bad)

    traj = typed("trajectory", dict, "a table with t, x and u", required=True)
    for key in ("t", "x", "u"):
        if key not in traj:
            raise bad(f"trajectory.{key}", f"missing {_NOT_A_RESULT}")
    t = np.asarray(_floats(traj["t"], "trajectory.t", bad, none=math.nan), float)
    n, m = _dimensions(settings, decisions, terminal)
    x = _rows(traj["x"], "trajectory.x", n, bad)
    u = _rows(traj["u"], "trajectory.u", m, bad)
    violation = None
    if traj.get("violation") is not None:
        violation = np.asarray(_floats(traj["violation"], "trajectory.violation", bad,
                                       none=math.nan), float)
    for key, arr in (("x", x), ("u", u), ("violation", violation)):
        if arr is not None and arr.shape[0] != t.size:
            raise bad(f"trajectory.{key}", f"has {arr.shape[0]} samples but trajectory.t has "
                      f"{t.size}")
    estimates = None
    est = typed("estimation", (dict, type(None)), "a table with t and x_hat")
    if est is not None:
        for key in ("t", "x_hat"):
            if key not in est:
                raise bad(f"estimation.{key}", f"missing {_NOT_A_RESULT}")
        te = np.asarray(_floats(est["t"], "estimation.t", bad, none=math.nan), float)
        xe = _rows(est["x_hat"], "estimation.x_hat", n, bad)
        if xe.shape[0] != te.size:
            raise bad("estimation.x_hat", f"has {xe.shape[0]} samples but estimation.t has "
                      f"{te.size}")
        estimates = {"t": te, "x_hat": xe}
    return Result(scenario=scenario, strategy=strategy, metrics=metrics, decisions=decisions,
                  t=t, x=x, u=u, report_times=report_times, ledger=ledger, failures=failures,
                  terminal=terminal, constants=constants, settings=settings,
                  completed=completed, warnings=warnings, interrupted=interrupted,
                  violation=violation, estimates=estimates)


def _kind(value: Any) -> str:
    """What a JSON value is, in words (for messages)."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return f"{str(value).lower()}"
    if isinstance(value, int | float):
        return f"the number {value!r}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    if isinstance(value, list):
        return f"a list of {len(value)}"
    if isinstance(value, dict):
        return "a table"
    return type(value).__name__


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _floats(value: Any, key: str, bad: Callable[[str, str], InputError],
            none: float | None = None) -> list[Any]:
    """A list of numbers (JSON ``null``: ``none``; kept as None when ``none`` is None)."""
    if not isinstance(value, list):
        raise bad(key, f"expected a list of numbers, got {_kind(value)}")
    out: list[Any] = []
    for j, v in enumerate(value):
        if v is None:
            out.append(none)
        elif _is_number(v):
            out.append(v)
        else:
            raise bad(key, f"entry {j}: expected a number, got {_kind(v)}")
    return out


def _rows(value: Any, key: str, width: int | None, bad: Callable[[str, str], InputError]
          ) -> Array:
    """A list of rows of numbers as a (rows, width) float array (``null``: NaN)."""
    if not isinstance(value, list):
        raise bad(key, f"expected a list of rows of numbers, got {_kind(value)}")
    rows = []
    for j, row in enumerate(value):
        if not isinstance(row, list):
            raise bad(key, f"row {j}: expected a list of numbers, got {_kind(row)}")
        rows.append(_floats(row, f"{key}[{j}]", bad, none=math.nan))
    if not rows:
        return np.zeros((0, width or 0))
    lengths = {len(r) for r in rows}
    if len(lengths) > 1:
        raise bad(key, f"rows of different lengths ({', '.join(map(str, sorted(lengths)))})")
    return np.array(rows, float).reshape(len(rows), lengths.pop())


def _dimensions(settings: dict[str, Any], decisions: list[dict[str, Any]],
                terminal: dict[str, Any] | None) -> tuple[int | None, int | None]:
    """n and m of a run as its result records them elsewhere than in the trajectory (for a
    trajectory of 0 samples)."""
    n = m = None
    if isinstance(settings.get("state_names"), list):
        n = len(settings["state_names"])
    elif isinstance(settings.get("x0"), list):
        n = len(settings["x0"])
    elif decisions and isinstance(decisions[0].get("x"), list):
        n = len(decisions[0]["x"])
    if isinstance(settings.get("input_names"), list):
        m = len(settings["input_names"])
    elif terminal is not None and isinstance(terminal.get("K"), list):
        m = len(terminal["K"])
    return n, m


def _ledger(value: dict[str, Any], bad: Callable[[str, str], InputError]) -> Ledger:
    """The ledger's counts (a count that is absent is 0: files of older versions; a count
    :class:`Ledger` does not know is refused)."""
    known = [f.name for f in fields(Ledger)]
    counts = {}
    for key, v in value.items():
        if key not in known:
            raise bad(f"ledger.{key}", f"unknown count; expected some of {', '.join(known)}")
        if not isinstance(v, int) or isinstance(v, bool):
            raise bad(f"ledger.{key}", f"expected a whole number, got {_kind(v)}")
        counts[key] = v
    return Ledger(**counts)
