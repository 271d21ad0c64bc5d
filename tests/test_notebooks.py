"""The tutorial notebooks in docs/tutorials/ run from top to bottom on this interpreter, and
their last cell says what the tutorial claims: the aperiodic scheme transmits less than periodic
MPC.  They run once, when the site is built (tests/conftest.py ``docs_build``, whose hook
tools/mkdocs_notebooks.py executes them with nbclient in a kernel of ``sys.executable``, a time
limit per cell); these tests read the executed copies that the site shows."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

nbformat = pytest.importorskip("nbformat", reason="the test extra installs nbformat")

TUTORIALS = Path(__file__).resolve().parents[1] / "docs" / "tutorials"


@pytest.fixture(scope="module")
def executed(docs_build: tuple[Path, Path]) -> Path:
    return docs_build[1]


def execute(name: str, executed: Path) -> Any:
    """The executed copy of ``docs/tutorials/NAME.ipynb`` from the site's build; the committed
    notebook itself holds no outputs."""
    nb = nbformat.read(TUTORIALS / f"{name}.ipynb", as_version=4)
    assert all(not c.get("outputs") for c in nb.cells if c.cell_type == "code"), \
        "the committed notebook holds outputs; clear them"
    copies = sorted(executed.glob(f"*/tutorials/{name}.ipynb"))
    assert len(copies) == 1, f"the site build executed {len(copies)} copies of {name}"
    return nbformat.read(copies[0], as_version=4)


def last_json(nb: Any) -> dict[str, Any]:
    """The JSON line the notebook's last cell prints."""
    last = [c for c in nb.cells if c.cell_type == "code"][-1]
    text = "".join(o.get("text", "") for o in last.outputs if o.output_type == "stream")
    return json.loads(text.strip().splitlines()[-1])


def figures(nb: Any) -> int:
    return sum("image/png" in o.get("data", {}) for c in nb.cells if c.cell_type == "code"
               for o in c.outputs)


def test_own_linear_plant(executed: Path) -> None:
    """Periodic MPC against Algorithm 3.1 on a new LTI plant: both settle; Algorithm 3.1 needs
    under a fifth of the transmissions at a cost within 10 % of periodic MPC's."""
    nb = execute("own-linear-plant", executed)
    out = last_json(nb)
    periodic, alg31 = out["periodic"], out["multiple-discretizations"]
    assert periodic["convergence_time"] is not None and alg31["convergence_time"] is not None
    assert alg31["transmissions"] * 5 < periodic["transmissions"]
    assert alg31["cost"] <= 1.1 * periodic["cost"]
    assert figures(nb) == 1


def test_nonlinear_plant_over_a_lossy_network(executed: Path) -> None:
    """Periodic nonlinear MPC against Algorithm 5.1 on Van der Pol, ideal and 30 % loss each way:
    messages are lost only on the lossy network, every run enters Phi_f, and Algorithm 5.1
    sends fewer reports than periodic MPC on both networks."""
    nb = execute("nonlinear-lossy-network", executed)
    out = last_json(nb)
    assert set(out) == {f"{s} / {n}" for s in ("periodic", "intermittent-event")
                        for n in ("ideal", "lossy")}
    for key, run in out.items():
        assert run["terminal_entry_time"] is not None, key
        assert (run["lost"] > 0) == key.endswith("lossy"), key
    for net in ("ideal", "lossy"):
        assert out[f"intermittent-event / {net}"]["reports"] < out[f"periodic / {net}"]["reports"]
    assert figures(nb) == 1
