"""One direction of the network between plant and controller: ideal, delayed, lossy.

A :class:`Channel` decides, for each message, whether it is lost (Bernoulli with probability
``loss``) and when it arrives (a constant delay, or one drawn uniformly from ``[d_min, d_max]``).
It is seeded, so a run is reproducible; the two directions get independent streams.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from .._validation import in_interval, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError


class Channel:
    """A unidirectional channel.

    Parameters
    ----------
    delay : float or (float, float)
        A constant delay, or the bounds of a uniformly distributed random delay.
    loss : float
        Probability in [0, 1) that a message is lost.
    seed : int
        Seed of the channel's random stream.
    """

    def __init__(self, delay: float | Sequence[float] = 0.0, loss: float = 0.0, seed: int = 0):
        if isinstance(delay, list | tuple | np.ndarray):
            if len(delay) != 2:
                raise InputError("a random delay is given as [d_min, d_max]", key="delay")
            lo = positive_scalar(delay[0], "delay", allow_zero=True)
            hi = positive_scalar(delay[1], "delay", allow_zero=True)
            if hi < lo:
                raise InputError(f"[d_min, d_max] needs d_min <= d_max, got [{lo:g}, {hi:g}]",
                                 key="delay")
        else:
            lo = hi = positive_scalar(delay, "delay", allow_zero=True)
        self.delay_min, self.delay_max = lo, hi
        self.loss = in_interval(loss, "loss", 0.0, 1.0, closed="[)")
        self.seed = seed_value(seed, "seed")
        self._rng = np.random.default_rng(self.seed)

    @property
    def is_ideal(self) -> bool:
        return self.delay_max == 0.0 and self.loss == 0.0

    def transmit(self, t_send: float) -> float | None:
        """Arrival time of a message sent at ``t_send``, or None if it is lost."""
        lost = self.loss > 0 and self._rng.uniform() < self.loss
        if self.delay_max > self.delay_min:
            d = float(self._rng.uniform(self.delay_min, self.delay_max))
        else:
            d = self.delay_min
        return None if lost else t_send + d

    def describe(self) -> dict:
        delay: float | list[float] = (self.delay_min if self.delay_min == self.delay_max
                                      else [self.delay_min, self.delay_max])
        return {"delay": delay, "loss": self.loss, "seed": self.seed}


def ideal() -> Channel:
    """A channel with no delay and no loss."""
    return Channel()


def default_timeout(uplink: Channel, downlink: Channel, base_interval: float) -> float:
    """A report's retransmission timeout: one base interval, and at least twice the worst
    round trip."""
    rtt = uplink.delay_max + downlink.delay_max
    return max(base_interval, 2.0 * rtt) if math.isfinite(base_interval) else 2.0 * rtt
