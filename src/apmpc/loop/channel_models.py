"""The loss and delay models of a :class:`~apmpc.loop.channel.Channel`, one class each, and
their registry (:data:`CHANNELS`).

A channel asks its **loss model** (:class:`LossModel`) whether a message sent at ``t`` is lost,
then its **delay model** (:class:`DelayModel`) how long the message takes; both draw from the
channel's one seeded random stream, in that order, for every message (the delay is drawn for a
lost message too, so that the stream does not depend on the outcomes).  The built-in models:

* loss ``"bernoulli"``: independent losses with probability ``loss`` (one uniform draw per
  message when ``loss > 0``, none otherwise);
* loss ``"gilbert-elliott"``: the bursty two-state chain, a good (G) and a bad (B) state,
  advanced once per message (first the transition, then the loss draw in the new state),
  starting in G;
* delay ``"constant"``: the same transit delay for every message (no draw);
* delay ``"uniform"``: drawn uniformly from ``[d_min, d_max]`` for each message (one draw when
  ``d_max > d_min``);
* loss and delay ``"trace"``: replayed from a trace (:class:`~apmpc.loop.trace.Trace`), no
  draw.

Every model is an entry of :data:`CHANNELS` (a :class:`ChannelModel`: name, summary, the keys
it takes and ``build``), registered through :meth:`~apmpc._registry.Registry.add` exactly as a
third-party package's entries, which come from the entry-point group ``apmpc.channels``.
:func:`build_models` turns the keys of a channel (those of ``[channel]``, or the keyword
arguments of :class:`~apmpc.loop.channel.Channel`) into its two models.
"""

from __future__ import annotations

import math
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from .._registry import Key, Registry
from .._validation import in_interval, instance, positive_scalar
from ..errors import InputError
from .trace import Trace

Role = Literal["loss", "delay"]
ROLES: tuple[Role, ...] = ("loss", "delay")


class LossModel(ABC):
    """Whether each message is lost.

    A subclass draws from the ``rng`` it is handed (the channel's stream) and keeps any state
    of its own between messages, which :meth:`reset` clears.
    """

    name: ClassVar[str] = ""
    """The name it is registered under (``loss_model = NAME``)."""

    @abstractmethod
    def lost(self, t_send: float, rng: np.random.Generator) -> bool:
        """Whether the message sent at ``t_send`` is lost."""

    @property
    @abstractmethod
    def can_lose(self) -> bool:
        """Whether a message can be lost."""

    @property
    def stationary_loss(self) -> float | None:
        """Long-run fraction of messages lost (None: not known in advance)."""
        return None

    @property
    def mean_burst_length(self) -> float | None:
        """Mean number of consecutive messages in a bad state (None: the model has none)."""
        return None

    def reset(self) -> None:  # noqa: B027  (a model without state keeps it)
        """Start again, as before the first message (the channel resets its stream itself)."""

    def describe(self) -> dict[str, Any]:
        """The model's settings, recorded in a run's settings (override it to add the
        parameters)."""
        return {"loss_model": self.name}


class DelayModel(ABC):
    """How long each message takes (its transit delay, seconds of scenario time)."""

    name: ClassVar[str] = ""
    """The name it is registered under (``delay_model = NAME``)."""

    @property
    @abstractmethod
    def bounds(self) -> tuple[float, float]:
        """(least, worst) transit delay: the worst one sets the retransmission timeout and the
        strategies' default tau_d."""

    @abstractmethod
    def draw(self, t_send: float, rng: np.random.Generator) -> float:
        """The transit delay of the message sent at ``t_send`` (drawn for a lost message too;
        its value is then not used)."""

    def reset(self) -> None:  # noqa: B027  (a model without state keeps it)
        """Start again, as before the first message."""

    def describe(self) -> dict[str, Any]:
        """The model's settings, recorded in a run's settings (override it to add the
        parameters)."""
        return {"delay_model": self.name}


class Bernoulli(LossModel):
    """Independent losses: each message is lost with probability ``loss`` in [0, 1)."""

    name = "bernoulli"

    def __init__(self, loss: float = 0.0):
        self.loss = in_interval(loss, "loss", 0.0, 1.0, closed="[)")

    def lost(self, t_send: float, rng: np.random.Generator) -> bool:
        return bool(self.loss > 0 and rng.uniform() < self.loss)

    @property
    def can_lose(self) -> bool:
        return self.loss > 0

    @property
    def stationary_loss(self) -> float:
        return self.loss

    def describe(self) -> dict[str, Any]:
        return {"loss_model": self.name, "loss": self.loss}


class GilbertElliott(LossModel):
    """The Gilbert-Elliott chain: a good (G) and a bad (B) state, advanced once per message
    (first the transition, then the loss draw in the new state), starting in G.

    Parameters
    ----------
    p_gb, p_bg : float
        Probabilities in [0, 1] of the transitions G -> B and B -> G per message.
    loss_good : float
        Loss probability in G, in [0, 1) (default 0).
    loss_bad : float
        Loss probability in B, in [0, 1] (default 1, Gilbert's model; then p_bg > 0 unless
        p_gb = 0).
    """

    name = "gilbert-elliott"

    def __init__(self, p_gb: float, p_bg: float, loss_good: float = 0.0, loss_bad: float = 1.0):
        self.p_gb = in_interval(p_gb, "p_gb", 0.0, 1.0, closed="[]")
        self.p_bg = in_interval(p_bg, "p_bg", 0.0, 1.0, closed="[]")
        self.loss_good = in_interval(loss_good, "loss_good", 0.0, 1.0, closed="[)")
        self.loss_bad = in_interval(loss_bad, "loss_bad", 0.0, 1.0, closed="[]")
        if self.loss_bad == 1.0 and self.p_gb > 0 and self.p_bg == 0:
            raise InputError("is 0 with loss_bad = 1: the chain would stay in the bad state and "
                             "lose every message from then on; give p_bg > 0", key="p_bg")
        self.reset()

    def reset(self) -> None:
        self._bad = False                     # the chain starts in G

    def lost(self, t_send: float, rng: np.random.Generator) -> bool:
        flip = rng.random() < (self.p_bg if self._bad else self.p_gb)
        self._bad = self._bad != flip
        return bool(rng.random() < (self.loss_bad if self._bad else self.loss_good))

    @property
    def can_lose(self) -> bool:
        return self.loss_good > 0 or (self.p_gb > 0 and self.loss_bad > 0)

    @property
    def stationary_loss(self) -> float:
        """``pi_B loss_bad + pi_G loss_good`` with the stationary probabilities
        ``pi_B = p_gb / (p_gb + p_bg)``, ``pi_G = 1 - pi_B`` (the chain starts in G, so
        ``pi_B = 0`` when ``p_gb = p_bg = 0``)."""
        pi_b = self.p_gb / (self.p_gb + self.p_bg) if self.p_gb > 0 else 0.0
        return pi_b * self.loss_bad + (1.0 - pi_b) * self.loss_good

    @property
    def mean_burst_length(self) -> float:
        """``1 / p_bg``, the mean sojourn in B (geometric; inf when ``p_bg = 0``).  With
        ``loss_bad = 1`` and ``loss_good = 0`` it is the mean length of a run of consecutive
        losses."""
        return 1.0 / self.p_bg if self.p_bg > 0 else math.inf

    def describe(self) -> dict[str, Any]:
        return {"loss_model": self.name, "p_gb": self.p_gb, "p_bg": self.p_bg,
                "loss_good": self.loss_good, "loss_bad": self.loss_bad,
                "stationary_loss": self.stationary_loss,
                "mean_burst_length": self.mean_burst_length}


class ConstantDelay(DelayModel):
    """The same transit delay ``delay`` >= 0 for every message."""

    name = "constant"

    def __init__(self, delay: float = 0.0):
        self.delay = positive_scalar(delay, "delay", allow_zero=True)

    @property
    def bounds(self) -> tuple[float, float]:
        return self.delay, self.delay

    def draw(self, t_send: float, rng: np.random.Generator) -> float:
        return self.delay

    def describe(self) -> dict[str, Any]:
        return {"delay": self.delay}


class UniformDelay(DelayModel):
    """A transit delay drawn uniformly and independently from ``delay = [d_min, d_max]`` for
    each message (no draw when ``d_min = d_max``)."""

    name = "uniform"

    def __init__(self, delay: Sequence[float]):
        if not isinstance(delay, list | tuple | np.ndarray) or len(delay) != 2:
            raise InputError("a random delay is given as [d_min, d_max]", key="delay")
        lo = positive_scalar(delay[0], "delay", allow_zero=True)
        hi = positive_scalar(delay[1], "delay", allow_zero=True)
        if hi < lo:
            raise InputError(f"[d_min, d_max] needs d_min <= d_max, got [{lo:g}, {hi:g}]",
                             key="delay")
        self.d_min, self.d_max = lo, hi

    @property
    def bounds(self) -> tuple[float, float]:
        return self.d_min, self.d_max

    def draw(self, t_send: float, rng: np.random.Generator) -> float:
        if self.d_max > self.d_min:
            return float(rng.uniform(self.d_min, self.d_max))
        return self.d_min

    def describe(self) -> dict[str, Any]:
        return {"delay": self.d_min if self.d_min == self.d_max else [self.d_min, self.d_max]}


class TraceModel(LossModel, DelayModel):
    """The delays and losses of a trace, replayed exactly: a message sent at ``t`` takes the
    row with the largest time <= t (before the first row: the first row).

    Parameters
    ----------
    trace : str, path or sequence of rows
        A CSV file with the header row ``time, delay, lost`` in any order (``lost``: 0/1 or
        true/false; the delay of a lost row may be empty), or the rows themselves
        (:class:`~apmpc.loop.trace.Trace`).  Times must increase strictly; at least one row
        must be delivered.
    """

    name = "trace"

    def __init__(self, trace: str | os.PathLike[str] | Sequence[Sequence[Any]] | Trace):
        if isinstance(trace, Trace):
            self.trace = trace
        elif isinstance(trace, str | os.PathLike):
            self.trace = Trace.read(trace)
        else:
            self.trace = Trace.from_rows(trace)

    def lost(self, t_send: float, rng: np.random.Generator) -> bool:
        return bool(self.trace.lost[self.trace.row(t_send)])

    def draw(self, t_send: float, rng: np.random.Generator) -> float:
        return float(self.trace.delay[self.trace.row(t_send)])

    @property
    def can_lose(self) -> bool:
        return self.trace.can_lose

    @property
    def bounds(self) -> tuple[float, float]:
        """The least and worst delay of the delivered rows."""
        return self.trace.delay_min, self.trace.delay_max

    def describe(self) -> dict[str, Any]:
        return self.trace.describe()


@dataclass(frozen=True)
class ChannelModel:
    """A registered loss or delay model (an entry of :data:`CHANNELS`).

    Attributes
    ----------
    name : str
        The name ``[channel] loss_model`` (or ``delay_model``) gives.
    aliases : tuple of str
        Other names accepted for it.
    summary : str
        One line for ``apmpc list``.
    keys : mapping of str to Key
        The ``[channel]`` keys it takes (its parameters), with their types, defaults (the
        default ``"required"`` marks one that must be given), units and meanings.
    build : callable
        ``build(**keys) -> model``, called with the keys given (each validated by ``build``,
        an :class:`~apmpc.InputError` naming the key otherwise).
    roles : tuple of {"loss", "delay"}
        What ``build`` returns: a :class:`LossModel`, a :class:`DelayModel`, or (both roles)
        one object that is both.
    """

    name: str
    aliases: tuple[str, ...]
    summary: str
    keys: Mapping[str, Key]
    build: Callable[..., LossModel | DelayModel] = field(repr=False)
    roles: tuple[Role, ...] = ("loss",)


def _check(entry: ChannelModel) -> None:
    """The fields of a ChannelModel have their types (an InputError naming the field)."""
    instance(entry, "entry", ChannelModel, "a ChannelModel")
    fields: tuple[tuple[str, Any, str], ...] = (
        ("name", str, "a string"), ("aliases", tuple, "a tuple of strings"),
        ("summary", str, "a string"), ("keys", Mapping, "a mapping of [channel] keys to Key"),
        ("build", Callable, "a function build(**keys) -> model"),
        ("roles", tuple, 'a tuple of "loss" and "delay"'))
    for name, kinds, what in fields:
        instance(getattr(entry, name), f"entry.{name}", kinds, what)
    if not entry.roles or not set(entry.roles) <= set(ROLES):
        raise InputError(f'expected "loss", "delay" or both, got {entry.roles!r}',
                         key="entry.roles", source="argument")
    if not all(isinstance(k, str) and isinstance(v, Key) for k, v in entry.keys.items()):
        raise InputError("expected [channel] key names (strings), each with a Key",
                         key="entry.keys", source="argument")


#: The loss and delay models (``[channel] loss_model``, ``delay_model``): the built-in ones,
#: and those of third-party packages registered under the entry-point group
#: ``apmpc.channels`` (a ChannelModel, or a list of them; :mod:`apmpc._registry`).
CHANNELS: Registry[ChannelModel] = Registry("loss or delay model", "apmpc.channels",
                                            ChannelModel, check=_check)

_LOSS = "1"
for _entry in (
        ChannelModel("bernoulli", (), "independent losses, each with probability loss",
                     {"loss": Key("number in [0, 1)", "0", "Bernoulli loss probability per "
                                  "message", _LOSS)},
                     Bernoulli, ("loss",)),
        ChannelModel("gilbert-elliott", (), "bursty losses: a good and a bad state, a Markov "
                     "chain advanced per message",
                     {"p_gb": Key("number in [0, 1]", "required", "good -> bad transition "
                                  "probability per message", _LOSS),
                      "p_bg": Key("number in [0, 1]", "required", "bad -> good transition "
                                  "probability per message", _LOSS),
                      "loss_good": Key("number in [0, 1)", "0", "loss probability in the good "
                                       "state", _LOSS),
                      "loss_bad": Key("number in [0, 1]", "1", "loss probability in the bad "
                                      "state", _LOSS)},
                     GilbertElliott, ("loss",)),
        ChannelModel("trace", (), "measured delays and losses replayed from a CSV file",
                     {"trace": Key('string "file.csv"', "required", "replays measured delays "
                                   "and losses (columns time, delay, lost), relative to the "
                                   "scenario file")},
                     TraceModel, ("loss", "delay")),
        ChannelModel("constant", (), "the same transit delay for every message",
                     {"delay": Key("number >= 0", "0", "transit delay of every message", "s",
                                   "tau")},
                     ConstantDelay, ("delay",)),
        ChannelModel("uniform", (), "a transit delay drawn uniformly per message",
                     {"delay": Key("[d_min, d_max]", "required", "bounds of the transit delay, "
                                   "drawn uniformly per message", "s", "tau")},
                     UniformDelay, ("delay",)),
):
    CHANNELS.add(_entry)


def model_keys() -> tuple[str, ...]:
    """Every key a registered loss or delay model takes, plug-ins' included, in the order of
    the registry."""
    return tuple(dict.fromkeys(k for entry in CHANNELS.entries() for k in entry.keys))


def _entry_of(name: object, role: Role) -> ChannelModel:
    """The entry a ``loss_model`` / ``delay_model`` names, or an InputError listing the
    models of that role."""
    found = CHANNELS.find(name)
    if found is not None and role in found.entry.roles:
        return found.entry
    valid = ", ".join(e.name + (f" ({', '.join(e.aliases)})" if e.aliases else "")
                      for e in CHANNELS.entries() if role in e.roles)
    broken = "".join(f"; {line}" for line in CHANNELS.broken)
    raise InputError(f"unknown {role} model {name!r}; valid: {valid}{broken}",
                     key=f"{role}_model")


def _default_delay_model(parameters: Mapping[str, Any]) -> str:
    if "trace" in parameters:
        return "trace"
    return "uniform" if isinstance(parameters.get("delay"), list | tuple | np.ndarray) \
        else "constant"


def _not_taken(key: str, chosen: dict[Role, ChannelModel]) -> InputError:
    """The error of a key that none of the chosen models takes."""
    for role, entry in chosen.items():
        owners = [e.name for e in CHANNELS.entries() if key in e.keys and role in e.roles]
        if owners:
            takes = ", ".join(entry.keys) or "no keys"
            return InputError(f"is a parameter of {role}_model = "
                              f"{' or '.join(repr(o) for o in owners)} (the {role} model is "
                              f"{entry.name!r}: {entry.summary}; it takes {takes})", key=key)
    return InputError("is not a parameter of any loss or delay model "
                      f"({', '.join(model_keys())})", key=key)


def build_models(parameters: Mapping[str, Any], loss_model: object = None,
                 delay_model: object = None, *, loss: LossModel | None = None,
                 delay: DelayModel | None = None) -> tuple[LossModel, DelayModel]:
    """The loss and delay models of a channel from its keys.

    Parameters
    ----------
    parameters : mapping
        The keys of the two models (``loss``, ``p_gb``, ``delay``, ``trace``, a plug-in's),
        each taken by one of the two chosen models.
    loss_model, delay_model : str, optional
        Names (or aliases) of registered models.  By default ``"trace"`` when ``trace`` is
        given, else ``"bernoulli"``, and for the delay ``"uniform"`` when ``delay`` is a pair
        ``[d_min, d_max]``, else ``"constant"``.  A model used in both roles (the trace) is
        built once.
    loss, delay : LossModel or DelayModel, optional
        A model already built, used as it is (then its role takes no keys nor name).

    Raises
    ------
    InputError
        An unknown model (key ``loss_model`` / ``delay_model``), a key neither chosen model
        takes, a required key missing, or a bad value (the key at fault).
    """
    given = dict(parameters)
    chosen: dict[Role, ChannelModel] = {}
    roles: tuple[tuple[Role, LossModel | DelayModel | None, object], ...] = (
        ("loss", loss, loss_model), ("delay", delay, delay_model))
    for role, built, name in roles:
        if built is not None:
            if name is not None:
                raise InputError(f"the {role} model is given as an object; leave "
                                 f"{role}_model out", key=f"{role}_model")
            continue
        if name is None:
            name = ("trace" if "trace" in given else "bernoulli") if role == "loss" \
                else _default_delay_model(given)
        chosen[role] = _entry_of(name, role)
    for key in given:
        if not any(key in entry.keys for entry in chosen.values()):
            raise _not_taken(key, chosen)
    models: dict[str, LossModel | DelayModel] = {}
    for role, entry in chosen.items():
        if entry.name not in models:
            for key, spec in entry.keys.items():
                if spec.default == "required" and key not in given:
                    raise InputError(f"is required by {role}_model = {entry.name!r}", key=key)
            models[entry.name] = entry.build(**{k: v for k, v in given.items()
                                                if k in entry.keys})
        model = models[entry.name]
        if role == "loss" and isinstance(model, LossModel):
            loss = model
        elif role == "delay" and isinstance(model, DelayModel):
            delay = model
        else:
            raise InputError(f"{role}_model {entry.name!r} built a {type(model).__name__}, not "
                             f"a {role} model", key=f"{role}_model")
    assert loss is not None and delay is not None      # each role chosen or given
    return loss, delay
