"""A throw-away plug-in package for the tests of third-party entries (issue 28): its module
and dist-info (with ``entry_points.txt``) in a directory put on PYTHONPATH, and the command
line run with it in a subprocess, as a user's environment with the package installed would."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path


def install_plugin(tmp_path: Path, name: str, version: str, source: str,
                   entry_points: str) -> dict[str, str]:
    """Write package ``name`` (``source`` as its ``__init__.py``) and its dist-info under
    ``tmp_path / "site"``; the environment in which it is installed."""
    site = tmp_path / "site"
    (site / name).mkdir(parents=True)
    (site / name / "__init__.py").write_text(source, encoding="utf-8")
    dist = site / f"{name}-{version}.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n",
                                   encoding="utf-8")
    (dist / "entry_points.txt").write_text(textwrap.dedent(entry_points), encoding="utf-8")
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path, "COLUMNS": "200"}


def apmpc_cli(args: list[str], env: dict[str, str], cwd: Path
              ) -> subprocess.CompletedProcess[str]:
    """``python -m apmpc ARGS`` in ``env``, its output captured."""
    return subprocess.run([sys.executable, "-m", "apmpc", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=300, check=False)
