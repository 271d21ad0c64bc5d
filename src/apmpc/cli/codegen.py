"""``apmpc codegen-node``: the plant node of a scenario as portable C99."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from ..errors import InputError
from . import output as ui
from .output import check_directory, fail_input
from .root import app


@app.command("codegen-node")
def codegen_node(
        scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
        out_dir: Annotated[Path, typer.Option("--out", help="Directory of the C sources "
                                              "(created; its files are overwritten).")],
        max_payload: Annotated[int | None, typer.Option(
            "--max-payload", help="Bytes of the largest packet the node holds (default: 4 "
            "times the first packet, at least 1024).")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary.")] = False
        ) -> None:
    """Write the plant node of the scenario's strategy as portable C99 (docs/guide/
    microcontroller.md): the core apmpc_node.c (no heap, no OS calls), its generated
    apmpc_config.h, SHA-256/HMAC, the CasADi-generated model, and node_posix.c with a Makefile
    (make -C DIR builds DIR/apmpc-node, the C twin of apmpc plant)."""
    from ..nodegen import generate_node
    from ..scenario.loading import load_scenario
    try:
        check_directory(out_dir, "--out")
        spec = generate_node(load_scenario(scenario), out_dir, max_payload=max_payload)
    except InputError as exc:
        fail_input(exc)
    if not quiet:
        ui.out.print(f"plant node of {scenario} in {out_dir}: n = {spec.n}, m = {spec.m}, plans "
                     f"{', '.join(spec.plans)}; rules {', '.join(spec.rules)}; packets up to "
                     f"{spec.max_payload} bytes (make -C {out_dir})", markup=False,
                     highlight=False, soft_wrap=True)
