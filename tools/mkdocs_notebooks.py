"""MkDocs hook: the tutorial notebooks are executed before the site renders them, so that their
pages show their outputs (tables, figures, the JSON line each tutorial ends with).

Each ``docs/tutorials/*.ipynb`` runs top to bottom with nbclient, in a kernel of the interpreter
that runs MkDocs (a kernelspec in a temporary directory that points at ``sys.executable``, so the
site shows what this installation of apmpc computes), in a temporary working directory, with a
time limit per cell (``APMPC_DOCS_CELL_TIMEOUT``, default 300 s).  A cell that raises or runs out
of time fails the build.  The executed copy goes to ``APMPC_DOCS_EXECUTED`` (default
``.cache/apmpc-notebooks``), under a folder named after a hash of the notebook and of apmpc's
sources, so that a rebuild with nothing changed reuses it; the page is rendered from that copy by
mkdocs-jupyter (which itself executes nothing).  ``APMPC_DOCS_EXECUTE=false`` renders the
notebooks as committed, without outputs, for a quick ``mkdocs serve``.

The committed notebooks hold no outputs (tests/test_notebooks.py checks it); the tests read the
executed copies of the site's own build, so the notebooks run once per test session.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

from mkdocs.plugins import event_priority

ROOT = Path(__file__).resolve().parents[1]


def _sources_digest() -> str:
    """A hash of apmpc's Python sources: an executed copy is reused only for the code it ran."""
    h = hashlib.sha256()
    for path in sorted((ROOT / "src" / "apmpc").rglob("*")):
        if path.is_file() and path.suffix in {".py", ".toml"}:
            h.update(str(path.relative_to(ROOT)).encode())
            h.update(path.read_bytes())
    return h.hexdigest()


def execute_notebook(source: Path, target: Path, cell_timeout: int) -> None:
    """Run the notebook ``source`` in a kernel of ``sys.executable`` and write it, with its
    outputs, to ``target``."""
    import nbclient
    import nbformat
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import KernelManager

    with tempfile.TemporaryDirectory(prefix="apmpc-nb-") as tmp:
        spec = Path(tmp) / "kernels" / "apmpc-docs"
        spec.mkdir(parents=True)
        (spec / "kernel.json").write_text(json.dumps({
            "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
            "display_name": "apmpc docs kernel", "language": "python"}))
        km = KernelManager(kernel_name="apmpc-docs",
                           kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(spec.parent)]))
        work = Path(tmp) / "work"
        work.mkdir()
        nb = nbformat.read(source, as_version=4)
        nbclient.NotebookClient(nb, km=km, timeout=cell_timeout,
                                resources={"metadata": {"path": str(work)}}).execute()
    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_suffix(".partial")
    nbformat.write(nb, partial)
    partial.replace(target)


@event_priority(-50)     # after mkdocs-jupyter has wrapped the notebooks as pages
def on_files(files: Any, config: Any) -> Any:
    """Point each tutorial notebook's page at its executed copy."""
    if os.environ.get("APMPC_DOCS_EXECUTE", "true").strip().lower() in {"0", "false", "no"}:
        return files
    out = Path(os.environ.get("APMPC_DOCS_EXECUTED", ROOT / ".cache" / "apmpc-notebooks"))
    timeout = int(os.environ.get("APMPC_DOCS_CELL_TIMEOUT", "300"))
    digest = None
    for file in files:
        if not (file.src_uri.startswith("tutorials/") and file.src_uri.endswith(".ipynb")):
            continue
        source = Path(file.abs_src_path)
        digest = digest or _sources_digest()
        key = hashlib.sha256(source.read_bytes() + digest.encode()).hexdigest()[:16]
        # the same relative path under the key's folder, which mkdocs-jupyter's include pattern
        # (tutorials/*.ipynb) still matches
        target = out / key / file.src_uri
        if not target.exists():
            execute_notebook(source, target, timeout)
        file.abs_src_path = str(target)
    return files
