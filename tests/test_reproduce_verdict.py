"""``apmpc reproduce`` ends with a verdict: each target judged against the values the thesis
prints (within the 20 % that docs/reproduction.md explains beyond), every "not reached" and
every check that did not hold ("0 of 3") with its reason beside the table, an ETA from the
targets' measured times, and a closing summary that fits 120 columns."""

from __future__ import annotations

import csv
import io
import json
import time

import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc import thesis
from apmpc.cli import app, progress
from apmpc.loop.ledger import Ledger
from apmpc.loop.result import Result
from apmpc.thesis import (
    DIFFERS,
    MATCHES,
    NOTHING_PRINTED,
    TargetResult,
    claim,
    describe,
    explain_missing,
    judge,
)

runner = CliRunner()


def _table(results: dict, thesis_values: dict, **kw) -> TargetResult:
    return TargetResult("table-x", "Table X", "table", results, thesis_values, **kw)


def test_a_value_matches_within_twenty_percent() -> None:
    """20 % off is a match, 21 % is not; a time not reached never matches a printed one."""
    printed = {"Algorithm 3.1": {"Convergence time": 10.0, "Transmission instants": 100}}
    ok = judge(_table({"Algorithm 3.1": {"Convergence time": 12.0,
                                         "Transmission instants": 80}}, printed))
    assert ok["status"] == MATCHES and ok["compared"] == 2
    off = judge(_table({"Algorithm 3.1": {"Convergence time": 12.1,
                                          "Transmission instants": None}}, printed,
                       reason="the settings are open"))
    assert off["status"] == DIFFERS and len(off["differing"]) == 2
    assert describe(off) == "differs (2 of 2 values): the settings are open"
    unexplained = judge(_table({"Algorithm 3.1": {"Convergence time": None}}, printed))
    assert unexplained["reason"] == "Algorithm 3.1, Convergence time not reached against 10"


def test_printed_rows_meet_the_first_computed_variant() -> None:
    """A printed row "Algorithm 3.1" is compared with the first computed "Algorithm 3.1
    [...]" row, as the table prints them side by side."""
    res = _table({"Algorithm 3.1 [one state and one input per step]": {"10": 910},
                  "Algorithm 3.1 [condensed]": {"10": 455}}, {"Algorithm 3.1": {"10": 900}})
    assert judge(res)["status"] == MATCHES


def test_figures_and_statements() -> None:
    """A figure with no printed value has nothing to compare; a printed statement is judged
    by the target (claim)."""
    fig = TargetResult("fig-x", "Fig. X", "figure", {"a": {"t": [0.0]}}, {})
    assert judge(fig)["status"] == NOTHING_PRINTED
    stated = TargetResult("fig-y", "Fig. Y", "figure", {"N": [1, 2]},
                          {"trend": "fewer for larger N"})
    assert judge(stated)["status"] == NOTHING_PRINTED
    assert describe(claim(False, "9 at N = 1, 10 at N = 2")) == \
        "differs: 9 at N = 1, 10 at N = 2"


def _run(final: list[float], duration: float = 30.0) -> Result:
    t = np.linspace(0.0, duration, 31)
    x = np.outer(np.linspace(1.0, 0.0, 31), np.ones(2)) + np.array(final)
    return Result("s", "periodic", {"transmissions": 3, "convergence_time": None}, [], t, x,
                  np.zeros((31, 1)), [0.0, 1.0, 2.0], Ledger(), [],
                  settings={"convergence_radius": 1e-3})


def test_every_cell_not_reached_has_its_reason() -> None:
    """A time not reached counts against its run's end and radius; a count until that time
    says so; a reason the target gave is kept."""
    res = _table({"Periodic (0.1)": {"Convergence time": None, "Transmission instants": None,
                                     "entry into Phi": None},
                  "Algorithm 4.2": {"Convergence time": None, "entry into Phi": 3.0}}, {},
                 runs={"Periodic (0.1)": _run([0.03, 0.04])})
    res.footnote("Algorithm 4.2", "Convergence time", "the local controller cannot")
    explain_missing(res)
    notes = res.footnotes
    assert notes["Periodic (0.1)"]["Convergence time"] == \
        "||x|| does not stay within 0.001 before t = 30 (final ||x|| = 0.05)"
    assert "not reached" in notes["Periodic (0.1)"]["Transmission instants"]
    assert notes["Periodic (0.1)"]["entry into Phi"] == "x does not enter Phi before t = 30"
    assert notes["Algorithm 4.2"] == {"Convergence time": "the local controller cannot"}


def test_summary_counts_and_reasons() -> None:
    done = []
    for name, verdict in (("table-a", claim(True, "within")),
                          ("table-b", claim(False, "the settings are open")),
                          ("fig-c", judge(TargetResult("fig-c", "", "figure", {}, {})))):
        r = TargetResult(name, "", "table", {}, {})
        r.verdict = verdict
        done.append(r)
    lines = thesis.summary(done, took="0:01:00", outputs=["values: out.json"])
    assert lines[0] == ("verdict: 3 targets run in 0:01:00: 1 match the thesis, 1 differ, 1 "
                        "with nothing to compare")
    assert "  table-b: differs: the settings are open" in lines
    assert lines[-2:] == ["  nothing printed to compare (figures): fig-c", "  values: out.json"]


def test_eta_scales_the_estimates_by_the_pace_so_far(monkeypatch) -> None:
    """After a target that took twice its estimate the ETA is twice what the estimates
    leave; during a target, its own remainder counts."""
    clock = [100.0]
    monkeypatch.setattr(time, "perf_counter", lambda: clock[0])
    targets = [thesis.Target(f"t{k}", "", lambda o: None, seconds=s)
               for k, s in enumerate((10.0, 20.0, 30.0))]
    bars = progress.Reproduction(targets)
    assert bars.estimate() == 60.0
    bars.start("t0")
    clock[0] += 4.0
    assert bars._eta() == pytest.approx(6.0 + 50.0)
    clock[0] += 16.0
    bars.finish()
    assert bars._eta() == pytest.approx(2 * 50.0)
    bars.start("t1")
    clock[0] += 10.0
    assert bars._eta() == pytest.approx(2 * 20.0 - 10.0 + 2 * 30.0)


def test_every_target_stores_its_measured_time() -> None:
    assert all(t.seconds is not None and t.seconds >= 0 for t in thesis.targets())


def test_reproduce_ends_with_the_verdict_within_120_columns(tmp_path, monkeypatch) -> None:
    """``apmpc reproduce all`` (here of two cheap targets) piped: plain tables, every "not
    reached" with its footnote, every line within 120 columns, and the closing verdict with
    the time against the estimate and where the outputs are."""
    chosen = [thesis.lookup_target("table-3.1"), thesis.lookup_target("table-3.2")]
    monkeypatch.setattr(thesis, "targets", lambda: chosen)
    out = runner.invoke(app, ["reproduce", "all", "--json", str(tmp_path / "all.json")])
    assert out.exit_code == 0, out.output
    text = out.stdout
    assert max(map(len, text.splitlines())) <= 120
    assert "┃" not in text
    lines = text.rstrip().splitlines()
    head = next(k for k, line in enumerate(lines) if line.startswith("verdict: 2 targets"))
    assert f"(estimated {progress.clock(sum(t.seconds for t in chosen))})" in lines[head]
    assert lines[head + 1].startswith("  table-3.1: differs (")
    assert lines[-1] == f"  values: {tmp_path / 'all.json'}"
    # every cell that reads "not reached" carries a marker whose reason follows the table
    for line in lines:
        if "not reached" in line and not line.startswith(("[", " ")):
            assert "not reached [" in line, line
    doc = json.loads((tmp_path / "all.json").read_text())
    for target in doc["targets"]:
        for row, cols in target["results"].items():
            for col, v in cols.items():
                if v is None:
                    assert target["footnotes"][row][col], (row, col)
        assert target["verdict"]["status"] in (MATCHES, DIFFERS)
    stderr = out.stderr
    assert "2 targets, estimated" in stderr


def test_reproduce_records(tmp_path) -> None:
    """--table-format csv: one record per computed value with the printed one and the
    footnote; the verdict goes to stderr, so stdout stays CSV."""
    out = runner.invoke(app, ["reproduce", "table-3.1", "--table-format", "csv"])
    assert out.exit_code == 0, out.output
    rows = list(csv.DictReader(io.StringIO(out.stdout)))
    cell = next(r for r in rows if r["row"] == "Algorithm 3.1"
                and r["column"] == "Convergence time")
    assert cell["thesis"] == "35.8" and cell["computed"] == "" and cell["footnote"]
    assert "verdict: 1 target run" in out.stderr
    bad = runner.invoke(app, ["reproduce", "table-3.1", "--table-format", "html"])
    assert bad.exit_code == 2 and "--table-format" in bad.output
