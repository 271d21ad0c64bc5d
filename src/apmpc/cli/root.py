"""The root of the ``apmpc`` command: the typer application every command module registers
on, ``--version`` and ``apmpc version``, and :func:`main`, the console script's entry point.
"""

from __future__ import annotations

import signal
import sys
from typing import Annotated

import typer

from .. import __version__
from . import output as ui
from .signals import exit_code

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Aperiodic (event- and self-triggered) MPC for networked control "
                       "systems.")


def _version() -> str:
    """The package's version (``apmpc.__version__``, the version of its metadata: without
    importing importlib.metadata, a tenth of a second of the start-up)."""
    return __version__


def _print_version(value: bool) -> None:
    if value:
        ui.out.print(_version(), markup=False, highlight=False)
        raise typer.Exit()


@app.callback()
def _main(show_version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True,
        help="Print the version and exit.")] = False) -> None:
    """Aperiodic (event- and self-triggered) MPC for networked control systems."""


@app.command()
def version() -> None:
    """Print the version (as apmpc --version)."""
    ui.out.print(_version(), markup=False, highlight=False)


def main() -> None:
    """Entry point of the console script."""
    try:
        app()
    except KeyboardInterrupt:
        ui.err.print("interrupted", markup=False)
        sys.exit(exit_code(signal.SIGINT))
