"""The Python API of apmpc.net (issue 27, item 6): every argument of the processes, drives and
key, address and log functions checked, a wrong one answered with one InputError naming it.

test_public_api_types gives every required argument a wrong type at once, so that only the
first check is reached; here every argument is valid but one, so that each check is reached,
the optional ones included.  A few wrong values that are of the right type -- a port in
Unicode digits, a directory where a key file is to be written, a log that is not text, an
adapter whose state has the wrong size -- are refused the same way."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_public_api_types import WRONG, _call

from apmpc.errors import InputError
from apmpc.net import (
    AdapterDrive,
    ControllerProcess,
    EventLog,
    ModelDrive,
    PlantProcess,
    load_key_dir,
    new_key_file,
    parse_address,
    parse_plant_id,
    read_log,
)
from apmpc.scenario.loading import load_scenario

SCENARIO = load_scenario("example:spring-mass-damper-periodic")
KEY = b"0123456789abcdef0123456789abcdef"


class Rig:
    """A plant adapter of the spring-mass-damper's two states."""

    def __init__(self, state: Any = (1.0, 0.0)):
        self.state = state

    def read_state(self) -> Any:
        return self.state

    def write_input(self, u: np.ndarray) -> None:
        pass


#: Every argument valid, the optional ones with a value of their own (not the default).
VALID: dict[str, tuple[Any, dict[str, Any]]] = {
    "PlantProcess": (PlantProcess, {
        "scenario": SCENARIO, "controller": ("127.0.0.1", 9), "key": KEY, "plant_id": 7,
        "time_scale": 2.0, "log": EventLog(None), "adapter": Rig(), "actuation_step": 0.05,
        "timeout": 0.5, "backoff": 2.0, "max_backoff": 4.0, "max_size": 4096,
        "local": ("127.0.0.1", 0), "status": print, "notice": print, "on_fault": "continue",
        "silence": 5.0, "divergence": 10.0, "compute_share": 0.5}),
    "ControllerProcess": (ControllerProcess, {
        "scenario": SCENARIO, "listen": ("127.0.0.1", 0), "key": KEY, "log": EventLog(None),
        "idle_timeout": 5.0, "session_timeout": 10.0, "max_sessions": 4, "max_size": 4096,
        "status": print, "notice": print, "build": lambda: SCENARIO.strategy, "spares": 0}),
    "ModelDrive": (ModelDrive, {
        "model": SCENARIO.model, "x0": [1.0, 0.0], "Q": np.eye(2), "R": [[0.1]],
        "output_step": 0.1, "disturbance": None, "local_laws": {}, "reltol": 1e-8,
        "targets": [{"t": 0.0, "x_s": [0.0, 0.0], "u_s": [0.0]}]}),
    "AdapterDrive": (AdapterDrive, {"adapter": Rig(), "n": 2, "m": 1, "step": 0.1}),
}


@pytest.mark.parametrize(("name", "parameter"), [
    pytest.param(name, p, id=f"{name}-{p}") for name, (_, kwargs) in VALID.items()
    for p in kwargs])
@settings(max_examples=15, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_one_wrong_argument_among_valid_ones_raises_input_error(
        name: str, parameter: str, data: st.DataObject) -> None:
    obj, kwargs = VALID[name]
    _call(obj, {**kwargs, parameter: data.draw(WRONG, label=parameter)})


def test_the_valid_arguments_are_accepted() -> None:
    """The table above is valid (else every case would pass by refusing it)."""
    for obj, kwargs in VALID.values():
        obj(**kwargs)


@pytest.mark.parametrize(("call", "fragment"), [
    (lambda: PlantProcess(SCENARIO, ("127.0.0.1", 9), b"short"), "key: the key has 5 bytes"),
    (lambda: PlantProcess(SCENARIO, ("127.0.0.1", 70000), KEY),
     "controller[1]: expected a port from 0 to 65535"),
    (lambda: PlantProcess(SCENARIO, "127.0.0.1:9", KEY), "controller: expected (host, port)"),
    (lambda: PlantProcess(SCENARIO, ("h", 9), KEY, plant_id=2**64),
     "plant_id: expected a plant id from 0 to"),
    (lambda: PlantProcess(SCENARIO, ("h", 9), KEY, divergence=1.0),
     "divergence: expected a number in (1, inf)"),
    (lambda: ControllerProcess(SCENARIO, ("h", 0), KEY, max_sessions=0),
     "max_sessions: expected an integer >= 1, got 0"),
    (lambda: AdapterDrive(Rig(state=[1.0, 0.0, 0.0]), 2, 1, 0.1),
     "the adapter's read_state(): returned 3 numbers; expected the state's 2"),
    (lambda: AdapterDrive(Rig(state=1.0), 2, 1, 0.1),
     "the adapter's read_state(): expected a vector"),
    (lambda: AdapterDrive(Rig(state=["a", "b"]), 2, 1, 0.1),
     "the adapter's read_state(): expected numbers"),
    (lambda: parse_address("host:\u00b2", "--listen"), "--listen: expected HOST:PORT"),
    (lambda: parse_address(9000, "--listen"), "--listen: expected HOST:PORT as text"),
    (lambda: parse_plant_id(3), "--plant-id: expected a plant id as text (a str), got int"),
])
def test_a_wrong_value_is_one_line_naming_the_argument(call, fragment: str) -> None:
    with pytest.raises(InputError) as info:
        call()
    assert fragment in info.value.one_line(), info.value.one_line()
    assert "\n" not in info.value.one_line()


def test_files_that_cannot_be_written_or_read_are_named(tmp_path: Path) -> None:
    """A key file where a directory is, a log that is not text, a key directory that is a
    file: one line naming the path and what is wrong."""
    with pytest.raises(InputError, match="cannot write the key file") as info:
        new_key_file(tmp_path)
    assert info.value.source == str(tmp_path)
    binary = tmp_path / "log.jsonl"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(InputError, match="is not a text file") as info:
        read_log(binary)
    assert info.value.source == str(binary)
    with pytest.raises(InputError, match="is not a directory"):
        load_key_dir(new_key_file(tmp_path / "k"))
    with pytest.raises(InputError, match="key: expected the name of the option"):
        load_key_dir(tmp_path, key=3)             # a number where the option's name belongs
