"""``python -m apmpc`` runs the command line."""

from .cli import main

main()
