"""The shipped scenarios run, the thesis ones agree with the thesis's tables in code, and a
reduced reproduction prints computed values next to the thesis's."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

from apmpc import load_scenario
from apmpc.cli import app
from apmpc.scenario.thesis_examples import example

DIR = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"
EXAMPLES = sorted(DIR.glob("*.toml"))


@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_example_scenario_runs(path: Path) -> None:
    """Every scenario in src/apmpc/examples/ loads and runs (shortened to 4 s) without failures,
    and no decision violates its scheme's theorem unless a fault put it outside the theorem's
    assumptions (metrics.theorem_checks, apmpc.loop.faults)."""
    sc = load_scenario(path)
    sc.duration = min(sc.duration, 4.0)
    res = sc.run()
    assert res.completed and not res.failures
    assert res.metrics["transmissions"] >= 1
    assert res.ledger.balanced()
    checks = res.metrics.get("theorem_checks")
    if checks is not None:
        assert checks["violated_no_fault"] == 0, checks


@pytest.mark.parametrize(("file", "name"), [
    ("cart-pendulum-periodic.toml", "example-3.2"),
    ("spring-mass-damper-periodic.toml", "example-3.1"),
    ("unicycle-periodic.toml", "example-4.2"),
])
def test_thesis_examples_agree_with_code(file: str, name: str) -> None:
    """src/apmpc/examples/*.toml of thesis plants say what apmpc.scenario.thesis_examples says (one
    truth)."""
    data = tomllib.loads((DIR / file).read_text())
    ref = example(name)
    for sec in ("plant", "constraints", "cost", "terminal", "controller", "simulation"):
        got, want = data.get(sec, {}), ref.get(sec, {})
        if sec == "plant" and "parameters" not in got and "parameters" in want:
            got = {**got, "parameters": want["parameters"]}
        if sec == "simulation":
            got = {k: v for k, v in got.items() if k in want}
        assert got == want, sec


def test_reproduce_table_3_2(tmp_path: Path) -> None:
    """`apmpc reproduce table-3.2` prints computed and thesis values and writes DESIGN.md's
    reproduction JSON (results, thesis, settings) with the thesis's row and column names."""
    res = CliRunner().invoke(app, ["reproduce", "table-3.2", "--json", str(tmp_path / "t.json"),
                                   "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    assert "Transmission" in res.output and "(thesis)" in res.output
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["target"] == "table-3.2"
    assert data["results"]["Periodic (0.1)"]["Transmission instants"] == 301
    assert data["thesis"]["Periodic (0.1)"] == {"Convergence time": 17.8,
                                                "Transmission instants": 301}
    assert data["results"]["Algorithm 3.1 [printed P_f]"]["Transmission instants"] <= 20
    assert data["thesis"]["Algorithm 3.1"] == {"Convergence time": 20.1,
                                               "Transmission instants": 15}
    assert {"algorithm_3_1", "periodic", "printed_P_f"} <= set(data["settings"])
    assert list((tmp_path / "plots").glob("*.png"))


@pytest.mark.parametrize("target", ["fig-3.4", "fig-3.13", "fig-4.5", "fig-5.4", "fig-5.10"])
def test_figure_targets_of_every_chapter_run(tmp_path: Path, target: str) -> None:
    """One figure or table target per chapter module runs end to end from the CLI and writes
    its figure: the targets share helpers (apmpc.thesis.common) that a table test alone would
    not exercise."""
    res = CliRunner().invoke(app, ["reproduce", target, "--json", str(tmp_path / "t.json"),
                                   "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "t.json").read_text())
    assert data["target"] == target and data["results"]
    assert list((tmp_path / "plots").glob("*.png"))
