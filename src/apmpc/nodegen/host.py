"""The generated C node on the host: built with the system C compiler and driven through
ctypes (the lockstep tests and the benchmark drive it beside the Python plant node).

:func:`build` runs ``make`` in a generated directory; :class:`CNode` wraps the core's four
calls (``node_init``, ``node_on_datagram``, ``node_step``, ``node_poll_report``) and its
books.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import Array

RX_NAMES = ("applied", "stale", "oversized", "malformed", "unknown-plant", "unauthenticated",
            "out-of-window", "replayed", "undecodable", "unexpected", "invalid")
"""What ``node_on_datagram`` returns, by code (``APMPC_RX_*``; from 2 on the drop reasons of
:mod:`apmpc.net.transport`)."""


def c_compiler() -> str | None:
    """The C compiler ``make`` uses (``$CC``, else cc, gcc or clang); None if there is none."""
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


def build(directory: str | Path, target: str = "shared") -> Path:
    """``make -C DIRECTORY TARGET``: the shared library (``shared``), the POSIX node
    (``apmpc-node``) or the Cortex-M4F image (``board``); returns its path.

    Raises
    ------
    RuntimeError
        No C compiler, or the build failed (with the compiler's output).
    """
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC, or install cc, gcc or clang)")
    d = Path(directory)
    res = subprocess.run(["make", "-s", "-C", str(d), f"CC={cc}", target],
                         capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise RuntimeError(f"make {target} failed:\n{res.stdout}{res.stderr}")
    return d / {"shared": "libapmpc_node.so", "apmpc-node": "apmpc-node",
                "board": "apmpc-node-m4.elf"}[target]


class Ledger(ctypes.Structure):
    """``apmpc_ledger``."""

    _fields_ = [(name, ctypes.c_uint32) for name in (
        "reports_sent", "report_retries", "packets_received", "packets_stale", "measurements",
        "sensor_samples", "bytes_up", "bytes_down")] + [("rx", ctypes.c_uint32 * len(RX_NAMES))]


class CNode:
    """One node of a shared library built by :func:`build`.

    Parameters
    ----------
    library : path
        ``libapmpc_node.so``.
    n, m : int
        The plant's dimensions (as generated).
    p : int, optional
        With an estimator: the sensor's outputs (``node_step`` then takes y, not x).
    key : bytes
        The shared key, or with ``plant_id`` this plant's own key.
    plant_id : int, optional
        Seal as this plant (envelope version 2).
    session : int
        The node's session number.
    wall : float
        The Unix time at creation (the receiver's start for the time window).
    """

    def __init__(self, library: str | Path, n: int, m: int, key: bytes, *, p: int | None = None,
                 plant_id: int | None = None, session: int = 1, wall: float = 0.0):
        lib = ctypes.CDLL(str(library))
        self.lib, self.n, self.m = lib, n, m
        lib.node_sizeof.restype = ctypes.c_size_t
        lib.node_init.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t, ctypes.c_int,
                                  ctypes.c_uint64, ctypes.c_uint64, ctypes.c_double]
        lib.node_on_datagram.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                         ctypes.c_double, ctypes.c_double]
        lib.node_on_datagram.restype = ctypes.c_int
        lib.node_step.argtypes = [ctypes.c_void_p, ctypes.c_double, ctypes.c_void_p,
                                  ctypes.c_void_p]
        lib.node_step.restype = ctypes.c_double
        lib.node_poll_report.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t,
                                         ctypes.POINTER(ctypes.c_size_t), ctypes.c_double]
        lib.node_poll_report.restype = ctypes.c_int
        lib.node_ledger.argtypes = [ctypes.c_void_p]
        lib.node_ledger.restype = ctypes.POINTER(Ledger)
        lib.node_in_fallback.argtypes = [ctypes.c_void_p]
        lib.node_state.argtypes = [ctypes.c_void_p]
        lib.node_state.restype = ctypes.POINTER(ctypes.c_double)
        self._mem = ctypes.create_string_buffer(lib.node_sizeof())
        self._x = np.zeros(n if p is None else p)
        self._u = np.zeros(m)
        self._buf = ctypes.create_string_buffer(65536)
        lib.node_init(self._mem, key, len(key), plant_id is not None, plant_id or 0, session,
                      wall)

    def on_datagram(self, data: bytes, t: float, wall: float) -> str:
        """What the node did with a datagram (a name of :data:`RX_NAMES`)."""
        return RX_NAMES[self.lib.node_on_datagram(self._mem, data, len(data), t, wall)]

    def step(self, t: float, x: Array) -> tuple[Array, float]:
        """(u, t_next): the input applied from t on, and when to step next (``x``: the
        state, or with an estimator the measurement y, NaN away from the sensor instants)."""
        self._x[:] = x
        t_next = self.lib.node_step(self._mem, t, self._x.ctypes.data, self._u.ctypes.data)
        return self._u.copy(), t_next

    def poll(self, wall: float) -> bytes | None:
        """The next report, sealed at ``wall`` (None: none)."""
        size = ctypes.c_size_t(0)
        if not self.lib.node_poll_report(self._mem, self._buf, len(self._buf),
                                         ctypes.byref(size), wall):
            return None
        return self._buf.raw[:size.value]

    @property
    def estimate(self) -> Array | None:
        """The estimate x^ (None without an estimator)."""
        ptr = self.lib.node_state(self._mem)
        return None if not ptr else np.ctypeslib.as_array(ptr, (self.n,)).copy()

    @property
    def in_fallback(self) -> bool:
        return bool(self.lib.node_in_fallback(self._mem))

    def ledger(self) -> dict[str, Any]:
        """The node's books; ``rx``: what every datagram came to, by name."""
        led = self.lib.node_ledger(self._mem).contents
        out: dict[str, Any] = {name: int(getattr(led, name)) for name, *_ in Ledger._fields_[:-1]}
        out["rx"] = {name: int(led.rx[j]) for j, name in enumerate(RX_NAMES)}
        return out


def sha256_library(directory: str | Path) -> ctypes.CDLL:
    """SHA-256 and HMAC-SHA256 of the node's ``sha256.c``, compiled alone into DIRECTORY."""
    cc = c_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (set CC, or install cc, gcc or clang)")
    d = Path(directory)
    src = Path(__file__).parent / "c" / "sha256.c"
    shutil.copyfile(src, d / "sha256.c")
    shutil.copyfile(src.with_suffix(".h"), d / "sha256.h")
    out = d / "libapmpc_sha256.so"
    subprocess.run([cc, "-std=c99", "-O2", "-fPIC", "-shared", "-o", str(out),
                    str(d / "sha256.c")], check=True, capture_output=True)
    lib = ctypes.CDLL(str(out))
    lib.apmpc_sha256.argtypes = [ctypes.c_char_p, ctypes.c_size_t, ctypes.c_char_p]
    lib.apmpc_hmac_prepare.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.apmpc_hmac_sha256.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_size_t,
                                      ctypes.c_char_p]
    return lib


def sha256(lib: ctypes.CDLL, data: bytes) -> bytes:
    """SHA-256 of ``data`` computed by the C code."""
    out = ctypes.create_string_buffer(32)
    lib.apmpc_sha256(data, len(data), out)
    return out.raw


def hmac_sha256(lib: ctypes.CDLL, key: bytes, data: bytes) -> bytes:
    """HMAC-SHA256 of ``data`` under ``key`` computed by the C code."""
    k = ctypes.create_string_buffer(1024)   # apmpc_hmac_key: two SHA-256 contexts (224 B)
    out = ctypes.create_string_buffer(32)
    lib.apmpc_hmac_prepare(k, key, len(key))
    lib.apmpc_hmac_sha256(k, data, len(data), out)
    return out.raw


def arm_compiler() -> str | None:
    """Debian's Cortex-M cross-compiler ``arm-none-eabi-gcc`` (None if it is not installed)."""
    return shutil.which("arm-none-eabi-gcc")


_NODE = re.compile(r'node: \{ title: "([^"]+)" label: "([^"]*)"')
_FRAME = re.compile(r"(\d+) bytes \((\w+)")
_EDGE = re.compile(r'edge: \{ sourcename: "([^"]+)" targetname: "([^"]+)"')


def stack_depth(directory: str | Path, root: str = "main", *, recursion: int = 1
                ) -> tuple[int, list[str], list[str]]:
    """The worst stack depth from ``root`` in the call graphs of ``-fcallgraph-info=su``
    (the ``.ci`` files of DIRECTORY): (bytes, the deepest call chain, the functions without a
    measured frame -- libgcc's and libm's routines, compiled without ``-fstack-usage``).

    A recursive function (numpy's pairwise summation, at most ``recursion`` levels deep) is
    counted ``recursion`` times."""
    frames: dict[str, int] = {}
    calls: dict[str, set[str]] = {}
    for ci in Path(directory).glob("*.ci"):
        text = ci.read_text()
        for name, label in _NODE.findall(text):
            m = _FRAME.search(label)
            if m:
                frames[name] = max(frames.get(name, 0), int(m.group(1)))
        for a, b in _EDGE.findall(text):
            calls.setdefault(a, set()).add(b)
    unmeasured: set[str] = set()
    memo: dict[str, tuple[int, list[str]]] = {}

    def depth(f: str, path: tuple[str, ...]) -> tuple[int, list[str]]:
        if f in memo:
            return memo[f]
        if f not in frames:
            unmeasured.add(f)
        best, chain = 0, []
        for g in calls.get(f, ()):
            if g in path or g == f:
                continue                   # recursion: counted below
            d, c = depth(g, (*path, f))
            if d > best:
                best, chain = d, c
        own = frames.get(f, 0) * (recursion if f in calls.get(f, ()) else 1)
        memo[f] = (own + best, [f, *chain])
        return memo[f]

    total, chain = depth(root, ())
    return total, chain, sorted(unmeasured)


def board_size(directory: str | Path) -> dict[str, Any]:
    """Build ``board`` (node_board.c and the core for a Cortex-M4F) in DIRECTORY and measure
    it: bytes of ``.text``, ``.rodata``, ``.data``, ``.bss``, flash (text + rodata + data),
    RAM (data + bss), the worst stack depth from ``main`` and its call chain."""
    elf = build(directory, "board")
    res = subprocess.run(["arm-none-eabi-size", "-A", str(elf)], capture_output=True,
                         text=True, check=True)
    sections = {m.group(1): int(m.group(2))
                for m in re.finditer(r"^(\.\w+)\s+(\d+)", res.stdout, re.M)}
    out: dict[str, Any] = {k.lstrip("."): sections.get(k, 0)
                           for k in (".text", ".rodata", ".data", ".bss")}
    out["flash"] = out["text"] + out["rodata"] + out["data"]
    out["ram"] = out["data"] + out["bss"]
    config = (Path(directory) / "apmpc_config.h").read_text()
    payload = int(re.search(r"#define APMPC_MAX_PAYLOAD (\d+)", config).group(1))  # type: ignore[union-attr]
    levels = max(1, math.ceil(math.log2(max(payload / 8 / 128, 1))) + 1)
    out["stack"], out["stack_chain"], out["stack_unmeasured"] = stack_depth(
        directory, recursion=levels)
    return out
