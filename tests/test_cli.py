"""The command line: runs, JSON results, and every bad input of the foundation issue giving
exit status 2 with a one-line message that names the file and the key (no traceback)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from typer.testing import CliRunner

from apmpc.cli import app

runner = CliRunner()

GOOD = """
name = "cart"

[plant]
kind = "linear"
A = [[0, 1, 0, 0], [0, 0, -1.96, 0], [0, 0, 0, 1], [0, 0, 4.9, 0]]
B = [[0], [0.2], [0], [-0.1]]

[constraints]
u_min = [-10.0]
u_max = [10.0]

[cost]
Q = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
R = [[0.1]]

[terminal]
epsilon = 0.01

[controller]
strategy = "periodic"
horizon = 10.0
delta = 0.1

[simulation]
x0 = [1.0, 0.0, 0.0, 0.0]
duration = 3.0
"""


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def test_run_writes_json_and_plot(tmp_path: Path) -> None:
    """`apmpc run` prints the metrics, writes the JSON of DESIGN.md and a PNG."""
    path = write(tmp_path, GOOD)
    res = runner.invoke(app, ["run", str(path), "--json", str(tmp_path / "r.json"),
                              "--plot", str(tmp_path / "r.png")])
    assert res.exit_code == 0, res.output
    assert "transmissions" in res.output
    data = json.loads((tmp_path / "r.json").read_text())
    for key in ("scenario", "strategy", "metrics", "decisions", "trajectory", "terminal",
                "constants", "failures", "settings"):
        assert key in data
    for key in ("transmissions", "measurements", "ocp_solves", "convergence_time",
                "terminal_entry_time", "cost", "max_constraint_violation", "mean_interval",
                "decision_time", "solve_time"):
        assert key in data["metrics"]
    assert data["metrics"]["transmissions"] == 31          # t_k = 0, 0.1, ..., 3.0
    assert set(data["decisions"][0]) >= {"t", "x", "interval", "mode", "certificate"}
    assert set(data["decisions"][0]["certificate"]) >= {"pattern", "cost", "stage_cost"}
    assert len(data["trajectory"]["t"]) == len(data["trajectory"]["x"])
    assert (tmp_path / "r.png").stat().st_size > 10_000


BAD_INPUTS = [
    # (description, old text, new text, fragments the message must contain)
    ("wrong shape of B", "B = [[0], [0.2], [0], [-0.1]]", "B = [[0], [0.2], [0]]",
     ["[plant] B", "shape 4x?"]),
    ("non-square A", "A = [[0, 1, 0, 0], [0, 0, -1.96, 0], [0, 0, 0, 1], [0, 0, 4.9, 0]]",
     "A = [[0, 1, 0, 0], [0, 0, -1.96, 0], [0, 0, 0, 1]]", ["[plant] A", "square"]),
    ("non-symmetric Q", "Q = [[1, 0, 0, 0], [0, 1, 0, 0]", "Q = [[1, 0.5, 0, 0], [0, 1, 0, 0]",
     ["[cost] Q", "symmetric"]),
    ("indefinite Q", "Q = [[1, 0, 0, 0], [0, 1, 0, 0]", "Q = [[-1, 0, 0, 0], [0, 1, 0, 0]",
     ["[cost] Q", "indefinite"]),
    ("R not positive definite", "R = [[0.1]]", "R = [[0.0]]", ["[cost] R", "positive definite"]),
    ("non-stabilisable plant", "B = [[0], [0.2], [0], [-0.1]]", "B = [[0], [0.2], [0], [0]]",
     ["[plant] A, B", "not stabilisable", "eigenvalue 2.214"]),
    ("x0 outside X", "u_max = [10.0]", "u_max = [10.0]\nx_max = [0.5, 1, 1, 1]",
     ["[simulation] x0", "violates the hard state constraints"]),
    ("unknown soft row", "u_max = [10.0]", 'u_max = [10.0]\nx_max = [5, 5, 5, 5]\nsoft = ["x_mid"]',
     ["[constraints] soft", "unknown constraint 'x_mid'", "'x_max'"]),
    ("soft input row", "u_max = [10.0]", 'u_max = [10.0]\nsoft = ["u_max"]',
     ["[constraints] soft", "input constraints are always hard"]),
    ("soft row not given", "u_max = [10.0]", 'u_max = [10.0]\nsoft = ["x_min"]',
     ["[constraints] soft", "no x_min is given"]),
    ("soft weight not positive", "u_max = [10.0]",
     "u_max = [10.0]\nx_max = [5, 5, 5, 5]\nsoft = true\nsoft_weight = -1",
     ["[constraints] soft_weight"]),
    ("infeasible first OCP", "horizon = 10.0", "horizon = 1.0",
     ["[controller] horizon", "infeasible", "longer horizon"]),
    ("unknown strategy", 'strategy = "periodic"', 'strategy = "magic"',
     ["[controller] strategy", "unknown strategy 'magic'", "periodic", "event-triggered"]),
    ("unknown controller key", "delta = 0.1", "delta = 0.1\nbeta = 1.0",
     ["[controller] beta", "unknown key", "valid keys", "horizon"]),
    ("unknown section", "[simulation]", "[simulatoin]\nx0 = [0]\n[simulation]",
     ["simulatoin", "unknown key", "valid keys"]),
    ("NaN", "R = [[0.1]]", "R = [[nan]]", ["[cost] R", "NaN or inf"]),
    ("inf", "u_max = [10.0]", "u_max = [inf]", ["[constraints] u_max", "NaN or inf"]),
    ("horizon not a multiple of delta", "horizon = 10.0", "horizon = 10.05",
     ["[controller] horizon", "whole multiple"]),
    ("epsilon too large", "epsilon = 0.01", "epsilon = 100.0",
     ["[terminal] epsilon", "too large"]),
    ("missing x0", "x0 = [1.0, 0.0, 0.0, 0.0]", "", ["[simulation] x0", "required"]),
    ("text instead of a number", "duration = 3.0", 'duration = "long"',
     ["[simulation] duration", "expected a number"]),
    ("wrong x0 length", "x0 = [1.0, 0.0, 0.0, 0.0]", "x0 = [1.0, 0.0]",
     ["[simulation] x0", "expected 4 entries"]),
]


@pytest.mark.parametrize(("what", "old", "new", "fragments"), BAD_INPUTS,
                         ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_exit_2(tmp_path: Path, what: str, old: str, new: str,
                          fragments: list[str]) -> None:
    """Each bad input gives exit 2 and one line naming the file, the key and what was expected."""
    path = write(tmp_path, edit(GOOD, old, new))
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2, (what, res.output, res.exception)
    message = res.output.strip()
    assert "\n" not in message.replace("\r", ""), message
    assert "Traceback" not in message
    assert str(path) in message
    for frag in fragments:
        assert frag in message, (frag, message)


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    """Unparseable TOML and a missing file are bad input too."""
    path = write(tmp_path, "this is = = not toml")
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2 and "not valid TOML" in res.output
    res = runner.invoke(app, ["run", str(tmp_path / "nope.toml")])
    assert res.exit_code == 2 and "no such file" in res.output


def test_unknown_reproduce_target() -> None:
    """An unknown target lists the valid ones."""
    res = runner.invoke(app, ["reproduce", "table-9.9"])
    assert res.exit_code == 2
    assert "unknown target" in res.output and "table-3.2" in res.output


def test_console_script_prints_no_traceback(tmp_path: Path) -> None:
    """The installed entry point itself exits 2 with one line on stderr."""
    path = write(tmp_path, edit(GOOD, "R = [[0.1]]", "R = [[-1.0]]"))
    proc = subprocess.run([sys.executable, "-m", "apmpc", "run", str(path)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "[cost] R" in proc.stderr


def test_list_shows_strategies_and_targets() -> None:
    """`apmpc list` names the strategies, targets and example scenarios."""
    res = runner.invoke(app, ["list"])
    assert res.exit_code == 0
    for name in ("periodic", "event-triggered-feedback", "self-triggered-feedback",
                 "table-3.2", "example-3.2"):
        assert name in res.output
