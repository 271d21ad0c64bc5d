"""Issue "one plug-in shape", items 1 and 5, for strategies, plant models and solver backends: a
third-party package registers a strategy through the entry-point group ``apmpc.strategies``, a
plant through ``apmpc.plants`` and a QP backend through ``apmpc.qp_solvers``, without touching
apmpc, and a scenario runs with them from the command line; ``apmpc list`` says where each came
from; a broken plug-in is one line naming its package and the error, and every other entry still
loads.  The second NLP backend (CasADi's SQP with qpOASES) solves the OCP of Problem 4.1 to
IPOPT's optimum through the same adapter seam.

The throw-away plug-in is a package and its ``.dist-info`` (METADATA and entry_points.txt, what
``pip install`` would write) in a temporary directory put on ``PYTHONPATH`` of the subprocesses,
so the test environment itself is never changed."""

from __future__ import annotations

import json
import os
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from _plugin_package import apmpc_cli, install_plugin

from apmpc import Constraints, NonlinearModel
from apmpc.errors import InputError
from apmpc.numerics.nlp_solvers import DEFAULT_NLP_SOLVER, NLP_SOLVERS, nlp_backend
from apmpc.ocp.nonlinear import ContinuousOCP, OCPSettings
from apmpc.scenario import scenario_from_dict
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


from apmpc.numerics.qp_backends import DAQPSolver
from apmpc.numerics.solvers import QPBackend


class PluggedDAQP(DAQPSolver):
    """DAQP under another name: one adapter class plus one entry."""
    name, label = "plugged-daqp", "DAQP through stretchplug"


QP_BACKEND = QPBackend(PluggedDAQP, "DAQP under another name (a plug-in)")
'''


def _plugin(tmp_path: Path, entry_points: str) -> dict[str, str]:
    return install_plugin(tmp_path, "stretchplug", "0.3", PLUGIN, entry_points)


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
    listed = apmpc_cli(["list"], env, tmp_path)
    assert listed.returncode == 0, listed.stderr
    row = next(line for line in listed.stdout.splitlines() if "stretched-periodic" in line)
    assert "stretchplug 0.3" in row and "sp" in row
    assert "built-in" in next(line for line in listed.stdout.splitlines()
                              if "multiple-discretizations" in line)
    run = apmpc_cli(["run", str(scenario), "--json", "run.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "run.json").read_text())
    assert result["strategy"] == "stretched-periodic"
    times = [d["t"] for d in result["decisions"]]
    assert times[1] - times[0] == pytest.approx(4 * 0.05)     # periods x delta
    assert result["metrics"]["convergence_time"] is not None
    # the same scenario without the plug-in installed: one line naming the strategy
    bare = apmpc_cli(["run", str(scenario), "-q"], {**os.environ, "COLUMNS": "200"}, tmp_path)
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
    listed = apmpc_cli(["list"], env, tmp_path)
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
    listed = apmpc_cli(["list"], env, tmp_path)
    row = next(line for line in listed.stdout.splitlines() if "double-integrator" in line)
    assert "stretchplug 0.3" in row
    run = apmpc_cli(["run", str(scenario), "--json", "run.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "run.json").read_text())
    assert result["metrics"]["convergence_time"] is not None
    assert result["settings"]["plant_kind"]["kind"] == "linear"


def test_a_qp_backend_from_a_third_party_package_solves_problem_3_1(tmp_path: Path) -> None:
    """Algorithm 3.1 on the DC motor with ``[controller] solver`` naming the plug-in's backend:
    the run records the plug-in's solver and has DAQP's closed loop; a broken QP plug-in is one
    line in the message naming the valid solvers, and the built-ins still load."""
    env = _plugin(tmp_path, """
        [apmpc.qp_solvers]
        plugged-daqp = stretchplug:QP_BACKEND
        broken-qp = stretchplug:NOT_AN_INFO
    """)
    scenario = EXAMPLES_DIR / "dc-motor.toml"
    run = apmpc_cli(["run", str(scenario), "--set", "controller.solver=plugged-daqp", "--json",
                  "run.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    plugged = json.loads((tmp_path / "run.json").read_text())
    assert plugged["settings"]["strategy"]["solver"].startswith("DAQP through stretchplug")
    daqp = scenario_from_dict(tomllib.loads(scenario.read_text("utf-8"))).run()
    assert plugged["metrics"]["transmissions"] == daqp.metrics["transmissions"]
    assert plugged["metrics"]["cost"] == pytest.approx(daqp.metrics["cost"], rel=1e-12)
    bad = apmpc_cli(["run", str(scenario), "--set", "controller.solver=cplex", "-q"], env, tmp_path)
    assert bad.returncode == 2
    line, = bad.stderr.strip().splitlines()
    assert "unknown QP/LP solver 'cplex'" in line and "plugged-daqp" in line and "daqp" in line
    assert "'broken-qp' of stretchplug 0.3" in line and "not a QPBackend" in line


def pendulum() -> NonlinearModel:
    return NonlinearModel(lambda x, u: ca.vertcat(x[1], 9.8 * ca.sin(x[0]) - 0.1 * x[1] + u[0]),
                          2, 1, name="pendulum")


@pytest.mark.parametrize("jit", [False, True], ids=["virtual machine", "compiled"])
def test_the_sqp_backend_reaches_ipopts_optimum_of_problem_4_1(jit: bool) -> None:
    """Problem 4.1 on the inverted pendulum (input and state bounds, terminal cost) solved by the
    second NLP backend, CasADi's SQP with qpOASES, through the same structured derivatives: the
    optimum and the inputs are IPOPT's to the solvers' tolerances, cold and warm-started from
    the shifted primal-dual solution."""
    cons = Constraints(2, 1, u_min=-12, u_max=12, x_min=[-1.5, -0.8], x_max=[1.5, 0.8])
    settings = OCPSettings(horizon=2.0, intervals=20, jit=jit)
    P = np.array([[20.0, 5.0], [5.0, 3.0]])
    ocps = {name: ContinuousOCP(pendulum(), np.eye(2), np.array([[0.1]]), P, settings,
                                constraints=cons, solver=name)
            for name in (DEFAULT_NLP_SOLVER, "sqp")}
    sqp = ocps["sqp"]
    assert sqp.settings.solver == "sqp" and sqp.derivatives == "structured"
    assert sqp.warm_start_policy.duals
    sols = {}
    for name, ocp in ocps.items():
        first = ocp.solve([0.4, 0.0])
        ocp.warm_start(first, 0.1)
        sols[name] = first, ocp.solve(first.state_at(0.1))
    for k in range(2):
        ref, got = sols[DEFAULT_NLP_SOLVER][k], sols["sqp"][k]
        assert got.cost == pytest.approx(ref.cost, rel=1e-6)
        assert np.max(np.abs(got.u - ref.u)) <= 1e-4
    assert sols["sqp"][1].raw["attempts"] == ["warm"]


def test_the_nlp_solver_choice_reaches_the_run_settings() -> None:
    """``[controller] solver = "sqpmethod"`` (the alias of "sqp") builds periodic MPC of the
    unicycle (Example 4.2's OCP, short horizon) on the SQP backend with its own options, and
    the run's settings record it; an unknown name is one line naming the registered backends,
    and any other CasADi nlpsol plugin is taken through the generic adapter."""
    table = tomllib.loads((EXAMPLES_DIR / "unicycle-periodic.toml").read_text("utf-8"))
    table["controller"].update(solver="sqpmethod", solver_options={"max_iter": 50},
                               horizon=2.0)
    table["simulation"].update(x0=[0.4, 0.3, 0.2], duration=0.3)
    result = scenario_from_dict(table).run()
    assert result.settings["strategy"]["solver"] == "sqp"
    with pytest.raises(InputError) as err:
        scenario_from_dict({**table, "controller": {**table["controller"], "solver": "nope"}})
    assert "unknown NLP solver 'nope'" in err.value.message
    assert "ipopt" in err.value.message and "sqp" in err.value.message
    assert nlp_backend("ipopt") is NLP_SOLVERS.get(DEFAULT_NLP_SOLVER)
    # a CasADi nlpsol plugin without an adapter of its own gets the generic one: CasADi's AD,
    # no multipliers as a start, success as CasADi reports it
    generic = nlp_backend("feasiblesqpmethod")
    assert "generic adapter" in generic.summary
    assert not generic.structured and generic.warm is None
