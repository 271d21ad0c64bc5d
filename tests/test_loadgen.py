"""The load generator's two cadences (``apmpc loadgen --cadence``): every base interval, or the
replayed run's own intervals, as plants running the scheme report."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.net import ControllerProcess, EventLog
from apmpc.net.loadgen import LoadGenerator, Replay, replay_of
from apmpc.scenario.loading import load_scenario

KEY = b"0123456789abcdef0123456789abcdef"
SCENARIO = "example:cart-pendulum-self-triggered"     # Algorithm 3.1: intervals i_k delta


def test_a_replays_gaps_are_its_intervals_cycle_after_cycle() -> None:
    replay = Replay(np.array([0.0, 0.1, 0.4, 1.0]), np.zeros((4, 2)))
    assert replay.period == pytest.approx(1.1)             # the last interval: the smallest
    gaps = [replay.gap(seq, 1) for seq in range(7)]         # from the second decision on
    assert gaps == pytest.approx([0.3, 0.6, 0.1, 0.1, 0.3, 0.6, 0.1])
    assert replay.mean_gap == pytest.approx(np.mean(gaps[:4]))
    times = [replay.report(seq, 1).t for seq in range(8)]     # t of the run, shifted per cycle
    assert times == pytest.approx([0.1, 0.4, 1.0, 1.1, 1.2, 1.5, 2.1, 2.2])


@pytest.mark.parametrize(("kwargs", "key"), [
    ({"cadence": "poisson"}, "cadence"),
    ({"cadence": "scheme", "interval": 0.5}, "interval"),
])
def test_a_wrong_cadence_is_refused(kwargs: dict[str, object], key: str) -> None:
    sc = load_scenario("example:dc-motor")
    with pytest.raises(InputError) as err:
        LoadGenerator(sc, ("127.0.0.1", 9), [(None, KEY)], **kwargs)
    assert err.value.key == key


def test_a_run_without_intervals_has_no_schemes_cadence() -> None:
    """A replay whose decisions all fall at one t (gaps of 0) would send without pause."""
    sc = load_scenario("example:dc-motor")
    flat = Replay(np.zeros(3), np.zeros((3, 2)))
    with pytest.raises(InputError) as err:
        LoadGenerator(sc, ("127.0.0.1", 9), [(None, KEY)], cadence="scheme", replay=flat)
    assert err.value.key == "cadence" and "no intervals" in err.value.message


@pytest.mark.parametrize(("args", "option"), [
    (["--cadence", "poisson"], "--cadence"),
    (["--cadence", "scheme", "--interval", "0.5"], "--interval"),
])
def test_the_cli_refuses_a_wrong_cadence_in_one_line(tmp_path: Path, args: list[str],
                                                     option: str) -> None:
    key = tmp_path / "key"
    key.write_bytes(KEY)
    key.chmod(0o600)
    res = CliRunner().invoke(app, ["loadgen", "example:dc-motor", "--controller",
                                   "127.0.0.1:9", "--key-file", str(key), *args])
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert res.exit_code == 2 and len(lines) == 1, res.output
    assert lines[0].startswith(f"error: {option}: "), lines[0]


def test_at_the_schemes_cadence_a_plant_reports_no_sooner_than_its_run_did(
        tmp_path: Path) -> None:
    """Three emulated Algorithm 3.1 plants at ``cadence="scheme"`` against a controller in this
    process for 4 s: each report's scenario time t, counted from the plant's first report,
    never runs ahead of the wall time since its first report arrived (a report goes out no
    sooner than its run's interval after the one before; 2 s allowed for the first one's
    lateness).  At the base cadence the same plants would send a report every 0.1 s, and t
    would run ahead by the run's mean interval (over 0.5 s) less 0.1 s at each."""
    sc = load_scenario(SCENARIO)
    replay = replay_of(sc)
    assert replay.mean_gap > 0.5            # (so that the base cadence would fail the check)
    log_path = tmp_path / "controller.jsonl"

    async def main() -> list[int]:
        log = EventLog(log_path)
        ctrl = ControllerProcess(load_scenario(SCENARIO), ("127.0.0.1", 0), KEY, log=log)
        task = asyncio.create_task(ctrl.serve())
        await ctrl.ready.wait()
        gen = LoadGenerator(sc, ctrl.address, [(None, KEY)] * 3, cadence="scheme",
                            replay=replay, seed=3)
        try:
            plants = await gen.add(3)
            assert await gen.warm_up(plants, 60.0) == 0
            await asyncio.sleep(4.0)
            return [p.answers for p in plants]
        finally:
            gen.close()
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            log.close()

    answers = asyncio.run(main())
    assert min(answers) >= 2
    reports: dict[int, list[tuple[float, float]]] = {}
    for line in log_path.read_text(encoding="utf-8").splitlines():
        event = json.loads(line)
        if event["event"] == "report":
            reports.setdefault(event["session"], []).append((event["wall"], event["t"]))
    assert len(reports) == 3
    for seen in reports.values():
        (wall0, t0), *rest = seen
        assert rest
        for wall, t in rest:
            assert t - t0 <= wall - wall0 + 2.0, (t - t0, wall - wall0)
