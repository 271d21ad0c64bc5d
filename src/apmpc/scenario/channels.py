"""``[channel]``: the uplink and downlink of a scenario, and the controller's timeout.

The loss and delay models are the entries of :data:`apmpc.loop.channel_models.CHANNELS`:
``loss_model`` and ``delay_model`` name one (a built-in one or a plug-in's), and the keys each
takes are its entry's ``keys``, accepted in ``[channel]`` and the direction tables besides the
schema's.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .._validation import positive_scalar, seed
from ..errors import InputError
from ..loop.channel import Channel
from ..loop.channel_models import model_keys
from . import schema
from .checks import check_keys, relocated

LINK_KEYS = schema.keys("channel.uplink")
"""The keys of ``[channel.uplink]`` and ``[channel.downlink]`` in the schema (the built-in
models'; :func:`link_keys` adds the plug-ins')."""
CHANNEL_KEYS = schema.keys("channel")
"""The keys of ``[channel]`` in the schema (:func:`channel_keys` adds the plug-ins')."""


def link_keys() -> tuple[str, ...]:
    """The keys a direction table accepts: the schema's, and every registered loss and delay
    model's."""
    return tuple(dict.fromkeys((*LINK_KEYS, *model_keys())))


def channel_keys() -> tuple[str, ...]:
    """The keys ``[channel]`` accepts: the schema's, and every registered loss and delay
    model's."""
    return tuple(dict.fromkeys((*CHANNEL_KEYS, *model_keys())))


def build_channels(table: dict[str, Any], base: Path | None = None
                   ) -> tuple[Channel, Channel, float | None]:
    """(uplink, downlink, timeout) of a ``[channel]`` table.

    The keys of ``[channel]`` set both directions, except ``compute_delay`` and
    ``compute_scale``, which set the downlink only; ``[channel.uplink]`` and
    ``[channel.downlink]`` override them key by key (``compute_delay`` and ``compute_scale`` in
    ``[channel.uplink]`` are bad input).  Without a ``seed`` of its own, the uplink's stream is
    ``[channel] seed`` and the downlink's ``seed + 1``.

    Parameters
    ----------
    table : dict
        The ``[channel]`` table (with its ``uplink`` and ``downlink`` sub-tables).
    base : Path, optional
        The directory a relative ``trace`` path starts from (the scenario file's; None: the
        current directory).
    """
    check_keys(table, channel_keys(), "[channel]")
    links_keys = link_keys()
    downlink_only = ("compute_delay", "compute_scale")     # the controller's computation
    base_seed = seed(table.get("seed", 0), "seed")
    links = []
    for i, direction in enumerate(("uplink", "downlink")):
        where = f"[channel.{direction}]"
        sub = check_keys(table.get(direction), links_keys, where)
        common = {k: table[k] for k in links_keys
                  if k in table and k != "seed"
                  and (direction == "downlink" or k not in downlink_only)}
        if direction == "uplink":
            for key in downlink_only:
                if key in sub:
                    raise InputError("belongs to the downlink (the time between a report's "
                                     "arrival at the controller and its packet's departure); "
                                     "give it in [channel] or [channel.downlink]",
                                     key=f"{where} {key}")
        spec = {**common, **{k: v for k, v in sub.items() if k != "seed"}}

        def origin(key: str | None, sub: dict[str, Any] = sub, where: str = where) -> str:
            """Where the key at fault was given; a missing one (a required parameter of the
            loss or delay model) belongs with loss_model or delay_model."""
            if key is None:
                return where if sub else "[channel]"
            for given in (key, "loss_model", "delay_model"):
                if given in sub:
                    return f"{where} {key}"
                if given in table:
                    return f"[channel] {key}"
            return f"{where} {key}" if sub else f"[channel] {key}"

        try:
            link_seed = (seed(sub["seed"], "seed") if "seed" in sub
                         else (base_seed + i) % 2**63)
            if "trace" in spec:                 # a file name, relative to the scenario's
                name = spec["trace"]
                if not isinstance(name, str) or not name:
                    raise InputError(f"expected the name of a CSV file, got {name!r}",
                                     key="trace")
                path = Path(name)
                spec["trace"] = path if path.is_absolute() or base is None else base / path
            links.append(Channel(seed=link_seed, **spec))
        except InputError as exc:
            raise relocated(exc, origin(exc.key)) from None
    timeout = None
    if "timeout" in table:
        timeout = positive_scalar(table["timeout"], "timeout")
    return links[0], links[1], timeout
