"""One direction of the network between plant and controller: ideal, delayed, lossy, bursty,
replayed from a trace, with or without reordering, with a computation delay.

A :class:`Channel` decides, for each message handed to it, whether it is lost and when it
arrives:

* **loss**: Bernoulli with probability ``loss`` (``loss_model = "bernoulli"``, the default), or
  the bursty two-state Gilbert-Elliott chain (``loss_model = "gilbert-elliott"``);
* **delay**: a constant, or drawn uniformly from ``[d_min, d_max]`` for each message;
* or both from a **trace** (a CSV file of ``time, delay, lost`` rows) replayed exactly;
* **reordering**: with ``reorder = False`` a message never overtakes an earlier one;
* **computation delay** (downlink): the time between a report's arrival at the controller and
  its packet's departure, :meth:`Channel.departure`.

It is seeded, so a run is reproducible (except ``compute_delay = "measured"``, which takes the
wall time of each decision); the two directions get independent streams.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from .._validation import boolean, choice, in_interval, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError
from .protocol import TIME_TOLERANCE

LOSS_MODELS = ("bernoulli", "gilbert-elliott")
"""The values of ``loss_model``."""
TRACE_COLUMNS = ("time", "delay", "lost")
"""The columns of a trace file (its header row names them, in any order)."""
MAX_TRACE_BYTES = 64 * 2**20
"""Largest trace file read."""
MEASURED = "measured"
"""``compute_delay = "measured"``: the decision's wall time, times ``compute_scale``."""
_TRUE, _FALSE = ("1", "true"), ("0", "false")


class Trace:
    """A delay-and-loss trace: rows ``(time, delay, lost)``, times strictly increasing.

    A message sent at ``t`` takes the row with the largest ``time <= t`` (to within
    :data:`~apmpc.loop.protocol.TIME_TOLERANCE`); a message sent before the first row takes
    the first row, one sent after the last row the last row.

    Parameters
    ----------
    time, delay : array_like
        Send times and delays (seconds of scenario time); the delay of a lost row may be NaN.
    lost : array_like of bool
        Whether a message sent in that row's span is lost.
    path : str, optional
        The file the rows came from (for :meth:`describe`).
    sha256 : str, optional
        The file's SHA-256 (for :meth:`describe`).
    """

    def __init__(self, time: Any, delay: Any, lost: Any, *, path: str | None = None,
                 sha256: str | None = None):
        self.time = np.asarray(time, float)
        self.delay = np.asarray(delay, float)
        self.lost = np.asarray(lost, bool)
        self.path, self.sha256 = path, sha256
        kept = self.delay[~self.lost]
        self.delay_min = float(kept.min()) if kept.size else 0.0
        self.delay_max = float(kept.max()) if kept.size else 0.0

    def __len__(self) -> int:
        return int(self.time.size)

    def row(self, t: float) -> int:
        """The index of the row a message sent at ``t`` takes."""
        i = int(np.searchsorted(self.time, t + TIME_TOLERANCE, side="right")) - 1
        return max(i, 0)

    @property
    def can_lose(self) -> bool:
        return bool(self.lost.any())

    def describe(self) -> dict[str, Any]:
        return {"trace": self.path if self.path is not None else "<rows>",
                "trace_rows": len(self), "trace_sha256": self.sha256}

    @classmethod
    def from_rows(cls, rows: Any) -> Trace:
        """A trace from a sequence of ``(time, delay, lost)`` rows (validated like a file)."""
        try:
            table = [list(r) for r in rows]
        except TypeError:
            raise InputError("expected a file name or a sequence of (time, delay, lost) rows",
                             key="trace") from None
        cells = [(None, ["time", "delay", "lost"]),
                 *[(None, [_cell(v) for v in r]) for r in table]]
        return _parse(cells, "trace rows", None, None)

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> Trace:
        """Read and validate a trace file (CSV with the header ``time, delay, lost``).

        Raises
        ------
        InputError
            With ``key = "trace"`` and a one-line message naming the file, the row (and its
            line) and the column at fault.
        """
        p = Path(path)
        name = str(p)
        if not p.is_file():
            raise InputError(f"trace file {name!r} not found" if not p.exists() else
                             f"trace {name!r} is not a regular file", key="trace")
        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read the trace file {name!r}: {exc.strerror}",
                             key="trace") from None
        if len(raw) > MAX_TRACE_BYTES:
            raise InputError(f"trace file {name!r} is {len(raw)} bytes; at most "
                             f"{MAX_TRACE_BYTES} are read", key="trace")
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputError(f"trace file {name!r} is not UTF-8 text (byte {exc.start})",
                             key="trace") from None
        if "\x00" in text:
            raise InputError(f"trace file {name!r} contains NUL bytes; a trace is CSV text",
                             key="trace")
        reader = csv.reader(io.StringIO(text, newline=""))
        cells: list[tuple[int | None, list[str]]] = []
        try:
            for r in reader:
                cells.append((reader.line_num, r))
        except csv.Error as exc:
            raise InputError(f"trace file {name!r}, line {reader.line_num}: not valid CSV "
                             f"({exc})", key="trace") from None
        return _parse(cells, f"trace file {name!r}", name, hashlib.sha256(raw).hexdigest())


def _cell(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    return str(v)


def _parse(cells: list[tuple[int | None, list[str]]], where: str, path: str | None,
           sha256: str | None) -> Trace:
    """The rows of a trace, validated: ``cells`` are ``(line, [cell, ...])``, the header first
    (``line`` is the line of the file, None for rows given in Python); blank rows are
    skipped."""
    numbered = [(line, row) for line, row in cells if any(s.strip() for s in row)]
    if not numbered:
        raise InputError(f"{where} is empty; expected a header row time, delay, lost and at "
                         "least one row", key="trace")
    line, header = numbered[0]
    head = where if line is None else f"{where}, line {line}"
    names = [s.strip().lower() for s in header]
    for name in names:
        if name not in TRACE_COLUMNS:
            hint = (" (the first row must be the header time, delay, lost)"
                    if _is_number(name) else "")
            raise InputError(f"{head}: unknown column {name!r} in the header; "
                             f"expected the columns {', '.join(TRACE_COLUMNS)}{hint}",
                             key="trace")
    for name in TRACE_COLUMNS:
        if names.count(name) != 1:
            what = "is missing from" if name not in names else "appears twice in"
            raise InputError(f"{head}: column {name!r} {what} the header; "
                             f"expected the columns {', '.join(TRACE_COLUMNS)}", key="trace")
    col = {name: names.index(name) for name in TRACE_COLUMNS}
    rows = numbered[1:]
    if not rows:
        raise InputError(f"{where} has a header but no rows", key="trace")
    n = len(rows)
    time, delay, lost = np.empty(n), np.empty(n), np.zeros(n, bool)
    for i, (line, row) in enumerate(rows):
        at = f"{where}, row {i + 1}" + ("" if line is None else f" (line {line})")
        if len(row) != len(names):
            raise InputError(f"{at}: expected {len(names)} columns, got {len(row)}",
                             key="trace")
        flag = row[col["lost"]].strip().lower()
        if flag not in _TRUE + _FALSE:
            raise InputError(f"{at}, column 'lost': expected 0, 1, true or false, got "
                             f"{row[col['lost']]!r}", key="trace")
        lost[i] = flag in _TRUE
        t = _number(row[col["time"]], f"{at}, column 'time'")
        if t < 0:
            raise InputError(f"{at}, column 'time': expected a time >= 0 (a run starts at "
                             f"t = 0), got {t:g}", key="trace")
        if i > 0 and not t > time[i - 1]:
            raise InputError(f"{at}, column 'time': times must increase strictly, but {t:g} "
                             f"follows {time[i - 1]:g}", key="trace")
        time[i] = t
        text = row[col["delay"]].strip()
        if not text and lost[i]:
            delay[i] = math.nan              # the delay of a lost message does not matter
            continue
        d = _number(text, f"{at}, column 'delay'")
        if d < 0:
            raise InputError(f"{at}, column 'delay': expected a number >= 0, got {d:g}",
                             key="trace")
        delay[i] = d
    if lost.all():
        raise InputError(f"{where}: every row is lost; a trace must deliver some messages",
                         key="trace")
    return Trace(time, delay, lost, path=path, sha256=sha256)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _number(text: str, at: str) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise InputError(f"{at}: expected a number, got {text!r}", key="trace") from None
    if not math.isfinite(v):
        raise InputError(f"{at}: expected a finite number, got {text!r}", key="trace")
    return v


class Channel:
    """A unidirectional channel.

    Parameters
    ----------
    delay : float or (float, float), optional
        A constant delay, or the bounds ``[d_min, d_max]`` of a delay drawn uniformly and
        independently for each message (default 0).  Not with ``trace``.
    loss : float, optional
        ``loss_model = "bernoulli"``: probability in [0, 1) that a message is lost (default 0).
    seed : int
        Seed of the channel's random stream (the loss draws, the Gilbert-Elliott chain and the
        random delays).
    loss_model : {"bernoulli", "gilbert-elliott"}, optional
        Independent losses (default), or the Gilbert-Elliott chain: a good (G) and a bad (B)
        state, advanced once per message (first the transition, then the loss draw in the new
        state), starting in G.
    p_gb, p_bg : float
        Gilbert-Elliott: probabilities in [0, 1] of the transitions G -> B and B -> G per
        message (both required).
    loss_good, loss_bad : float
        Gilbert-Elliott: loss probability in G, in [0, 1) (default 0), and in B, in [0, 1]
        (default 1, Gilbert's model; then p_bg > 0 unless p_gb = 0).
    trace : str, path or sequence of rows, optional
        A CSV file with the header row ``time, delay, lost`` in any order (``lost``: 0/1 or
        true/false; the delay of a lost row may be empty; a relative path starts from the
        current directory, in a scenario from the scenario file's), or the rows themselves.
        A message sent at ``t`` takes the row with the largest time <= t (before the first
        row: the first row), and its delay and loss exactly.  Times must increase strictly;
        at least one row must be delivered.  Replaces ``delay``, ``loss`` and ``loss_model``.
    reorder : bool
        True (default): each message is delayed independently, so a later message may
        overtake an earlier one (a random delay reorders).  False: a message never arrives
        before one sent earlier on this channel (its arrival is the later of its own and the
        previous arrival).
    compute_delay : float or "measured"
        The time between a report's arrival at the controller and its packet's departure on
        this (downlink) channel, :meth:`departure`: a number >= 0 (default 0), or
        ``"measured"``: ``compute_scale`` times the wall time of the strategy's decision (not
        reproducible bit for bit; its worst case is unknown in advance).  The simulator
        applies it on the downlink only.
    compute_scale : float, optional
        ``compute_delay = "measured"``: seconds of scenario time per second of wall time
        (default 1).

    Attributes
    ----------
    transit_min, transit_max : float
        Bounds of the transit delay (of the trace's delivered rows for a trace).
    delay_min, delay_max : float
        Bounds of the whole delay from the moment a message is handed to the channel (for the
        downlink, its report's arrival at the controller) to its arrival: transit plus a
        numeric ``compute_delay``.  A ``"measured"`` computation delay is not included
        (:attr:`delay_bounded` is then False): the retransmission timeout and the strategies'
        default tau_d, which are derived from ``delay_max``, do not cover it.
    """

    def __init__(self, delay: float | Sequence[float] | None = None, loss: float | None = None,
                 seed: int = 0, *, loss_model: str | None = None, p_gb: float | None = None,
                 p_bg: float | None = None, loss_good: float | None = None,
                 loss_bad: float | None = None,
                 trace: str | os.PathLike[str] | Sequence[Sequence[Any]] | None = None,
                 reorder: bool = True, compute_delay: float | str = 0.0,
                 compute_scale: float | None = None):
        self.seed = seed_value(seed, "seed")
        self.reorder = boolean(reorder, "reorder")
        self.trace: Trace | None = None
        if trace is not None:
            for key, value in (("delay", delay), ("loss", loss), ("loss_model", loss_model),
                               ("p_gb", p_gb), ("p_bg", p_bg), ("loss_good", loss_good),
                               ("loss_bad", loss_bad)):
                if value is not None:
                    raise InputError("the trace gives every message's delay and loss; leave "
                                     f"{key} out", key=key)
            if isinstance(trace, str | os.PathLike):
                self.trace = Trace.read(trace)
            else:
                self.trace = Trace.from_rows(trace)
            lo, hi = self.trace.delay_min, self.trace.delay_max
        else:
            lo, hi = _delay_bounds(0.0 if delay is None else delay)
        self.transit_min, self.transit_max = lo, hi
        self.loss_model = "bernoulli" if loss_model is None else choice(
            loss_model, "loss_model", LOSS_MODELS)
        self._ge_parameters(loss, p_gb, p_bg, loss_good, loss_bad)
        self.compute_delay, self.compute_scale = _compute(compute_delay, compute_scale)
        self.reset()

    def reset(self) -> None:
        """Start the channel's random stream again from its seed (the Gilbert-Elliott chain in
        G, no message in flight): every run on the channel draws the same losses and delays,
        whatever ran on it before.  :func:`apmpc.simulate` resets the channels it is given."""
        self._rng = np.random.default_rng(self.seed)
        self._bad = False                     # the Gilbert-Elliott chain starts in G
        self._last_arrival = -math.inf

    def _ge_parameters(self, loss: float | None, p_gb: float | None, p_bg: float | None,
                       loss_good: float | None, loss_bad: float | None) -> None:
        ge = {"p_gb": p_gb, "p_bg": p_bg, "loss_good": loss_good, "loss_bad": loss_bad}
        self.p_gb = self.p_bg = self.loss_good = self.loss_bad = 0.0
        if self.loss_model == "bernoulli":
            for key, value in ge.items():
                if value is not None:
                    raise InputError("is a parameter of loss_model = \"gilbert-elliott\" (the "
                                     "loss model is \"bernoulli\")", key=key)
            self.loss = in_interval(0.0 if loss is None else loss, "loss", 0.0, 1.0,
                                    closed="[)")
            return
        if loss is not None:
            raise InputError("is the probability of the Bernoulli model; loss_model = "
                             "\"gilbert-elliott\" takes loss_good and loss_bad", key="loss")
        self.loss = 0.0
        for key in ("p_gb", "p_bg"):
            if ge[key] is None:
                raise InputError("is required by loss_model = \"gilbert-elliott\"", key=key)
        self.p_gb = in_interval(p_gb, "p_gb", 0.0, 1.0, closed="[]")
        self.p_bg = in_interval(p_bg, "p_bg", 0.0, 1.0, closed="[]")
        self.loss_good = in_interval(0.0 if loss_good is None else loss_good, "loss_good",
                                     0.0, 1.0, closed="[)")
        self.loss_bad = in_interval(1.0 if loss_bad is None else loss_bad, "loss_bad",
                                    0.0, 1.0, closed="[]")
        if self.loss_bad == 1.0 and self.p_gb > 0 and self.p_bg == 0:
            raise InputError("is 0 with loss_bad = 1: the chain would stay in the bad state and "
                             "lose every message from then on; give p_bg > 0", key="p_bg")

    # ---- what the channel guarantees -----------------------------------------------------
    @property
    def delay_min(self) -> float:
        """Least delay from hand-over to arrival (transit plus a numeric compute delay)."""
        return self.transit_min + self._compute_fixed

    @property
    def delay_max(self) -> float:
        """Worst delay from hand-over to arrival (transit plus a numeric compute delay; a
        ``"measured"`` compute delay is unknown in advance and not included)."""
        return self.transit_max + self._compute_fixed

    @property
    def delay_bounded(self) -> bool:
        """Whether :attr:`delay_max` bounds every delay (False with a measured compute
        delay)."""
        return self.compute_delay != MEASURED

    @property
    def _compute_fixed(self) -> float:
        return 0.0 if self.compute_delay == MEASURED else float(self.compute_delay)

    @property
    def can_lose(self) -> bool:
        """Whether a message can be lost."""
        if self.trace is not None:
            return self.trace.can_lose
        if self.loss_model == "bernoulli":
            return self.loss > 0
        return self.loss_good > 0 or (self.p_gb > 0 and self.loss_bad > 0)

    @property
    def is_ideal(self) -> bool:
        """No delay (transit or computation) and no loss."""
        return self.delay_max == 0.0 and self.delay_bounded and not self.can_lose

    @property
    def stationary_loss(self) -> float | None:
        """Long-run fraction of messages lost.

        Bernoulli: ``loss``.  Gilbert-Elliott: ``pi_B loss_bad + pi_G loss_good`` with the
        stationary probabilities ``pi_B = p_gb / (p_gb + p_bg)``, ``pi_G = 1 - pi_B`` (the
        chain starts in G, so ``pi_B = 0`` when ``p_gb = p_bg = 0``).  None for a trace (its
        loss rate depends on when messages are sent).
        """
        if self.trace is not None:
            return None
        if self.loss_model == "bernoulli":
            return self.loss
        pi_b = self.p_gb / (self.p_gb + self.p_bg) if self.p_gb > 0 else 0.0
        return pi_b * self.loss_bad + (1.0 - pi_b) * self.loss_good

    @property
    def mean_burst_length(self) -> float | None:
        """Gilbert-Elliott: mean number of consecutive messages spent in the bad state,
        ``1 / p_bg`` (its sojourn is geometric; inf when ``p_bg = 0``).  With ``loss_bad = 1``
        and ``loss_good = 0`` it is the mean length of a run of consecutive losses.  None for
        the other models."""
        if self.trace is not None or self.loss_model != "gilbert-elliott":
            return None
        return 1.0 / self.p_bg if self.p_bg > 0 else math.inf

    # ---- one message ---------------------------------------------------------------------
    def departure(self, t_arrival: float, decision_wall_time: float = 0.0) -> float:
        """When the packet answering a report that reached the controller at ``t_arrival``
        leaves on this channel: ``t_arrival + compute_delay``, or with ``"measured"``
        ``t_arrival + compute_scale * decision_wall_time`` (the wall time of the strategy's
        decision, in seconds)."""
        if self.compute_delay == MEASURED:
            return t_arrival + self.compute_scale * max(float(decision_wall_time), 0.0)
        if self.compute_delay == 0.0:
            return t_arrival
        return t_arrival + float(self.compute_delay)

    def transmit(self, t_send: float) -> float | None:
        """Arrival time of a message sent at ``t_send``, or None if it is lost."""
        if self.trace is not None:
            i = self.trace.row(t_send)
            if self.trace.lost[i]:
                return None
            return self._arrive(t_send + float(self.trace.delay[i]))
        if self.loss_model == "bernoulli":
            lost = self.loss > 0 and self._rng.uniform() < self.loss
        else:
            flip = self._rng.random() < (self.p_bg if self._bad else self.p_gb)
            self._bad = self._bad != flip
            lost = bool(self._rng.random() < (self.loss_bad if self._bad else self.loss_good))
        if self.transit_max > self.transit_min:
            d = float(self._rng.uniform(self.transit_min, self.transit_max))
        else:
            d = self.transit_min
        return None if lost else self._arrive(t_send + d)

    def _arrive(self, t: float) -> float:
        if not self.reorder:
            t = max(t, self._last_arrival)
            self._last_arrival = t
        return t

    def describe(self) -> dict[str, Any]:
        """Every setting of the channel (recorded in a run's settings)."""
        out: dict[str, Any]
        if self.trace is not None:
            out = self.trace.describe()
        else:
            delay: float | list[float] = (self.transit_min
                                          if self.transit_min == self.transit_max
                                          else [self.transit_min, self.transit_max])
            out = {"delay": delay, "loss_model": self.loss_model}
            if self.loss_model == "bernoulli":
                out["loss"] = self.loss
            else:
                out.update(p_gb=self.p_gb, p_bg=self.p_bg, loss_good=self.loss_good,
                           loss_bad=self.loss_bad, stationary_loss=self.stationary_loss,
                           mean_burst_length=self.mean_burst_length)
        out.update(seed=self.seed, reorder=self.reorder, compute_delay=self.compute_delay)
        if self.compute_delay == MEASURED:
            out["compute_scale"] = self.compute_scale
        return out


def _delay_bounds(delay: float | Sequence[float]) -> tuple[float, float]:
    if isinstance(delay, list | tuple | np.ndarray):
        if len(delay) != 2:
            raise InputError("a random delay is given as [d_min, d_max]", key="delay")
        lo = positive_scalar(delay[0], "delay", allow_zero=True)
        hi = positive_scalar(delay[1], "delay", allow_zero=True)
        if hi < lo:
            raise InputError(f"[d_min, d_max] needs d_min <= d_max, got [{lo:g}, {hi:g}]",
                             key="delay")
        return lo, hi
    v = positive_scalar(delay, "delay", allow_zero=True)
    return v, v


def _compute(value: float | str, scale: float | None
             ) -> tuple[float | Literal["measured"], float]:
    """``compute_delay`` (a number >= 0 or "measured") and ``compute_scale``."""
    if isinstance(value, str):
        if value != MEASURED:
            raise InputError(f"expected a number >= 0 (seconds) or \"measured\", got {value!r}",
                             key="compute_delay")
        return MEASURED, (1.0 if scale is None else positive_scalar(scale, "compute_scale"))
    if scale is not None:
        raise InputError("scales a measured computation delay; it needs compute_delay = "
                         "\"measured\"", key="compute_scale")
    return positive_scalar(value, "compute_delay", allow_zero=True), 1.0


def ideal() -> Channel:
    """A channel with no delay and no loss."""
    return Channel()


def default_timeout(uplink: Channel, downlink: Channel, base_interval: float) -> float:
    """A report's retransmission timeout: one base interval, and at least twice the worst
    round trip (``uplink.delay_max + downlink.delay_max``: transit delays, a trace's worst
    delivered delay and a numeric computation delay; a measured computation delay is not
    known in advance and not covered)."""
    rtt = uplink.delay_max + downlink.delay_max
    return max(base_interval, 2.0 * rtt) if math.isfinite(base_interval) else 2.0 * rtt
