"""Parameter sweeps (issue 14): dotted overrides (`apmpc run --set`, `load_scenario(overrides=)`),
the sweep file, the results store, and running on Dask distributed: the same rows as a serial
run, no cell lost with a killed worker, SIGINT then --resume, failed cells recorded.

No test asserts a wall-clock time; every wait is bounded generously (2 busy cores)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import apmpc
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.scenario import apply_overrides
from apmpc.scenario.overrides import controller_for, parse_override
from apmpc.study import load_sweep, read_sweep, run_sweep
from apmpc.study.store import finished_cells

runner = CliRunner()

# dc-motor (Algorithm 3.1, 2 states) cut to 2 s: a few hundredths of a second per cell
FAST = """
scenario = "example:dc-motor"
[set]
"simulation.duration" = 2.0
[grid]
"controller.strategy" = ["periodic", "multiple-discretizations"]
"channel.loss" = [0.0, 0.2, 1.5]
"channel.seed" = [1, 2]
[random]
n = 2
seed = 3
"simulation.x0" = { box = [[-1.0, 1.0], [-0.5, 0.5]] }
[strategies]
periodic = { delta = 0.1 }
"""
# the self-triggered spring-mass-damper over 30 s: long enough cells to stop a sweep midway
SLOW = """
scenario = "example:spring-mass-damper-self-triggered"
[random]
n = {n}
seed = 1
"simulation.x0" = {{ box = [[-2.5, 2.5], [-2.0, 2.0]] }}
"""
#: The columns of a store whose cells ran dc-motor (docs: the store's columns).
COLUMNS = ["cell", "status", "error", "wall_time_s", "controller.strategy", "channel.loss",
           "channel.seed", "simulation.x0", "scenario", "strategy", "transmissions",
           "measurements", "ocp_solves", "convergence_time", "terminal_entry_time", "cost",
           "max_constraint_violation", "mean_interval", "decision_time.mean",
           "decision_time.median", "decision_time.max", "solve_time.mean",
           "solve_time.median", "solve_time.max", "theorem_checks.name", "theorem_checks.held",
           "theorem_checks.violated_under_fault", "theorem_checks.violated_no_fault",
           "theorem_checks.not_checked", "fallback_time", "intervals", "completed",
           "failures"]
#: Columns that hold wall-clock times (they differ between two runs of the same cell).
WALL = ("wall_time_s", "decision_time.", "solve_time.")


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[[c for c in frame.columns if not c.startswith(WALL)]]


# --- dotted overrides ---------------------------------------------------------------------------

def test_apply_overrides_sets_dotted_keys_on_a_copy() -> None:
    data = {"controller": {"strategy": "multiple-discretizations", "horizon": 2.0,
                           "delta": 0.05, "M": 10},
            "simulation": {"x0": [1.0, 0.0], "duration": 6.0}}
    out = apply_overrides(data, ["controller.strategy=periodic", "simulation.x0=[1,0,0,0]",
                                 "channel.uplink.delay=0.01", "channel.loss=0.1",
                                 "name=renamed", 'description="a b"'])
    assert out["controller"] == {"strategy": "periodic", "horizon": 2.0, "delta": 0.05}
    assert out["simulation"] == {"x0": [1, 0, 0, 0], "duration": 6.0}
    assert out["channel"] == {"uplink": {"delay": 0.01}, "loss": 0.1}
    assert out["name"] == "renamed" and out["description"] == "a b"
    assert data["controller"]["M"] == 10 and "channel" not in data     # the input is unchanged
    # a key given with the new strategy is kept (and then rejected by the build, if bad)
    both = apply_overrides(data, {"controller.M": 8, "controller.strategy": "periodic"})
    assert both["controller"]["M"] == 8
    assert apply_overrides(data, {"controller.M": None})["controller"].get("M") is None
    assert parse_override("controller.strategy=periodic") == ("controller.strategy", "periodic")
    assert parse_override("a.b=true") == ("a.b", True)
    assert parse_override("a.b={x = [1]}") == ("a.b", {"x": [1]})


@pytest.mark.parametrize("item,fragment", [
    ("controller.M", "expected KEY=VALUE"),
    ("=3", "dotted scenario key before '='"),
    ("controller.M=", "expected a value after '='"),
    ("contoller.M=3", "no section 'contoller'"),
    ("controller..M=3", "a part is empty"),
    ("simulation.x0.a=1", "'simulation.x0' is list"),
])
def test_malformed_overrides_are_input_errors_of_set(item: str, fragment: str) -> None:
    data = {"simulation": {"x0": [1, 0]}}
    with pytest.raises(InputError) as err:
        apply_overrides(data, [item])
    assert err.value.key == "--set" and fragment in err.value.message


def test_controller_for_is_the_network_files_strategy_switch() -> None:
    ctl = {"strategy": "multiple-discretizations", "horizon": 2.0, "delta": 0.05, "M": 10}
    assert controller_for(ctl) == ctl
    assert controller_for(ctl, "periodic") == {"strategy": "periodic", "horizon": 2.0,
                                               "delta": 0.05}
    assert controller_for(ctl, None, {"alg3.1": {"M": 4}})["M"] == 4     # by alias
    assert controller_for(ctl, "periodic", {"alg3.1": {"M": 4}}).get("M") is None
    with pytest.raises(InputError) as err:
        controller_for(ctl, "magic")
    assert err.value.key == "[controller] strategy"


def test_load_scenario_with_overrides() -> None:
    sc = apmpc.load_scenario("example:dc-motor", overrides={"simulation.duration": 1.5,
                                                            "controller.M": 5,
                                                            "simulation.x0": [0.5, 0.0]})
    assert sc.duration == 1.5 and sc.strategy.M == 5 and sc.x0.tolist() == [0.5, 0.0]
    assert sc.data["controller"]["M"] == 5
    with pytest.raises(InputError) as err:
        apmpc.load_scenario("example:dc-motor", overrides={"controller.M": 0})
    assert err.value.one_line().startswith("example:dc-motor: [controller] M: ")
    with pytest.raises(InputError) as err:
        apmpc.load_scenario("example:dc-motor", overrides=["controller.M"])
    assert err.value.one_line().startswith("example:dc-motor: --set: expected KEY=VALUE")


def test_run_set_option(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", "example:dc-motor", "--set", "simulation.duration=1.5",
                              "--set", "controller.M=5", "--set", "simulation.x0=[0.5,0]",
                              "-q", "--json", str(out)])
    assert res.exit_code == 0, res.output
    given = json.loads(out.read_text())["settings"]["scenario"]
    assert given["simulation"]["duration"] == 1.5 and given["simulation"]["x0"] == [0.5, 0]
    assert given["controller"]["M"] == 5
    for args, fragment in ((["--set", "controller.M"], "--set: expected KEY=VALUE"),
                           (["--set", "contoller.M=3"], "--set: 'contoller.M'"),
                           (["--set", "controller.M=0"], "[controller] M: expected an integer"),
                           (["--set", "controller.strategy=periodic", "--set",
                             "controller.M=4"], "[controller] M: unknown key 'M'")):
        res = runner.invoke(app, ["run", "example:dc-motor", *args, "-q"])
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: example:dc-motor: "), lines
        assert fragment in lines[0]


def test_run_unset_option_removes_keys_and_sections(tmp_path: Path) -> None:
    """--unset removes a key or a whole section before validation: the encoder example runs
    on the measured state once [measurement] and [estimator] are gone (and its plant's
    process_noise, which only an estimator uses); a key both set and removed is refused."""
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", "example:dc-motor-encoder", "--unset", "estimator",
                              "--unset", "measurement", "--unset", "plant.process_noise",
                              "--set", "simulation.duration=1.0", "-q", "--json", str(out)])
    assert res.exit_code == 0, res.output
    given = json.loads(out.read_text())["settings"]["scenario"]
    assert "estimator" not in given and "measurement" not in given
    assert "process_noise" not in given["plant"]
    for args, fragment in (
            (["--unset", "controller.M", "--set", "controller.M=3"],
             "--unset: 'controller.M' is both set (--set) and removed (--unset)"),
            (["--unset", "contoller.M"], "--unset: 'contoller.M': a scenario has no section"),
            (["--unset", "controller.M"], "[controller] M: is required")):
        res = runner.invoke(app, ["run", "example:dc-motor", *args, "-q"])
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], lines


# --- the sweep file -----------------------------------------------------------------------------

def test_cells_are_the_grid_times_the_samples(tmp_path: Path) -> None:
    """Cell g * n + r is grid point g (the first key varying slowest) with sample r; every
    grid point sees the same samples; the resolved copy reads back as the same sweep."""
    sweep = read_sweep(write(tmp_path / "s.toml", FAST))
    cells = sweep.cells()
    assert len(cells) == len(sweep) == 2 * 3 * 2 * 2
    assert [c.index for c in cells] == list(range(24))
    assert sweep.keys == ["controller.strategy", "channel.loss", "channel.seed",
                          "simulation.x0"]
    assert cells[0].values["controller.strategy"] == "periodic"
    assert cells[12].values["controller.strategy"] == "multiple-discretizations"
    assert [c.values["channel.seed"] for c in cells[:4]] == [1, 1, 2, 2]
    x0 = [c.values["simulation.x0"] for c in cells]
    assert x0[0] != x0[1] and all(x0[i] == x0[i % 2] for i in range(24))
    assert all(-1 <= a <= 1 and -0.5 <= b <= 0.5 for a, b in x0)
    again = read_sweep(write(tmp_path / "again.toml", sweep.to_toml()))
    assert again.manifest()["fingerprint"] == sweep.manifest()["fingerprint"]
    # a cell's scenario: [set], the strategy switch, [strategies], the cell's keys
    data = sweep.cell_data(cells[0])
    assert data["controller"] == {"strategy": "periodic", "horizon": 2.0, "delta": 0.1}
    assert data["simulation"]["duration"] == 2.0 and data["channel"] == {"loss": 0.0,
                                                                         "seed": 1}
    assert sweep.cell_data(cells[12])["controller"]["M"] == 10


BAD_SWEEPS = [
    # (what, sweep text, fragments of the one-line message)
    ("unknown top-level key", "repeat = 2\n" + FAST, ["repeat", "unknown key"]),
    ("grid value not a list", FAST.replace('"channel.seed" = [1, 2]', '"channel.seed" = 1'),
     ["[grid] channel.seed", "expected a list"]),
    ("empty grid list", FAST.replace('"channel.seed" = [1, 2]', '"channel.seed" = []'),
     ["[grid] channel.seed", "empty list"]),
    ("unknown distribution", FAST.replace("box = [[-1.0, 1.0], [-0.5, 0.5]]",
                                          "normal = [0, 1]"),
     ["[random] simulation.x0", "unknown distribution 'normal'"]),
    ("bad box", FAST.replace("[-0.5, 0.5]]", "[0.5, -0.5]]"),
     ["[random] simulation.x0.box", "lo <= hi"]),
    ("no section", FAST.replace('"channel.seed"', '"chanel.seed"'),
     ["[grid] chanel.seed", "no section 'chanel'"]),
    ("random without n", FAST.replace("n = 2\n", ""), ["[random] n", "required"]),
    ("missing scenario", FAST.replace('"example:dc-motor"', '"missing.toml"'),
     ["scenario", "no such file"]),
    ("unknown strategy table", FAST + "\nmagic = {M = 1}\n",
     ["[strategies] magic", "unknown strategy"]),
    ("a key in [set] and [grid]", FAST.replace('"simulation.duration" = 2.0',
                                               '"channel.seed" = 2'),
     ["[set] channel.seed", "also in [grid]"]),
]


@pytest.mark.parametrize("text,fragments", [b[1:] for b in BAD_SWEEPS],
                         ids=[b[0] for b in BAD_SWEEPS])
def test_bad_sweep_files_exit_2_naming_file_and_key(tmp_path: Path, text: str,
                                                    fragments: list[str]) -> None:
    path = write(tmp_path / "bad.toml", text)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"), "--serial"])
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"error: {path}: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    assert not (tmp_path / "out").exists()


def test_bad_sweep_options_exit_2(tmp_path: Path) -> None:
    path = write(tmp_path / "s.toml", FAST)
    afile = write(tmp_path / "afile", "x")
    for args, fragment in (
            (["--out", str(afile)], "--out: "),
            (["--out", str(tmp_path / "o"), "--workers", "2", "--scheduler",
              "tcp://127.0.0.1:1"], "--scheduler: give either --workers"),
            (["--out", str(tmp_path / "o"), "--serial", "--workers", "2"], "--serial: "),
            (["--out", str(tmp_path / "o"), "--workers", "0"], "--workers: "),
            (["--out", str(tmp_path / "o"), "--scheduler", "localhost"], "--scheduler: ")):
        res = runner.invoke(app, ["sweep", str(path), *args])
        assert res.exit_code == 2, res.output
        lines = res.output.strip().splitlines()
        assert len(lines) == 1 and fragment in lines[0], lines


# --- running and the store ----------------------------------------------------------------------

def test_dask_sweep_gives_the_serial_rows(tmp_path: Path) -> None:
    """Two local workers and the serial run give the same table, cell for cell and metric for
    metric (wall times excepted), failed cells included; the store has the documented
    columns."""
    sweep = read_sweep(write(tmp_path / "s.toml", FAST))
    serial = run_sweep(sweep, tmp_path / "serial", serial=True)
    seen: list[tuple[int, int, int]] = []
    dask = run_sweep(sweep, tmp_path / "dask", workers=2,
                     progress=lambda ok, failed, total: seen.append((ok, failed, total)))
    assert (serial.ok, serial.failed, serial.missing) == (16, 8, 0)
    assert (dask.ok, dask.failed, dask.missing, dask.interrupted) == (16, 8, 0, False)
    assert seen[0] == (0, 0, 24) and seen[-1] == (16, 8, 24) and len(seen) == 25
    a, b = load_sweep(tmp_path / "serial"), load_sweep(tmp_path / "dask")
    assert list(a.columns) == COLUMNS and list(b.columns) == COLUMNS
    pd.testing.assert_frame_equal(comparable(a), comparable(b))
    assert a.attrs == {"swept": COLUMNS[4:8], "total": 24}
    # the columns' types
    assert a["cell"].tolist() == list(range(24))
    assert str(a["transmissions"].dtype) == "Int64" and a["cost"].dtype == np.float64
    assert a["completed"].dtype == bool
    ok = a[a.status == "ok"]
    assert ok.error.isna().all() and ok.completed.all() and (ok.failures == 0).all()
    row = ok.iloc[0]
    assert isinstance(row["simulation.x0"], np.ndarray) and row["simulation.x0"].size == 2
    assert row["intervals"].dtype == np.float64
    assert len(row["intervals"]) == row["transmissions"] - 1
    assert row["intervals"].mean() == pytest.approx(row["mean_interval"])
    assert set(ok.strategy) == {"periodic", "multiple-discretizations"}
    assert a["channel.seed"].tolist() == [c.values["channel.seed"] for c in sweep.cells()]
    # every cell with loss 1.5 failed with the scenario's one-line message
    bad = a[a["channel.loss"] == 1.5]
    assert (bad.status == "failed").all() and len(bad) == 8
    assert (bad.error.str.startswith("example:dc-motor: [channel] loss: ")).all()
    assert bad.transmissions.isna().all() and not bad.completed.any()
    assert set(bad.strategy) == {"periodic", "multiple-discretizations"}
    assert (a[a.status == "failed"]["channel.loss"] == 1.5).all()


def test_cli_sweep_records_failed_cells_and_keeps_runs(tmp_path: Path) -> None:
    """`apmpc sweep --serial --keep-runs`: a cell with bad input is a failed row with its
    one-line message, the others succeed; exit 1; each good cell's run result is in runs/."""
    path = write(tmp_path / "s.toml", """
        scenario = "example:dc-motor"
        [set]
        simulation.duration = 1.0
        [grid]
        controller.M = [5, 0, 8]
        """)
    out = tmp_path / "out"
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--serial",
                              "--keep-runs"])
    assert res.exit_code == 1, res.output
    message = "example:dc-motor: [controller] M: expected an integer >= 1, got 0"
    assert f"failed: cell 1: {message}" in res.output
    assert "3 cells, 2 ok, 1 failed" in res.output
    df = load_sweep(out)
    assert df.status.tolist() == ["ok", "failed", "ok"]
    assert df.error.iloc[1] == message and df["controller.M"].tolist() == [5, 0, 8]
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["0.json", "2.json"]
    run = json.loads((out / "runs" / "2.json").read_text())
    assert run["metrics"]["transmissions"] == df.transmissions.iloc[2]
    assert run["settings"]["scenario"]["controller"]["M"] == 8
    assert (out / "sweep.toml").is_file() and (out / "results.parquet").is_file()
    assert json.loads((out / "cells.json").read_text())["total"] == 3
    # a second run into the same directory needs --resume; --resume of another sweep is refused
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--serial"])
    assert res.exit_code == 2 and "--out: " in res.output and "--resume" in res.output
    res = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--serial", "--resume"])
    assert res.exit_code == 1 and "(0 run now" in res.output
    other = write(tmp_path / "other.toml", path.read_text().replace("[5, 0, 8]", "[5, 6]"))
    res = runner.invoke(app, ["sweep", str(other), "--out", str(out), "--serial", "--resume"])
    assert res.exit_code == 2 and "--resume: " in res.output and "another sweep" in res.output


def test_a_killed_worker_loses_no_cell(tmp_path: Path) -> None:
    """A worker process killed (SIGKILL) while it runs a cell: the scheduler runs the cell
    again, no finished cell is lost, and the sweep ends with every cell, once."""
    from distributed import Client, LocalCluster
    sweep = read_sweep(write(tmp_path / "s.toml", SLOW.format(n=10)))
    out = tmp_path / "out"
    killed: list[int] = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster, \
            Client(cluster, set_as_default=False) as client:

        def kill_a_busy_worker() -> None:
            deadline = time.monotonic() + 300
            while not killed and time.monotonic() < deadline:
                if finished_cells(out):
                    busy = [w for w, keys in client.processing().items() if keys]
                    if busy:
                        pid = client.run(os.getpid, workers=busy[:1])[busy[0]]
                        os.kill(pid, signal.SIGKILL)
                        killed.append(pid)
                        return
                time.sleep(0.05)

        thread = threading.Thread(target=kill_a_busy_worker, daemon=True)
        thread.start()
        outcome = run_sweep(sweep, out, scheduler=cluster.scheduler_address)
        thread.join(timeout=30)
    assert killed, "no worker was killed"
    assert (outcome.ok, outcome.failed, outcome.missing) == (10, 0, 0)
    df = load_sweep(out)
    assert df.cell.tolist() == list(range(10)) and (df.status == "ok").all()
    assert finished_cells(out) == set(range(10))


def test_a_cell_that_always_kills_its_worker_is_a_failed_row(tmp_path: Path) -> None:
    """A cell whose every attempt kills its worker process is recorded as failed
    (KilledWorker, with the reason) once the scheduler gives up on it; the other cells run."""
    import dask
    from distributed import LocalCluster
    killer = write(tmp_path / "killer.py", """
        import os
        import signal
        os.kill(os.getpid(), signal.SIGKILL)
        def f(x, u):
            return x
        """)
    sweep = read_sweep(write(tmp_path / "s.toml", f"""
        scenario = "example:dc-motor"
        [set]
        "simulation.duration" = 1.0
        "plant.dynamics" = "{killer}:f"
        "plant.state_dim" = 2
        "plant.input_dim" = 1
        [grid]
        "plant.kind" = ["linear", "nonlinear"]
        """))
    # the scheduler gives up after one death, and a worker holds one task at a time (so that
    # no other cell shares the killer's fate)
    with dask.config.set({"distributed.scheduler.allowed-failures": 0,
                          "distributed.scheduler.worker-saturation": 1.0}), \
            LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                         dashboard_address=None, silence_logs=logging.CRITICAL) as cluster:
        outcome = run_sweep(sweep, tmp_path / "out", scheduler=cluster.scheduler_address)
    assert (outcome.ok, outcome.failed, outcome.missing) == (1, 1, 0), outcome.failures
    df = load_sweep(tmp_path / "out")
    assert df.status.tolist() == ["ok", "failed"]
    assert df.error.iloc[1].startswith("KilledWorker: ")


def test_sigint_mid_sweep_then_resume(tmp_path: Path) -> None:
    """`apmpc sweep` in a subprocess: SIGINT once some cells are done ends it with exit 130
    and one line, keeping every finished cell; `--resume` completes it (exit 0): the full
    table, no cell twice."""
    path = write(tmp_path / "s.toml", SLOW.format(n=24))
    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "apmpc", "sweep", str(path), "--out", str(out),
           "--workers", "2", "-q"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            cwd=tmp_path)
    try:
        deadline = time.monotonic() + 300
        while len(finished_cells(out)) < 2 and proc.poll() is None \
                and time.monotonic() < deadline:
            time.sleep(0.1)
        assert proc.poll() is None, proc.communicate()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("interrupted: "), err
    assert "--resume" in lines[0]
    kept = finished_cells(out)
    assert 2 <= len(kept) < 24
    part = load_sweep(out)
    assert sorted(part.cell) == sorted(kept) and (part.status == "ok").all()
    res = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, timeout=600,
                         cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    df = load_sweep(out)
    assert df.cell.tolist() == list(range(24)) and df.cell.is_unique
    assert (df.status == "ok").all() and df.attrs["total"] == 24
    before = part.set_index("cell")
    after = df.set_index("cell").loc[before.index]
    pd.testing.assert_frame_equal(comparable(before), comparable(after))


def test_load_sweep_reads_the_parts_of_an_unfinished_store(tmp_path: Path) -> None:
    """Without a consolidated table (a sweep killed before it wrote one), load_sweep reads the
    parts; results.parquet is rebuilt on --resume."""
    sweep = read_sweep(write(tmp_path / "s.toml", FAST))
    out = tmp_path / "out"
    run_sweep(sweep, out, serial=True, stop=lambda: len(finished_cells(out)) >= 5)
    (out / "results.parquet").unlink()
    df = load_sweep(out)
    assert df.cell.tolist() == list(range(5)) and df.attrs["total"] == 24
    assert list(df.columns) == COLUMNS
    again = run_sweep(sweep, out, serial=True, resume=True)
    assert again.ran == 19 and again.missing == 0
    assert load_sweep(out / "results.parquet").cell.tolist() == list(range(24))
    with pytest.raises(InputError):
        load_sweep(tmp_path / "nothing")
