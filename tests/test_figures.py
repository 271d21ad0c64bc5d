"""Issue 17, figures fit for a paper: the model's names and units on every axis, the
transmission instants in a strip of their own (never over the data), legends outside the data,
PDF and SVG output chosen by the file's suffix, every row of a table in its figure, and
``[plant] state_units`` / ``input_units`` validated like the names."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_cli_newcomer import NAMED_SCENARIO, write
from typer.testing import CliRunner

import apmpc
from apmpc import plotting
from apmpc.cli import app
from apmpc.loop.ledger import Ledger
from apmpc.loop.result import Result
from apmpc.plotting import style
from apmpc.scenario.loading import load_scenario

runner = CliRunner()

#: the named scenario of the newcomer's tests, with units
UNITS_SCENARIO = NAMED_SCENARIO.replace('name = "named"', 'name = "units"').replace(
    'input_names = ["force"]\n',
    'input_names = ["force"]\nstate_units = ["m", "m/s"]\ninput_units = ["N"]\n')


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """The figures the plotting functions make, kept open instead of written."""
    figures: list[Any] = []
    monkeypatch.setattr(plotting, "_save", lambda fig, path: figures.append(fig))
    return figures


@pytest.fixture(scope="module")
def units_run(tmp_path_factory: pytest.TempPathFactory) -> Result:
    return load_scenario(write(tmp_path_factory.mktemp("units"), UNITS_SCENARIO)).run()


def _data_axes(fig: Any) -> list[Any]:
    return [ax for ax in fig.axes if ax.get_gid() == "data"]


def _strips(fig: Any) -> list[Any]:
    return [ax for ax in fig.axes if ax.get_gid() == "transmission-strip"]


def _transmission_rows(ax: Any) -> list[Any]:
    return [ln for ln in ax.get_lines() if ln.get_gid() == "transmissions"]


def _hand_unicycle(label: str, shift: float) -> Result:
    """A unicycle-shaped run (3 states, 2 inputs) without solving anything."""
    t = np.linspace(0.0, 5.0, 51)
    x = np.column_stack([-5.0 + t, -2.0 + 0.4 * t + shift, 0.3 * np.cos(t)])
    u = np.column_stack([np.ones_like(t), np.sin(t)])
    return Result(scenario="hand", strategy=label, metrics={"transmissions": 3},
                  decisions=[], t=t, x=x, u=u, report_times=[0.0, 1.5, 3.2],
                  ledger=Ledger(reports_sent=3), failures=[],
                  settings={"state_names": ["x", "y", "theta"], "input_names": ["v", "omega"],
                            "state_units": ["m", "m", "rad"],
                            "input_units": ["m/s", "rad/s"]})


# --------------------------------------------------------------------- names and units

def test_plot_run_labels_carry_the_scenarios_names_and_units(units_run: Result,
                                                             captured: list[Any],
                                                             tmp_path: Path) -> None:
    assert units_run.settings["state_units"] == ["m", "m/s"]
    plotting.plot_run(units_run, str(tmp_path / "run.png"))
    fig = captured[0]
    assert [ax.get_ylabel() for ax in _data_axes(fig)] == ["position [m]", "speed [m/s]",
                                                           "force [N]"]
    (strip,) = _strips(fig)
    assert strip.get_xlabel() == "t [s]"


def test_plot_run_from_python_uses_the_models_names_and_units(captured: list[Any],
                                                              tmp_path: Path) -> None:
    """A run made with apmpc.simulate (no scenario file) is labelled from its model."""
    plant = apmpc.spring_mass_damper()
    assert plant.state_units == ["m", "m/s"] and plant.input_units == ["N"]
    limits = apmpc.Constraints(plant.n, plant.m, u_min=-5, u_max=5)
    mpc = apmpc.PeriodicLinearMPC(plant, Q=np.eye(2), R=[[0.1]], horizon=2.0, delta=0.2,
                                  constraints=limits)
    res = apmpc.simulate(plant, mpc, x0=[1.0, 0.0], duration=1.0)
    plotting.plot_run(res, str(tmp_path / "run.png"))
    labels = [ax.get_ylabel() for ax in _data_axes(captured[0])]
    assert labels == ["position [m]", "velocity [m/s]", "force [N]"]
    # explicit names and units win over the model's
    plotting.plot_run(res, str(tmp_path / "run2.png"), state_names=["p", "v"],
                      state_units=["mm", "mm/s"])
    assert [ax.get_ylabel() for ax in _data_axes(captured[1])][:2] == ["p [mm]", "v [mm/s]"]


def test_models_carry_units_and_default_to_none() -> None:
    bare = apmpc.LinearModel([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
    assert bare.state_units is None and bare.input_units is None
    model = apmpc.LinearModel([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]],
                              state_units=["m", "m/s"], input_units=["N"])
    shifted = model.about([1.0, 0.0], [0.0])
    assert shifted.state_units == ["m", "m/s"] and shifted.input_units == ["N"]
    assert apmpc.unicycle().state_units == ["m", "m", "rad"]
    with pytest.raises(apmpc.InputError, match="state_units"):
        apmpc.LinearModel([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], state_units=["m"])


def test_contractive_set_plot_uses_names_and_units(tmp_path: Path, captured: list[Any],
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("APMPC_CACHE_DIR", str(tmp_path / "cache"))
    text = UNITS_SCENARIO.replace('strategy = "periodic"', 'strategy = "contractive-set"\n'
                                  'lambda = 0.95').replace(
        "u_max = [5.0]", "u_max = [5.0]\nx_min = [-2.0, -2.0]\nx_max = [2.0, 2.0]")
    res = runner.invoke(app, ["contractive-set", str(write(tmp_path, text)), "--plot",
                              str(tmp_path / "S.svg")])
    assert res.exit_code == 0, res.output
    ax = captured[0].axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("position [m]", "speed [m/s]")


# ------------------------------------------------------------------ transmission strip

def _assert_strip_apart(fig: Any, runs: int) -> None:
    (strip,) = _strips(fig)
    data = _data_axes(fig)
    assert data and strip not in data
    assert len(_transmission_rows(strip)) == runs
    for ax in data:                       # no transmission mark in a data axes
        assert not _transmission_rows(ax)
        assert not [ln for ln in ax.get_lines() if ln.get_marker() == "|"]
    # the strip is under the panels it shares the time axis with, and overlaps none of them
    fig.canvas.draw()
    box = strip.get_window_extent()
    timed = [ax for ax in data if strip.get_shared_x_axes().joined(strip, ax)]
    assert timed
    for ax in timed:
        other = ax.get_window_extent()
        assert box.y1 <= other.y0 + 1e-6
        assert not box.overlaps(other)


def test_transmissions_are_in_their_own_strip(units_run: Result, captured: list[Any],
                                              tmp_path: Path) -> None:
    other = Result.from_dict(units_run.to_dict(), source="copy")
    plotting.plot_comparison({"Algorithm 3.1": units_run, "Periodic (0.1)": other},
                             str(tmp_path / "c.png"))
    _assert_strip_apart(captured[0], 2)
    (strip,) = _strips(captured[0])
    tk = _transmission_rows(strip)[0].get_xdata()
    assert list(tk) == sorted(set(units_run.report_times))


def test_vehicle_path_marks_no_path(captured: list[Any], tmp_path: Path) -> None:
    runs = {"Algorithm 4.2": _hand_unicycle("a", 0.0),
            "Periodic (0.1)": _hand_unicycle("b", 0.3)}
    plotting.plot_vehicle_path(runs, str(tmp_path / "p.png"))
    fig = captured[0]
    _assert_strip_apart(fig, 2)
    path_ax = _data_axes(fig)[0]
    assert (path_ax.get_xlabel(), path_ax.get_ylabel()) == ("x [m]", "y [m]")
    assert "theta [rad]" in [ax.get_ylabel() for ax in _data_axes(fig)]


def test_legends_cover_no_data_axes(units_run: Result, captured: list[Any],
                                    tmp_path: Path) -> None:
    plotting.plot_comparison({"Algorithm 3.1": units_run, "Periodic": units_run},
                             str(tmp_path / "c.png"))
    plotting.plot_vehicle_path({"a": _hand_unicycle("a", 0.0)}, str(tmp_path / "p.png"))
    plotting.plot_series([1, 2, 3], {"Example 3.1": [3, 2, 1], "Example 3.2": [4, 3, 2]},
                         str(tmp_path / "s.png"), xlabel="M", ylabel="transmissions")
    assert len(captured) == 3
    for fig in captured:
        fig.canvas.draw()
        legends = [*fig.legends, *[ax.get_legend() for ax in fig.axes if ax.get_legend()]]
        assert legends
        for leg in legends:
            box = leg.get_window_extent()
            for ax in fig.axes:
                assert not box.overlaps(ax.get_window_extent()), ax.get_ylabel()


def test_strategy_colours_are_the_same_everywhere() -> None:
    a = style.series_styles(["Algorithm 3.1", "Periodic (0.1)"])
    b = style.series_styles(["Periodic (0.1) [printed P_f]", "Algorithm 4.2",
                             "multiple-discretizations"])
    assert a["Algorithm 3.1"][0] == b["multiple-discretizations"][0]
    assert a["Periodic (0.1)"][0] == b["Periodic (0.1) [printed P_f]"][0]
    assert len({a["Algorithm 3.1"][0], a["Periodic (0.1)"][0], b["Algorithm 4.2"][0]}) == 3
    # variants of one strategy: the same hue, other line styles and lightness
    c = style.series_styles(["Algorithm 3.1", "Algorithm 3.1 [printed P_f]",
                             "Algorithm 3.1 [delta = 0.1]"])
    assert len({c[k][1] for k in c}) == 3 and len({c[k][0] for k in c}) == 3
    assert c["Algorithm 3.1"][0] == a["Algorithm 3.1"][0]
    assert c["Algorithm 3.1 [printed P_f]"][0] == style.shade(a["Algorithm 3.1"][0],
                                                              style.SHADES[1])
    # every strategy colour is from the colour-blind-safe palette
    assert {col for _, col in style.STRATEGY_COLORS} <= set(style.OKABE_ITO.values())


# ---------------------------------------------------------------------- file formats

@pytest.mark.parametrize("suffix", [".pdf", ".svg", ".png"])
def test_the_suffix_chooses_the_format(units_run: Result, tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    plotting.plot_run(units_run, str(path))
    data = path.read_bytes()
    if suffix == ".pdf":
        assert data.startswith(b"%PDF")
    elif suffix == ".svg":
        root = ET.fromstring(data)
        assert root.tag.endswith("svg")
    else:
        assert data.startswith(b"\x89PNG")


def test_run_plot_writes_pdf_and_svg(tmp_path: Path) -> None:
    scenario = write(tmp_path, UNITS_SCENARIO)
    for suffix in ("pdf", "svg"):
        out = tmp_path / f"run.{suffix}"
        res = runner.invoke(app, ["run", str(scenario), "-q", "--plot", str(out)])
        assert res.exit_code == 0, res.output
        assert out.read_bytes().startswith(b"%PDF") if suffix == "pdf" else \
            ET.parse(out).getroot().tag.endswith("svg")


def test_reproduce_format_option(tmp_path: Path) -> None:
    plots = tmp_path / "plots"
    res = runner.invoke(app, ["reproduce", "table-3.2", "--plots", str(plots), "--format",
                              "pdf"])
    assert res.exit_code == 0, res.output
    written = sorted(p.name for p in plots.iterdir())
    assert written == ["table-3.2-rows.pdf", "table-3.2.pdf"]
    assert all(p.read_bytes().startswith(b"%PDF") for p in plots.iterdir())
    bad = runner.invoke(app, ["reproduce", "table-3.2", "--plots", str(plots), "--format",
                              "docx"])
    assert bad.exit_code == 2
    lines = [ln for ln in bad.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "--format" in lines[0] and "svg" in lines[0], bad.output


# --------------------------------------------------------------- every row of a table

def test_table_3_2_figure_has_every_row(tmp_path: Path, captured: list[Any]) -> None:
    from apmpc.thesis import TargetOptions, lookup_target
    res = lookup_target("table-3.2").run(TargetOptions(plots=tmp_path))
    rows = list(res.results)
    assert len(rows) == 4 and "Algorithm 3.1" in rows and "Periodic (0.1)" in rows
    runs_fig, rows_fig = captured
    # the runs: one line per row in every panel, one legend entry and one strip row per row
    for ax in _data_axes(runs_fig):
        assert len(ax.get_lines()) == len(rows)
    (legend,) = runs_fig.legends
    assert [t.get_text() for t in legend.get_texts()] == rows
    _assert_strip_apart(runs_fig, len(rows))
    # the table: one bar per row in each column, labelled with the rows
    ax0 = _data_axes(rows_fig)[0]
    assert [t.get_text() for t in ax0.get_yticklabels()] == rows
    for ax in _data_axes(rows_fig):
        computed = [p for p in ax.patches if p.get_facecolor()[:3] != (1.0, 1.0, 1.0)]
        assert len(computed) == len(rows)
    assert res.figures == [str(tmp_path / "table-3.2.png"),
                           str(tmp_path / "table-3.2-rows.png")]


def test_plot_table_marks_values_not_reached(captured: list[Any], tmp_path: Path) -> None:
    results = {"Algorithm 3.1": {"Convergence time": None, "Transmission instants": 12},
               "Periodic (0.1)": {"Convergence time": 13.3, "Transmission instants": 301}}
    plotting.plot_table(results, str(tmp_path / "t.png"),
                        thesis={"Algorithm 3.1": {"Convergence time": 20.1}})
    texts = [t.get_text() for ax in captured[0].axes for t in ax.texts]
    assert "not reached" in texts and "13.3" in texts and "20.1" in texts
    with pytest.raises(apmpc.InputError):
        plotting.plot_table({"row": {"other": 1}}, str(tmp_path / "u.png"))


# --------------------------------------------------------------------------- bad input

def _one_line_exit_2(res: Any, *needles: str) -> str:
    assert res.exit_code == 2, (res.exit_code, res.output)
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert "Traceback" not in res.output
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    return lines[0]


@pytest.mark.parametrize(("old", "new", "needles"), [
    ('state_units = ["m", "m/s"]', 'state_units = ["m"]',
     ("[plant] state_units", "expected 2 units")),
    ('input_units = ["N"]', 'input_units = ["N", "N"]',
     ("[plant] input_units", "expected 1 units")),
    ('state_units = ["m", "m/s"]', 'state_units = ["m", 2]',
     ("[plant] state_units", "strings")),
    ('state_units = ["m", "m/s"]', 'state_units = "m"', ("[plant] state_units",)),
], ids=["state length", "input length", "not a string", "not a list"])
def test_bad_units_exit_2_with_one_line(tmp_path: Path, old: str, new: str,
                                        needles: tuple[str, ...]) -> None:
    assert old in UNITS_SCENARIO
    path = write(tmp_path, UNITS_SCENARIO.replace(old, new))
    _one_line_exit_2(runner.invoke(app, ["run", str(path)]), str(path), *needles)


def test_preset_plants_take_the_scenarios_names_and_units(tmp_path: Path) -> None:
    plant = UNITS_SCENARIO[UNITS_SCENARIO.index("[plant]"):UNITS_SCENARIO.index("[constraints]")]
    text = UNITS_SCENARIO.replace(plant, '[plant]\nmodel = "spring-mass-damper"\n'
                                         'state_names = ["p", "v"]\n'
                                         'state_units = ["cm", "cm/s"]\n\n')
    model = load_scenario(write(tmp_path, text)).model
    assert model.state_names == ["p", "v"] and model.state_units == ["cm", "cm/s"]
    assert model.input_units == ["N"]             # the preset's own
    bad = write(tmp_path, text.replace('["cm", "cm/s"]', '["cm"]'), "bad.toml")
    _one_line_exit_2(runner.invoke(app, ["run", str(bad)]), str(bad), "[plant] state_units")


@pytest.mark.slow
def test_table_4_3_writes_its_figures_with_every_row(tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """Table 4.3 used to write no figure: now its rows' paths and its rows' values, every row
    in each (the unicycle: x-y path, states against time, transmissions in the strip)."""
    from apmpc.thesis import TargetOptions, lookup_target
    figures: list[Any] = []
    real = plotting._save

    def keep(fig: Any, path: str) -> None:
        figures.append(fig)
        real(fig, path)

    monkeypatch.setattr(plotting, "_save", keep)
    res = lookup_target("table-4.3").run(TargetOptions(plots=tmp_path, format="svg"))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table-4.3-rows.svg", "table-4.3.svg"]
    for p in tmp_path.iterdir():
        assert ET.parse(p).getroot().tag.endswith("svg")
    paths_fig, rows_fig = figures
    rows = list(res.results)
    assert [t.get_text() for t in paths_fig.legends[0].get_texts()] == rows
    _assert_strip_apart(paths_fig, len(rows))
    assert [t.get_text() for t in _data_axes(rows_fig)[0].get_yticklabels()] == rows
