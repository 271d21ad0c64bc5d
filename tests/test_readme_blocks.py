"""A new user's first hour (issue 30): every ```bash, ```sh and ```python block of README.md and
of the user guide (docs/guide/*.md) runs as written, from a fresh directory.

Each document's blocks run in order in one temporary directory (a later block may read what an
earlier one wrote, as a reader following the page would), with the venv's ``bin`` first on
PATH (``apmpc``, ``python``); a command written ``.venv/bin/X`` runs the venv's X.  A shell
block runs under ``bash -e -o pipefail`` (a failing command, or a failing command inside a
pipe, fails the block) and must exit 0; a Python block is written to a file and run with the
venv's python, and must exit 0 too.

**The two-shell network blocks** (a block with ``apmpc controller``) run as the processes a
user starts in two shells: the commands before the controller in order, the controller in the
background (the test waits for its "listening on" line), every ``apmpc plant`` of the block at
once (each must exit 0), then SIGINT to the controller (Ctrl-C in its shell; it must still be
running, and it must stop), then the rest (``apmpc summarize``).  The documents run side by
side, two at a time, but a network block runs alone (its processes keep the wall clock, and
a loaded machine makes their packets late).  When 127.0.0.1:47800 is taken (by anything else
on the machine) a document's 47800 is replaced by a free port, the only change made to a
block.

``jq`` may be missing: the test then puts a stand-in first on PATH that prints the member a
``.a.b`` filter names (the only filter the documents use).

Blocks that cannot run in the default test run are listed in :data:`EXCLUDED`, each with its
reason; those marked slow run with ``APMPC_SLOW_DOCS=1`` (minutes).  docs/index.md's block
is run by tests/test_docs_site.py.  Runtime of the default run: 70 to 105 s on 2 shared cores
(measured while other test runs shared them).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOCUMENTS = ["README.md", *sorted(p.relative_to(REPO).as_posix()
                                  for p in (REPO / "docs" / "guide").glob("*.md"))]
BIN = Path(sys.executable).parent
SLOW = os.environ.get("APMPC_SLOW_DOCS") == "1"
PORT = 47800
#: Longest a command may take (a slow one: a thesis target, a capacity search).
COMMAND_TIMEOUT = 1800.0 if SLOW else 600.0


@dataclass(frozen=True)
class Exclusion:
    """A block the default run does not run: the ``text`` it contains and why.  ``slow``: it
    runs with APMPC_SLOW_DOCS=1; ``instead``: with APMPC_SLOW_DOCS=1 this command runs in its
    place (the block's part that is not an install)."""

    text: str
    reason: str
    slow: bool = False
    instead: str | None = None


EXCLUDED = (
    Exclusion("pip install -e . && .venv/bin/apmpc reproduce all",
              "an install (.ci/run performs it) and `apmpc reproduce all` (minutes)",
              instead="apmpc reproduce all"),
    Exclusion('pip install -e ".[test]" && .venv/bin/mypy && .venv/bin/pytest',
              "an install, the type check and the whole test suite (.ci/run performs them)"),
    Exclusion("source .venv/bin/activate",
              "activates the clone's environment; the test puts the venv's bin on PATH"),
    Exclusion('pip install -e ".[docs]" && .venv/bin/mkdocs serve',
              "an install and a server (tests/test_docs_site.py builds the site)"),
    Exclusion("tools/paper_figures.py",
              "a script of the clone that rewrites the checked-in figures (tests/test_figures.py)"),
    Exclusion("tools/guide_figures.py",
              "a script of the clone that rewrites the checked-in figure of the guide"),
    Exclusion("apmpc capacity example:ten-motors --loops 1:60 --seeds 3",
              "the capacity search of the headline figure: minutes", slow=True),
    Exclusion("apmpc capacity example:ten-motors --loops 1:60\n",
              "the capacity search on one seed: minutes", slow=True),
    Exclusion("--plant-id 2 --key-file keys/2.key",
              "two plants in real time (no --time-scale): 60 s of the wall clock; the "
              "two-shell blocks with --time-scale run the same processes", slow=True),
    Exclusion("node/apmpc-node --controller",
              "the C plant node: a C compiler, and 60 s of the wall clock (--time-scale 1)",
              slow=True),
)


#: The futures of the documents' runs: (the blocks run with their times, those left out).
Runs = dict[str, "Future[tuple[list[str], list[str]]]"]


@dataclass(frozen=True)
class Block:
    """One fenced block of a document: its language, first line (1-based) and text."""

    document: str
    line: int
    lang: str
    text: str

    @property
    def where(self) -> str:
        return f"{self.document}:{self.line}"


FENCE = re.compile(r"^```(bash|sh|python)[ \t]*\n(.*?)^```[ \t]*$", re.M | re.S)


def blocks(document: str) -> list[Block]:
    """The bash, sh and python blocks of a document, in order."""
    text = (REPO / document).read_text(encoding="utf-8")
    return [Block(document, text.count("\n", 0, m.start()) + 1, m.group(1), m.group(2))
            for m in FENCE.finditer(text)]


def exclusion(block: Block) -> Exclusion | None:
    return next((e for e in EXCLUDED if e.text in block.text), None)


# ---------------------------------------------------------------------------------------------
# running a document


class BlockFailed(AssertionError):
    pass


def _bindable(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _port() -> int:
    """47800 when it is free, else a free port (network blocks run one at a time)."""
    if _bindable(PORT):
        return PORT
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


JQ_STAND_IN = """#!{python}
\"\"\"A stand-in for jq (not installed here): prints the member a .a.b filter names.\"\"\"
import json, sys
value = json.load(sys.stdin)
for part in [p for p in sys.argv[1].split(".") if p]:
    value = value[part]
print(json.dumps(value, indent=2))
"""


def _environment(work: Path) -> dict[str, str]:
    env = dict(os.environ)
    path = [str(BIN)]
    if shutil.which("jq") is None:
        stand_in = work / ".bin" / "jq"
        stand_in.parent.mkdir()
        stand_in.write_text(JQ_STAND_IN.format(python=sys.executable))
        stand_in.chmod(0o755)
        path.insert(0, str(stand_in.parent))
    env["PATH"] = os.pathsep.join([*path, env.get("PATH", "")])
    env["MPLBACKEND"] = "Agg"
    env.pop("VIRTUAL_ENV", None)
    return env


def _venv(text: str) -> str:
    """``.venv/bin/X`` is the venv's X (the document's reader is in the clone's root)."""
    return re.sub(r"(?<![\w/.])\.venv/bin/", f"{BIN}/", text)


def _tail(text: str, lines: int = 25) -> str:
    return "\n".join(text.strip().splitlines()[-lines:])


class _Machine:
    """The machine's share of each block: ordinary blocks run side by side, a network block
    (plant and controller on the wall clock, sensitive to a loaded machine) runs alone."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._shared = 0
        self._alone = False
        self._waiting = 0

    @contextmanager
    def shared(self) -> Iterator[None]:
        with self._cond:
            self._cond.wait_for(lambda: not self._alone and not self._waiting)
            self._shared += 1
        try:
            yield
        finally:
            with self._cond:
                self._shared -= 1
                self._cond.notify_all()

    @contextmanager
    def alone(self) -> Iterator[None]:
        with self._cond:
            self._waiting += 1
            self._cond.wait_for(lambda: not self._alone and self._shared == 0)
            self._waiting -= 1
            self._alone = True
        try:
            yield
        finally:
            with self._cond:
                self._alone = False
                self._cond.notify_all()


MACHINE = _Machine()


def _run(command: str, block: Block, work: Path, env: dict[str, str]) -> None:
    try:
        res = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", command], cwd=work, env=env,
                             capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
    except subprocess.TimeoutExpired:
        raise BlockFailed(f"{block.where}: did not finish in {COMMAND_TIMEOUT:.0f} s:\n"
                          f"{command}") from None
    if res.returncode != 0:
        raise BlockFailed(f"{block.where}: exit {res.returncode}:\n{command}\n--- stdout\n"
                          f"{_tail(res.stdout)}\n--- stderr\n{_tail(res.stderr)}")


def _commands(text: str) -> list[str]:
    """The block's commands: its lines with backslash continuations joined, comments and
    blank lines left out."""
    out: list[str] = []
    for line in text.replace("\\\n", " ").splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            out.append(line)
    return out


def _is(command: str, *programs: str) -> bool:
    first = command.split()[0].rsplit("/", 1)[-1] + " " + [*command.split(), ""][1]
    return any(first.startswith(p) for p in programs)


def _run_network(block: Block, work: Path, env: dict[str, str]) -> None:
    """A two-shell block: the controller in the background, the plants at once, then Ctrl-C
    to the controller, then the rest."""
    controller: subprocess.Popen[str] | None = None
    plants: list[tuple[str, subprocess.Popen[str]]] = []
    try:
        for command in _commands(block.text):
            if _is(command, "apmpc controller"):
                controller = subprocess.Popen(["bash", "-c", f"exec {command}"], cwd=work,
                                              env=env, stdout=subprocess.PIPE,
                                              stderr=subprocess.STDOUT, text=True)
                seen: list[str] = []
                for line in controller.stdout:  # type: ignore[union-attr]
                    seen.append(line)
                    if "listening on" in line:
                        break
                else:
                    raise BlockFailed(f"{block.where}: the controller stopped before listening "
                                      f"(exit {controller.wait()}):\n{command}\n"
                                      f"{_tail(''.join(seen))}")
                threading.Thread(target=controller.stdout.read, daemon=True).start()  # type: ignore[union-attr]
            elif _is(command, "apmpc plant", "apmpc-node "):
                plants.append((command, subprocess.Popen(
                    ["bash", "-e", "-o", "pipefail", "-c", command], cwd=work, env=env,
                    stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
            else:
                _wait_plants(plants, block)
                if controller is not None and plants:
                    _stop(controller, block)
                    controller, plants = None, []
                _run(command, block, work, env)
        _wait_plants(plants, block)
        if controller is not None:
            _stop(controller, block)
            controller = None
    finally:
        for _, p in plants:
            if p.poll() is None:
                p.kill()
        if controller is not None and controller.poll() is None:
            controller.kill()


def _wait_plants(plants: list[tuple[str, subprocess.Popen[str]]], block: Block) -> None:
    for command, p in plants:
        try:
            out, err = p.communicate(timeout=COMMAND_TIMEOUT)
        except subprocess.TimeoutExpired:
            raise BlockFailed(f"{block.where}: the plant did not finish in "
                              f"{COMMAND_TIMEOUT:.0f} s:\n{command}") from None
        if p.returncode != 0:
            raise BlockFailed(f"{block.where}: the plant exited {p.returncode}:\n{command}\n"
                              f"--- stdout\n{_tail(out)}\n--- stderr\n{_tail(err)}")


def _stop(controller: subprocess.Popen[str], block: Block) -> None:
    """Ctrl-C in the controller's shell, after its plants finished."""
    if controller.poll() is not None:
        raise BlockFailed(f"{block.where}: the controller exited {controller.returncode} "
                          "before its plants finished")
    controller.send_signal(signal.SIGINT)
    try:
        controller.wait(timeout=60)
    except subprocess.TimeoutExpired:
        raise BlockFailed(f"{block.where}: the controller did not stop on SIGINT") from None


def run_document(document: str, work: Path) -> tuple[list[str], list[str]]:
    """Run a document's blocks in order in ``work``: the blocks run, each with its time, and
    those left out, each with the reason."""
    env = _environment(work)
    ran: list[str] = []
    skipped: list[str] = []
    for block in blocks(document):
        excluded = exclusion(block)
        text = block.text
        if excluded is not None:
            if not SLOW or not (excluded.slow or excluded.instead):
                skipped.append(f"{block.where}: {excluded.reason}")
                continue
            text = excluded.instead or text
        if f"127.0.0.1:{PORT}" in text:
            text = text.replace(f"127.0.0.1:{PORT}", f"127.0.0.1:{_port()}")
        text = _venv(text)
        block = Block(block.document, block.line, block.lang, text)
        started = time.monotonic()
        if block.lang == "python":
            script = work / f"block_{block.line}.py"
            script.write_text(text, encoding="utf-8")
            with MACHINE.shared():
                _run(f"python {script.name}", block, work, env)
        elif any(_is(c, "apmpc controller") for c in _commands(text)):
            with MACHINE.alone():
                _run_network(block, work, env)
        else:
            with MACHINE.shared():
                _run(text, block, work, env)
        ran.append(f"{block.where} {time.monotonic() - started:.0f} s")
    return ran, skipped


# ---------------------------------------------------------------------------------------------
# the tests


@pytest.fixture(scope="module")
def runs(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
         ) -> Runs:
    """Every selected document, run side by side (two at a time), longest first."""
    selected = [item.callspec.params["document"] for item in request.session.items
                if item.module is request.module and hasattr(item, "callspec")
                and "document" in item.callspec.params]
    order = sorted(set(selected), key=lambda d: -len(blocks(d)))
    pool = ThreadPoolExecutor(max_workers=2)
    request.addfinalizer(lambda: pool.shutdown(wait=True))
    return {d: pool.submit(run_document, d, tmp_path_factory.mktemp(Path(d).stem))
            for d in order}


@pytest.mark.parametrize("document", [d for d in DOCUMENTS if blocks(d)])
def test_every_block_of_the_document_runs_as_written(document: str,
                                                    runs: Runs) -> None:
    """The document's shell blocks exit 0 and its Python blocks run, in order, from a fresh
    directory (the excluded ones aside, each with its reason)."""
    ran, skipped = runs[document].result()
    print(f"{document}: ran {', '.join(ran) or 'none'}; left out: {'; '.join(skipped) or 'none'}")


def test_every_exclusion_names_a_block_of_the_documents() -> None:
    """The exclusion list does not outlive the blocks it excludes: each names a block."""
    texts = [b.text for d in DOCUMENTS for b in blocks(d)]
    for e in EXCLUDED:
        assert sum(e.text in t for t in texts) >= 1, f"no block contains {e.text!r}"


def test_the_readme_names_only_shipped_examples() -> None:
    """Every example:NAME of the README and the guide's blocks is a shipped scenario, network or
    study (what `apmpc list` shows)."""
    from apmpc.scenario.loading import example_scenarios
    from apmpc.scenario.network_file import example_networks
    from apmpc.study.sweep_file import example_studies
    shipped = {*example_scenarios(), *example_networks(), *example_studies()}
    named = {m for d in DOCUMENTS for b in blocks(d)
             for m in re.findall(r"example:[\w.-]+", b.text)}
    assert named and named <= shipped, sorted(named - shipped)


def test_the_jq_stand_in_prints_the_member(tmp_path: Path) -> None:
    """The stand-in used where jq is missing prints what jq prints for a .a.b filter."""
    script = tmp_path / "jq"
    script.write_text(JQ_STAND_IN.format(python=sys.executable))
    res = subprocess.run([sys.executable, str(script), ".metrics.cost"], text=True,
                         input=json.dumps({"metrics": {"cost": 0.5}}), capture_output=True)
    assert res.returncode == 0 and json.loads(res.stdout) == 0.5


def test_the_shipped_studies_resolve_and_are_listed() -> None:
    """`apmpc sweep example:NAME` reads a study shipped with the package (its scenario path is
    relative to the study file), an unknown name lists the shipped ones, and `apmpc list` shows
    each with its command."""
    from typer.testing import CliRunner

    from apmpc.cli import app
    from apmpc.errors import InputError
    from apmpc.study import read_sweep
    from apmpc.study.sweep_file import example_studies
    assert "example:dc-motor-loss" in example_studies()
    sweep = read_sweep("example:dc-motor-loss")
    assert sweep.name == "dc-motor-loss" and len(list(sweep.cells())) == 12
    with pytest.raises(InputError, match="expected one of example:dc-motor-loss"):
        read_sweep("example:no-such-study")
    res = CliRunner().invoke(app, ["list"], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    assert "apmpc sweep example:dc-motor-loss --out results/dc-motor-loss" in res.output
    assert "apmpc network example:ten-motors" in res.output
