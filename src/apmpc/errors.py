"""Exceptions of apmpc.

Two families matter to users:

* :class:`InputError` -- something the user gave is wrong (a matrix shape, an indefinite Q, an
  unknown strategy, an infeasible first OCP).  The command line turns it into a one-line message
  and exit status 2.  ``source`` names the file (or the Python argument) and ``key`` the entry.
* :class:`SolverFailure` -- an optimiser failed during a run.  The controller node records it and
  the loop follows the fallback rule; a run never stops half-way because of it.
"""

from __future__ import annotations

import threading


class ApmpcError(Exception):
    """Base class of every error raised on purpose by apmpc."""


class InputError(ApmpcError, ValueError):
    """Bad user input: the message names where (``source``), which entry (``key``) and what
    was expected.

    Parameters
    ----------
    message : str
        What was expected and what was found (any other object is shown as ``str()`` does).
    key : str, optional
        The entry at fault.  The library names its Python parameter, e.g. ``"Q"``,
        ``"delta"`` or ``"constants.L_phi"``; the scenario layer replaces it by the entry's
        place in the file, e.g. ``"[cost] Q"`` (``apmpc.scenario.loading.PARAMETER_LOCATIONS``).
    source : str, optional
        The scenario file (or ``"argument"`` when the value came from Python).
    """

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None):
        self.message = str(message)
        self.key = key
        self.source = source
        super().__init__(self.one_line())

    def one_line(self) -> str:
        """The message as the command line prints it: ``FILE: KEY: message``."""
        parts = [p for p in (self.source, self.key) if p]
        prefix = ": ".join(parts)
        text = " ".join(self.message.split())
        return f"{prefix}: {text}" if prefix else text

    def located(self, *, source: str | None = None, key: str | None = None) -> InputError:
        """A copy with the location filled in where it was missing."""
        return InputError(self.message, key=self.key or key, source=self.source or source)


class InfeasibleProblem(ApmpcError):
    """An optimal control problem has no feasible point (for this state)."""


class SolverFailure(ApmpcError):
    """An optimiser did not return a usable solution (iteration limit, numerical trouble...)."""


class StopRequested(KeyboardInterrupt):
    """Stop the whole job now (Ctrl-C or SIGTERM during ``apmpc reproduce``, or a
    :class:`Cancellation` requested).

    A plain :class:`KeyboardInterrupt` inside :func:`apmpc.simulate` ends that run and returns
    its partial result (``completed`` False); this subclass is not caught there, so a sequence
    of runs (a thesis target) stops at once instead of going on to its next run.
    """


class Cancellation:
    """An explicit request to stop a job, passed down to what computes it (no global flag).

    The command line makes one per command (``apmpc.cli.signals.Interrupts``) and
    requests it on Ctrl-C or SIGTERM; a Python caller makes its own and calls
    :meth:`request` from any thread.  :func:`apmpc.simulate` (``cancel=``) and
    :meth:`apmpc.scenario.build.Scenario.run` look at it at every step of the run: once it
    is requested, the run raises :class:`StopRequested` there, even when a solver swallowed
    the KeyboardInterrupt that came with the signal; a serial sweep stops its running cell
    the same way, and submits no more.  Calling it (``cancel()``) tells whether it was
    requested, so that it serves wherever a ``stop()`` callable is expected.

    Examples
    --------
    >>> import threading
    >>> cancel = Cancellation()
    >>> timer = threading.Timer(5.0, cancel.request)     # stop whatever runs after 5 s
    >>> cancel.requested
    False
    """

    def __init__(self) -> None:
        self._event = threading.Event()

    def request(self) -> None:
        """Ask the job to stop (idempotent; safe from a signal handler or another thread)."""
        self._event.set()

    @property
    def requested(self) -> bool:
        """Whether :meth:`request` was called."""
        return self._event.is_set()

    def check(self) -> None:
        """Raise :class:`StopRequested` when the job is to stop."""
        if self._event.is_set():
            raise StopRequested()

    def __call__(self) -> bool:
        return self._event.is_set()
