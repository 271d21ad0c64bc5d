"""Scenario files: the TOML schema, its validation, and the builders that turn a scenario into a
model, a strategy, channels and a disturbance.

This is the only layer that speaks the file's language: the library below it raises errors that
name their own parameters, and :mod:`apmpc.scenario.checks` turns them into one-line
``file: [section] key: ...`` messages.  :mod:`apmpc.scenario.read` reads a file,
:mod:`~apmpc.scenario.schema` and the strategies' :mod:`~apmpc.scenario.registry` entries hold
the keys, :mod:`~apmpc.scenario.plant`, :mod:`~apmpc.scenario.sections`,
:mod:`~apmpc.scenario.channels` and :mod:`~apmpc.scenario.output_feedback` validate the
sections, and :mod:`~apmpc.scenario.build` builds the run; :mod:`apmpc.scenario.loading` gathers
their public names in one module.
"""

from .._registry import Key
from . import builders  # noqa: F401  (registers the built-in strategies)
from .build import Scenario, contractive_set_of, load_scenario, scenario_from_dict
from .context import BuildContext
from .overrides import apply_overrides
from .read import example_scenarios, thesis_scenarios
from .registry import StrategyInfo, available, lookup, register

__all__ = [
    "BuildContext",
    "Key",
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
