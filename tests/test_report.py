"""Loading and comparing saved runs (Result.from_json, apmpc compare) and the HTML report of a
sweep (apmpc.study.report, apmpc report), including a check in headless Chromium."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from apmpc import InputError, Result, load_scenario
from apmpc.cli import app
from apmpc.loop.ledger import Ledger
from apmpc.plotting import plot_comparison
from apmpc.study.report import pareto_front, write_report

DIR = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"
EXAMPLES = sorted(DIR.glob("*.toml"))
runner = CliRunner()


def _run(name: str, duration: float = 2.0) -> Result:
    sc = load_scenario(DIR / f"{name}.toml")
    sc.duration = min(sc.duration, duration)
    return sc.run()


# ----------------------------------------------------------------------------- from_json

@pytest.mark.parametrize("path", EXAMPLES, ids=[p.stem for p in EXAMPLES])
def test_every_example_result_round_trips(path: Path, tmp_path: Path) -> None:
    """Result.from_json(r.to_json()) gives r back: to_dict() and the JSON text equal, numpy
    float arrays of the right shapes, the ledger a Ledger (from text and from a file)."""
    sc = load_scenario(path)
    sc.duration = min(sc.duration, 2.0)
    r = sc.run()
    text = r.to_json()
    back = Result.from_json(text)
    assert back.to_dict() == r.to_dict()
    assert back.to_json() == text
    for name in ("t", "x", "u"):
        a, b = getattr(r, name), getattr(back, name)
        assert b.dtype == np.float64 and b.shape == a.shape, name
    assert isinstance(back.ledger, Ledger) and back.ledger == r.ledger
    assert (back.violation is None) == (r.violation is None)
    file = tmp_path / "run.json"
    r.to_json(str(file))
    assert Result.from_json(file).to_dict() == r.to_dict()
    assert Result.from_json(str(file)).to_dict() == r.to_dict()


def test_soft_and_setpoint_results_keep_their_extras() -> None:
    """trajectory.violation (soft constraints) comes back as an array of one value per
    sample; metrics.segments (setpoints) and soft_constraints as they were written."""
    soft = _run("cart-wall-soft")
    back = Result.from_json(soft.to_json())
    assert soft.violation is not None and back.violation is not None
    assert back.violation.shape == (soft.t.size,)
    np.testing.assert_array_equal(back.violation, soft.violation)
    assert back.metrics["soft_constraints"] == soft.metrics["soft_constraints"]
    zones = _run("two-zone-setpoints")
    back = Result.from_json(zones.to_json())
    assert back.metrics["segments"] == zones.metrics["segments"]
    assert back.metrics["segments"] and back.violation is None


def _hand_result(**kw: Any) -> Result:
    base: dict[str, Any] = dict(
        scenario="hand", strategy="periodic",
        metrics={"transmissions": 0, "cost": None, "convergence_time": None,
                 "terminal_entry_time": None, "max_constraint_violation": None,
                 "mean_interval": None,
                 "decision_time": {"mean": None, "median": None, "max": None}},
        decisions=[], t=np.zeros(0), x=np.zeros((0, 3)), u=np.zeros((0, 2)),
        report_times=[], ledger=Ledger(reports_sent=1), failures=[
            {"t": 0.0, "reason": "InputError: boom", "fallback": "stop"}],
        settings={"state_names": ["a", "b", "c"], "input_names": ["u1", "u2"]},
        completed=False, warnings=["a floor was applied"], interrupted=True)
    base.update(kw)
    return Result(**base)


def test_none_metrics_and_an_empty_trajectory_round_trip() -> None:
    """Metrics that are None stay None; a trajectory of 0 samples comes back as (0, n) and
    (0, m) arrays (n, m from the settings); interrupted, completed, warnings, failures kept."""
    r = _hand_result()
    back = Result.from_json(r.to_json())
    assert back.to_dict() == r.to_dict()
    assert back.metrics["cost"] is None and back.metrics["decision_time"]["median"] is None
    assert back.x.shape == (0, 3) and back.u.shape == (0, 2) and back.t.shape == (0,)
    assert back.interrupted and not back.completed
    assert back.warnings == ["a floor was applied"] and back.failures == r.failures
    # without state and input names: n from settings.x0, m from terminal.K
    r = _hand_result(settings={"x0": [1.0, 2.0, 3.0]}, terminal={"K": [[0, 0, 0], [0, 0, 0]]})
    back = Result.from_json(r.to_json())
    assert back.x.shape == (0, 3) and back.u.shape == (0, 2)
    assert back.to_dict() == r.to_dict()


def test_non_finite_trajectory_values_read_as_nan() -> None:
    """inf and NaN in a trajectory are written as null and read back as NaN; writing the
    loaded result again gives the same JSON text."""
    t = np.array([0.0, 0.1, 0.2])
    x = np.array([[1.0, math.inf], [math.nan, 2.0], [0.0, -math.inf]])
    r = _hand_result(t=t, x=np.c_[x, np.zeros(3)], u=np.zeros((3, 2)),
                     violation=np.array([0.0, math.nan, 1.0]))
    text = r.to_json()
    assert "null" in text and "Infinity" not in text and "NaN" not in text
    back = Result.from_json(text)
    assert np.isnan(back.x[0, 1]) and np.isnan(back.x[1, 0]) and np.isnan(back.x[2, 1])
    assert np.isnan(back.violation[1])
    assert back.to_json() == text


@pytest.mark.parametrize(("content", "fragment"), [
    (None, "no such file"),
    ("", "not JSON"),
    ("{not json", "not JSON"),
    ("[1, 2]", "expected a JSON object"),
    ('{"target": "table-3.2", "results": {}}', "scenario: missing"),
    ("EDIT:trajectory", "trajectory: missing"),
    ("EDIT:trajectory.x=[[1, 2], [3]]", "trajectory.x: rows of different lengths"),
    ('EDIT:trajectory.x=[[1, "a"]]', "trajectory.x[0]: entry 1: expected a number"),
    ("EDIT:trajectory.t=[0, 1, 2, 3]", "trajectory.x: has"),
    ('EDIT:ledger={"reports_sent": 1, "carrier_pigeons": 2}', "ledger.carrier_pigeons"),
    ('EDIT:ledger={"reports_sent": 1.5}', "ledger.reports_sent: expected a whole number"),
    ('EDIT:metrics=[1]', "metrics: expected a table"),
    ('EDIT:completed="yes"', "completed: expected true or false"),
])
def test_from_json_refuses_what_is_not_a_run_result(tmp_path: Path, content: str | None,
                                                    fragment: str) -> None:
    """A file that is not a run result: InputError, one line naming the file and the key."""
    path = tmp_path / "run.json"
    if content is not None and content.startswith("EDIT:"):
        doc = json.loads(_hand_result(t=np.zeros(2), x=np.zeros((2, 3)),
                                      u=np.zeros((2, 2))).to_json())
        key, _, value = content[5:].partition("=")
        parts = key.split(".")
        holder = doc
        for p in parts[:-1]:
            holder = holder[p]
        if value:
            holder[parts[-1]] = json.loads(value)
        else:
            del holder[parts[-1]]
        content = json.dumps(doc)
    if content is not None:
        path.write_text(content)
    with pytest.raises(InputError) as info:
        Result.from_json(path)
    message = info.value.one_line()
    assert "\n" not in message and str(path) in message and fragment in message, message


def test_from_json_of_a_directory_and_of_bytes_that_are_not_text(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="is a directory"):
        Result.from_json(tmp_path)
    (tmp_path / "b.json").write_bytes(b"\xff\xfe\x00")
    with pytest.raises(InputError, match="not UTF-8"):
        Result.from_json(tmp_path / "b.json")


def test_plot_comparison_takes_loaded_results(tmp_path: Path) -> None:
    """plot_comparison overlays loaded Results (and dicts of run results); runs of different
    dimensions are an InputError."""
    a, b = _run("spring-mass-damper-periodic"), _run("spring-mass-damper-event-triggered")
    la, lb = Result.from_json(a.to_json()), json.loads(b.to_json())
    plot_comparison({"a": la, "b": lb}, str(tmp_path / "c.png"))
    assert (tmp_path / "c.png").stat().st_size > 0
    with pytest.raises(InputError, match="different dimensions"):
        plot_comparison({"a": la, "c": _hand_result()}, str(tmp_path / "d.png"))


# ----------------------------------------------------------------------------- compare

@pytest.fixture(scope="module")
def saved_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("runs")
    out = {}
    for name in ("spring-mass-damper-periodic", "spring-mass-damper-event-triggered",
                 "cart-pendulum-periodic"):
        out[name] = d / f"{name}.json"
        _run(name).to_json(str(out[name]))
    return out


def test_compare_prints_both_runs_and_writes_the_plot(saved_runs: dict[str, Path],
                                                      tmp_path: Path) -> None:
    """`apmpc compare A B --plot P --json J`: a table with a column per run (file stem and
    strategy) and every metric row, the PNG, and the compared metrics as JSON."""
    a, b = (saved_runs["spring-mass-damper-periodic"],
            saved_runs["spring-mass-damper-event-triggered"])
    png, js = tmp_path / "cmp.png", tmp_path / "cmp.json"
    res = runner.invoke(app, ["compare", str(a), str(b), "--plot", str(png), "--json", str(js)])
    assert res.exit_code == 0, res.output
    for text in ("spring-mass-damper-periodic", "spring-mass-damper-event-triggered",
                 "periodic", "event-triggered-feedback", "transmissions", "cost",
                 "convergence time", "terminal entry time", "max constraint violation",
                 "mean interval", "decision time median", "ocp solves"):
        assert text in res.output, text
    assert png.stat().st_size > 0
    doc = json.loads(js.read_text())
    ra, rb = (Result.from_json(a), Result.from_json(b))
    assert [r["label"] for r in doc["runs"]] == [
        f"spring-mass-damper-periodic ({ra.strategy})",
        f"spring-mass-damper-event-triggered ({rb.strategy})"]
    assert doc["runs"][0]["metrics"]["transmissions"] == ra.metrics["transmissions"]
    assert doc["runs"][1]["metrics"]["decision_time.median"] == \
        rb.metrics["decision_time"]["median"]


def test_compare_bad_input_exits_2_with_one_line(saved_runs: dict[str, Path],
                                                 tmp_path: Path) -> None:
    """A missing file, a file that is not JSON, JSON that is not a run result and runs of
    different state dimensions with --plot: exit 2, one line naming the file or option."""
    a = saved_runs["spring-mass-damper-periodic"]
    (tmp_path / "bad.json").write_text("{not json")
    (tmp_path / "other.json").write_text('{"target": "table-3.2"}')
    cases = [([str(a), str(tmp_path / "missing.json")], "missing.json"),
             ([str(a), str(tmp_path / "bad.json")], "not JSON"),
             ([str(tmp_path / "other.json")], "not a run result"),
             ([str(a), str(saved_runs["cart-pendulum-periodic"]), "--plot",
               str(tmp_path / "x.png")], "different dimensions"),
             ([str(a), "--plot", str(tmp_path / "x.nope")], "--plot")]
    for args, fragment in cases:
        res = runner.invoke(app, ["compare", *args])
        message = res.output.strip()
        assert res.exit_code == 2, (args, res.output)
        assert "\n" not in message and "Traceback" not in message, message
        assert fragment in message, (fragment, message)
    assert not (tmp_path / "x.png").exists()
    # without --plot, runs of different dimensions compare fine
    res = runner.invoke(app, ["compare", str(a), str(saved_runs["cart-pendulum-periodic"])])
    assert res.exit_code == 0 and "cart-pendulum-periodic" in res.output


# ----------------------------------------------------------------------------- the report

STRATEGIES = ("periodic", "event-triggered-feedback")


def synthetic_store(directory: Path, *, failed: bool = True) -> pd.DataFrame:
    """A sweep table as apmpc.study writes it (DIR/results.parquet): 2 strategies x 3 losses
    x 2 initial states x 2 seeds = 24 cells, the last one failed (``failed``)."""
    rng = np.random.default_rng(7)
    rows = []
    for strategy in STRATEGIES:
        for loss in (0.0, 0.1, 0.3):
            for x0 in ([1.0, 0.0], [2.0, 0.5]):
                for seed in (1, 2):
                    cell = len(rows)
                    tx = int(rng.integers(5, 40))
                    rows.append({
                        "cell": cell, "status": "ok", "error": None,
                        "wall_time_s": float(rng.random()),
                        "controller.strategy": strategy, "channel.loss": loss,
                        "channel.seed": seed, "simulation.x0": x0, "scenario": "smd",
                        "strategy": strategy, "transmissions": tx,
                        "cost": float(10 * rng.random()),
                        "convergence_time": None if cell % 5 == 0 else float(20 * rng.random()),
                        "terminal_entry_time": float(5 * rng.random()),
                        "max_constraint_violation": float(0.1 * rng.random()),
                        "mean_interval": float(rng.random()),
                        "decision_time.median": 1e-3, "decision_time.mean": 1e-3,
                        "ocp_solves": tx, "intervals": list(rng.random(tx)), "completed": True})
    if failed:
        rows[-1].update({"status": "failed", "strategy": None, "transmissions": None,
                         "cost": None, "convergence_time": None, "terminal_entry_time": None,
                         "max_constraint_violation": None, "mean_interval": None,
                         "decision_time.median": None, "decision_time.mean": None,
                         "ocp_solves": None, "intervals": None, "completed": None,
                         "error": "SolverFailure: QP <infeasible> & stopped"})
    df = pd.DataFrame(rows)
    directory.mkdir(parents=True, exist_ok=True)
    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({   # as apmpc.study.store records the swept keys
        **(table.schema.metadata or {}), b"apmpc.total": json.dumps(len(df)).encode(),
        b"apmpc.swept": json.dumps(["controller.strategy", "channel.loss", "simulation.x0",
                                    "channel.seed"]).encode()})
    pq.write_table(table, directory / "results.parquet")
    return df


class _Page(HTMLParser):
    """Tags, attributes, section ids, headings, script sizes and text of an HTML page."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.urls: list[str] = []
        self.sections: list[str] = []
        self.figures: list[str] = []
        self.headings: list[str] = []
        self.scripts: list[int] = []
        self.script_src: list[str] = []
        self.links: list[dict[str, str | None]] = []
        self.text: list[str] = []
        self._tag: str | None = None
        self._script = 0

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = dict(attrs)
        for name in ("src", "href", "data", "poster", "action"):
            if a.get(name):
                self.urls.append(str(a[name]))
        if tag == "section" and a.get("id"):
            self.sections.append(str(a["id"]))
        if tag == "div" and str(a.get("id") or "").startswith("fig-"):
            self.figures.append(str(a["id"]))
        if tag == "script":
            self._script = 0
            if a.get("src"):
                self.script_src.append(str(a["src"]))
        if tag == "link":
            self.links.append(a)
        self._tag = tag

    def handle_endtag(self, tag: str) -> None:
        if tag == "script":
            self.scripts.append(self._script)
        self._tag = None

    def handle_data(self, data: str) -> None:
        if self._tag == "script":
            self._script += len(data)
            return
        if self._tag == "h2":
            self.headings.append(data)
        self.text.append(data)


def _page(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def _check_report(path: Path, *, cells: int, ok: int, failed: int, keys: list[str],
                  not_plotted: list[str], source: str) -> _Page:
    page = _page(path)
    text = " ".join(" ".join(page.text).split())
    assert "Sweep report" in text and source in text
    assert f"{cells} cells: {ok} ok, {failed} failed" in text
    for section in ("summary", "pareto", "intervals", "violations", "failed"):
        assert section in page.sections, section
    for key in keys:
        assert f"Against {key}" in page.headings, (key, page.headings)
    for key in not_plotted:
        assert f"Against {key}" not in page.headings, key
    assert len(page.figures) == 3 + len(keys)
    assert "Pareto front" in text and "median" in text and "min" in text
    # self-contained: no script or stylesheet to fetch, no external URL in any src/href
    assert not page.script_src and not page.links, (page.script_src, page.links)
    external = [u for u in page.urls if re.match(r"\s*(https?:)?//", u, re.I)]
    assert not external, external
    assert sum(1 for n in page.scripts if n > 1_000_000) == 1   # plotly.js, inlined once
    return page


def test_pareto_front() -> None:
    """The non-dominated points by increasing transmissions; NaN left out."""
    tx = [10, 5, 20, 5, 12, math.nan, 30]
    cost = [3.0, 6.0, 1.0, 7.0, 4.0, 0.0, 1.0]
    assert pareto_front(tx, cost) == [1, 0, 2]
    assert pareto_front([], []) == []


def test_report_from_a_synthetic_store(tmp_path: Path) -> None:
    """Every section: the Pareto figure, a figure per swept key other than the strategy and
    the seeds, the intervals, the violations, the failed cells with their error; the title,
    the directory and the counts; no external URL; plotly.js inlined once."""
    store = tmp_path / "sweep"
    df = synthetic_store(store)
    out = write_report(df, tmp_path / "report.html", source=str(store))
    assert out == tmp_path / "report.html"
    page = _check_report(out, cells=24, ok=23, failed=1,
                         keys=["channel.loss", "simulation.x0"],
                         not_plotted=["controller.strategy", "channel.seed"],
                         source=str(store))
    text = " ".join(page.text)
    assert "SolverFailure: QP <infeasible> & stopped" in text
    assert "[2, 0.5]" in text                     # the failed cell's swept x0
    # no failed cell: said so
    df = synthetic_store(tmp_path / "clean", failed=False)
    out = write_report(df, tmp_path / "clean.html")
    assert "No failed cells." in " ".join(_page(out).text)


def test_report_with_one_strategy_and_no_swept_key(tmp_path: Path) -> None:
    """A sweep over seeds only still has every figure (and says there is no key to plot
    against); a table without the status column is an InputError."""
    df = synthetic_store(tmp_path / "s", failed=False)
    df = df[(df["strategy"] == "periodic") & (df["channel.loss"] == 0.1)
            & (df["simulation.x0"].map(lambda v: list(v) == [1.0, 0.0]))]
    df = df.drop(columns=["channel.loss", "simulation.x0"])
    out = write_report(df, tmp_path / "r.html")
    page = _page(out)
    assert "keys" in page.sections and len(page.figures) == 3
    with pytest.raises(InputError, match="status"):
        write_report(df.drop(columns=["status"]), tmp_path / "x.html")


def test_report_command(tmp_path: Path) -> None:
    """`apmpc report DIR --html OUT` writes the report; a missing directory or one without
    results.parquet exits 2 with one line."""
    store = tmp_path / "sweep"
    synthetic_store(store)
    out = tmp_path / "r.html"
    res = runner.invoke(app, ["report", str(store), "--html", str(out)])
    assert res.exit_code == 0, res.output
    assert str(out) in res.output
    _check_report(out, cells=24, ok=23, failed=1, keys=["channel.loss", "simulation.x0"],
                  not_plotted=["channel.seed"], source=str(store))
    (tmp_path / "empty").mkdir()
    (tmp_path / "garbage").mkdir()
    (tmp_path / "garbage" / "results.parquet").write_bytes(b"not parquet at all")
    for args in (["report", str(tmp_path / "nope")], ["report", str(tmp_path / "empty")],
                 ["report", str(tmp_path / "garbage")],
                 ["report", str(store), "--html", str(tmp_path / "no" / "r.html")]):
        res = runner.invoke(app, args)
        message = res.output.strip()
        assert res.exit_code == 2, (args, res.output)
        assert "\n" not in message and "Traceback" not in message, message
        assert args[1] in message or "--html" in message, message


def _chromium() -> str | None:
    return shutil.which("chromium") or shutil.which("chromium-browser")


NO_CHROMIUM = ("no chromium binary on PATH (Debian: apt-get install chromium); the "
               "headless-browser check of the report needs one")


@pytest.mark.skipif(_chromium() is None, reason=NO_CHROMIUM)
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    """The report opens in headless Chromium: every figure is rendered as plotly SVG
    (class="main-svg" inside each figure's div) and the page logs no error to the console."""
    store = tmp_path / "sweep"
    df = synthetic_store(store)
    _check_in_chromium(write_report(df, tmp_path / "report.html", source=str(store)), tmp_path)


def _check_in_chromium(out: Path, tmp_path: Path) -> None:
    figures = _page(out).figures
    chromium = _chromium()
    assert chromium is not None
    try:
        proc = subprocess.run(
            [chromium, "--headless=new", "--no-sandbox", "--disable-gpu",
             "--virtual-time-budget=10000", "--enable-logging=stderr", "--v=0",
             f"--user-data-dir={tmp_path / 'profile'}", "--dump-dom", out.as_uri()],
            capture_output=True, text=True, timeout=600, check=False)
    except subprocess.TimeoutExpired:
        pytest.fail("chromium did not finish (10 minutes)")
    dom = proc.stdout
    assert proc.returncode == 0, proc.stderr[-2000:]
    starts = [(m.start(), m.group(1)) for m in re.finditer(r'<div id="(fig-[^"]+)"', dom)]
    assert [name for _, name in starts] == figures
    ends = [s for s, _ in starts[1:]] + [len(dom)]
    for (start, name), end in zip(starts, ends, strict=True):
        assert 'class="main-svg"' in dom[start:end], f"{name} not rendered"
    console = [line for line in proc.stderr.splitlines() if "CONSOLE" in line]
    bad = [line for line in console if "Uncaught" in line or "error" in line.lower()]
    assert not bad, bad


def test_report_of_a_real_four_cell_sweep(tmp_path: Path) -> None:
    """A real sweep (`apmpc sweep --serial`: 2 strategies x 2 losses of a 2 s run) read from
    its directory by `apmpc report`: the swept keys as the store records them, every section,
    no failed cell; and, with Chromium, every figure rendered without a console error."""
    file = tmp_path / "four.toml"
    file.write_text('name = "four"\nscenario = "example:spring-mass-damper-periodic"\n'
                    '[set]\n"simulation.duration" = 2.0\n[grid]\n'
                    '"controller.strategy" = ["periodic", "event-triggered-feedback"]\n'
                    '"channel.loss" = [0.0, 0.2]\n')
    store = tmp_path / "out"
    res = runner.invoke(app, ["sweep", str(file), "--out", str(store), "--serial", "--quiet"])
    assert res.exit_code == 0, res.output
    out = tmp_path / "report.html"
    res = runner.invoke(app, ["report", str(store), "--html", str(out)])
    assert res.exit_code == 0, res.output
    page = _check_report(out, cells=4, ok=4, failed=0, keys=["channel.loss"],
                         not_plotted=["controller.strategy"], source=str(store))
    text = " ".join(page.text)
    assert "No failed cells." in text
    assert "periodic" in text and "event-triggered-feedback" in text
    if _chromium() is not None:
        _check_in_chromium(out, tmp_path)
