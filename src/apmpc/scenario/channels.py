"""``[channel]``: the uplink and downlink of a scenario, and the controller's timeout."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .._validation import positive_scalar, seed
from ..errors import InputError
from ..loop.channel import Channel
from . import schema
from .checks import check_keys, relocated

LINK_KEYS = schema.keys("channel.uplink")
CHANNEL_KEYS = schema.keys("channel")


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
    check_keys(table, CHANNEL_KEYS, "[channel]")
    downlink_only = ("compute_delay", "compute_scale")     # the controller's computation
    base_seed = seed(table.get("seed", 0), "seed")
    links = []
    for i, direction in enumerate(("uplink", "downlink")):
        where = f"[channel.{direction}]"
        sub = check_keys(table.get(direction), LINK_KEYS, where)
        common = {k: table[k] for k in LINK_KEYS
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
            loss model) belongs with loss_model."""
            if key is None:
                return where if sub else "[channel]"
            for given in (key, "loss_model"):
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
            links.append(Channel(spec.pop("delay", None), spec.pop("loss", None), link_seed,
                                 **spec))
        except InputError as exc:
            raise relocated(exc, origin(exc.key)) from None
    timeout = None
    if "timeout" in table:
        timeout = positive_scalar(table["timeout"], "timeout")
    return links[0], links[1], timeout
