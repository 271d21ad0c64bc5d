"""The documentation site (mkdocs.yml) builds with ``mkdocs build --strict``: a broken link, a
nav entry without its page, a docstring that griffe cannot parse or a Markdown cross-reference
to nothing fails the run.  The API reference holds the docs of the key objects, and the
tutorial notebooks are rendered with the outputs of their execution during the build
(tools/mkdocs_notebooks.py; tests/test_notebooks.py checks what those outputs say)."""

from __future__ import annotations

import html
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def site(docs_build: tuple[Path, Path]) -> Path:
    """The site built from the repository's mkdocs.yml (tests/conftest.py ``docs_build``)."""
    return docs_build[0]


def _page(site: Path, name: str) -> str:
    return (site / name / "index.html").read_text()


def test_home_page_has_the_example_and_the_theme(site: Path) -> None:
    """The home page is Material's, with the ten-line example and links into every section."""
    home = (site / "index.html").read_text()
    assert "assets/stylesheets/main" in home                  # the Material theme's CSS
    text = re.sub(r"<[^>]+>", "", home)                        # the highlighted code as text
    assert "apmpc.MultipleDiscretizations(plant" in text and "apmpc.simulate(plant" in text
    for link in ("tutorials/own-linear-plant/", "api/", "design/", "guide/many-loops/"):
        assert f'href="{link}' in home, link


def test_api_reference_documents_the_key_objects(site: Path) -> None:
    """The top-level page documents the names users import, with their docstrings rendered
    (numpy sections as tables); the area pages document the objects where they live."""
    top = _page(site, "api/apmpc")
    for name in ("simulate", "MultipleDiscretizations", "PeriodicLinearMPC", "Channel", "Result",
                 "LinearModel", "NonlinearModel", "IntermittentEventMPC", "load_scenario"):
        assert f'id="apmpc.{name}"' in top, name
    simulate = top[top.index('id="apmpc.simulate"'):]
    assert "Run the networked closed loop" in simulate[:20000]
    assert "SimulationOptions" in simulate[:20000]               # the Parameters section
    loop = _page(site, "api/loop")
    options = loop[loop.index('id="apmpc.loop.simulation.SimulationOptions"'):]
    assert "Retransmission timeout" in options[:20000]           # the options, documented
    assert "Algorithm 3.1 (self-triggered MPC via multiple discretizations)" in top
    expected = {
        "api/loop": ("apmpc.loop.simulation.simulate", "apmpc.loop.result.Result",
                     "apmpc.loop.channel.Channel", "apmpc.loop.protocol.ControlPacket",
                     "apmpc.loop.strategy.Strategy"),
        "api/strategies": ("apmpc.strategies.multiple_discretizations.MultipleDiscretizations",
                           "apmpc.strategies.variable_horizon.IntermittentEventMPC"),
        "api/models": ("apmpc.models.linear.LinearModel", "apmpc.models.constraints.Constraints"),
        "api/ocp": ("apmpc.ocp.linear_qp.SampledDataQP",),
        "api/sets": ("apmpc.sets.polytope.Polytope",),
        "api/numerics": ("apmpc.numerics.terminal.continuous_terminal",
                         "apmpc.numerics.lipschitz.lipschitz_phi"),
        "api/scenario": ("apmpc.scenario.loading.load_scenario",),
        "api/study": ("apmpc.study.store.load_sweep",),
        "api/net": ("apmpc.net.plant.PlantProcess", "apmpc.net.controller.ControllerProcess"),
        "api/plotting": ("apmpc.plotting.plot_run", "apmpc.plotting.style"),
    }
    for page, ids in expected.items():
        html = _page(site, page)
        for ident in ids:
            assert f'id="{ident}"' in html, (page, ident)


def test_api_signatures_are_formatted(site: Path) -> None:
    """The API signatures are formatted (mkdocstrings-python calls ruff, part of the docs and
    test extras): ``simulate``'s parameters stand one per line, each with its annotation."""
    top = _page(site, "api/apmpc")
    start = top.index('id="apmpc.simulate"')
    block = top[start:top.index("</code></pre>", start)]
    signature = html.unescape(re.sub(r"<[^>]+>", "", block[block.index("doc-signature"):]))
    lines = [line.strip() for line in signature.splitlines()]
    assert "model: LinearModel | NonlinearModel," in lines
    assert "duration: float," in lines and ") -> Result" in lines


def test_docstring_roles_become_links(site: Path) -> None:
    """tools/griffe_sphinx_roles.py turns the docstrings' Sphinx roles into cross-references:
    no raw ``:func:`` is left, and ClosedLoop's :func:`simulate` links to the function."""
    for page in (site / "api").glob("*/index.html"):
        assert not re.search(r":(func|class|mod|meth|attr|data):`", page.read_text()), page
    loop = _page(site, "api/loop")
    closed = loop[loop.index('id="apmpc.loop.simulation.ClosedLoop"'):]
    assert re.search(r'<a class="autorefs autorefs-internal"[^>]*href="#apmpc\.loop\.simulation'
                     r'\.simulate"', closed[:20000])


def test_tutorials_are_rendered_with_their_outputs(site: Path) -> None:
    """Both notebooks are pages of the site, with their code and the outputs of their run: the
    figure each one draws (an embedded PNG) and the JSON line each one ends with."""
    pages = {"tutorials/own-linear-plant": ("MultipleDiscretizations", "LinearModel",
                                            '"multiple-discretizations"'),
             "tutorials/nonlinear-lossy-network": ("IntermittentEventMPC", "Channel",
                                                   '"intermittent-event / lossy"')}
    for name, words in pages.items():
        html = _page(site, name)
        text = re.sub(r"<[^>]+>", "", html).replace("&quot;", '"')
        for word in words:
            assert word in text, (name, word)
        assert "data:image/png;base64," in html, name


def test_home_page_example_prints_what_the_page_says() -> None:
    """The ten-line example of docs/index.md, run as it stands, prints the output shown under
    it."""
    text = (ROOT / "docs" / "index.md").read_text()
    section = text[text.index("## Ten lines"):]
    code = re.search(r"```python\n(.*?)```", section, flags=re.S)
    shown = re.search(r"```text\n(.*?)```", section, flags=re.S)
    assert code and shown
    proc = subprocess.run([sys.executable, "-c", code.group(1)], capture_output=True, text=True,
                          timeout=300, check=False)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout.split() == shown.group(1).split()
