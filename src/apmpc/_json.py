"""JSON conversion of numpy values, shared by results and the wire format."""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np


def json_default(o: object) -> object:
    """``default=`` hook of :func:`json.dumps`: numpy arrays and scalars become Python values,
    non-finite floats become None (JSON has no inf or NaN)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer | np.bool_):
        v = o.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sanitize(obj: object) -> object:
    """Replace non-finite floats by None, recursively (JSON has no inf or NaN)."""
    if isinstance(obj, dict):
        return {k: sanitize(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [sanitize(v) for v in obj]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        return None
    if isinstance(obj, np.ndarray):
        return sanitize(obj.tolist())
    if isinstance(obj, np.floating | np.integer | np.bool_):
        return sanitize(obj.item())
    return obj


def dumps(obj: object, *, indent: int | None = 1, lenient: bool = False) -> str:
    """JSON text of ``obj`` under the project's rule for numbers JSON cannot hold: every
    non-finite float (inf, -inf, NaN), wherever it occurs, is written as ``null``
    (docs/design.md, "JSON encoding").  numpy values are converted; any other value that is
    not JSON raises TypeError (``lenient``: is written as its ``str``)."""
    def default(o: object) -> object:
        try:
            return sanitize(json_default(o))
        except TypeError:
            if lenient:
                return str(o)
            raise
    return json.dumps(sanitize(obj), indent=indent, default=default, allow_nan=False)


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` so that the file is either absent/unchanged or complete: a
    temporary file next to it is renamed over it.  Paths that are not regular files (or whose
    directory takes no temporary file) are written directly."""
    target = Path(path)
    if target.exists() and not target.is_file():
        target.write_text(text, encoding="utf-8")
        return
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp",
                                   dir=target.parent if str(target.parent) else ".")
    except OSError:
        target.write_text(text, encoding="utf-8")
        return
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        if target.exists():
            shutil.copymode(target, tmp)
        else:
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | os.PathLike[str], obj: object, *, indent: int | None = 1,
               lenient: bool = False) -> None:
    """:func:`dumps` written with :func:`write_text_atomic`."""
    write_text_atomic(path, dumps(obj, indent=indent, lenient=lenient))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
