"""The wheel outside the repository (issue 17): built from this checkout, installed into a
directory of its own and run from a temporary directory with that directory first on the
path (so the wheel's copy, not the editable install, is imported): `apmpc list` shows the
shipped examples, an example and a thesis table run.  The example scenarios, their dynamics
modules and the example networks are in the wheel."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "src" / "apmpc" / "examples"


def _run(args: list[str], cwd: Path, env: dict[str, str] | None = None,
         timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=timeout, check=False)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel of this checkout: pip's isolated build (setuptools from the package index),
    else a build with the environment's setuptools.  It is built from a copy of the project's
    files (as a fresh clone has them): an in-tree build would leave build/ in the checkout,
    whose stale modules setuptools would put in later wheels."""
    out = tmp_path_factory.mktemp("wheel")
    tree = tmp_path_factory.mktemp("tree")
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(REPO / name, tree / name)
    shutil.copytree(REPO / "src", tree / "src", ignore=shutil.ignore_patterns(
        "__pycache__", "*.pyc", "*.egg-info"))
    base = [sys.executable, "-m", "pip", "wheel", "--no-deps", "--quiet", "-w", str(out)]
    tries = []
    for extra in ([], ["--no-build-isolation"]):
        res = _run([*base, *extra, str(tree)], cwd=out)
        tries.append(res.stdout[-2000:] + res.stderr[-2000:])
        wheels = list(out.glob("apmpc-*.whl"))
        if res.returncode == 0 and wheels:
            return wheels[0]
    pytest.fail("the wheel does not build:\n" + "\n---\n".join(tries))


@pytest.fixture(scope="module")
def site(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    target = tmp_path_factory.mktemp("site")
    res = _run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target",
                str(target), str(wheel)], cwd=target)
    assert res.returncode == 0, res.stderr
    return target


def test_the_wheel_ships_the_examples(wheel: Path) -> None:
    """Every example scenario, dynamics module, network and study file of the source tree, the
    C plant node's sources (and py.typed) are in the wheel."""
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = [p.relative_to(EXAMPLES.parent.parent).as_posix()
               for pattern in ("*.toml", "*.py", "networks/*.toml", "studies/*.toml")
               for p in EXAMPLES.glob(pattern)]
    assert len([s for s in shipped if s.endswith(".py")]) >= 3
    assert "apmpc/examples/networks/ten-motors.toml" in shipped
    # the C plant node's sources, which apmpc codegen-node copies (src/apmpc/nodegen/c/)
    shipped += [p.relative_to(EXAMPLES.parent.parent).as_posix()
                for p in (EXAMPLES.parent / "nodegen" / "c").iterdir() if p.is_file()]
    missing = sorted(set(shipped) - names)
    assert not missing, f"not in the wheel: {missing}"
    assert "apmpc/py.typed" in names
    assert any(n.endswith("entry_points.txt") for n in names)
    # the modules of the source tree, no stale one (a plotting.py next to plotting/)
    modules = {p.relative_to(EXAMPLES.parent.parent).as_posix()
               for p in (EXAMPLES.parent).rglob("*.py") if "__pycache__" not in p.parts}
    assert {n for n in names if n.endswith(".py")} == modules


def test_the_wheel_runs_outside_the_repository(site: Path, tmp_path: Path) -> None:
    work = tmp_path / "elsewhere"
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "APMPC_CACHE_DIR": str(tmp_path / "cache"),
           "MPLBACKEND": "Agg"}
    python = [sys.executable, "-m", "apmpc"]
    res = _run([sys.executable, "-c", "import apmpc; print(apmpc.__file__)"], work, env)
    assert res.returncode == 0, res.stderr
    assert Path(res.stdout.strip()).is_relative_to(site), res.stdout

    res = _run([*python, "list"], work, env)
    assert res.returncode == 0, res.stderr
    for row in ("apmpc run example:cart-pendulum-lossy", "apmpc run example:dc-motor",
                "apmpc run example:pendulum-adaptive-samples", "apmpc run thesis:example-3.2",
                "apmpc reproduce table-3.2"):
        assert row in res.stdout, row

    res = _run([*python, "run", "example:dc-motor", "--json", "run.json"], work, env)
    assert res.returncode == 0, res.stderr
    assert "transmissions" in res.stdout and (work / "run.json").is_file()

    res = _run([*python, "reproduce", "table-3.2"], work, env)
    assert res.returncode == 0, res.stderr
    assert "Table 3.2" in res.stdout and "Transmission instants" in res.stdout
    assert "table-3.2: done in" in res.stderr
