"""Scenario files (TOML): the public names of reading, validating and building a scenario, as
one module (``from apmpc.scenario.loading import load_scenario``).

The work is done in the modules of the layer, each small:

- :mod:`apmpc.scenario.read`: the file (``example:NAME``, ``thesis:NAME``), its numbers
  checked, the code it names;
- :mod:`apmpc.scenario.schema`: the keys of every section (the ``[controller]`` keys are the
  strategies' own, in their :mod:`~apmpc.scenario.registry` entries);
- :mod:`apmpc.scenario.checks`: unknown keys, and library parameters located in the file;
- :mod:`apmpc.scenario.plant`, :mod:`~apmpc.scenario.sections`,
  :mod:`~apmpc.scenario.channels`, :mod:`~apmpc.scenario.output_feedback`: the sections;
- :mod:`apmpc.scenario.context` (what a strategy is built from) and
  :mod:`apmpc.scenario.build` (the :class:`Scenario` and its run).

Every problem is reported as an :class:`InputError` naming the file, the ``[section] key`` and
what was expected, e.g.::

    cart.toml: [cost] R: must be positive definite, but its smallest eigenvalue is -0.1

Python users can build the same objects directly; :func:`scenario_from_dict` accepts the parsed
table.
"""

from __future__ import annotations

from .build import Scenario, contractive_set_of, load_scenario, scenario_from_dict
from .channels import CHANNEL_KEYS, LINK_KEYS, build_channels
from .checks import PARAMETER_LOCATIONS, parameters, scenario_key, section
from .context import COMMON_KEYS, BuildContext
from .plant import CONSTRAINT_KEYS, PLANT_KEYS, build_model, plant_kind
from .read import (
    EXAMPLE_PREFIX,
    EXAMPLES_DIR,
    MAX_FILE_BYTES,
    MAX_MAGNITUDE,
    THESIS_PREFIX,
    example_scenarios,
    load_callable,
    read_file,
    thesis_scenarios,
)
from .schema import SECTION_NAMES as SECTIONS
from .schema import TOP_LEVEL
from .sections import (
    BUDGET,
    COST_KEYS,
    DISTURBANCE_KEYS,
    REFERENCE_KEYS,
    SIMULATION_KEYS,
    STEP_KEYS,
    TERMINAL_KEYS,
    build_disturbance,
    check_budget,
)

#: The former private name of :func:`read_file` (study.sweep read it); kept for this session
#: only, while importers move to the public one.
_read = read_file

__all__ = [
    "BUDGET", "CHANNEL_KEYS", "COMMON_KEYS", "CONSTRAINT_KEYS", "COST_KEYS", "DISTURBANCE_KEYS",
    "EXAMPLES_DIR", "EXAMPLE_PREFIX", "LINK_KEYS", "MAX_FILE_BYTES", "MAX_MAGNITUDE",
    "PARAMETER_LOCATIONS", "PLANT_KEYS", "REFERENCE_KEYS", "SECTIONS", "SIMULATION_KEYS",
    "STEP_KEYS", "TERMINAL_KEYS", "THESIS_PREFIX", "TOP_LEVEL", "BuildContext", "Scenario",
    "build_channels", "build_disturbance", "build_model", "check_budget", "contractive_set_of",
    "example_scenarios", "load_callable", "load_scenario", "parameters", "plant_kind",
    "read_file", "scenario_from_dict", "scenario_key", "section", "thesis_scenarios",
]
