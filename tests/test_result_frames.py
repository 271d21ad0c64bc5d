"""Results a user can work with: the run as pandas frames that round-trip with the JSON result,
its figure with the certificate's value, overlays of lists of runs or files, the headline
``repr``, and the command line's tables in plain text of at most 120 columns, CSV, JSON and
Markdown."""

from __future__ import annotations

import copy
import csv
import io
import json

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

import apmpc
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.loop.result import Result
from apmpc.plotting import label_runs, plot_comparison
from apmpc.study.tables import TextTable, csv_text, markdown, plain

#: A short run of Algorithm 3.1 on the DC motor (named states, Theorem 3.1's check).
DURATION = 2.0


@pytest.fixture(scope="module")
def motor() -> Result:
    return apmpc.load_scenario("example:dc-motor",
                               overrides={"simulation.duration": DURATION}).run()


@pytest.fixture(scope="module")
def feedback() -> Result:
    return apmpc.load_scenario("example:spring-mass-damper-self-triggered",
                               overrides={"simulation.duration": DURATION}).run()


def test_frame_is_the_trajectory_with_the_model_names(motor: Result) -> None:
    """One row per sample: t, the named states and input, the transmission flag at every
    t_k, the mode in force; the columns are the arrays themselves."""
    frame = motor.to_pandas()
    assert list(frame.columns) == ["t", "angle", "speed", "voltage", "transmission", "mode"]
    assert np.array_equal(frame["t"].to_numpy(), motor.t)
    assert np.array_equal(frame[["angle", "speed"]].to_numpy(), motor.x)
    assert np.array_equal(frame[["voltage"]].to_numpy(), motor.u)
    assert frame["transmission"].dtype == bool
    tk = sorted(set(motor.report_times))
    assert frame["transmission"].sum() == len(tk) > 1
    assert np.allclose(frame.loc[frame["transmission"], "t"].to_numpy(), tk, atol=1e-9)
    assert set(frame["mode"]) <= {"mpc", "local"} and frame["mode"].iloc[0] == "mpc"
    assert frame.attrs["states"] == ["angle", "speed"] and frame.attrs["inputs"] == ["voltage"]
    assert frame.attrs["strategy"] == "multiple-discretizations"


def test_frames_round_trip_through_the_json_result(motor: Result) -> None:
    """Result.from_json(r.to_json()).to_pandas() equals r.to_pandas(), values, types and
    attrs; the decisions' frame too."""
    again = Result.from_json(motor.to_json())
    pd.testing.assert_frame_equal(again.to_pandas(), motor.to_pandas())
    assert again.to_pandas().attrs == motor.to_pandas().attrs
    pd.testing.assert_frame_equal(again.decisions_frame(), motor.decisions_frame())


def test_a_non_finite_sample_reads_back_as_nan(motor: Result) -> None:
    """JSON has no inf: the sample is written as null and is NaN in the reloaded frame; the
    rest of the frame is unchanged."""
    data = copy.deepcopy(motor.to_dict())        # to_dict() shares the result's tables
    data["trajectory"]["x"][3][1] = float("inf")
    broken = Result.from_dict(data)
    again = Result.from_json(broken.to_json()).to_pandas()
    assert np.isnan(again.loc[3, "speed"]) and np.isinf(broken.to_pandas().loc[3, "speed"])
    pd.testing.assert_frame_equal(again.drop(index=3), broken.to_pandas().drop(index=3))


def test_columns_fall_back_to_the_thesis_indices(motor: Result) -> None:
    """Without names, or with names that repeat or take a fixed column: x1.., u1.."""
    for names in (None, ["t", "speed"], ["a", "a"]):
        data = copy.deepcopy(motor.to_dict())
        data["settings"]["state_names"] = names
        data["settings"]["input_names"] = None
        res = Result.from_dict(data)
        assert res.names() == (["x1", "x2"], ["u1"])
        assert list(res.to_pandas().columns[:4]) == ["t", "x1", "x2", "u1"]


def test_decisions_frame_flattens_the_certificates(motor: Result) -> None:
    """One row per decision with the state it used and every certificate scalar under its
    dotted path (Theorem 3.1's check of (3.18) among them)."""
    frame = motor.decisions_frame()
    assert len(frame) == len(motor.decisions)
    assert np.array_equal(frame[["angle", "speed"]].to_numpy(),
                          np.array([d["x"] for d in motor.decisions]))
    assert frame["certificate.pattern"].tolist() == [d["certificate"]["pattern"]
                                                      for d in motor.decisions]
    held = frame["certificate.theorem.holds"]
    checks = motor.metrics["theorem_checks"]
    assert (held == True).sum() == checks["held"]  # noqa: E712  (None where not checked)
    assert frame["failure"].isna().all()


def test_repr_gives_the_headline_metrics(motor: Result) -> None:
    text = repr(motor)
    m = motor.metrics
    assert text.startswith("Result(scenario='dc-motor'")
    assert f"transmissions={m['transmissions']}" in text
    assert f"Theorem 3.1 (3.18): {m['theorem_checks']['held']} held" in text
    assert "array" not in text and len(text) < 300


def test_plot_draws_the_certificate_value(motor: Result, feedback: Result, tmp_path) -> None:
    """States, input, the certificate's value (J* for Algorithm 3.1, V for the feedback
    trigger) and the transmission strip; the Figure is returned and written when asked."""
    fig = motor.plot(tmp_path / "motor.png")
    assert (tmp_path / "motor.png").stat().st_size > 0
    assert len(fig.axes) == 2 + 1 + 1 + 1
    assert "J^*" in fig.axes[3].get_ylabel()
    assert "V" in feedback.plot().axes[3].get_ylabel()
    assert len(motor.plot(certificate=None).axes) == 4
    with pytest.raises(InputError, match="certificate"):
        motor.plot(certificate="no-such-value")


def test_plot_comparison_takes_lists_of_results_and_files(motor: Result, tmp_path) -> None:
    """plot_comparison([r1, r2]) and plot_comparison([path1, path2]) overlay the runs,
    labelled by strategy, or by file and strategy."""
    other = Result.from_dict({**motor.to_dict(), "strategy": "periodic"})
    fig = plot_comparison([motor, other])
    assert {t.get_text() for t in fig.legends[0].get_texts()} == {
        "multiple-discretizations", "periodic"}
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    motor.to_json(str(a))
    other.to_json(str(b))
    assert list(label_runs([a, b, a])) == [f"{a} (multiple-discretizations)",
                                           "b (periodic)", f"{a} (multiple-discretizations) #3"]
    plot_comparison([str(a), b], tmp_path / "both.svg")
    assert (tmp_path / "both.svg").read_text().startswith("<?xml")
    assert list(label_runs([motor, motor])) == ["dc-motor: multiple-discretizations",
                                                "dc-motor: multiple-discretizations #2"]


def test_plain_tables_fit_their_width() -> None:
    """A table wider than the width is split into blocks of columns (each repeating the row
    names), headers wrap at spaces, and every reason follows the table with its marker."""
    cols = [""] + [f"column number {j}\n(computed)" for j in range(12)]
    rows = [[f"row {i} with a long name [variant]"] + [f"{i * j:.3f}" for j in range(12)]
            for i in range(3)]
    table = TextTable("a wide table", cols, rows, notes={(1, 3): "why this cell reads so"})
    text = plain(table, 120)
    assert max(map(len, text.splitlines())) <= 120
    assert text.count("row 2 with a long name") >= 2          # the row names repeat
    assert "[1]" in text and text.rstrip().endswith("[1] why this cell reads so")
    assert "| column number 0 (computed) |" in markdown(table)
    assert plain(TextTable("", ["a", "b"], [["x", "1"]]), 120).splitlines()[0].split() == \
        ["a", "b"]


def test_csv_text_writes_every_digit() -> None:
    rows = list(csv.DictReader(io.StringIO(csv_text([{"a": 0.1 + 0.2, "b": None}]))))
    assert rows == [{"a": repr(0.1 + 0.2), "b": ""}]


runner = CliRunner()


def test_run_prints_its_metrics_in_every_format(motor: Result, tmp_path) -> None:
    """apmpc run: plain text of at most 120 columns when not a terminal; --format csv,
    json and markdown; a bad format is refused in one line naming --format."""
    args = ["run", "example:dc-motor", "--set", f"simulation.duration={DURATION}"]
    table = runner.invoke(app, args)
    assert table.exit_code == 0, table.output
    assert max(map(len, table.stdout.splitlines())) <= 120
    assert "┃" not in table.stdout and "transmissions" in table.stdout
    out = runner.invoke(app, [*args, "--format", "csv"])
    rows = {r["metric"]: r["value"] for r in csv.DictReader(io.StringIO(out.stdout))}
    assert int(rows["transmissions"]) == motor.metrics["transmissions"]
    assert "theorem_checks.held" in rows
    out = runner.invoke(app, [*args, "--format", "json"])
    assert json.loads(out.stdout)["transmissions"] == motor.metrics["transmissions"]
    out = runner.invoke(app, [*args, "--format", "markdown"])
    assert "| metric | value |" in out.stdout
    bad = runner.invoke(app, [*args, "--format", "xml"])
    assert bad.exit_code == 2 and "--format" in bad.output and "markdown" in bad.output


def test_compare_formats(motor: Result, tmp_path) -> None:
    a = tmp_path / "a.json"
    motor.to_json(str(a))
    out = runner.invoke(app, ["compare", str(a), str(a), "--format", "csv"])
    assert out.exit_code == 0, out.output
    rows = list(csv.DictReader(io.StringIO(out.stdout)))
    assert [r["label"] for r in rows] == [f"{a} (multiple-discretizations)",
                                          f"{a} (multiple-discretizations) #2"]
    assert int(rows[0]["transmissions"]) == motor.metrics["transmissions"]
