"""Two rules every scenario section shares: a table has only the keys of its section, and an
error raised by code that names a library parameter is moved to the key of the file."""

from __future__ import annotations

from typing import Any

from ..errors import InputError


def relocated(exc: InputError, key: str) -> InputError:
    """The same error, at ``key``."""
    return InputError(exc.message, key=key, source=exc.source)


def check_keys(table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
    """``table`` (None: an empty one), refused when it is not a table or has a key outside
    ``allowed``; ``where`` names the section ("[channel]", "(top level)")."""
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise InputError(f"expected a table, got {type(table).__name__}", key=where)
    for key in table:
        if key not in allowed:
            raise InputError(f"unknown key {key!r}; valid keys: {', '.join(allowed)}",
                             key=f"{where} {key}" if where != "(top level)" else key)
    return table
