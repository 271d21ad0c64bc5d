"""The signal policy of every command: SIGINT and SIGTERM stop what computes, keep what is
finished, print one line and exit 128 + the signal's number (:func:`exit_code`: 130 for
Ctrl-C, 143 for SIGTERM).

:class:`Interrupts` serves the commands that compute in the main thread (a run keeps its
partial result, a reproduction stops at once), :class:`SweepStop` a sweep (the first signal
asks it to stop, a second stops at once), :func:`on_sigterm` the event loops of the network
processes, which end their run with the log's end event.
"""

from __future__ import annotations

import contextlib
import signal
from typing import Any, Self

import typer

from ..errors import Cancellation, StopRequested
from . import output as ui

#: What the network processes print when a signal ends them (:func:`exit_on_signal`).
_SIGNAL_TEXT = {"SIGTERM": "terminated (SIGTERM)", "SIGINT": "interrupted (SIGINT)"}


def exit_code(signum: int) -> int:
    """The exit status of a command a signal stopped: 128 + the signal's number."""
    return 128 + int(signum)


class Interrupts:
    """SIGINT and SIGTERM while a command computes: the first one raises ``exc`` in the main
    thread (KeyboardInterrupt: a run stops and keeps its partial result; StopRequested: a
    reproduction stops at once, and ``cancel`` is requested too, so that a run whose solver
    swallowed the interrupt still stops at its next step) and is remembered in ``signum``;
    the previous handlers are restored at the end.

    ``cancel`` (:class:`apmpc.errors.Cancellation`) is the command's stop request, passed
    down to what it computes; there is no process-wide flag."""

    def __init__(self, exc: type[KeyboardInterrupt] = KeyboardInterrupt):
        self.exc = exc
        self.signum: int | None = None
        self.cancel = Cancellation()
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        self.signum = signum
        if issubclass(self.exc, StopRequested):
            self.cancel.request()
        raise self.exc()

    def __enter__(self) -> Self:
        import threading
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(ValueError, OSError):
                    self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}

    @property
    def interrupted(self) -> bool:
        return self.signum is not None


class SweepStop(Interrupts):
    """SIGINT / SIGTERM during a sweep: the first requests ``cancel`` (nothing more is
    submitted, the running cells are cancelled, the finished ones are kept); a second stops
    at once."""

    def _handler(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt()
        self.signum = signum
        self.cancel.request()


def exit_interrupted(what: str, signals: Interrupts) -> None:
    """One line "interrupted: ``what``", then exit :func:`exit_code` of the signal caught
    (of SIGINT when none was: a KeyboardInterrupt from elsewhere)."""
    signum = signals.signum if signals.signum is not None else signal.SIGINT
    ui.err.print(f"interrupted: {what}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(exit_code(signum))


def on_sigterm(stop: Any, seen: list[str], *, sigint: bool = False) -> None:
    """Handle SIGTERM (and, with ``sigint``, SIGINT) in the running event loop:
    ``stop("terminated (SIGTERM)")`` ends the run with its log's end event; ``seen`` records it
    for the exit status.  Taking SIGINT here too does not depend on asyncio's own Ctrl-C
    handling, which a process started with SIGINT ignored (a child of a shell or test runner
    that ignores it) never gets."""
    import asyncio

    def handler(name: str) -> None:
        seen.append(name)
        stop(_SIGNAL_TEXT[name])

    names = ("SIGTERM", "SIGINT") if sigint else ("SIGTERM",)
    # (no signal handlers on Windows or outside the main thread: the defaults stay)
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        for name in names:
            asyncio.get_running_loop().add_signal_handler(getattr(signal, name), handler, name)


def exit_on_signal(seen: list[str]) -> None:
    """After a network process's run: the line of the first signal that ended it, and exit
    :func:`exit_code` of it (nothing when no signal came)."""
    if seen:
        ui.err.print(_SIGNAL_TEXT[seen[0]], markup=False)
        raise typer.Exit(exit_code(signal.Signals[seen[0]]))
