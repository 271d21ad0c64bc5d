"""Sweep files validated like scenarios, and every file operation of a sweep answered in one
line (issue 27, items 2-4): a key given twice in two spellings, nothing to sweep, repeated grid
values, the cells-per-sweep budget, an empty or blocked --out, a store that cannot be written
(a full disk: the finished cells are kept, exit 1), an unreadable part on --resume (run
again, and said so), and stray or duplicated parts (refused, naming the files).

The runs are dc-motor cells of 0.5 s in this process (--serial).  Tests run as root, who
writes into read-only directories: a full disk is simulated by making the writer raise
``OSError(ENOSPC)`` in-process."""

from __future__ import annotations

import errno
import os
import shutil
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.study import load_sweep, read_sweep, run_sweep
from apmpc.study.store import StoreError, finished_cells

runner = CliRunner()

TINY = """
scenario = "example:dc-motor"
[set]
"simulation.duration" = 0.5
[grid]
"channel.seed" = [{seeds}]
"""
ENOSPC = OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


def write(path: Path, text: str) -> Path:
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def one_line(res: object, code: int) -> str:
    """The only line of a command's output that is not a warning or progress: its error."""
    assert res.exit_code == code, res.output
    assert "Traceback" not in res.output, res.output
    lines = [line for line in res.output.strip().splitlines()
             if line.startswith("error:")]
    assert len(lines) == 1, res.output
    return lines[0]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-cell sweep (tests copy it before changing it)."""
    base = tmp_path_factory.mktemp("store")
    outcome = run_sweep(read_sweep(write(base / "s.toml", TINY.format(seeds="1, 2"))),
                        base / "out", serial=True)
    assert outcome.ok == 2 and outcome.missing == 0
    return base


def copy_of(store: Path, tmp_path: Path) -> tuple[Path, Path]:
    """(the sweep file, its store) copied into tmp_path."""
    shutil.copy(store / "s.toml", tmp_path / "s.toml")
    shutil.copytree(store / "out", tmp_path / "out")
    return tmp_path / "s.toml", tmp_path / "out"


# --- the sweep file -------------------------------------------------------------------------

TWICE = [
    # (what, sweep text, the two spellings the message names)
    ("quoted and dotted in [grid]", TINY.format(seeds="1") + '"controller.M" = [4, 8]\n'
     "controller.M = [16]\n", ['"controller.M"', "controller.M (or M in [grid.controller])"]),
    ("quoted and a [grid.controller] table", TINY.format(seeds="1")
     + '"controller.M" = [4, 8]\n[grid.controller]\nM = [16]\n',
     ['"controller.M"', "controller.M (or M in [grid.controller])"]),
    ("quoted and dotted in [set]", TINY.format(seeds="1").replace(
        "[grid]", "simulation.duration = 1.0\n[grid]"),
     ['"simulation.duration"', "simulation.duration (or duration in [set.simulation])"]),
    ("quoted and dotted in [random]", TINY.format(seeds="1") + "[random]\nn = 2\n"
     '"simulation.x0" = { box = [[-1, 1], [-1, 1]] }\n'
     "simulation.x0 = { box = [[0, 1], [0, 1]] }\n",
     ['"simulation.x0"', "simulation.x0 (or x0 in [random.simulation])"]),
]


@pytest.mark.parametrize("text,spellings", [t[1:] for t in TWICE], ids=[t[0] for t in TWICE])
def test_a_key_given_twice_in_two_spellings_is_refused_naming_both(
        tmp_path: Path, text: str, spellings: list[str]) -> None:
    """One of the two used to win silently, and the other's values vanished."""
    path = write(tmp_path / "twice.toml", text)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "o"), "--serial"])
    line = one_line(res, 2)
    assert line.startswith(f"error: {path}: [") and "is given twice" in line, line
    for spelling in spellings:
        assert spelling in line, line
    assert not (tmp_path / "o").exists()


NOTHING = [
    ("no [grid] and no [random]", 'scenario = "example:dc-motor"\n', "[grid]: nothing to sweep"),
    ("an empty [grid]", 'scenario = "example:dc-motor"\n[grid]\n', "[grid]: is an empty table"),
    ("an empty [grid] with [random]", 'scenario = "example:dc-motor"\n[grid]\n[random]\nn = 2\n'
     '"simulation.x0" = { box = [[-1, 1], [-1, 1]] }\n', "[grid]: is an empty table"),
    ("an empty [random]", 'scenario = "example:dc-motor"\n[random]\n',
     "[random]: gives no key to sample"),
    ("a key inside another", TINY.format(seeds="1") + 'channel = [{loss = 0.1}]\n',
     "[grid] channel.seed: is inside [grid] channel"),
    ("one strategy's keys twice", TINY.format(seeds="1") + "[strategies]\n\"alg3.1\" = {M = 4}\n"
     "multiple-discretizations = {M = 8}\n",
     "[strategies] multiple-discretizations: names the strategy"),
]


@pytest.mark.parametrize("text,fragment", [t[1:] for t in NOTHING], ids=[t[0] for t in NOTHING])
def test_a_sweep_of_nothing_is_refused(tmp_path: Path, text: str, fragment: str) -> None:
    """An empty grid used to run the scenario once as a one-cell "sweep"."""
    path = write(tmp_path / "nothing.toml", text)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "o"), "--serial"])
    line = one_line(res, 2)
    assert line.startswith(f"error: {path}: {fragment}"), line


def test_repeated_grid_values_are_warned_and_run_once(tmp_path: Path) -> None:
    """[4, 4, 4] used to run three identical cells."""
    path = write(tmp_path / "s.toml", TINY.format(seeds="4, 4, 4, 5") + '"channel.loss" = '
                 '[0.0, 0.0]\n')
    sweep = read_sweep(path)
    assert sweep.grid == {"channel.seed": [4, 5], "channel.loss": [0.0]} and len(sweep) == 2
    assert sweep.warnings == [
        f"{path}: [grid] channel.seed: the value 4 is given 3 times; its cells run once",
        f"{path}: [grid] channel.loss: the value 0.0 is given 2 times; its cells run once"]
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "o"), "--serial"])
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.output.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: {w}" for w in sweep.warnings]
    df = load_sweep(tmp_path / "o")
    assert df["channel.seed"].tolist() == [4, 5]
    assert read_sweep(tmp_path / "o" / "sweep.toml").warnings == []   # the resolved copy


def test_the_cells_per_sweep_budget_and_allow_large(tmp_path: Path) -> None:
    grid = "[grid]\n" + "".join(f'"channel.{k}" = {list(range(400))}\n'
                                for k in ("seed", "loss"))
    path = write(tmp_path / "big.toml", 'scenario = "example:dc-motor"\n' + grid)
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "o"), "--serial"])
    line = one_line(res, 2)
    assert line.startswith(f"error: {path}: [grid]: the sweep expands to 1.6e+05 cells "
                           "(160000 grid points)"), line
    assert "size budget (cells <= 100000)" in line and "allow_large = true" in line, line
    samples = write(tmp_path / "samples.toml", 'scenario = "example:dc-motor"\n[random]\n'
                    'n = 200000\n"simulation.x0" = { box = [[-1, 1], [-1, 1]] }\n')
    with pytest.raises(InputError, match="200000 samples") as err:
        read_sweep(samples)
    assert err.value.key == "[random] n"
    large = read_sweep(write(tmp_path / "large.toml", "allow_large = true\n"
                             + path.read_text()))
    assert len(large) == 160_000 and large.allow_large
    assert "allow_large = true" in large.to_toml()
    with pytest.raises(InputError, match="allow_large: expected true or false"):
        read_sweep(write(tmp_path / "bad.toml", "allow_large = 1\n" + path.read_text()))


# --- --out and the shared output check --------------------------------------------------------

def test_an_empty_out_is_refused(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """--out '' used to write the sweep into the current directory."""
    path = write(tmp_path / "s.toml", TINY.format(seeds="1"))
    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    res = runner.invoke(app, ["sweep", str(path), "--out", "", "--serial"])
    assert one_line(res, 2) == ("error: --out: expected a directory, got an empty path (the "
                                "current directory is written as '.')")
    assert list(work.iterdir()) == []
    with pytest.raises(InputError) as err:
        run_sweep(read_sweep(path), "", serial=True)
    assert err.value.key == "--out"


def test_an_output_below_a_file_names_the_file(store: Path, tmp_path: Path) -> None:
    """`--json afile/x.json` used to say that the directory afile does not exist."""
    afile = write(tmp_path / "afile", "x")
    for args in (["compare", str(tmp_path / "run.json"), "--json", str(afile / "x.json")],
                 ["compare", str(tmp_path / "run.json"), "--plot", str(afile / "d" / "x.png")],
                 ["report", str(store / "out"), "--html", str(afile / "r.html")],
                 ["sweep", str(store / "s.toml"), "--out", str(afile / "o"), "--serial"]):
        line = one_line(runner.invoke(app, args), 2)
        assert line.endswith(f"{str(afile)!r} is a file, not a directory"), (args, line)
    line = one_line(runner.invoke(app, ["compare", str(tmp_path / "run.json"), "--json",
                                        str(tmp_path / "none" / "x.json")]), 2)
    assert line.endswith(f"directory {str(tmp_path / 'none')!r} does not exist"), line


# --- a store that cannot be written -----------------------------------------------------------

def _full_disk(monkeypatch: pytest.MonkeyPatch, fails: Callable[[Path], bool]) -> None:
    """os.replace fails with ENOSPC for the targets for which ``fails`` holds (the store's
    atomic write renames its temporary file over the target)."""
    real = os.replace

    def replace(src: str, dst: str) -> None:
        if fails(Path(dst)):
            raise ENOSPC
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)


def _parts_from(first: int) -> Callable[[Path], bool]:
    return lambda p: p.parent.name == "parts" and int(p.stem) >= first


def _raise_enospc(*args: object, **kwargs: object) -> None:
    raise ENOSPC


@pytest.mark.parametrize("what", ["part", "run", "parquet"])
def test_a_full_disk_stops_the_sweep_in_one_line_and_keeps_every_finished_cell(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, what: str) -> None:
    """ENOSPC (or a read-only directory) used to end the sweep with pyarrow's or the OS's
    traceback.  Now: one line naming the file and the OS error, exit 1, the finished cells'
    parts kept, and --resume completes the sweep once there is room."""
    path = write(tmp_path / "s.toml", TINY.format(seeds="1, 2, 3"))
    out = tmp_path / "out"
    args = ["sweep", str(path), "--out", str(out), "--serial", "--quiet"]
    if what == "part":
        _full_disk(monkeypatch, _parts_from(2))
        failing, kept = out / "parts" / "2.json", {0, 1}
    elif what == "run":                     # --keep-runs: a cell's run is written first
        _full_disk(monkeypatch, lambda p: p.parent.name == "runs")
        args.append("--keep-runs")
        failing, kept = out / "runs" / "0.json", set()
    else:                                   # pyarrow's own OSError
        monkeypatch.setattr("pyarrow.parquet.write_table", _raise_enospc)
        failing, kept = out / "results.parquet", {0, 1, 2}
    line = one_line(runner.invoke(app, args), 1)
    assert line.startswith(f"error: cannot write {str(failing)!r}: No space left on device; "
                           f"the sweep stopped, its finished cells are kept in {out}"), line
    assert "--resume" in line
    assert finished_cells(out) == kept
    monkeypatch.undo()
    res = runner.invoke(app, [*args, "--resume"])
    assert res.exit_code == 0, res.output
    assert load_sweep(out).cell.tolist() == [0, 1, 2]


def test_the_python_api_raises_store_error(tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:
    _full_disk(monkeypatch, _parts_from(1))
    out = tmp_path / "out"
    with pytest.raises(StoreError) as err:
        run_sweep(read_sweep(write(tmp_path / "s.toml", TINY.format(seeds="1, 2"))), out,
                  serial=True)
    assert err.value.path == out / "parts" / "1.json"
    assert err.value.error.errno == errno.ENOSPC
    assert finished_cells(out) == {0}


def test_a_full_disk_under_dask_stops_the_cluster_and_keeps_the_finished_cells(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The rows come back from the workers and are written here: the first part that cannot be
    written stops the sweep (the cluster closed, the tasks in flight cancelled)."""
    _full_disk(monkeypatch, _parts_from(1))
    out = tmp_path / "out"
    with pytest.raises(StoreError) as err:
        run_sweep(read_sweep(write(tmp_path / "s.toml", TINY.format(seeds="1, 2, 3"))), out,
                  workers=1)
    assert err.value.path.parent == out / "parts" and int(err.value.path.stem) >= 1
    assert finished_cells(out) <= {0}
    monkeypatch.undo()
    again = run_sweep(read_sweep(tmp_path / "s.toml"), out, serial=True, resume=True)
    assert again.missing == 0 and load_sweep(out).cell.tolist() == [0, 1, 2]


def test_a_report_that_cannot_be_written_names_the_file(
        store: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("apmpc.study.report.write_text_atomic", _raise_enospc)
    html = tmp_path / "r.html"
    line = one_line(runner.invoke(app, ["report", str(store / "out"), "--html", str(html)]), 1)
    assert line == f"error: --html: cannot write {str(html)!r}: No space left on device"


# --- unreadable, stray and duplicated parts ---------------------------------------------------

def test_resume_runs_an_unreadable_part_again_and_says_so(store: Path, tmp_path: Path) -> None:
    """A truncated part used to stop --resume with a JSONDecodeError traceback, and `apmpc
    report` did not name the file."""
    sweep, out = copy_of(store, tmp_path)
    part = out / "parts" / "1.json"
    part.write_text(part.read_text()[:20])
    (out / "results.parquet").unlink()
    line = one_line(runner.invoke(app, ["report", str(out)]), 2)
    assert line.startswith(f"error: {part}: cannot read this part (JSONDecodeError: "), line
    with pytest.raises(InputError, match="cannot read this part"):
        load_sweep(out)
    res = runner.invoke(app, ["sweep", str(sweep), "--out", str(out), "--serial", "--resume"])
    assert res.exit_code == 0, res.output
    warnings = [line for line in res.output.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1 and warnings[0].startswith(f"warning: {part}: cannot read this "
                                                         "part (JSONDecodeError"), warnings
    assert warnings[0].endswith("removed, its cell runs again")
    assert "2 cells, 2 ok, 0 failed (1 run now" in res.output, res.output
    df = load_sweep(out)
    assert df.cell.tolist() == [0, 1] and (df.status == "ok").all()


def test_an_unreadable_cells_json_is_named(store: Path, tmp_path: Path) -> None:
    sweep, out = copy_of(store, tmp_path)
    cells = out / "cells.json"
    cells.write_text(cells.read_text()[:30])
    for args in (["report", str(out)],
                 ["sweep", str(sweep), "--out", str(out), "--serial", "--resume"]):
        line = one_line(runner.invoke(app, args), 2)
        assert line.startswith(f"error: {cells}: cannot read the sweep's cells"), line


STRAY = [
    # (what, source part, copied to, the files the message names, its words)
    ("a part outside the sweep", "0.json", "7.json", ["7.json"],
     "is a stray part: cell 7 is outside the sweep's 2 cells"),
    ("two parts for one cell", "0.json", "1.json", ["1.json", "0.json"],
     "holds the row of cell 0, as"),
    ("not a part's name", "0.json", "01.json", ["01.json"], "is not a part of the sweep"),
]


@pytest.mark.parametrize("source,copy,names,words", [s[1:] for s in STRAY],
                         ids=[s[0] for s in STRAY])
def test_stray_and_duplicated_parts_are_refused_naming_the_files(
        store: Path, tmp_path: Path, source: str, copy: str, names: list[str],
        words: str) -> None:
    """A stray part used to add a second row for one cell to load_sweep."""
    sweep, out = copy_of(store, tmp_path)
    parts = out / "parts"
    shutil.copy(parts / source, parts / copy)
    later = (out / "results.parquet").stat().st_mtime_ns + 10**9
    os.utime(parts / copy, ns=(later, later))           # written after the table
    with pytest.raises(InputError) as err:
        load_sweep(out)
    message = str(err.value)
    assert message.startswith(f"{parts / copy}: {words}"), message
    assert all(name in message for name in names), message
    for args in (["report", str(out)],
                 ["sweep", str(sweep), "--out", str(out), "--serial", "--resume"]):
        line = one_line(runner.invoke(app, args), 2)
        assert line == f"error: {message}", (args, line)
