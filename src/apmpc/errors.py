"""Exceptions of apmpc.

Two families matter to users:

* :class:`InputError` -- something the user gave is wrong (a matrix shape, an indefinite Q, an
  unknown strategy, an infeasible first OCP).  The command line turns it into a one-line message
  and exit status 2.  ``source`` names the file (or the Python argument) and ``key`` the entry.
* :class:`SolverFailure` -- an optimiser failed during a run.  The controller node records it and
  the loop follows the fallback rule; a run never stops half-way because of it.
"""

from __future__ import annotations


class ApmpcError(Exception):
    """Base class of every error raised on purpose by apmpc."""


class InputError(ApmpcError, ValueError):
    """Bad user input: the message names where (``source``), which entry (``key``) and what
    was expected.

    Parameters
    ----------
    message : str
        What was expected and what was found.
    key : str, optional
        The entry at fault, e.g. ``"[cost] Q"`` or ``"Q"`` for a Python argument.
    source : str, optional
        The scenario file (or ``"argument"`` when the value came from Python).
    """

    def __init__(self, message: str, *, key: str | None = None, source: str | None = None):
        self.message = message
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
