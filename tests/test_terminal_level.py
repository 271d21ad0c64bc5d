"""One convention for the size of the terminal region: ``[terminal] level`` (and ``level_f``)
means Phi = {x : x'Px <= level} for every strategy; ``epsilon`` keeps the form of the
strategy's chapter (level = epsilon in Chapters 3-4, epsilon^2 in Chapter 5) and is converted.
Giving both is bad input, and so is a level that is not positive (docs/design.md, "Terminal
ingredients and their certification")."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.scenario.loading import EXAMPLES_DIR, scenario_from_dict

runner = CliRunner()


def _example(name: str) -> dict[str, Any]:
    return tomllib.loads((EXAMPLES_DIR / f"{name}.toml").read_text(encoding="utf-8"))


def _with_terminal(data: dict[str, Any], **terminal: Any) -> dict[str, Any]:
    """``data`` with [terminal]'s epsilon and epsilon_f replaced by ``terminal``."""
    out = copy.deepcopy(data)
    table = {k: v for k, v in out.get("terminal", {}).items()
             if k not in ("epsilon", "epsilon_f")}
    out["terminal"] = {**table, **terminal}
    return out


def _run(data: dict[str, Any]) -> dict[str, Any]:
    return scenario_from_dict(data, source="s.toml", base=EXAMPLES_DIR).run().to_dict()


def _same_run(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a["metrics"]["transmissions"] == b["metrics"]["transmissions"]
    assert a["report_times"] == b["report_times"]
    np.testing.assert_allclose(np.asarray(a["trajectory"]["x"], float),
                               np.asarray(b["trajectory"]["x"], float), rtol=0, atol=1e-12)
    for key in ("level", "level_f", "epsilon", "epsilon_f", "convention", "P", "K"):
        assert a["terminal"][key] == b["terminal"][key], key


def test_level_is_epsilon_in_chapter_3() -> None:
    # periodic sampled-data MPC (Problem 3.1): Phi = {x'Px <= epsilon}
    data = _example("spring-mass-damper-periodic")
    data["simulation"]["duration"] = 10.0
    eps = data["terminal"]["epsilon"]
    by_eps = _run(data)
    by_level = _run(_with_terminal(data, level=eps))
    _same_run(by_eps, by_level)
    assert by_level["terminal"]["level"] == pytest.approx(eps)
    assert by_level["terminal"]["epsilon"] == pytest.approx(eps)
    assert by_level["terminal"]["convention"] == "x'Px <= epsilon"


def test_level_is_epsilon_squared_in_chapter_5() -> None:
    # Algorithm 5.2: Phi = {x'Px <= epsilon^2}, Phi_f = {x'Px <= epsilon_f^2}
    data = _example("vanderpol-variable-horizon")
    eps, eps_f = data["terminal"]["epsilon"], data["terminal"]["epsilon_f"]
    by_eps = _run(data)
    by_level = _run(_with_terminal(data, level=eps**2, level_f=eps_f**2))
    _same_run(by_eps, by_level)
    t = by_level["terminal"]
    assert t["level"] == pytest.approx(eps**2) and t["level_f"] == pytest.approx(eps_f**2)
    assert t["epsilon"] == pytest.approx(eps) and t["epsilon_f"] == pytest.approx(eps_f)
    assert t["convention"] == "x'Px <= epsilon^2"
    # a level and the other region's epsilon may be mixed: each is converted on its own
    mixed = _run(_with_terminal(data, level=eps**2, epsilon_f=eps_f))
    _same_run(by_eps, mixed)


def test_the_computed_level_is_recorded() -> None:
    # no [terminal] size given: the largest admissible level, stated as level and as epsilon
    data = _example("dc-motor")
    data["simulation"]["duration"] = 0.5
    t = _run(data)["terminal"]
    assert t["level"] > 0 and t["epsilon"] == pytest.approx(t["level"])


@pytest.mark.parametrize(("name", "old", "new", "key"), [
    ("spring-mass-damper-periodic", "epsilon = 1.0", "epsilon = 1.0\nlevel = 1.0",
     "[terminal] level"),
    ("vanderpol-variable-horizon", "epsilon = 0.4 ", "level = 0.16\nepsilon = 0.4 ",
     "[terminal] level"),
    ("vanderpol-variable-horizon", "epsilon_f = 0.32 ", "level_f = 0.1\nepsilon_f = 0.32 ",
     "[terminal] level_f"),
])
def test_level_and_epsilon_together_are_refused(tmp_path: Path, name: str, old: str, new: str,
                                                key: str) -> None:
    text = (EXAMPLES_DIR / f"{name}.toml").read_text(encoding="utf-8")
    assert text.count(old) == 1, old
    path = tmp_path / "s.toml"
    path.write_text(text.replace(old, new), encoding="utf-8")
    for module in EXAMPLES_DIR.glob("*.py"):       # the dynamics modules, next to the file
        (tmp_path / module.name).write_text(module.read_text(encoding="utf-8"),
                                            encoding="utf-8")
    res = runner.invoke(app, ["run", str(path), "-q"])
    assert res.exit_code == 2, (res.exit_code, res.output, res.exception)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    line = lines[0]
    assert line.startswith("error: ") and str(path) in line, line
    assert key in line and "epsilon" in line and "give one" in line, line
    assert "Traceback" not in res.output


@pytest.mark.parametrize("value", [-0.5, 0.0])
@pytest.mark.parametrize("key", ["level", "level_f"])
def test_a_level_must_be_positive(key: str, value: float) -> None:
    data = _with_terminal(_example("vanderpol-variable-horizon"), epsilon=0.4,
                          **{key: value})
    if key == "level_f":
        data["terminal"].pop("epsilon_f", None)
    with pytest.raises(InputError) as err:
        scenario_from_dict(data, source="s.toml", base=EXAMPLES_DIR)
    assert err.value.key == f"[terminal] {key}", err.value
    assert "s.toml" in str(err.value)


def test_errors_name_the_key_that_was_written() -> None:
    # a region too large for the input bound: the message names level when level was given,
    # epsilon when epsilon was
    data = _example("vanderpol-variable-horizon")
    for terminal, key in (({"level": 1e4}, "[terminal] level"),
                          ({"epsilon": 100.0}, "[terminal] epsilon")):
        with pytest.raises(InputError) as err:
            scenario_from_dict(_with_terminal(data, **terminal), source="s.toml",
                               base=EXAMPLES_DIR)
        assert err.value.key == key, err.value
        assert "too large" in str(err.value)
