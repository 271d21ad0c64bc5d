"""The library names its own parameters in its errors; the scenario layer alone knows where a
parameter lives in a scenario file (``apmpc.scenario.loading.PARAMETER_LOCATIONS``), so a Python
caller reads ``delta: ...`` and the command line ``file: [controller] delta: ...``."""

from __future__ import annotations

import inspect
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _probe import probe_scenario
from typer.testing import CliRunner

import apmpc
import apmpc.strategies
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.models.plants import PLANTS, unicycle_local_controller
from apmpc.numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from apmpc.scenario import registry
from apmpc.scenario.loading import (
    CONSTRAINT_KEYS,
    COST_KEYS,
    PLANT_KEYS,
    SIMULATION_KEYS,
    TERMINAL_KEYS,
    scenario_key,
)
from apmpc.sets import Polytope
from apmpc.sets.contractive import lambda_contractive_set
from apmpc.strategies.adaptive_samples import CONSTANT_NAMES
from apmpc.strategies.variable_horizon import VariableHorizonMPC

SRC = Path(__file__).resolve().parents[1] / "src" / "apmpc"
runner = CliRunner()


# --- a Python caller: parameter names, no TOML ----------------------------------------------

def _plant() -> apmpc.LinearModel:
    return apmpc.spring_mass_damper()


def _terminal() -> TerminalIngredients:
    return TerminalIngredients(P=np.eye(2), K=np.array([[-1.0, -1.0]]), level=1.0,
                               convention="x'Px <= epsilon^2")


def _common(**bad: Any) -> dict[str, Any]:
    return {"constraints": apmpc.Constraints(2, 1, u_min=-5, u_max=5, du_max=10), **bad}


BAD_DELTA = [
    ("periodic linear", lambda d: apmpc.PeriodicLinearMPC(
        _plant(), np.eye(2), [[0.1]], horizon=2.0, **_common(delta=d))),
    ("periodic nonlinear", lambda d: apmpc.PeriodicNonlinearMPC(
        _plant(), np.eye(2), [[0.1]], horizon=2.0, **_common(delta=d))),
    ("multiple discretizations", lambda d: apmpc.MultipleDiscretizations(
        _plant(), np.eye(2), [[0.1]], horizon=2.0, M=3, **_common(delta=d))),
    ("adaptive samples", lambda d: apmpc.AdaptiveSamples(
        _plant(), np.eye(2), [[0.1]], horizon=2.0, terminal=_terminal(),
        constants={"L_phi": 1.0, "L_G": 1.0}, **_common(delta=d))),
    ("intermittent event", lambda d: apmpc.IntermittentEventMPC(
        _plant(), np.eye(2), [[0.1]], T0=3.0, terminal=_terminal(), alpha=0.5, L_phi=1.0,
        **_common(delta=d))),
    ("variable horizon", lambda d: apmpc.SelfTriggeredVariableHorizonMPC(
        _plant(), np.eye(2), [[0.1]], T0=3.0, terminal=_terminal(), alpha=0.5, L_phi=1.0,
        **_common(delta=d))),
]


@pytest.mark.parametrize("build", [b for _, b in BAD_DELTA], ids=[n for n, _ in BAD_DELTA])
@pytest.mark.parametrize("delta", [-0.1, "0.1", float("nan")])
def test_a_bad_delta_from_python_names_the_parameter(build: Any, delta: Any) -> None:
    with pytest.raises(InputError) as info:
        build(delta)
    assert info.value.key == "delta"
    assert "[" not in str(info.value), str(info.value)


@pytest.mark.parametrize(("call", "key"), [
    (lambda: apmpc.PeriodicLinearMPC(apmpc.unicycle(), np.eye(3), np.eye(2), horizon=2.0,
                                     delta=0.1), "model"),
    (lambda: apmpc.PeriodicLinearMPC(_plant(), -np.eye(2), [[0.1]], horizon=2.0, delta=0.1),
     "Q"),
    (lambda: apmpc.PeriodicLinearMPC(_plant(), np.eye(2), [[0.1]], horizon=2.05, delta=0.1),
     "horizon"),
    (lambda: apmpc.AdaptiveSamples(_plant(), np.eye(2), [[0.1]], horizon=2.0, delta=0.1,
                                   constraints=apmpc.Constraints(2, 1, u_min=-5, u_max=5),
                                   terminal=_terminal(), constants={}), "constraints.du_max"),
    (lambda: apmpc.AdaptiveSamples(_plant(), np.eye(2), [[0.1]], horizon=2.0, terminal=_terminal(),
                                   constants={"L_phi": -1.0}, **_common(delta=0.1)),
     "constants.L_phi"),
    (lambda: apmpc.IntermittentEventMPC(_plant(), np.eye(2), [[0.1]], T0=3.0, delta=0.1,
                                        terminal=_terminal(), alpha=0.5, L_phi=1.0, gamma=0.0,
                                        **_common()), "gamma"),
    (lambda: apmpc.SelfTriggeredVariableHorizonMPC(
        _plant(), np.eye(2), [[0.1]], T0=3.0, delta=0.1, terminal=_terminal(), alpha=0.5,
        L_phi=1.0, period=-1.0, **_common()), "period"),
    (lambda: apmpc.IntermittentEventMPC(_plant(), np.eye(2), [[0.1]], T0=3.0, delta=0.1,
                                        terminal=_terminal(), alpha=1.5, L_phi=1.0,
                                        **_common()), "alpha"),
    (lambda: discrete_terminal(_plant(), np.eye(2), [[0.1]], 0.1), "epsilon"),
    (lambda: continuous_terminal(_plant(), np.eye(2), [[0.1]], None, level=-1.0), "level"),
    (lambda: lambda_contractive_set(np.eye(2), np.ones((2, 1)),
                                    Polytope.from_bounds([-1, -1], [1, 1]),
                                    Polytope.from_bounds([-1], [1]), 1.5), "lam"),
])
def test_library_errors_name_python_parameters(call: Any, key: str) -> None:
    with pytest.raises(InputError) as info:
        call()
    assert info.value.key == key
    assert "[controller]" not in str(info.value) and "[terminal]" not in str(info.value)


def test_variable_horizon_is_abstract_and_the_algorithms_keep_their_options() -> None:
    """Algorithms 5.1 and 5.2 are two classes on one abstract base: each takes only the
    options of its own next-report rule."""
    assert inspect.isabstract(VariableHorizonMPC)
    shared = {"T0": 3.0, "delta": 0.1, "terminal": _terminal(), "alpha": 0.5, "L_phi": 1.0,
              **_common()}
    with pytest.raises(TypeError):
        apmpc.IntermittentEventMPC(_plant(), np.eye(2), [[0.1]], period=1.0, **shared)
    with pytest.raises(TypeError):
        apmpc.SelfTriggeredVariableHorizonMPC(_plant(), np.eye(2), [[0.1]], gamma=0.5,
                                              **shared)


# --- the mapping ----------------------------------------------------------------------------

SCHEMA = {"cost": COST_KEYS, "terminal": TERMINAL_KEYS, "constraints": CONSTRAINT_KEYS,
          "simulation": SIMULATION_KEYS, "plant": (*PLANT_KEYS, "A, B")}


def assert_in_schema(location: str, controller_keys: tuple[str, ...]) -> None:
    """``location`` is a section of the schema, or a key of one."""
    match = re.fullmatch(r"\[(\w+)\](?: (.+))?", location)
    assert match, location
    sec, key = match.groups()
    valid = controller_keys if sec == "controller" else SCHEMA.get(sec)
    assert valid is not None, location
    if key is not None:
        assert key.split(".")[0] in valid, location


@pytest.mark.parametrize(("parameter", "own", "location"), [
    ("Q", (), "[cost] Q"), ("R", (), "[cost] R"),
    ("P", (), "[terminal] P"), ("K", (), "[terminal] K"), ("terminal.K", (), "[terminal] K"),
    ("epsilon", (), "[terminal] epsilon"), ("level", (), "[terminal] level"),
    ("epsilon_f", (), "[terminal] epsilon_f"), ("level_f", (), "[terminal] level_f"),
    ("constraints", (), "[constraints]"), ("constraints.du_max", (), "[constraints] du_max"),
    ("u_max", (), "[constraints] u_max"), ("X", (), "[constraints] X"),
    ("X.H", (), "[constraints] X.H"),
    ("x0", (), "[simulation] x0"),
    ("model", (), "[plant] kind"), ("model.is_input_affine", (), "[plant] input_affine"),
    ("model.linearization", (), "[plant] dynamics"), ("A, B", (), "[plant] A, B"),
    ("lam", (), "[controller] lambda"), ("method", (), "[controller] set_method"),
    ("constants.L_phi", (), "[controller] L_phi"), ("delta", (), "[controller] delta"),
    ("region.x_min", ("region",), "[controller] region.x_min"),
    ("K", ("K", "sigma"), "[controller] K"),          # Chapter 2's gain is a [controller] key
    (None, (), "[controller]"), ("[plant] kind", ("kind",), "[plant] kind"),
])
def test_parameters_map_to_their_place_in_the_file(parameter: str | None, own: tuple[str, ...],
                                                   location: str) -> None:
    assert scenario_key(parameter, own) == location


def _strategy_classes() -> list[type]:
    """The registered schemes (Tracking, the setpoint wrapper, is made by the scenario layer
    from [reference], not named by [controller] strategy)."""
    return [obj for obj in vars(apmpc.strategies).values()
            if inspect.isclass(obj) and issubclass(obj, apmpc.Strategy)
            and not inspect.isabstract(obj) and obj is not apmpc.Tracking]


def _parameters(cls: type) -> list[str]:
    """The keyword parameters of a constructor, through ``**shared`` to the base class."""
    names: list[str] = []
    for klass in cls.__mro__:
        init = vars(klass).get("__init__")
        if init is None:
            continue
        params = inspect.signature(init).parameters.values()
        names += [p.name for p in params if p.kind is p.KEYWORD_ONLY or
                  (p.kind is p.POSITIONAL_OR_KEYWORD and p.name != "self")]
        if not any(p.kind is p.VAR_KEYWORD for p in params):
            break
    return names


#: Constructor parameters that no scenario key gives (the scenario layer fills them in, or a
#: Python caller passes a precomputed object).
NOT_FROM_THE_FILE = {"provenance", "progress", "contractive"}


@pytest.mark.parametrize("cls", _strategy_classes(), ids=lambda c: c.__name__)
def test_every_constructor_parameter_has_a_place_in_the_file(cls: type) -> None:
    """Every parameter of every strategy's constructor is located in the right section: Q, R
    -> [cost], terminal -> [terminal], constraints -> [constraints], model -> [plant], every
    other one -> [controller], a registered [controller] key under its own name."""
    info = registry.lookup(cls.name)
    keys = tuple(info.keys)
    for name in _parameters(cls):
        if name in NOT_FROM_THE_FILE:
            continue
        where = scenario_key(name, keys)
        if name in keys:
            assert where == f"[controller] {name}"
        elif name in ("Q", "R"):
            assert where == f"[cost] {name}"
        elif name in ("terminal", "constraints"):
            assert where == f"[{name}]"
        elif name == "model":
            assert where == "[plant] kind"
        else:
            assert where.startswith("[controller]"), (name, where)


#: The library modules whose errors must not speak the file's language, and the strategies
#: whose [controller] keys their parameters may be.
LIBRARY = {
    "strategies/periodic.py": ("periodic",),
    "strategies/multiple_discretizations.py": ("multiple-discretizations",),
    "strategies/feedback_triggers.py": ("event-triggered-feedback", "self-triggered-feedback"),
    "strategies/adaptive_samples.py": ("adaptive-samples",),
    "strategies/variable_horizon.py": ("intermittent-event", "variable-horizon"),
    "strategies/dual_mode.py": ("adaptive-samples", "intermittent-event", "variable-horizon"),
    "numerics/terminal.py": ("periodic",),       # discrete_terminal's delta: [controller]'s
    "numerics/lqr.py": (),
    "sets/contractive.py": (),
}
_KEYS = re.compile(r'key(?:: str)?=f?"([^"]+)"|(?:positive_scalar|in_interval|positive_int|'
                   r'choice|symmetric_psd|as_matrix|as_vector|finite_number)'
                   r'\([^,()]+(?:\([^()]*\))?, f?"([^"]+)"')


@pytest.mark.parametrize("module", sorted(LIBRARY))
def test_every_key_the_library_raises_is_a_parameter_located_in_the_file(module: str) -> None:
    text = (SRC / module).read_text(encoding="utf-8")
    found = {a or b for a, b in _KEYS.findall(text)}
    assert found, module
    own = tuple(k for name in LIBRARY[module] for k in registry.lookup(name).keys)
    for key in found:
        assert not key.startswith("["), f"{module}: {key!r} is a scenario key"
        for name in ((f"constants.{c}" for c in CONSTANT_NAMES) if "{" in key else [key]):
            assert_in_schema(scenario_key(name, own), own or ("lambda", "set_method"))


# --- the command line: the same values, located in the file ---------------------------------

BASE = probe_scenario(2.0)

VARIABLE_HORIZON = BASE.replace('''strategy = "periodic"
horizon = 2.0
delta = 0.2''', '''strategy = "variable-horizon"
T0 = 3.0
delta = 0.1
L_phi = 1.0''')

TRIGGERED = BASE.replace('''strategy = "periodic"
horizon = 2.0
delta = 0.2''', '''strategy = "event-triggered-feedback"''')


def _exit_2(tmp_path: Path, text: str) -> str:
    path = tmp_path / "s.toml"
    path.write_text(text, encoding="utf-8")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and str(path) in lines[0], res.output
    return lines[0]


@pytest.mark.parametrize(("text", "old", "new", "needles"), [
    (BASE, "delta = 0.2", "delta = -0.2", ["[controller] delta", "> 0"]),
    # refused by the library (delta > T0) and located by the scenario layer
    (VARIABLE_HORIZON, "delta = 0.1", "delta = 4.0", ["[controller] delta", "T0"]),
    (VARIABLE_HORIZON, "L_phi = 1.0", "L_phi = 1.0\nalpha = 2.0", ["[controller] alpha"]),
    (BASE.replace("horizon = 2.0", "horizon = 2.0\nM = 0").replace(
        '"periodic"', '"multiple-discretizations"'), "M = 0", "M = 0", ["[controller] M"]),
    # K: the gain of Chapter 2 is a [controller] key, a terminal gain a [terminal] one
    (TRIGGERED, 'strategy = "event-triggered-feedback"',
     'strategy = "event-triggered-feedback"\nK = [[0.0, 0.0]]', ["[controller] K", "Hurwitz"]),
    (VARIABLE_HORIZON, "[controller]", "[terminal]\nK = [[0.0, 0.0]]\n\n[controller]",
     ["[terminal] K", "Hurwitz"]),
    # the library's level is the key the file wrote: [terminal] epsilon here
    (VARIABLE_HORIZON, "[controller]", "[terminal]\nepsilon = 100.0\n\n[controller]",
     ["[terminal] epsilon", "too large"]),
    (BASE, "delta = 0.2", 'delta = 0.2\n\n[disturbance]\nbound = "auto"',
     ["[disturbance] bound", "strategy 'periodic' defines none"]),
])
def test_the_command_line_names_the_key_in_the_file(tmp_path: Path, text: str, old: str,
                                                    new: str, needles: list[str]) -> None:
    assert old in text
    line = _exit_2(tmp_path, text.replace(old, new, 1))
    for needle in needles:
        assert needle in line, (needle, line)


# --- the built-in plants --------------------------------------------------------------------

def test_a_built_in_plant_with_a_local_law_is_one_entry(monkeypatch: pytest.MonkeyPatch,
                                                        tmp_path: Path) -> None:
    """The kind of a built-in plant is the model's own, and its local law is found by name."""
    from apmpc.models.plants import BuiltinPlant, builtin_local_laws
    assert builtin_local_laws() == {"unicycle": unicycle_local_controller}
    monkeypatch.setattr(PLANTS, "_entries", dict(PLANTS._entries))     # restored afterwards
    PLANTS.add(BuiltinPlant("toy", apmpc.spring_mass_damper, local_law=unicycle_local_controller))
    assert builtin_local_laws() == {"unicycle": unicycle_local_controller,
                                    "toy": unicycle_local_controller}
    text = BASE.replace('kind = "linear"\nA = [[0.0, 1.0], [0.6, -0.3]]\nB = [[0.0], [1.0]]',
                        'model = "toy"\nkind = "nonlinear"')
    assert "toy" in text
    line = _exit_2(tmp_path, text)
    assert "[plant] kind" in line and "model 'toy' is linear" in line
