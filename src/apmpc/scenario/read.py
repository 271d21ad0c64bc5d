"""Reading a scenario: the file (or ``example:NAME``, ``thesis:NAME``) as a parsed table, every
number in it checked finite and of a sane size, and the code a scenario names
(``[plant] dynamics``).

Nothing here knows the sections' keys: :func:`read_file` returns the table as written, and the
sections are validated when the scenario is built (:mod:`apmpc.scenario.build`).
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

#: Largest magnitude of a number in a scenario file (larger ones overflow products).
MAX_MAGNITUDE = 1e100
#: Largest scenario file read.
MAX_FILE_BYTES = 10 * 2**20
#: The example scenarios shipped with the package: ``example:NAME`` is ``EXAMPLES_DIR/NAME.toml``.
EXAMPLES_DIR = Path(__file__).resolve().parent.parent / "examples"
#: The prefixes of scenarios that are not file names: a shipped example, a thesis example.
EXAMPLE_PREFIX, THESIS_PREFIX = "example:", "thesis:"


def example_scenarios() -> dict[str, Path]:
    """The example scenarios shipped with the package: ``{"example:NAME": path}``."""
    return {f"{EXAMPLE_PREFIX}{p.stem}": p for p in sorted(EXAMPLES_DIR.glob("*.toml"))}


def thesis_scenarios() -> list[str]:
    """The thesis's examples as scenarios: ``["thesis:example-3.1", ...]``."""
    from .thesis_examples import EXAMPLES
    return [f"{THESIS_PREFIX}{name}" for name in EXAMPLES]


def read_file(path: str | Path) -> tuple[dict[str, Any], str, Path | None]:
    """The parsed table of a scenario file, ``example:NAME`` or ``thesis:NAME``, its name for
    messages (``source``) and the directory its relative paths start from (``base``; None for
    a thesis example): ``(data, source, base)``.  The file is checked for size, encoding and
    TOML syntax (an InputError naming the file), not yet validated as a scenario."""
    source = str(path)
    if source.startswith(THESIS_PREFIX):
        from .thesis_examples import example
        if source not in thesis_scenarios():
            raise InputError(f"no such thesis example; expected one of "
                             f"{', '.join(thesis_scenarios())}", source=source)
        return example(source[len(THESIS_PREFIX):]), source, None
    p = Path(path)
    if source.startswith(EXAMPLE_PREFIX):
        shipped = example_scenarios()
        if source not in shipped:
            raise InputError(f"no such example scenario; expected one of "
                             f"{', '.join(shipped)}", source=source)
        p = shipped[source]
    if p.is_dir():
        raise InputError("is a directory; expected a scenario file (TOML)", source=source)
    if not p.exists():
        raise InputError("no such file", source=source)
    if not p.is_file():
        raise InputError("is not a regular file; expected a scenario file (TOML)",
                         source=source)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the file: {exc.strerror}", source=source) from None
    if len(raw) > MAX_FILE_BYTES:
        raise InputError(f"is {len(raw)} bytes; a scenario file is at most {MAX_FILE_BYTES} "
                         "bytes", source=source)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte {exc.start}); a scenario file is TOML "
                         "text", source=source) from None
    if "\x00" in text:
        raise InputError("contains NUL bytes; a scenario file is TOML text", source=source)
    try:
        return tomllib.loads(text), source, p.parent
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", source=source) from None
    except RecursionError:
        raise InputError("not valid TOML here: arrays or tables nested too deep",
                         source=source) from None


def check_finite(obj: Any, path: str = "") -> None:
    """Every number of a parsed table: finite, |v| <= MAX_MAGNITUDE, not subnormal (an
    InputError at the ``[section] key`` holding it; ``path`` is where ``obj`` sits, ``""``
    for the whole file)."""
    stack: list[tuple[Any, str]] = [(obj, path)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, float):
            if not math.isfinite(item):
                raise InputError("is NaN or inf; every number must be finite (leave a bound out "
                                 "instead of writing inf)", key=where or None)
            if abs(item) > MAX_MAGNITUDE or 0 < abs(item) < np.finfo(float).tiny:
                raise InputError(f"contains {item:g}; numbers must be 0 or between 2.2e-308 "
                                 f"and {MAX_MAGNITUDE:g} in magnitude (larger or subnormal "
                                 "values overflow or make the matrices singular)",
                                 key=where or None)
        elif isinstance(item, int) and not isinstance(item, bool):
            if abs(item) > MAX_MAGNITUDE:
                raise InputError(f"contains an integer of {len(str(abs(item)))} digits; numbers "
                                 f"must be at most {MAX_MAGNITUDE:g} in magnitude",
                                 key=where or None)
        elif isinstance(item, dict):
            for k, v in item.items():
                if not where:
                    sub = f"[{k}]"
                elif where.endswith("]"):
                    sub = f"{where} {k}"
                else:
                    sub = f"{where}.{k}"
                stack.append((v, sub))
        elif isinstance(item, list):
            stack.extend((v, where) for v in item)


def load_callable(spec: str, base: Path | None, key: str = "dynamics") -> Callable[..., Any]:
    """``package.module:function`` or ``file.py:function`` (relative to ``base``)."""
    if not isinstance(spec, str) or ":" not in spec:
        raise InputError(f"expected 'package.module:function' or 'file.py:function', got "
                         f"{spec!r}", key=key)
    target, func = spec.rsplit(":", 1)
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise InputError(f"file {str(path)!r} not found", key=key)
        mod_spec = importlib.util.spec_from_file_location(path.stem, path)
        if mod_spec is None or mod_spec.loader is None:
            raise InputError(f"cannot import {str(path)!r}", key=key)
        module = importlib.util.module_from_spec(mod_spec)
        # a scenario's dynamics file is run like a Python script (docs/design.md): whatever
        # it raises at import, SystemExit included, is bad input
        try:
            mod_spec.loader.exec_module(module)
        except (Exception, SystemExit) as exc:
            raise InputError(f"importing {str(path)!r} failed: {_describe(exc)}",
                             key=key) from None
    else:
        try:
            module = importlib.import_module(target)
        except (Exception, SystemExit) as exc:
            raise InputError(f"cannot import module {target!r}: {_describe(exc)}",
                             key=key) from None
    fn = getattr(module, func, None)
    if not callable(fn):
        raise InputError(f"{target!r} has no function {func!r}", key=key)
    return fn


def _describe(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"it called sys.exit({exc.code!r})"
    return f"{type(exc).__name__}: {exc}"
