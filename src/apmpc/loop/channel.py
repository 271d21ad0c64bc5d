"""One direction of the network between plant and controller: ideal, delayed, lossy, bursty,
replayed from a trace, with or without reordering, with a computation delay.

A :class:`Channel` decides, for each message handed to it, whether it is lost and when it
arrives.  It composes

* a **loss model** (:class:`~apmpc.loop.channel_models.LossModel`): Bernoulli with
  probability ``loss`` (``loss_model = "bernoulli"``, the default), the bursty two-state
  Gilbert-Elliott chain (``"gilbert-elliott"``), a trace, or a plug-in's;
* a **delay model** (:class:`~apmpc.loop.channel_models.DelayModel`): a constant, drawn
  uniformly from ``[d_min, d_max]`` for each message, a trace, or a plug-in's;

(both registered in :data:`~apmpc.loop.channel_models.CHANNELS`), and adds

* **reordering**: with ``reorder = False`` a message never overtakes an earlier one;
* **computation delay** (downlink): the time between a report's arrival at the controller and
  its packet's departure, :meth:`Channel.departure`.

It is seeded, so a run is reproducible (except ``compute_delay = "measured"``, which takes the
wall time of each decision); the two directions get independent streams.
"""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np

from .._validation import boolean, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError
from .channel_models import DelayModel, LossModel, build_models
from .trace import Trace

__all__ = ["MEASURED", "Channel", "Trace", "default_timeout", "ideal"]

MEASURED: Literal["measured"] = "measured"
"""``compute_delay = "measured"``: the decision's wall time, times ``compute_scale``."""


class Channel:
    """A unidirectional channel: a loss model and a delay model on one seeded random stream,
    reordering, and a computation delay.

    Parameters
    ----------
    delay : float, (float, float) or DelayModel, optional
        A constant delay (default 0), the bounds ``[d_min, d_max]`` of a delay drawn uniformly
        and independently for each message, or a delay model.  Not with ``trace``.
    loss : float or LossModel, optional
        ``loss_model = "bernoulli"``: probability in [0, 1) that a message is lost (default 0);
        or a loss model.
    seed : int
        Seed of the channel's random stream (the loss draws, the Gilbert-Elliott chain and the
        random delays: for each message the loss model draws first, then the delay model).
    loss_model, delay_model : str, optional
        Names of registered models (:data:`~apmpc.loop.channel_models.CHANNELS`) built from
        ``loss`` / ``delay`` and ``parameters``.  By default ``"trace"`` when ``trace`` is
        given, else ``"bernoulli"``, and ``"uniform"`` for a pair ``delay``, else
        ``"constant"`` (:func:`~apmpc.loop.channel_models.build_models`).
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
    **parameters
        The other keys of the two models: Gilbert-Elliott's ``p_gb``, ``p_bg`` (required),
        ``loss_good`` (default 0) and ``loss_bad`` (default 1); the trace's ``trace`` (a CSV
        file with the header row ``time, delay, lost``, a relative path starting from the
        current directory, in a scenario from the scenario file's, or the rows themselves;
        it gives every message's delay and loss exactly); a plug-in model's own.

    Attributes
    ----------
    loss : LossModel
        The loss model.
    delay : DelayModel
        The delay model (the same object as ``loss`` for a trace).
    transit_min, transit_max : float
        Bounds of the transit delay (of the trace's delivered rows for a trace).
    delay_min, delay_max : float
        Bounds of the whole delay from the moment a message is handed to the channel (for the
        downlink, its report's arrival at the controller) to its arrival: transit plus a
        numeric ``compute_delay``.  A ``"measured"`` computation delay is not included
        (:attr:`delay_bounded` is then False): the retransmission timeout and the strategies'
        default tau_d, which are derived from ``delay_max``, do not cover it.
    """

    def __init__(self, delay: float | tuple[float, float] | list[float] | DelayModel | None = None,
                 loss: float | LossModel | None = None, seed: int = 0, *,
                 loss_model: str | None = None, delay_model: str | None = None,
                 reorder: bool = True, compute_delay: float | str = 0.0,
                 compute_scale: float | None = None, **parameters: Any):
        self.seed = seed_value(seed, "seed")
        self.reorder = boolean(reorder, "reorder")
        given = dict(parameters)
        if delay is not None and not isinstance(delay, DelayModel):
            given["delay"] = delay
        if loss is not None and not isinstance(loss, LossModel):
            given["loss"] = loss
        self.loss, self.delay = build_models(
            given, loss_model, delay_model, loss=loss if isinstance(loss, LossModel) else None,
            delay=delay if isinstance(delay, DelayModel) else None)
        self.transit_min, self.transit_max = self.delay.bounds
        self.compute_delay, self.compute_scale = _compute(compute_delay, compute_scale)
        self.reset()

    def reset(self) -> None:
        """Start the channel's random stream again from its seed (the models as before the
        first message, e.g. the Gilbert-Elliott chain in G; no message in flight): every run
        on the channel draws the same losses and delays, whatever ran on it before.
        :func:`apmpc.simulate` resets the channels it is given."""
        self._rng = np.random.default_rng(self.seed)
        self.loss.reset()
        self.delay.reset()
        self._last_arrival = -math.inf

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
        return self.loss.can_lose

    @property
    def is_ideal(self) -> bool:
        """No delay (transit or computation) and no loss."""
        return self.delay_max == 0.0 and self.delay_bounded and not self.can_lose

    @property
    def stationary_loss(self) -> float | None:
        """Long-run fraction of messages lost (:attr:`LossModel.stationary_loss
        <apmpc.loop.channel_models.LossModel.stationary_loss>`): Bernoulli: ``loss``;
        Gilbert-Elliott: ``pi_B loss_bad + pi_G loss_good``; None for a trace (its loss rate
        depends on when messages are sent)."""
        return self.loss.stationary_loss

    @property
    def mean_burst_length(self) -> float | None:
        """Gilbert-Elliott: mean number of consecutive messages spent in the bad state,
        ``1 / p_bg``; None for the other models."""
        return self.loss.mean_burst_length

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
        """Arrival time of a message sent at ``t_send``, or None if it is lost: the loss
        model draws, then the delay model (for a lost message too)."""
        lost = self.loss.lost(t_send, self._rng)
        d = self.delay.draw(t_send, self._rng)
        return None if lost else self._arrive(t_send + d)

    def _arrive(self, t: float) -> float:
        if not self.reorder:
            t = max(t, self._last_arrival)
            self._last_arrival = t
        return t

    def describe(self) -> dict[str, Any]:
        """Every setting of the channel (recorded in a run's settings)."""
        shared = id(self.delay) == id(self.loss)        # one model in both roles (a trace)
        out = {} if shared else self.delay.describe()
        out.update(self.loss.describe())
        out.update(seed=self.seed, reorder=self.reorder, compute_delay=self.compute_delay)
        if self.compute_delay == MEASURED:
            out["compute_scale"] = self.compute_scale
        return out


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
