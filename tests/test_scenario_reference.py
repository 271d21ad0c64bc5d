"""The scenario reference on the site (docs/reference/scenario.md) is generated from the table
validation reads (apmpc.scenario.schema) and the strategies' registry: the checked-in page is
what tools/scenario_reference.py writes, and every key that validation accepts is on it.
``[plant] kind`` is inferred when left out (A and B: linear, dynamics: nonlinear) and stated in
the run's settings."""

from __future__ import annotations

import importlib.util
import re
import tomllib
from pathlib import Path

import pytest

import apmpc.scenario.builders  # noqa: F401  (registers the built-in strategies)
from apmpc.errors import InputError
from apmpc.models import LinearModel, NonlinearModel
from apmpc.scenario import loading, network_file, output_feedback, registry, schema

REPO = Path(__file__).resolve().parents[1]
PAGE = REPO / "docs" / "reference" / "scenario.md"


def _tool():
    spec = importlib.util.spec_from_file_location("scenario_reference",
                                                  REPO / "tools" / "scenario_reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _sections(text: str, level: str) -> dict[str, str]:
    """The page's parts under each heading of a level ("##" or "###")."""
    parts = re.split(rf"^{level} (.+)$", text, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def _rows(part: str) -> set[str]:
    return set(re.findall(r"^\| `([^`]+)` \|", part, flags=re.M))


def test_the_checked_in_reference_is_what_the_tool_generates() -> None:
    """docs/reference/scenario.md equals tools/scenario_reference.py's output (run the tool
    after changing a key)."""
    assert PAGE.read_text(encoding="utf-8") == _tool().page()


def test_every_key_validation_accepts_is_in_the_reference() -> None:
    """Each section's keys as validation checks them (its key lists), the output-feedback
    sections' as output_feedback.py checks them, a network file's as network_file.py checks
    them, and every registered strategy's ``[controller]`` keys are rows of the page's section
    for them."""
    text = PAGE.read_text(encoding="utf-8")
    sections = _sections(text, "##")
    checked = {
        "Top level": ("name", "description"),
        "[plant]": loading.PLANT_KEYS, "[reference]": loading.REFERENCE_KEYS,
        "[reference] steps: each step": loading.STEP_KEYS,
        "[constraints]": loading.CONSTRAINT_KEYS, "[cost]": loading.COST_KEYS,
        "[terminal]": loading.TERMINAL_KEYS, "[disturbance]": loading.DISTURBANCE_KEYS,
        "[channel]": loading.CHANNEL_KEYS,
        "[channel.uplink] and [channel.downlink]": loading.LINK_KEYS,
        "[simulation]": loading.SIMULATION_KEYS,
        "[measurement]": output_feedback.MEASUREMENT_KEYS,
        "[measurement] noise": output_feedback.NOISE_KEYS,
        "[estimator]": output_feedback.ESTIMATOR_KEYS,
        "Network file: top level": network_file.NETWORK_KEYS,
        "Network file: [channel]": network_file.MEDIUM_KEYS,
        "Network file: [[loop]]": network_file.LOOP_KEYS,
    }
    for title, keys in checked.items():
        assert title in sections, title
        missing = set(keys) - _rows(sections[title])
        assert not missing, f"{title}: not in the reference: {sorted(missing)}"
    # every section a scenario may have is on the page
    assert {f"[{s}]" for s in loading.SECTIONS} <= set(sections)
    assert set(loading.TOP_LEVEL) - set(loading.SECTIONS) == {"name", "description"}
    strategies = _sections(sections["[controller]"], "###")
    for info in registry.available():
        title = next((t for t in strategies if t.startswith(f'strategy = "{info.name}"')), None)
        assert title is not None, info.name
        missing = set(info.keys) - _rows(strategies[title])
        assert not missing, f"{info.name}: not in the reference: {sorted(missing)}"


def test_the_output_feedback_keys_are_the_tables() -> None:
    """output_feedback.py's lists and the table hold the same keys (no second list drifts)."""
    assert set(output_feedback.MEASUREMENT_KEYS) == set(schema.keys("measurement"))
    assert set(output_feedback.NOISE_KEYS) == set(schema.keys("measurement.noise"))
    assert set(output_feedback.ESTIMATOR_KEYS) == set(schema.keys("estimator"))


def test_every_registered_controller_key_has_a_type_a_default_and_a_meaning() -> None:
    """Each built-in strategy's registry entry carries its [controller] keys' schema: a Key
    with a type, a default (or "required") and a meaning, which the page shows."""
    from apmpc._registry import Key
    text, cell = PAGE.read_text(encoding="utf-8"), _tool()._cell
    for info in registry.available():
        for name, key in info.keys.items():
            assert isinstance(key, Key), (info.name, name)
            assert key.type and key.default and key.meaning, (info.name, name)
            if registry.STRATEGIES.find(info.name).origin == "built-in":
                assert key.type != "see the strategy", (info.name, name)
                assert f"| `{name}` | {cell(key.type)} | {cell(key.default)} |" in text


def test_a_plug_in_may_give_its_keys_meanings_alone() -> None:
    """A StrategyInfo whose keys map to their meanings (strings) still registers: each
    becomes a Key whose type and default point to the strategy."""
    info = registry.StrategyInfo(name="meanings-only", aliases=(), summary="a test entry",
                                 keys={"horizon": "prediction horizon"},
                                 build=lambda ctx: None)  # type: ignore[arg-type,return-value]
    key = info.keys["horizon"]
    assert (key.type, key.default, key.meaning) == ("see the strategy", "see the meaning",
                                                    "prediction horizon")
    with pytest.raises(InputError, match=r"info.keys\['horizon'\]: expected a Key"):
        registry.register(registry.StrategyInfo(name="bad-keys", aliases=(), summary="x",
                                                keys={"horizon": 1},  # type: ignore[dict-item]
                                                build=lambda ctx: None))  # type: ignore


def test_the_reference_is_in_the_site_navigation() -> None:
    """mkdocs.yml lists the page (mkdocs build --strict then builds it)."""
    assert "reference/scenario.md" in (REPO / "mkdocs.yml").read_text(encoding="utf-8")


def _dc_motor() -> dict:
    return tomllib.loads(loading.example_scenarios()["example:dc-motor"].read_text())


def test_a_plant_with_A_and_B_is_linear_and_the_run_says_so() -> None:
    """Without [plant] kind, A and B make a linear plant, and the run's settings state the
    kind and the keys it was inferred from (the same run as with kind = "linear")."""
    data = _dc_motor()
    data["simulation"]["duration"] = 0.3
    given = loading.scenario_from_dict(data).run()
    del data["plant"]["kind"]
    inferred = loading.scenario_from_dict(data).run()
    assert inferred.settings["plant_kind"] == {"kind": "linear", "from": "[plant] A and B"}
    assert given.settings["plant_kind"] == {"kind": "linear", "from": "[plant] kind"}
    assert inferred.metrics["transmissions"] == given.metrics["transmissions"]


def test_a_plant_with_dynamics_is_nonlinear() -> None:
    table = {"dynamics": "vanderpol.py:vanderpol", "state_dim": 2, "input_dim": 1}
    assert loading.plant_kind(table) == ("nonlinear", "[plant] dynamics")
    model = loading.build_model(table, loading.EXAMPLES_DIR)
    assert isinstance(model, NonlinearModel) and not isinstance(model, LinearModel)


@pytest.mark.parametrize(("table", "message"), [
    ({"state_dim": 2}, "cannot be inferred: give A and B"),
    ({"A": [[0.0]], "B": [[1.0]], "dynamics": "f.py:f"}, "both A and B and dynamics"),
    ({"kind": "linearr", "A": [[0.0]], "B": [[1.0]]}, "linearr"),
])
def test_a_plant_whose_kind_cannot_be_inferred_names_the_key(table: dict, message: str) -> None:
    with pytest.raises(InputError, match=message) as info:
        loading.build_model(table, None)
    assert info.value.key == "kind"
