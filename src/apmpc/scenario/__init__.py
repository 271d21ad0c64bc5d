"""Scenario files: the TOML schema, its validation, and the builders that turn a scenario into a
model, a strategy, channels and a disturbance.

This is the only layer that speaks the file's language: the library below it raises errors that
name their own parameters, and :mod:`apmpc.scenario.loading` turns them into one-line
``file: [section] key: ...`` messages.
"""

from . import builders  # noqa: F401  (registers the built-in strategies)
from .loading import (
    BuildContext,
    Scenario,
    contractive_set_of,
    example_scenarios,
    load_scenario,
    scenario_from_dict,
    thesis_scenarios,
)
from .overrides import apply_overrides
from .registry import StrategyInfo, available, lookup, register

__all__ = [
    "BuildContext",
    "Scenario",
    "StrategyInfo",
    "apply_overrides",
    "available",
    "contractive_set_of",
    "example_scenarios",
    "load_scenario",
    "lookup",
    "register",
    "scenario_from_dict",
    "thesis_scenarios",
]
