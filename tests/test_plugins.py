"""Issue "one plug-in shape", item 1, for strategies and plant models: a third-party package
registers a strategy through the entry-point group ``apmpc.strategies`` and a plant through
``apmpc.plants``, without touching apmpc, and a scenario runs with them from the command line;
``apmpc list`` says where each came from; a broken plug-in is one line naming its package and
the error, and every other entry still loads.

The throw-away plug-in is a package and its ``.dist-info`` (METADATA and entry_points.txt, what
``pip install`` would write) in a temporary directory put on ``PYTHONPATH`` of the subprocesses,
so the test environment itself is never changed."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from apmpc.scenario.loading import EXAMPLES_DIR

PLUGIN = '''
"""A strategy from outside apmpc: periodic MPC (Problem 3.1) whose period is `periods` times
the given delta, so that a user can sweep the sampling period by an integer factor."""
import apmpc
from apmpc.models.plants import BuiltinPlant
from apmpc.scenario import StrategyInfo


class StretchedPeriodic(apmpc.PeriodicLinearMPC):
    name = "stretched-periodic"


def build(ctx):
    periods = ctx.value("periods", default=2)
    delta = periods * ctx.value("delta", required=True)
    return StretchedPeriodic(ctx.model, ctx.Q, ctx.R, horizon=ctx.value("horizon", required=True),
                             delta=delta, constraints=ctx.constraints,
                             tau_d=ctx.value("tau_d", None, ctx.delay_bound))


INFO = StrategyInfo(name="stretched-periodic", aliases=("sp",),
                    summary="periodic MPC at periods x delta (a plug-in)",
                    keys={"horizon": "prediction horizon", "delta": "base period",
                          "periods": "how many base periods one sample lasts (default 2)",
                          "tau_d": "delay bound"},
                    build=build)
NOT_AN_INFO = 42


def double_integrator(mass=1.0):
    """x = (position, velocity), u = force."""
    return apmpc.LinearModel([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0 / mass]])


PLANT = BuiltinPlant("double-integrator", double_integrator)
'''


def _plugin(tmp_path: Path, entry_points: str) -> dict[str, str]:
    site = tmp_path / "site"
    (site / "stretchplug").mkdir(parents=True)
    (site / "stretchplug" / "__init__.py").write_text(PLUGIN, encoding="utf-8")
    dist = site / "stretchplug-0.3.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: stretchplug\nVersion: 0.3\n",
                                   encoding="utf-8")
    (dist / "entry_points.txt").write_text(textwrap.dedent(entry_points), encoding="utf-8")
    path = os.pathsep.join(p for p in (str(site), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path, "COLUMNS": "200"}


def _apmpc(args: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "apmpc", *args], env=env, cwd=cwd,
                          capture_output=True, text=True, timeout=300, check=False)


def test_a_strategy_from_a_third_party_package_runs_a_scenario(tmp_path: Path) -> None:
    env = _plugin(tmp_path, """
        [apmpc.strategies]
        stretched-periodic = stretchplug:INFO
    """)
    text = (EXAMPLES_DIR / "dc-motor.toml").read_text(encoding="utf-8").replace(
        'strategy = "multiple-discretizations"', 'strategy = "stretched-periodic"\nperiods = 4'
    ).replace("M = 10\n", "")
    scenario = tmp_path / "motor.toml"
    scenario.write_text(text, encoding="utf-8")
    listed = _apmpc(["list"], env, tmp_path)
    assert listed.returncode == 0, listed.stderr
    row = next(line for line in listed.stdout.splitlines() if "stretched-periodic" in line)
    assert "stretchplug 0.3" in row and "sp" in row
    assert "built-in" in next(line for line in listed.stdout.splitlines()
                              if "multiple-discretizations" in line)
    run = _apmpc(["run", str(scenario), "--json", "run.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "run.json").read_text())
    assert result["strategy"] == "stretched-periodic"
    times = [d["t"] for d in result["decisions"]]
    assert times[1] - times[0] == pytest.approx(4 * 0.05)     # periods x delta
    assert result["metrics"]["convergence_time"] is not None
    # the same scenario without the plug-in installed: one line naming the strategy
    bare = _apmpc(["run", str(scenario), "-q"], {**os.environ, "COLUMNS": "200"}, tmp_path)
    assert bare.returncode == 2
    assert "unknown strategy 'stretched-periodic'" in bare.stderr
    assert len(bare.stderr.strip().splitlines()) == 1


def test_a_broken_plugin_is_one_line_and_the_rest_loads(tmp_path: Path) -> None:
    env = _plugin(tmp_path, """
        [apmpc.strategies]
        missing = stretchplug:NO_SUCH_NAME
        wrong = stretchplug:NOT_AN_INFO
        good = stretchplug:INFO
    """)
    listed = _apmpc(["list"], env, tmp_path)
    assert listed.returncode == 0, listed.stderr
    warnings = [line for line in listed.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2, listed.stderr
    assert any("'missing' of stretchplug 0.3" in w and "AttributeError" in w for w in warnings)
    assert any("'wrong' of stretchplug 0.3" in w and "not a StrategyInfo" in w
               for w in warnings)
    for name in ("periodic", "multiple-discretizations", "stretched-periodic"):
        assert any(name in line for line in listed.stdout.splitlines()), name


def test_a_plant_model_from_a_third_party_package_is_a_scenario_model(tmp_path: Path) -> None:
    env = _plugin(tmp_path, """
        [apmpc.plants]
        double-integrator = stretchplug:PLANT
    """)
    text = (EXAMPLES_DIR / "dc-motor.toml").read_text(encoding="utf-8").replace(
        'kind = "linear"\nA = [[0.0, 1.0], [0.0, -2.0]]\nB = [[0.0], [4.0]]',
        'model = "double-integrator"\nparameters = { mass = 0.5 }')
    assert "double-integrator" in text
    scenario = tmp_path / "di.toml"
    scenario.write_text(text, encoding="utf-8")
    listed = _apmpc(["list"], env, tmp_path)
    row = next(line for line in listed.stdout.splitlines() if "double-integrator" in line)
    assert "stretchplug 0.3" in row
    run = _apmpc(["run", str(scenario), "--json", "run.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "run.json").read_text())
    assert result["metrics"]["convergence_time"] is not None
    assert result["settings"]["plant_kind"]["kind"] == "linear"
