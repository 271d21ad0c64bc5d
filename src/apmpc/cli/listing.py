"""``apmpc list``: the registered parts (strategies, plant models, ...), the thesis targets,
the example scenarios, networks and studies.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.markup import escape
from rich.table import Table

from . import output as ui
from .root import app

#: A column of a registry's table: its header and its cell of an entry.
Column = tuple[str, Callable[[Any], str]]
#: The columns of an entry that describes itself (:class:`apmpc._registry.Described`).
DESCRIBED: tuple[Column, ...] = (("aliases", lambda e: ", ".join(e.aliases)),
                                 ("what it is", lambda e: e.summary))


@dataclass(frozen=True)
class Listed:
    """A registry shown by ``apmpc list``: one table with a row per entry (its name, the
    ``columns``, and where it came from: "built-in" or the plug-in's package), and one
    warning line per plug-in that could not be loaded.

    Attributes
    ----------
    title : str
        The table's title: what the entries are and the key that names one (rich markup).
    registry : str
        Where the :class:`apmpc._registry.Registry` is, "module:NAME" (imported when listed).
    columns : tuple of (header, cell)
        The columns between the name and the origin.
    """

    title: str
    registry: str
    columns: tuple[Column, ...] = DESCRIBED

    def load(self) -> Any:
        module, _, name = self.registry.partition(":")
        return getattr(importlib.import_module(module), name)


#: Every registry ``apmpc list`` shows, in this order: a new kind of part is one more line.
REGISTRIES = (
    Listed("strategies (\\[controller] strategy = ...)", "apmpc.scenario.registry:STRATEGIES"),
    Listed("plant models (\\[plant] model = ...)", "apmpc.models.plants:PLANTS",
           (("local law", lambda p: "yes" if p.local_law is not None else ""),)),
    Listed("QP/LP solvers (\\[controller] solver = ...)", "apmpc.numerics.solvers:QP_SOLVERS",
           (*DESCRIBED, ("installed", lambda e: "yes" if e.installed else "no"))),
    Listed("NLP solvers (\\[controller] solver = ...)", "apmpc.numerics.nlp_solvers:NLP_SOLVERS"),
    Listed("loss and delay models (\\[channel] loss_model = ..., delay_model = ...)",
           "apmpc.loop.channel_models:CHANNELS"),
    Listed("MACs (a network file's \\[channel] mac = ...)", "apmpc.loop.medium:MACS"),
)


def _registry_table(listed: Listed, registry: Any) -> Table:
    table = Table(title=listed.title, header_style="bold")
    for header in ("name", *(h for h, _ in listed.columns), "from"):
        table.add_column(header)
    for r in registry.registered():
        table.add_row(escape(r.entry.name), *(escape(cell(r.entry)) for _, cell in listed.columns),
                      escape(r.origin))
    return table


@app.command("list")
def list_cmd() -> None:
    """List the registered parts (strategies, plant models, solvers, loss and delay models,
    MACs; built-in or from a plug-in), the thesis targets, the example scenarios, networks
    and studies (each with the command that runs it, from any directory)."""
    from .. import thesis
    from ..scenario.loading import example_scenarios, thesis_scenarios
    from ..scenario.thesis_examples import EXAMPLES
    broken = []
    for listed in REGISTRIES:
        registry = listed.load()
        ui.out.print(_registry_table(listed, registry))
        broken += registry.broken
    for line in broken:                   # one line each, the rest loads
        ui.err.print(f"warning: {line}", markup=False, highlight=False, soft_wrap=True)
    t = Table(title="thesis targets", header_style="bold")
    t.add_column("command")
    t.add_column("what it reproduces")
    for target in thesis.targets():
        t.add_row(f"apmpc reproduce {target.name}", escape(target.title))
    t.add_row("apmpc reproduce all", "every target above")
    ui.out.print(t)
    t = Table(title="example scenarios (also for apmpc controller, plant, contractive-set)",
              header_style="bold")
    t.add_column("command")
    t.add_column("description")
    for name in thesis_scenarios():
        t.add_row(f"apmpc run {name}",
                  escape(EXAMPLES[name.split(":", 1)[1]]["description"]))
    for name, path in example_scenarios().items():
        t.add_row(f"apmpc run {name}", escape(_first_comment(path)))
    ui.out.print(t)
    from ..scenario.network_file import example_networks
    t = Table(title="example networks (several loops on one channel)", header_style="bold")
    t.add_column("command")
    t.add_column("description")
    for name, path in example_networks().items():
        t.add_row(f"apmpc network {name}", escape(_first_comment(path)))
        t.add_row(f"apmpc capacity {name}", "loops that fit, per strategy")
    ui.out.print(t)
    from ..study.sweep_file import example_studies
    t = Table(title="example studies (parameter sweeps; apmpc report DIR writes their report)",
              header_style="bold")
    t.add_column("command", no_wrap=True)
    t.add_column("description")
    for name, path in example_studies().items():
        t.add_row(f"apmpc sweep {name} --out results/{path.stem}", escape(_first_comment(path)))
    ui.out.print(t)


def _first_comment(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""
