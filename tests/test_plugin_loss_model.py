"""Issue "one plug-in shape", items 1 and 5, for channels and MACs: a third-party package
registers a loss model through the entry-point group ``apmpc.channels`` and a MAC through
``apmpc.macs``, without touching apmpc; a scenario names the loss model in ``[channel]
loss_model``, with keys of its own validated from its entry, and runs from the command line
with exactly the losses the model makes; a network file names the MAC; a broken channel
plug-in is one line naming its package and the error, and the built-in models still load.

The throw-away plug-in is a package and its ``.dist-info`` in a temporary directory put on
``PYTHONPATH`` of the subprocesses (as in tests/test_plugins.py), so the test environment
itself is never changed."""

from __future__ import annotations

import json
import os
import textwrap
from pathlib import Path

from _plugin_package import apmpc_cli, install_plugin

from apmpc.scenario.loading import EXAMPLES_DIR

PLUGIN = '''
"""A loss model and a MAC from outside apmpc."""
from apmpc._registry import Key
from apmpc.loop.channel_models import ChannelModel, LossModel
from apmpc.loop.medium import MACInfo, PriorityMAC


class DropEvery(LossModel):
    """Every k-th message is lost, the others arrive: a deterministic loss pattern."""

    name = "drop-every"

    def __init__(self, every):
        if not isinstance(every, int) or every < 2:
            from apmpc.errors import InputError
            raise InputError(f"expected an integer >= 2, got {every!r}", key="every")
        self.every = every
        self.reset()

    def reset(self):
        self.count = 0

    def lost(self, t_send, rng):
        self.count += 1
        return self.count % self.every == 0

    @property
    def can_lose(self):
        return True

    @property
    def stationary_loss(self):
        return 1.0 / self.every

    def describe(self):
        return {"loss_model": self.name, "every": self.every}


LOSS = ChannelModel(name="drop-every", aliases=("every-kth",),
                    summary="every k-th message is lost (a plug-in)",
                    keys={"every": Key("integer >= 2", "required", "k: the period of the "
                                       "losses, in messages")},
                    build=DropEvery, roles=("loss",))


class Fifo(PriorityMAC):
    """The priority MAC under another name (one class per MAC)."""

    name = "fifo-plugin"


def fifo(capacity, loops, channel, seed, share):
    return Fifo(capacity * share, loops, channel)


MAC = MACInfo(name="fifo-plugin", aliases=(), summary="the priority MAC under another name",
              keys={"share": Key("number in (0, 1]", "required", "the share of the capacity "
                                 "this MAC uses")}, build=fifo)
NOT_AN_ENTRY = 42
'''


def _plugin(tmp_path: Path, entry_points: str) -> dict[str, str]:
    return install_plugin(tmp_path, "lossplug", "1.2", PLUGIN, entry_points)


def _scenario(tmp_path: Path, name: str, channel: str) -> Path:
    """dc-motor.toml with the [channel] table ``channel``, as ``name``.toml."""
    text = (EXAMPLES_DIR / "dc-motor.toml").read_text(encoding="utf-8")
    head, _, rest = text.partition("[simulation]")
    head = head.split("[channel]")[0]
    path = tmp_path / f"{name}.toml"
    path.write_text(f"{head}[channel]\n{channel}\n\n[simulation]{rest}", encoding="utf-8")
    return path


def test_a_loss_model_from_a_third_party_package_loses_exactly_its_messages(
        tmp_path: Path) -> None:
    """[channel] loss_model = "drop-every" with every = 3 on the uplink: of the reports sent,
    exactly every third is lost (floor(sent / 3)), the downlink loses none; the run records the
    model's settings; a bad value of its own key is one line naming the key."""
    env = _plugin(tmp_path, """
        [apmpc.channels]
        drop-every = lossplug:LOSS
    """)
    scenario = _scenario(tmp_path, "motor", '[channel.uplink]\nloss_model = "every-kth"\n'
                         'every = 3')
    run = apmpc_cli(["run", str(scenario), "--json", "run.json", "-q",
                  "--set", "simulation.duration=3.0"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    result = json.loads((tmp_path / "run.json").read_text())
    assert result["settings"]["uplink"]["loss_model"] == "drop-every"
    assert result["settings"]["uplink"]["every"] == 3
    ledger = result["ledger"]
    sent = ledger["reports_sent"]
    assert sent >= 9
    assert ledger["reports_lost"] == sent // 3
    assert ledger["packets_lost"] == 0
    bad = apmpc_cli(["run", str(_scenario(tmp_path, "bad", 'loss_model = "drop-every"\n'
                                                          'every = 1')), "-q"], env, tmp_path)
    assert bad.returncode == 2
    assert len(bad.stderr.strip().splitlines()) == 1
    assert "[channel] every" in bad.stderr and "integer >= 2" in bad.stderr
    # without the plug-in installed its key is unknown: one line
    bare = apmpc_cli(["run", str(scenario), "-q"], {**os.environ, "COLUMNS": "200"}, tmp_path)
    assert bare.returncode == 2 and len(bare.stderr.strip().splitlines()) == 1
    assert "[channel.uplink] every" in bare.stderr


def test_a_mac_and_a_loss_model_from_a_plugin_run_a_network_file(tmp_path: Path) -> None:
    """A network file with mac = "fifo-plugin" and the plug-in's loss model on the shared
    medium runs; every loop's messages balance and the medium lost some (drop-every 4); the
    MAC's own key (share) reaches its build, and leaving it out is one line."""
    env = _plugin(tmp_path, """
        [apmpc.channels]
        drop-every = lossplug:LOSS
        [apmpc.macs]
        fifo-plugin = lossplug:MAC
    """)
    network = tmp_path / "net.toml"
    network.write_text(textwrap.dedent(f"""
        duration = 2.0
        [channel]
        capacity = 20000
        mac = "fifo-plugin"
        share = 1.0
        loss_model = "drop-every"
        every = 4
        [[loop]]
        scenario = "{EXAMPLES_DIR / 'dc-motor.toml'}"
        count = 2
    """), encoding="utf-8")
    run = apmpc_cli(["network", str(network), "--json", "net.json", "-q"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    doc = json.loads((tmp_path / "net.json").read_text())
    channel = doc["channel"]
    assert channel["mac"] == "fifo-plugin" and channel["loss_model"] == "drop-every"
    # every fourth transmission the medium ends is lost, over both loops
    ended = channel["delivered"] + channel["lost"]
    assert ended >= 8 and channel["lost"] == ended // 4
    # the plug-in MAC's own key reaches its build, and is required
    network.write_text(network.read_text(encoding="utf-8").replace("share = 1.0\n", ""),
                       encoding="utf-8")
    bad = apmpc_cli(["network", str(network), "-q"], env, tmp_path)
    assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "share" in bad.stderr


def test_a_broken_channel_plugin_is_one_line_and_the_built_in_models_load(
        tmp_path: Path) -> None:
    """Two broken entry points (a missing name, an object that is no ChannelModel) are one
    warning line each in ``apmpc list``, naming the package; the built-in models, the MACs and
    the good plug-in entry are listed with their origins, and a scenario naming an unknown
    model gets one line with the valid ones and the broken plug-ins."""
    env = _plugin(tmp_path, """
        [apmpc.channels]
        missing = lossplug:NO_SUCH_NAME
        wrong = lossplug:NOT_AN_ENTRY
        good = lossplug:LOSS
    """)
    listed = apmpc_cli(["list"], env, tmp_path)
    assert listed.returncode == 0, listed.stderr
    rows = listed.stdout.splitlines()
    assert "lossplug 1.2" in next(line for line in rows if "drop-every" in line)
    for name in ("bernoulli", "gilbert-elliott", "uniform", "tdma", "csma"):
        assert "built-in" in next(line for line in rows if f" {name} " in line), name
    warnings = [line for line in listed.stderr.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 2, listed.stderr
    typo = apmpc_cli(["run", str(_scenario(tmp_path, "typo", 'loss_model = "markov"')), "-q"],
                  env, tmp_path)
    assert typo.returncode == 2
    line = typo.stderr.strip()
    assert len(line.splitlines()) == 1
    assert "unknown loss model 'markov'; valid: bernoulli, gilbert-elliott, trace, " \
           "drop-every (every-kth)" in line
    assert "'missing' of lossplug 1.2 could not be loaded: AttributeError" in line
    assert "'wrong' of lossplug 1.2" in line and "not a ChannelModel" in line
