"""Network files validated like scenario files (issue 27): a ``[[loop]]`` naming a network file,
a key given twice in two spellings, the size budget of loops (``allow_large``), progress while
many loops are built, and messages that name the file, the ``[[loop]] N`` and the key; a
garbled datagram that is not taken for a key mismatch; and a ``[[loop]]``'s ``unset`` list
(item 5).  Every bad file is one line and exit 2 from ``apmpc network`` and ``apmpc
capacity``, and an InputError from :func:`apmpc.scenario.network_file.load_network`."""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.loop.protocol import StateReport
from apmpc.loop.wire import encode
from apmpc.net import ControllerProcess, EventLog
from apmpc.net.transport import open_endpoint
from apmpc.scenario import network_file
from apmpc.scenario.capacity import capacity
from apmpc.scenario.loading import CHANNEL_KEYS, EXAMPLES_DIR, load_scenario
from apmpc.scenario.network_file import MAX_LOOPS, MEDIUM_KEYS, load_network

MOTOR = EXAMPLES_DIR / "dc-motor.toml"
TEN = EXAMPLES_DIR / "networks" / "ten-motors.toml"
runner = CliRunner()


def network(tmp_path: Path, body: str = "", *, channel: str = "", loop: str = "",
            name: str = "net.toml") -> Path:
    """A network of one dc-motor loop on a priority MAC, 0.5 s long, with extra lines."""
    path = tmp_path / name
    path.write_text(f'duration = 0.5\n{body}\n[channel]\ncapacity = 20000\nmac = "priority"\n'
                    f'{channel}\n[[loop]]\nscenario = "{MOTOR}"\n{loop}\n')
    return path


def refused(path: Path, key: str, *words: str, when: str = "load") -> InputError:
    """The file is refused from Python (loading, or building its loops) and from both
    commands: one line naming the file and ``key``, exit 2, no traceback."""
    with pytest.raises(InputError) as err:
        net = load_network(path)
        if when == "run":
            net.run()
    exc = err.value
    assert exc.source == str(path) and exc.key == key, exc
    for word in words:
        assert word in exc.message, exc
    commands = [["network", str(path)]]
    if when == "load":
        commands.append(["capacity", str(path), "--loops", "1:1", "--workers", "1"])
    for args in commands:
        res = runner.invoke(app, args)
        out = res.output.strip()
        assert res.exit_code == 2, out
        assert "\n" not in out and "Traceback" not in out, out
        assert out.startswith(f"error: {path}: {key}: "), out
    return exc


# ---- a [[loop]] naming a network file ---------------------------------------------------------
def test_a_loop_naming_a_network_file_or_its_own_file_is_refused(tmp_path: Path) -> None:
    own = network(tmp_path, loop="")
    own.write_text(own.read_text().replace(str(MOTOR), "net.toml"))
    exc = refused(own, "[[loop]] 1 scenario", "net.toml is a network file, not a scenario",
                  "this network file itself")
    assert "KeyError" not in exc.message
    other = network(tmp_path, name="other.toml")
    other.write_text(other.read_text().replace(str(MOTOR), str(TEN)))
    refused(other, "[[loop]] 1 scenario", f"{TEN} is a network file, not a scenario")


# ---- a key given twice --------------------------------------------------------------------
@pytest.mark.parametrize(("where", "text", "key", "spellings"), [
    ("channel", '"uplink.loss" = 0.1\nuplink.loss = 0.2', "[channel] uplink.loss",
     ("'uplink.loss'", "sub-table uplink.loss")),
    ("channel", '"uplink.loss" = 0.1\n[channel.uplink]\nloss = 0.2', "[channel] uplink.loss",
     ("'uplink.loss'", "sub-table uplink.loss")),
    ("loop", 'controller = {M = 8}\n"controller.M" = 9', "[[loop]] 1 controller.M",
     ("'controller.M'", "dotted key or sub-table controller.M")),
    ("loop", 'strategy = "periodic"\ncontroller = {strategy = "contractive-set"}',
     "[[loop]] 1 strategy", ("strategy = 'periodic'", "controller.strategy = "
                             "'contractive-set'")),
    ("body", '[strategies]\ncontractive-set = {M = 8}\n"alg3.2" = {M = 9}',
     "[strategies] alg3.2", ("'contractive-set'", "'alg3.2'")),
])
def test_a_key_given_twice_in_two_spellings_is_refused_naming_both(
        tmp_path: Path, where: str, text: str, key: str, spellings: tuple[str, ...]) -> None:
    path = tmp_path / "net.toml"
    net = network(tmp_path, **{where: text}) if where != "body" else network(tmp_path)
    if where == "body":                          # [strategies] after the [[loop]]
        path.write_text(net.read_text() + text + "\n")
    refused(path, key, "is given twice", *spellings)


# ---- the size budget -------------------------------------------------------------------------
def test_loops_beyond_the_budget_are_refused_unless_allow_large(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    big = network(tmp_path, loop="count = 1000000")

    def never(*args: object, **kwargs: object) -> None:
        raise AssertionError("a loop was built before the budget refused the file")

    monkeypatch.setattr(network_file, "scenario_from_dict", never)   # refused before building
    refused(big, "[[loop]] 1 count", "1000000 loops in all", f"loops <= {MAX_LOOPS}",
            "allow_large = true")
    monkeypatch.undo()
    two = network(tmp_path, loop=f'count = 600\n[[loop]]\nscenario = "{MOTOR}"\ncount = 600',
                  name="two.toml")
    refused(two, "[[loop]] 2 count", "1200 loops in all")
    allowed = network(tmp_path, "allow_large = true", loop="count = 1000000", name="ok.toml")
    assert load_network(allowed).allow_large            # loaded; not run here
    refused(network(tmp_path, "allow_large = 1", name="bad.toml"), "allow_large",
            "true or false")


def test_capacity_counts_beyond_the_budget_are_refused_unless_allowed(tmp_path: Path) -> None:
    path = network(tmp_path)
    net = load_network(path)
    with pytest.raises(InputError) as err:
        capacity(net, ["periodic"], 1, 10**6)
    assert err.value.key == "--loops" and err.value.source == str(path)
    assert "--allow-large" in err.value.message
    two = load_network(network(tmp_path, loop=f'[[loop]]\nscenario = "{MOTOR}"',
                               name="two.toml"))
    with pytest.raises(InputError, match="1200 loops"):
        capacity(two, ["periodic"], 1, 600)
    # allowed: the search gets past the budget (and stops at the next check, --strategies)
    with pytest.raises(InputError) as err:
        capacity(net, ["magic"], 1, 10**6, allow_large=True)
    assert err.value.key == "--strategies"
    res = runner.invoke(app, ["capacity", str(path), "--loops", "1:1000000"])
    assert res.exit_code == 2 and "--loops" in res.output and "size budget" in res.output
    assert "\n" not in res.output.strip()
    res = runner.invoke(app, ["capacity", str(path), "--loops", "1:1000000", "--allow-large",
                              "--strategies", "magic"])
    assert res.exit_code == 2 and "--strategies" in res.output, res.output


# ---- progress while the loops are built ------------------------------------------------------
def test_building_loops_reports_progress_and_stays_off_a_pipe(tmp_path: Path) -> None:
    path = network(tmp_path, loop="count = 2")
    said: list[str] = []
    scenarios, _, _ = load_network(path).build(progress=said.append)
    assert len(scenarios) == 2
    assert [s for s in said if s.startswith("built")] == ["built 1 of 2 loops",
                                                           "built 2 of 2 loops"]
    res = runner.invoke(app, ["network", str(path)])      # not a terminal: no progress
    assert res.exit_code == 0, res.output
    assert "built" not in res.output and "building" not in res.output


# ---- messages that name every valid key, the right key, the file and the loop --------------
def test_the_channel_message_lists_every_valid_key(tmp_path: Path) -> None:
    exc = refused(network(tmp_path, channel="colour = 1"), "[channel] colour", "unknown key")
    listed = exc.message.split("valid keys: ")[1].split(", ")
    assert set(listed) == set(MEDIUM_KEYS) | set(CHANNEL_KEYS)
    assert {"capacity", "mac", "slot", "tau_d", "window"} <= set(listed)


def test_a_tdma_slot_too_long_for_the_strategies_is_blamed_on_the_slot(tmp_path: Path) -> None:
    """TDMA's round trip 2 (F + s) is every strategy's tau_d under tau_d = "mac": a slot of
    100 s gives 400 s, which Algorithm 3.1 refuses; the message names [channel] slot and
    what is expected, not the scenario's [controller] tau_d."""
    path = network(tmp_path, channel="slot = 100")
    path.write_text(path.read_text().replace('"priority"', '"tdma"'))
    exc = refused(path, "[channel] slot", "expected a shorter slot",
                  "2 (F + s) = 2 (1 + 1) x 100 s = 400 s", "[[loop]] 1", when="run")
    assert "[controller] tau_d" not in exc.key


@pytest.mark.parametrize(("loop", "key", "words", "when"), [
    ("count = 0", "[[loop]] 1 count", ("expected",), "load"),
    ("jitter = 2", "[[loop]] 1 jitter", (), "load"),
    ("seed = -1", "[[loop]] 1 seed", ("seed",), "load"),
    ("controller = {M = 0}", "[[loop]] 1 controller.M", (), "run"),
    ("x0 = [[1, 2, 3]]", "[[loop]] 1 x0", (), "run"),
    ("[[loop]]\nscenario = \"example:dc-motor\"\ncontroller = {delta = -1}",
     "[[loop]] 2 controller.delta", (), "run"),
    ('[[loop]]\nscenario = "example:dc-motor"\nstrategy = "periodic"\n'
     '[strategies]\nperiodic = {horizon = -1}',
     "[[loop]] 2 (example:dc-motor) [controller] horizon", (), "run"),
    ('[[loop]]\nscenario = "none.toml"', "[[loop]] 2 scenario", ("none.toml: no such file",),
     "load"),
    ('[[loop]]\nscenario = "example:dc-motor"\ncolour = 1', "[[loop]] 2 colour", (), "load"),
])
def test_every_loop_error_names_the_file_and_the_loop(
        tmp_path: Path, loop: str, key: str, words: tuple[str, ...], when: str) -> None:
    refused(network(tmp_path, loop=loop), key, *words, when=when)


def test_a_datagram_longer_than_the_slot_names_the_network_file(tmp_path: Path) -> None:
    path = network(tmp_path, channel="slot = 0.005")
    path.write_text(path.read_text().replace('"priority"', '"tdma"')
                    .replace("capacity = 20000", "capacity = 100"))
    refused(path, "[channel] slot", "longer than the slot", when="run")


# ---- a garbled datagram is no key mismatch ---------------------------------------------------
def test_only_datagrams_under_another_key_are_taken_for_a_key_mismatch(tmp_path: Path) -> None:
    """Damaged copies of an authenticated plant's datagrams (a flipped bit, a cut tag) from
    that plant's address fail the tag but are no key mismatch; three datagrams under another
    key are, once; malformed ones never are."""
    key = b"k" * 32
    sc = load_scenario(MOTOR)
    notices: list[str] = []
    proc = ControllerProcess(sc, ("127.0.0.1", 0), key, log=EventLog(tmp_path / "c.jsonl"),
                             notice=notices.append)
    answers: list[object] = []

    async def until(predicate, timeout: float = 60.0) -> None:
        end = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < end, "timed out"
            await asyncio.sleep(0.02)

    async def drive() -> tuple[tuple[str, int], tuple[str, int]]:
        await proc.bind()
        serving = asyncio.create_task(proc.serve())
        plant = await open_endpoint(key, ("127.0.0.1", 0),
                                    on_message=lambda msg, *_: answers.append(msg))
        other = await open_endpoint(b"o" * 32, ("127.0.0.1", 0), on_message=lambda *_: None)
        try:
            plant.send(StateReport(0, 0.0, np.asarray(sc.x0), "initial"), proc.address)
            await until(lambda: answers)                  # the plant's session is known
            good = plant.sealer.seal(encode(StateReport(1, 0.1, np.asarray(sc.x0),
                                                        "scheduled")))
            for bad in (good[:40] + bytes([good[40] ^ 1]) + good[41:], good[:-5],
                        good[:-1] + bytes([good[-1] ^ 0xFF]), b"XX" + good[2:], b"\x00\x01"):
                plant.send_sealed(bad, proc.address)
            for seq in range(3):
                other.send(StateReport(seq, 0.0, np.asarray(sc.x0), "initial"), proc.address)
            await until(lambda: proc.endpoint.dropped["unauthenticated"] >= 6
                        and proc.endpoint.dropped["malformed"] >= 2)
            return plant.address, other.address
        finally:
            plant.close()
            other.close()
            proc.stop()
            await asyncio.gather(serving, return_exceptions=True)

    plant_at, other_at = asyncio.run(drive())
    assert proc.endpoint.dropped["unauthenticated"] == 6
    assert len(notices) == 1, notices
    assert f"127.0.0.1:{other_at[1]}: likely a key mismatch" in notices[0]
    assert str(plant_at[1]) not in " ".join(notices)


# ---- a [[loop]]'s unset: keys of its scenario removed (item 5) --------------------------------
def test_a_loops_unset_removes_its_scenarios_keys(tmp_path: Path) -> None:
    """The encoder example as a loop on the measured state: its [estimator], [measurement]
    and process noise removed, before the loop's own keys go over the scenario (``unset =
    ["controller"]`` with a ``controller`` table replaces the scenario's); another loop of the
    same scenario keeps them."""
    path = tmp_path / "net.toml"
    path.write_text('duration = 0.3\n[channel]\ncapacity = 20000\nmac = "priority"\n'
                    '[[loop]]\nscenario = "example:dc-motor-encoder"\n'
                    'unset = ["estimator", "measurement", "plant.process_noise", "controller"]\n'
                    'strategy = "periodic"\ncontroller = {horizon = 1.0, delta = 0.05}\n'
                    '[[loop]]\nscenario = "example:dc-motor-encoder"\n')
    net = load_network(path)
    removed, kept = (entry.data for entry in net.entries)
    assert not {"estimator", "measurement"} & set(removed) and "controller" not in removed
    assert "process_noise" not in removed["plant"]
    assert {"estimator", "measurement"} <= set(kept) and kept["controller"]["M"] == 10
    scenarios = net.build()[0]
    assert scenarios[0].estimator is None and scenarios[1].estimator is not None
    assert scenarios[0].data["controller"] == {"strategy": "periodic", "horizon": 1.0,
                                               "delta": 0.05}
    res = runner.invoke(app, ["network", str(path), "-q"])
    assert res.exit_code == 0, res.output


@pytest.mark.parametrize(("loop", "words"), [
    ('unset = ["estimatr"]', "'estimatr': a scenario has no section 'estimatr'; expected one of"),
    ('unset = "estimator"', "expected a list of dotted scenario keys to remove"),
    ('unset = ["channel", "channel"]', "'channel' is given twice"),
    ('strategy = "periodic"\nunset = ["controller.strategy"]',
     "'controller.strategy' is both set ([[loop]] 1 strategy) and removed ([[loop]] 1 unset)"),
    ('controller = {M = 8}\nunset = ["controller.M"]',
     "'controller.M' is both set ([[loop]] 1 controller) and removed ([[loop]] 1 unset)"),
    ('x0 = [[1, 0]]\nunset = ["simulation.x0"]',
     "'simulation.x0' is both set ([[loop]] 1 x0) and removed ([[loop]] 1 unset)"),
    ('unset = ["controller.strategy.x"]',
     "cannot remove 'controller.strategy.x': 'controller.strategy' is str"),
], ids=["unknown section", "not a list", "given twice", "strategy", "controller", "x0",
        "through a value"])
def test_bad_unset_keys_of_a_loop_are_refused_naming_the_loop(
        tmp_path: Path, loop: str, words: str) -> None:
    """Like --unset of apmpc run: one line naming the network file, the [[loop]] N and what
    was expected."""
    refused(network(tmp_path, loop=loop), "[[loop]] 1 unset", words)
