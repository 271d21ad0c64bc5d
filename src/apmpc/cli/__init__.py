"""The ``apmpc`` command: run scenarios, list what exists, reproduce the thesis.

Exit status: 0 success; 2 bad input (one line naming the file, the key and what was expected;
no traceback); 1 a failure at run time (the results computed so far are still written).

One module per command group, each registering its commands on :data:`app`
(:mod:`.root`): :mod:`.run`, :mod:`.reproduce`, :mod:`.study` (sweep, report, compare),
:mod:`.network` (network, capacity: loops on one simulated channel), :mod:`.processes`
(controller, plant, loadgen: the loop over UDP) with :mod:`.summarize` (their logs),
:mod:`.sets` (contractive-set), :mod:`.listing` (list) and :mod:`.codegen` (codegen-node).
What they share: the consoles, tables and output checks (:mod:`.output`), the printed result
of a run (:mod:`.results`), the progress display (:mod:`.progress`) and the signal policy
(:mod:`.signals`).  Every module imports typer and rich only; the library's layers are
imported inside the commands, so that ``apmpc --version`` stays fast.
"""

# importing the command modules registers their commands
from . import (  # noqa: F401
    codegen,
    listing,
    network,
    processes,
    reproduce,
    run,
    sets,
    study,
    summarize,
)
from .root import app, main

__all__ = ["app", "main"]

#: The order of the commands in ``apmpc --help``.
_HELP_ORDER = ("run", "network", "capacity", "compare", "report", "list", "reproduce",
               "contractive-set", "controller", "plant", "summarize", "loadgen", "sweep",
               "codegen-node", "version")
app.registered_commands.sort(key=lambda command: _HELP_ORDER.index(
    command.name or getattr(command.callback, "__name__", "")))
