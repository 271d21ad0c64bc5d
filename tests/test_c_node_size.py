"""The generated C plant node fits a Cortex-M4F: the Algorithm 3.1 node of Example 3.2 (a
4-state plant) cross-compiled with Debian's gcc-arm-none-eabi (-mcpu=cortex-m4
-mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os) links without an OS (node_board.c, newlib-nano, no
start files) into at most 32 KiB of flash and 8 KiB of RAM, static RAM and the worst stack
depth together (tools/c_node_size.py measures every example).  Skipped, with the reason,
without the cross-compiler."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from apmpc.nodegen import generate_node
from apmpc.nodegen.host import arm_compiler, board_size
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

pytestmark = pytest.mark.skipif(
    arm_compiler() is None,
    reason="arm-none-eabi-gcc is not installed (apt-get install gcc-arm-none-eabi; .ci/run "
           "installs it)")

ROOT = Path(__file__).resolve().parents[1]


def test_algorithm_3_1_node_of_a_4_state_plant_fits_32_kib_flash_and_8_kib_ram(tmp_path):
    sc = load_scenario(EXAMPLES_DIR / "cart-pendulum-self-triggered.toml")
    spec = generate_node(sc, tmp_path)
    assert (spec.n, spec.m) == (4, 1)
    size = board_size(tmp_path)
    assert 0 < size["flash"] <= 32 * 1024, size
    assert size["stack"] > 0 and size["ram"] + size["stack"] <= 8 * 1024, size
    assert size["stack_chain"][0] == "main"
    # the checked-in table (tools/c_node_size.py) states the same target as met
    table = json.loads((ROOT / "docs" / "measurements" / "c-node-size.json").read_text())
    assert table["target"]["flash_ok"] and table["target"]["ram_ok"]


def test_the_kalman_filter_node_fits_too(tmp_path):
    """Output feedback (dc-motor-encoder.toml: the steady-state Kalman filter, its exact
    propagation between samples) stays within the same budget."""
    generate_node(load_scenario(EXAMPLES_DIR / "dc-motor-encoder.toml"), tmp_path)
    size = board_size(tmp_path)
    assert 0 < size["flash"] <= 32 * 1024 and size["ram"] + size["stack"] <= 8 * 1024, size
