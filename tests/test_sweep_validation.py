"""Sweep files validated like scenarios, and every file operation of a sweep answered in one
line (issue 27, items 2-4): a key given twice in two spellings, nothing to sweep, repeated grid
values, the cells-per-sweep budget, an empty or blocked --out, a store that cannot be written
(a full disk: the finished cells are kept, exit 1), an unreadable part on --resume (run
again, and said so), and stray or duplicated parts (refused, naming the files); the
``unset`` list of a sweep file and ``apmpc sweep --unset`` (item 5), and wrong-typed
arguments of the Python API (item 6).

The runs are dc-motor cells of 0.5 s in this process (--serial).  Tests run as root, who
writes into read-only directories: a full disk is simulated by making the writer raise
``OSError(ENOSPC)`` in-process."""

from __future__ import annotations

import errno
import json
import os
import shutil
import textwrap
from collections.abc import Callable
from pathlib import Path

import pytest
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.study import load_sweep, read_sweep, run_cell, run_sweep, sweep_from_dict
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


# --- unset: removing the scenario's keys in every cell (item 5) -------------------------------

ENCODER = """
scenario = "example:dc-motor-encoder"
{unset}
[set]
"simulation.duration" = 0.3
[grid]
"channel.seed" = [1]
"""
ON_THE_STATE = 'unset = ["estimator", "measurement", "plant.process_noise"]'


def _cell_scenario(out: Path) -> dict:
    """The scenario table the sweep's only cell ran (its --keep-runs result)."""
    return json.loads((out / "runs" / "0.json").read_text())["settings"]["scenario"]


def test_unset_removes_the_scenarios_keys_in_every_cell(tmp_path: Path) -> None:
    """The encoder example runs on the measured state once [measurement], [estimator] and the
    process noise only an estimator uses are removed; the resolved sweep.toml keeps the list,
    and a store of the sweep without it is another sweep (--resume refuses it)."""
    path = write(tmp_path / "s.toml", ENCODER.format(unset=ON_THE_STATE))
    sweep = read_sweep(path)
    assert sweep.unset == ["estimator", "measurement", "plant.process_noise"]
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"), "--serial",
                              "--keep-runs", "-q"])
    assert res.exit_code == 0, res.output
    given = _cell_scenario(tmp_path / "out")
    assert "estimator" not in given and "measurement" not in given
    assert "process_noise" not in given["plant"]
    assert read_sweep(tmp_path / "out" / "sweep.toml").unset == sweep.unset
    bare = write(tmp_path / "bare.toml", ENCODER.format(unset=""))
    line = one_line(runner.invoke(app, ["sweep", str(bare), "--out", str(tmp_path / "out"),
                                        "--serial", "--resume"]), 2)
    assert "holds another sweep" in line and "unset" in line, line


def test_the_unset_option_removes_keys_as_the_files_list_does(tmp_path: Path) -> None:
    """`apmpc sweep --unset KEY` adds to the file's list (a key in both counts once), and a
    --resume needs the same keys again."""
    path = write(tmp_path / "s.toml", ENCODER.format(unset='unset = ["estimator"]'))
    out = tmp_path / "out"
    args = ["sweep", str(path), "--out", str(out), "--serial", "--keep-runs", "-q",
            "--unset", "estimator", "--unset", "plant.process_noise", "--unset", "measurement"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.output
    assert read_sweep(out / "sweep.toml").unset == ["estimator", "plant.process_noise",
                                                    "measurement"]
    assert "measurement" not in _cell_scenario(out)
    assert runner.invoke(app, [*args, "--resume"]).exit_code == 0
    line = one_line(runner.invoke(app, [*args[:-2], "--resume"]), 2)
    assert line.startswith(f"error: --resume: {str(out)!r} holds another sweep"), line


def test_a_removed_section_is_replaced_by_the_keys_set_over_it(tmp_path: Path) -> None:
    """Removal comes before any value is set (apmpc run as apmpc sweep): `--unset estimator
    --set estimator.kind=ekf` switches the encoder example's Kalman filter to an EKF, whose
    [estimator] refuses the filter's initial_error that a bare --set would keep."""
    out = tmp_path / "r.json"
    switch = ["run", "example:dc-motor-encoder", "--set", "estimator.kind=ekf",
              "--set", "simulation.duration=0.3", "-q", "--json", str(out)]
    line = one_line(runner.invoke(app, switch), 2)
    assert "[estimator] initial_error" in line, line
    res = runner.invoke(app, [*switch, "--unset", "estimator"])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text())["settings"]["scenario"]["estimator"] == {"kind": "ekf"}
    path = write(tmp_path / "s.toml", ENCODER.format(unset='unset = ["estimator"]')
                 + '"estimator.kind" = ["ekf"]\n')
    res = runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"), "--serial",
                              "--keep-runs", "-q"])
    assert res.exit_code == 0, res.output
    assert _cell_scenario(tmp_path / "out")["estimator"] == {"kind": "ekf"}


UNSET_REFUSED = [
    # (what, the file's unset line, extra [set] lines, --unset options, key, words)
    ("unknown section", 'unset = ["estimatr"]', "", [], "unset",
     "'estimatr': a scenario has no section 'estimatr'; expected one of"),
    ("not a list", 'unset = "estimator"', "", [], "unset",
     "expected a list of dotted scenario keys to remove"),
    ("given twice", 'unset = ["estimator", " estimator"]', "", [], "unset",
     "'estimator' is given twice"),
    ("inside another", 'unset = ["estimator", "estimator.kind"]', "", [], "unset",
     "'estimator.kind' lies inside 'estimator', which is removed too"),
    ("also set", 'unset = ["simulation.duration"]', "", [], "unset",
     "'simulation.duration' is both set ([set]) and removed (unset)"),
    ("also swept", 'unset = ["channel.seed"]', "", [], "unset",
     "'channel.seed' is both set ([grid]) and removed (unset)"),
    ("inside a set key", 'unset = ["controller.M.x"]', '"controller.M" = 3', [], "unset",
     "'controller.M.x' is removed (unset) inside 'controller.M', which [set] sets whole"),
    ("through a value", 'unset = ["controller.strategy.x"]', "", [], "unset",
     "cannot remove 'controller.strategy.x': 'controller.strategy' is str"),
    ("option: unknown section", "", "", ["--unset", "nope.x"], "--unset",
     "'nope.x': a scenario has no section 'nope'"),
    ("option: also swept", "", "", ["--unset", "channel.seed"], "--unset",
     "'channel.seed' is both set ([grid]) and removed (--unset)"),
]


@pytest.mark.parametrize("unset,extra,options,key,words", [u[1:] for u in UNSET_REFUSED],
                         ids=[u[0] for u in UNSET_REFUSED])
def test_bad_unset_keys_are_refused_naming_the_file_and_the_key(
        tmp_path: Path, unset: str, extra: str, options: list[str], key: str,
        words: str) -> None:
    """Like --unset of apmpc run: one line naming the sweep file, the key and what was
    expected, exit 2, before any cell runs."""
    text = ENCODER.format(unset=unset).replace("[set]\n", f"[set]\n{extra}\n")
    path = write(tmp_path / "s.toml", text)
    with pytest.raises(InputError) as err:
        read_sweep(path, unset=options[1::2])
    assert (err.value.source, err.value.key) == (str(path), key), err.value
    assert words in err.value.message, err.value
    line = one_line(runner.invoke(app, ["sweep", str(path), "--out", str(tmp_path / "out"),
                                        "--serial", *options]), 2)
    assert line.startswith(f"error: {path}: {key}: ") and words in line, line
    assert not (tmp_path / "out").exists()


# --- the Python API: wrong types are InputErrors (item 6) -------------------------------------

WRONG_TYPES = [
    ("read_sweep", lambda: read_sweep(None), "path"),
    ("sweep_from_dict", lambda: sweep_from_dict(["scenario"]), "data"),
    ("sweep_from_dict source", lambda: sweep_from_dict({}, source=3), "source"),
    ("sweep_from_dict base", lambda: sweep_from_dict({}, base=3.0), "base"),
    ("run_sweep sweep", lambda: run_sweep(None, "out"), "sweep"),
    ("run_sweep out", lambda: run_sweep("s.toml", None), "--out"),
    ("run_sweep serial", lambda: run_sweep("s.toml", "out", serial="yes"), "serial"),
    ("run_sweep progress", lambda: run_sweep("s.toml", "out", progress=3), "progress"),
    ("run_cell spec", lambda: run_cell(None), "spec"),
    ("run_cell entry", lambda: run_cell({"cell": 0}), "spec['values']"),
    ("run_cell cell", lambda: run_cell({"cell": "0"}), "spec['cell']"),
]


@pytest.mark.parametrize("call,key", [w[1:] for w in WRONG_TYPES], ids=[w[0] for w in WRONG_TYPES])
def test_wrong_types_from_python_are_input_errors_naming_the_parameter(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, call: Callable[[], object],
        key: str) -> None:
    """No raw TypeError, KeyError or AttributeError: an InputError whose key is the
    parameter, and nothing written."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(InputError) as err:
        call()
    assert err.value.key == key, err.value
    assert list(tmp_path.iterdir()) == []


def test_a_file_given_as_the_store_is_named_as_a_file(tmp_path: Path) -> None:
    """`apmpc report afile` used to say that there is no such directory."""
    afile = write(tmp_path / "afile", "x")
    line = one_line(runner.invoke(app, ["report", str(afile)]), 2)
    assert line == (f"error: {afile}: is a file; expected the --out directory of a sweep (or "
                    "its results.parquet)")
