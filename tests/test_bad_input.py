"""Issue 18 (reliability), bad input: every scenario value and Python argument that used to
give a traceback, a misleading message, a run failure (exit 1) or a silent acceptance is refused
up front with exit status 2 and one line naming the file, the key and what was expected."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from _probe import probe_scenario
from typer.testing import CliRunner

import apmpc
from apmpc.cli import app
from apmpc.errors import InputError, SolverFailure
from apmpc.scenario.loading import BUDGET, check_budget, load_scenario

runner = CliRunner()
EXAMPLES = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"

BASE = probe_scenario(2.0)


def scenario(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


def add(section: str, lines: str, text: str = BASE) -> str:
    """``lines`` appended to ``[section]`` (a new section at the end when absent)."""
    head = f"[{section}]\n"
    if head in text:
        return text.replace(head, head + lines + "\n", 1)
    return text + f"\n{head}{lines}\n"


def assert_exit_2(res, path: Path | str, *needles: str) -> str:
    """Exit 2 with one line that names the file and contains every needle; no traceback."""
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    line = lines[0]
    assert line.startswith("error: "), line
    assert str(path) in line, line
    for needle in needles:
        assert needle in line, (needle, line)
    assert "Traceback" not in res.output
    return line


def run(path: Path, *extra: str):
    return runner.invoke(app, ["run", str(path), "-q", *extra])


# --- scenario values ------------------------------------------------------------------------

CASES = [
    # (id, scenario text, key expected in the message, another expected fragment)
    ("disturbance seed string", add("disturbance", 'bound = 0.01\nseed = "a"'),
     "[disturbance] seed", "integer seed"),
    ("disturbance seed array", add("disturbance", "bound = 0.01\nseed = [1, 2]"),
     "[disturbance] seed", "integer seed"),
    ("disturbance seed negative", add("disturbance", "bound = 0.01\nseed = -1"),
     "[disturbance] seed", "non-negative"),
    ("disturbance seed 1.7", add("disturbance", "bound = 0.01\nseed = 1.7"),
     "[disturbance] seed", "1.7"),
    ("disturbance seed true", add("disturbance", "bound = 0.01\nseed = true"),
     "[disturbance] seed", "True"),
    ("channel seed string", add("channel", 'loss = 0.1\nseed = "a"'), "[channel] seed",
     "integer seed"),
    ("uplink seed float", add("channel.uplink", "loss = 0.1\nseed = 0.5"),
     "[channel.uplink] seed", "integer seed"),
    ("terminal K wrong shape", add("terminal", "K = [[1, 2, 3]]"), "[terminal] K",
     "shape 1x2"),
    ("terminal K text", add("terminal", 'K = "abc"'), "[terminal] K", "expected numbers"),
    ("terminal P wrong shape", add("terminal", "P = [[1.0]]\nepsilon = 0.1"),
     "[terminal] P", "2x2"),
    ("U not a table", add("constraints", "U = [1, 2]"), "[constraints] U", "H-polytope"),
    ("X.H a scalar", add("constraints", "X = {H = 1, h = [1]}"), "[constraints] X.H",
     "matrix"),
    ("X unknown key", add("constraints", "X = {H = [[1, 0]], h = [2], foo = 1}"),
     "[constraints] X.foo", "unknown key"),
    ("state_names a string", add("plant", 'state_names = "ab"'), "[plant] state_names",
     "list of 2 strings"),
    ("input_names numbers", add("plant", "input_names = [1]"), "[plant] input_names",
     "strings"),
    ("A near 1e308", edit(BASE, "[[0.0, 1.0], [0.6, -0.3]]", "[[1e308, 1.0], [0.6, -0.3]]"),
     "[plant] A", "1e+100"),
    ("x0 near 1e308", edit(BASE, "x0 = [1.0, -0.5]", "x0 = [1e308, 0]"),
     "[simulation] x0", "magnitude"),
    ("delta subnormal", edit(BASE, "delta = 0.2", "delta = 1e-320"), "[controller] delta",
     "subnormal"),
    ("huge integer", edit(BASE, "duration = 2.0", "duration = " + "9" * 120),
     "[simulation] duration", "digits"),
    ("horizon 1e6", edit(BASE, "horizon = 2.0", "horizon = 1e6"), "[controller] delta",
     "allow_large"),
    ("delta 1e-6", edit(BASE, "delta = 0.2", "delta = 1e-6"), "[controller] delta",
     "size budget"),
    ("horizon 1000, delta 0.1", edit(edit(BASE, "horizon = 2.0", "horizon = 1000.0"),
                                     "delta = 0.2", "delta = 0.1"), "[controller] delta",
     "horizon / delta = 1e+04"),
    ("duration 1e12", edit(BASE, "duration = 2.0", "duration = 1e12"),
     "[simulation] duration", "allow_large"),
    ("output_step 1e-9", add("simulation", "output_step = 1e-9"), "[simulation] duration",
     "duration / output_step"),
    ("allow_large not a boolean", add("simulation", 'allow_large = "yes"'),
     "[simulation] allow_large", "true or false"),
    ("ocp quantum", add("controller", 'ocp = "quantum"'), "[controller] ocp", "'continuous'"),
    ("ocp 5", add("controller", "ocp = 5"), "[controller] ocp", "got 5"),
    ("matrix of numeric strings", edit(BASE, "B = [[0.0], [1.0]]", 'B = [["0.0"], ["1.0"]]'),
     "[plant] B", "expected numbers"),
    ("matrix of booleans", edit(BASE, "B = [[0.0], [1.0]]", "B = [[false], [true]]"),
     "[plant] B", "expected numbers"),
    ("B = 0", edit(BASE, "B = [[0.0], [1.0]]", "B = [[0.0], [0.0]]"), "[plant] B",
     "does not act"),
    ("delta 1e-9", edit(edit(edit(BASE, "delta = 0.2", "delta = 1e-9"), "horizon = 2.0",
                             "horizon = 1e-8"), "duration = 2.0", "duration = 1e-6"),
     "[controller] delta", "too small for this plant"),
    ("preset parameter text", edit(BASE, 'kind = "linear"\nA = [[0.0, 1.0], [0.6, -0.3]]\n'
                                         'B = [[0.0], [1.0]]',
                                   'model = "spring-mass-damper"\nparameters = {m = "a"}'),
     "[plant] parameters.m", "expected a number"),
    ("disturbance phase text", add("disturbance", 'kind = "sinusoid"\nbound = 0.01\n'
                                                  'direction = [1, 0]\nphase = "x"'),
     "[disturbance] phase", "expected a number"),
]


@pytest.mark.parametrize("text,key,fragment", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_scenario_value_is_refused_in_one_line(tmp_path: Path, text: str, key: str,
                                               fragment: str) -> None:
    path = scenario(tmp_path, text)
    assert_exit_2(run(path), path, key, fragment)


def test_budget_is_overridable_by_allow_large() -> None:
    big = {"horizon": 1000.0, "delta": 0.1}
    with pytest.raises(InputError, match="allow_large"):
        check_budget(big, {"duration": 10.0}, {})
    check_budget(big, {"duration": 10.0, "allow_large": True}, {})
    assert BUDGET["ocp_steps"] < 1000.0 / 0.1


def test_grid_of_1e_12_is_refused_before_any_allocation(tmp_path: Path) -> None:
    text = (EXAMPLES / "pendulum-adaptive-samples.toml").read_text(encoding="utf-8")
    text = add("controller", "grid = 1e-12", text)
    shutil.copy(EXAMPLES / "pendulum.py", tmp_path / "pendulum.py")
    path = scenario(tmp_path, text)
    assert_exit_2(run(path), path, "[controller] grid", "horizon / grid")


# --- files ----------------------------------------------------------------------------------

def test_not_utf8_binary_and_deeply_nested_files(tmp_path: Path) -> None:
    latin = tmp_path / "latin.toml"
    latin.write_bytes('name = "caf\xe9"\n'.encode("latin-1"))
    assert_exit_2(run(latin), latin, "not UTF-8")
    binary = tmp_path / "binary.toml"
    binary.write_bytes(bytes(range(256)) * 4)
    assert_exit_2(run(binary), binary)
    nul = tmp_path / "nul.toml"
    nul.write_bytes(b'name = "a"\x00\n')
    assert_exit_2(run(nul), nul, "NUL")
    nested = tmp_path / "nested.toml"
    nested.write_text("x = " + "[" * 3000 + "]" * 3000 + "\n", encoding="utf-8")
    assert_exit_2(run(nested), nested, "nested too deep")


def test_a_directory_is_not_reported_as_missing(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="is a directory"):
        load_scenario(tmp_path)
    assert_exit_2(run(tmp_path), tmp_path, "is a directory")


def test_dynamics_calling_sys_exit_is_bad_input(tmp_path: Path) -> None:
    (tmp_path / "bye.py").write_text("import sys\nsys.exit(0)\n", encoding="utf-8")
    text = (EXAMPLES / "vanderpol-variable-horizon.toml").read_text(encoding="utf-8")
    text = edit(text, 'dynamics = "vanderpol.py:vanderpol"', 'dynamics = "bye.py:f"')
    path = scenario(tmp_path, text)
    assert_exit_2(run(path), path, "[plant] dynamics", "sys.exit(0)")


def test_input_affine_must_be_a_boolean(tmp_path: Path) -> None:
    shutil.copy(EXAMPLES / "vanderpol.py", tmp_path / "vanderpol.py")
    text = (EXAMPLES / "vanderpol-variable-horizon.toml").read_text(encoding="utf-8")
    text = add("plant", 'input_affine = "no"', text)
    path = scenario(tmp_path, text)
    assert_exit_2(run(path), path, "[plant] input_affine", "true or false")


# --- solvers --------------------------------------------------------------------------------

@pytest.mark.parametrize("line,key,fragment", [
    ('solver = "quantum-annealer"', "[controller] solver", "no nlpsol plugin"),
    ("solver = 3", "[controller] solver", "NLP solver"),
    ("solver_options = {ipopt = 5}", "[controller] solver_options.ipopt", "a table"),
    ('solver_options = "fast"', "[controller] solver_options", "table of solver options"),
    ('solver_options = {"ipopt.max_iter" = 1}', "[controller]", "solver failed before the run"),
], ids=["unknown solver", "solver number", "plugin options not a table", "options text",
        "max_iter = 1"])
def test_solver_names_and_options(tmp_path: Path, line: str, key: str, fragment: str) -> None:
    shutil.copy(EXAMPLES / "vanderpol.py", tmp_path / "vanderpol.py")
    text = (EXAMPLES / "vanderpol-variable-horizon.toml").read_text(encoding="utf-8")
    path = scenario(tmp_path, add("controller", line, text))
    assert_exit_2(run(path), path, key, fragment)


def test_solver_failure_at_the_first_decision_is_bad_input(tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch
                                                           ) -> None:
    """An infeasible start that the QP solver reports as a failure (DAQP exit flag -2) is
    exit 2, not a recorded run failure with exit 1."""
    from apmpc.strategies.periodic import PeriodicLinearMPC

    def fail(self, t, x):
        raise SolverFailure("DAQP failed with exit flag -2 (pattern 1)")

    monkeypatch.setattr(PeriodicLinearMPC, "decide", fail)
    path = scenario(tmp_path, BASE)
    assert_exit_2(run(path), path, "[controller] horizon", "DAQP failed with exit flag -2")


def test_a_later_solver_failure_is_still_a_run_failure(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from apmpc.strategies.periodic import PeriodicLinearMPC
    original = PeriodicLinearMPC.decide
    calls = []

    def sometimes(self, t, x):
        calls.append(t)
        if len(calls) == 3:
            raise SolverFailure("DAQP failed with exit flag -2 (pattern 1)")
        return original(self, t, x)

    monkeypatch.setattr(PeriodicLinearMPC, "decide", sometimes)
    path = scenario(tmp_path, BASE)
    out = tmp_path / "r.json"
    res = run(path, "--json", str(out))
    assert res.exit_code == 1, res.output
    assert "DAQP" in out.read_text(encoding="utf-8")


# --- contractive-set ------------------------------------------------------------------------

@pytest.mark.parametrize("old,new,key", [
    ("lambda = 0.95", 'lambda = "a"', "[controller] lambda"),
    ("lambda = 0.95", "lambda = 1.5", "[controller] lambda"),
    ("lambda = 0.95", "lambda = 0.95\nmax_iterations = \"x\"", "[controller] max_iterations"),
    ("lambda = 0.95", "lambda = 0.95\nmax_facets = 2.5", "[controller] max_facets"),
    ("lambda = 0.95", "lambda = 0.95\nset_method = 1", "[controller] set_method"),
    ("delta = 0.1", 'delta = "0.1"', "[controller] delta"),
])
def test_contractive_set_refuses_what_run_refuses(tmp_path: Path, old: str, new: str,
                                                  key: str) -> None:
    text = edit((EXAMPLES / "unstable-contractive-set.toml").read_text(encoding="utf-8"), old,
                new)
    path = scenario(tmp_path, text)
    res = runner.invoke(app, ["contractive-set", str(path)])
    assert_exit_2(res, path, key)
    assert_exit_2(run(path), path, key)


def test_contractive_set_lambda_option(tmp_path: Path) -> None:
    path = scenario(tmp_path, (EXAMPLES / "unstable-contractive-set.toml").read_text("utf-8"))
    res = runner.invoke(app, ["contractive-set", str(path), "--lambda", "1.5"])
    assert_exit_2(res, path, "--lambda")


# --- numerical breakdowns --------------------------------------------------------------------

def test_overflow_gives_one_line_and_no_runtime_warnings(tmp_path: Path) -> None:
    text = edit(BASE, "[[0.0, 1.0], [0.6, -0.3]]", "[[1e90, 1.0], [0.6, -0.3]]")
    path = scenario(tmp_path, text)
    res = run(path)
    line = assert_exit_2(res, path)
    assert "RuntimeWarning" not in res.output and "[" in line


# --- the Python API --------------------------------------------------------------------------

@pytest.fixture(scope="module")
def loop():
    plant = apmpc.spring_mass_damper()
    limits = apmpc.Constraints(plant.n, plant.m, u_min=-2, u_max=2)
    mpc = apmpc.PeriodicLinearMPC(plant, Q=np.eye(2), R=[[0.1]], horizon=2.0, delta=0.2,
                                  constraints=limits)
    return plant, mpc


@pytest.mark.parametrize("kwargs,key", [
    ({"uplink": 0.5}, "uplink"),
    ({"downlink": "ideal"}, "downlink"),
    ({"timeout": math.nan}, "timeout"),
    ({"timeout": -1.0}, "timeout"),
    ({"convergence_radius": "small"}, "convergence_radius"),
    ({"reltol": 1.0}, "reltol"),
    ({"disturbance": 0.1}, "disturbance"),
    ({"progress": 3}, "progress"),
])
def test_simulate_checks_its_arguments(loop, kwargs: dict, key: str) -> None:
    plant, mpc = loop
    with pytest.raises(InputError) as info:
        apmpc.simulate(plant, mpc, [1.0, 0.0], 1.0, **kwargs)
    assert info.value.key == key


def test_simulate_refuses_a_missing_strategy_and_mismatched_sizes(loop) -> None:
    plant, mpc = loop
    with pytest.raises(InputError, match="Strategy") as info:
        apmpc.simulate(plant, None, [1.0, 0.0], 1.0)  # type: ignore[arg-type]
    assert info.value.key == "strategy"
    other = apmpc.cart_pendulum()
    with pytest.raises(InputError, match="n = 2") as info:
        apmpc.simulate(other, mpc, [1.0, 0.0, 0.0, 0.0], 1.0)
    assert info.value.key == "strategy"


def test_constraints_dimensions_are_checked_against_the_model() -> None:
    limits = apmpc.Constraints(3, 1, u_min=-1, u_max=1)
    with pytest.raises(InputError, match="n = 3"):
        limits.check_dimensions(2, 1)
    with pytest.raises(InputError):
        apmpc.Constraints(0, 1)
    with pytest.raises(InputError, match="polytope"):
        apmpc.Constraints(2, 1, X=np.eye(2))
    plant = apmpc.spring_mass_damper()
    with pytest.raises(InputError, match="n = 3") as info:     # refused by the strategy
        apmpc.PeriodicLinearMPC(plant, Q=np.eye(2), R=[[0.1]], horizon=2.0, delta=0.2,
                                constraints=limits)
    assert info.value.key == "constraints"
    with pytest.raises(InputError, match="Constraints") as info:
        apmpc.PeriodicLinearMPC(plant, Q=np.eye(2), R=[[0.1]], horizon=2.0, delta=0.2,
                                constraints={"u_min": -1})  # type: ignore[arg-type]


def test_models_without_states_or_inputs_are_refused() -> None:
    with pytest.raises(InputError, match="at least one state"):
        apmpc.LinearModel(np.zeros((0, 0)), np.zeros((0, 1)))
    with pytest.raises(InputError, match="at least one input"):
        apmpc.LinearModel(np.eye(2), np.zeros((2, 0)))
    with pytest.raises(InputError, match="state_names"):
        apmpc.LinearModel(np.eye(2), np.ones((2, 1)), state_names="ab")  # type: ignore


def test_seeds_are_integers_everywhere() -> None:
    for bad in (1.7, True, "1", -3, [1]):
        with pytest.raises(InputError, match="seed"):
            apmpc.Channel(loss=0.1, seed=bad)  # type: ignore[arg-type]
        with pytest.raises(InputError, match="seed"):
            apmpc.models.UniformDisturbance(2, 0.1, seed=bad)  # type: ignore[arg-type]
    assert apmpc.Channel(seed=np.int64(3)).seed == 3


def test_decide_refuses_a_state_it_cannot_read() -> None:
    """Strategy.decide validates the report for every strategy: a NaN or wrongly sized state,
    or a non-finite time, is an InputError naming it (no packet full of NaN)."""
    plant = apmpc.cart_pendulum()
    mpc = apmpc.PeriodicLinearMPC(plant, Q=np.eye(4), R=[[0.1]], horizon=2.0, delta=0.1,
                                  constraints=apmpc.Constraints(4, 1, u_min=-10, u_max=10))
    for t, x, key in ((0.0, [math.nan, 0, 0, 0], "x"), (0.0, [1.0, 0.0], "x"),
                      (math.inf, [1.0, 0, 0, 0], "t"), ("0", [1.0, 0, 0, 0], "t")):
        with pytest.raises(InputError) as info:
            mpc.decide(t, x)  # type: ignore[arg-type]
        assert info.value.key == key
    assert np.all(np.isfinite(mpc.decide(0.0, [1.0, 0, 0, 0]).schedule.values))


def test_simulate_checks_the_cost_weights() -> None:
    plant = apmpc.cart_pendulum()
    mpc = apmpc.PeriodicLinearMPC(plant, Q=np.eye(4), R=[[0.1]], horizon=2.0, delta=0.1,
                                  constraints=apmpc.Constraints(4, 1, u_min=-10, u_max=10))
    with pytest.raises(InputError, match="Q"):
        apmpc.simulate(plant, mpc, [1.0, 0, 0, 0], 1.0, Q=np.eye(3))
