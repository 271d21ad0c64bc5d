"""Compiled CasADi functions: C code generation, its on-disk cache and buffered calls.

The structured NLP functions of :mod:`apmpc.ocp.structured` (the N intervals as a loop, not
inlined) are generated as C, compiled once with the system C compiler (``$CC``, gcc, cc or
clang; ``-O2``) into a shared library whose name is the hash of the generated code, kept in
:func:`default_cache_dir` (``$APMPC_CACHE_DIR/ocp``, default ``~/.cache/apmpc/ocp``), and loaded
with ``casadi.external``; a second construction of the same problem loads the library.

Functions called on every solve (the NLP solver, the fine-grid function) are evaluated through
CasADi's buffer interface on numpy arrays (:class:`FastCall`): the DM conversions of a plain
call cost about 0.3 ms per solve.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .._validation import Array

_CODE_VERSION = "1"        # bump when the generated functions change meaning


@dataclass(frozen=True)
class CodegenOptions:
    """Whether and how the structured NLP functions are compiled (the ``jit``, ``jit_flags``
    and ``jit_cache`` keywords of :class:`~apmpc.ocp.nonlinear.ContinuousOCP`).

    Attributes
    ----------
    enabled : bool
        Compile to C (else CasADi's virtual machine runs the functions).
    flags : tuple of str
        Compiler flags.
    cache : str or Path, optional
        Directory of the compiled libraries (None: :func:`default_cache_dir`).
    """

    enabled: bool = True
    flags: tuple[str, ...] = ("-O2",)
    cache: str | os.PathLike[str] | None = None


def default_cache_dir() -> Path:
    """Where compiled OCP functions are kept: ``$APMPC_CACHE_DIR/ocp``, else
    ``$XDG_CACHE_HOME/apmpc/ocp``, else ``~/.cache/apmpc/ocp``."""
    base = os.environ.get("APMPC_CACHE_DIR")
    if base:
        return Path(base) / "ocp"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "apmpc" / "ocp"


def _find_compiler() -> str | None:
    for cand in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def compile_functions(functions: Sequence[ca.Function], options: CodegenOptions
                      ) -> tuple[list[ca.Function], dict[str, Any]]:
    """Generate C for ``functions``, compile it into a shared library named by the hash of the
    code (reused when it exists) and load every function from it with ``casadi.external``.

    Returns
    -------
    functions : list of casadi.Function
        The compiled functions, in the order given.
    info : dict
        ``library`` (its path), ``compiler``, ``flags``, ``cached`` (whether the library
        existed) and ``compile_time`` (s; 0 when cached).

    Raises
    ------
    RuntimeError
        When no compiler is found or the compilation fails.
    """
    flags = options.flags
    compiler = _find_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found ($CC, gcc, cc, clang)")
    cg = ca.CodeGenerator("apmpc_ocp.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    source = cg.dump()
    key = hashlib.sha256("\0".join([_CODE_VERSION, ca.__version__, compiler, *flags,  # type: ignore[attr-defined]
                                    source]).encode()).hexdigest()[:24]
    directory = Path(options.cache) if options.cache is not None else default_cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        directory = Path(tempfile.gettempdir()) / f"apmpc-ocp-{os.getuid()}"
        directory.mkdir(parents=True, exist_ok=True)
    library = directory / f"ocp-{key}.so"
    info: dict[str, Any] = {"library": str(library), "compiler": compiler,
                            "flags": list(flags), "cached": library.is_file(),
                            "compile_time": 0.0}
    if not library.is_file():
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            src = Path(tmp) / "apmpc_ocp.c"
            src.write_text(source)
            out = Path(tmp) / library.name
            res = subprocess.run([compiler, *flags, "-fPIC", "-shared", str(src), "-o", str(out),
                                  "-lm"], capture_output=True, text=True, check=False)
            if res.returncode != 0 or not out.is_file():
                raise RuntimeError(f"{compiler} failed: {res.stderr.strip()[:500]}")
            os.replace(out, library)                # atomic: concurrent builds are safe
        info["compile_time"] = time.perf_counter() - t0
    return [ca.external(fn.name(), str(library)) for fn in functions], info


class FastCall:
    """Evaluate a CasADi Function on numpy arrays through its buffer interface: no conversion
    to and from DM (which costs more than a compiled evaluation of the NLP functions)."""

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self.names_in, self.names_out = fn.name_in(), fn.name_out()
        self._default = [fn.default_in(i) for i in range(fn.n_in())]
        self._in = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._out = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buf, self._trigger = fn.buffer()
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))  # type: ignore[call-arg,arg-type]
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))  # type: ignore[call-arg,arg-type]

    def __call__(self, **kwargs: Any) -> dict[str, Array]:
        for i, name in enumerate(self.names_in):
            value = kwargs.get(name)
            self._in[i][:] = self._default[i] if value is None else np.ravel(value)
        self._trigger()
        return {name: out.copy() for name, out in zip(self.names_out, self._out, strict=True)}

    def stats(self) -> dict[str, Any]:
        return self._buf.stats()


class FastCalls:
    """The buffered evaluators of the functions called repeatedly, created at first use."""

    def __init__(self) -> None:
        self._calls: dict[int, tuple[ca.Function, FastCall | None]] = {}

    def get(self, fn: ca.Function) -> FastCall | None:
        """The buffered evaluator of ``fn``, or None when CasADi offers no buffer interface
        (then ``fn`` is called plainly)."""
        key = id(fn)
        if key not in self._calls:
            try:
                self._calls[key] = (fn, FastCall(fn))
            except Exception:
                self._calls[key] = (fn, None)
        return self._calls[key][1]
