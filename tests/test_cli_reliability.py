"""Issue 18 (reliability), the command line: Ctrl-C and SIGTERM stop a run or a reproduction at
once (exit 130, nothing written that could pass for a result), every output path is checked
before the computation starts, a failing figure does not lose the JSON, non-finite numbers
have one JSON encoding, and ill-typed or out-of-range scenario values (property-based, over
example scenarios) give exit 2 with one line and no traceback."""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from _probe import probe_scenario
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from apmpc import thesis
from apmpc._json import dumps, sanitize
from apmpc.cli import app
from apmpc.strategies.periodic import PeriodicLinearMPC

runner = CliRunner()
ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "src" / "apmpc" / "examples"

SCENARIO = probe_scenario(4.0)


@pytest.fixture
def good(tmp_path: Path) -> Path:
    p = tmp_path / "good.toml"
    p.write_text(SCENARIO, encoding="utf-8")
    return p


def one_error_line(res) -> str:
    lines = [ln for ln in res.output.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, res.output
    assert lines[0].startswith("error: "), lines[0]
    assert "Traceback" not in res.output
    return lines[0]


# --- Ctrl-C and SIGTERM -----------------------------------------------------------------------

def _signal_at_decision(monkeypatch: pytest.MonkeyPatch, signum: int, at: int) -> list[float]:
    """PeriodicLinearMPC.decide sends ``signum`` to this process at its ``at``-th call."""
    original = PeriodicLinearMPC.decide
    calls: list[float] = []

    def decide(self, t, x):
        calls.append(t)
        if len(calls) == at:
            os.kill(os.getpid(), signum)
        return original(self, t, x)

    monkeypatch.setattr(PeriodicLinearMPC, "decide", decide)
    return calls


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_keeps_the_partial_trajectory_and_exits_128_plus_signal(
        good: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, signum: int) -> None:
    _signal_at_decision(monkeypatch, signum, at=4)
    out, fig = tmp_path / "r.json", tmp_path / "r.png"
    before = signal.getsignal(signal.SIGINT)
    res = runner.invoke(app, ["run", str(good), "-q", "--json", str(out), "--plot", str(fig)])
    assert res.exit_code == 128 + signum, (res.output, res.exception)
    assert "interrupted" in res.output and "completed = false" in res.output
    data = json.loads(out.read_text(encoding="utf-8"))
    assert data["completed"] is False
    assert 0.0 < data["trajectory"]["t"][-1] < 4.0
    assert any("interrupted" in f["reason"] for f in data["failures"])
    assert not fig.exists()                 # a figure would not say that it is partial
    assert signal.getsignal(signal.SIGINT) is before


def _fake_target(calls: list[str]) -> thesis.Target:
    """A target of two runs; the first one is interrupted (SIGINT) at its third decision."""
    from apmpc.thesis.common import run_table

    def run(opts: thesis.TargetOptions) -> thesis.TargetResult:
        runs = {}
        for i, label in enumerate(("first", "second")):
            calls.append(label)
            table = tomllib.loads(SCENARIO)
            table["name"] = f"interrupt-probe-{label}-{time.monotonic_ns()}"
            table["simulation"]["duration"] = 4.0 + i
            runs[label] = run_table(table, opts, label)
        return thesis.TargetResult(target="fake", title="fake", kind="table",
                                   results={k: {"n": 1} for k in runs}, thesis={},
                                   runs=runs)

    return thesis.Target("fake", "fake", run)


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_reproduce_stops_at_once_and_writes_nothing(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, signum: int) -> None:
    _signal_at_decision(monkeypatch, signum, at=3)
    calls: list[str] = []
    monkeypatch.setattr(thesis, "lookup_target", lambda name: _fake_target(calls))
    out, runs = tmp_path / "r.json", tmp_path / "runs"
    res = runner.invoke(app, ["reproduce", "fake", "--json", str(out), "--runs", str(runs)])
    assert res.exit_code == 128 + signum, (res.output, res.exception)
    assert calls == ["first"]               # the target did not go on to its next run
    assert not out.exists()
    assert list(runs.iterdir()) == []
    assert "--json not written" in res.output


def test_ctrl_c_stops_a_real_reproduction(tmp_path: Path) -> None:
    """End to end, in a subprocess: SIGINT during `apmpc reproduce` (a figure of many runs)
    ends it with exit 130, a one-line message and no JSON (it does not go on to the next
    run and finish the target)."""
    out = tmp_path / "r.json"
    env = {**os.environ, "APMPC_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "apmpc", "reproduce", "fig-3.6", "--json",
                             str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env, cwd=tmp_path)
    assert proc.stderr is not None
    try:
        line = proc.stderr.readline()            # "  running ..." once the first run starts
        assert "running" in line, line
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=300)     # bounded; the whole target takes longer
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "interrupted" in err
    assert not out.exists()


# --- output paths -------------------------------------------------------------------------------

@pytest.fixture
def no_computation(monkeypatch: pytest.MonkeyPatch) -> None:
    """Fail the test if a run or a target starts computing."""
    def boom(*a: Any, **k: Any) -> None:
        raise AssertionError("the computation started before the output paths were checked")
    monkeypatch.setattr("apmpc.scenario.loading.Scenario.run", boom)
    monkeypatch.setattr("apmpc.scenario.loading.contractive_set_of", boom)


@pytest.mark.parametrize("option,value,fragment", [
    ("--json", "/proc/apmpc-result.json", "cannot write"),
    ("--json", "{tmp}", "is a directory"),
    ("--json", "", "empty path"),
    ("--json", "{tmp}/missing/r.json", "does not exist"),
    ("--json", "/proc/self/status", "cannot write"),
    ("--plot", "{tmp}/out.badext", "figure format"),
    ("--plot", "{tmp}/out", "figure format"),
    ("--plot", "/proc/apmpc.png", "cannot write"),
    ("--plot", "{tmp}", "figure format"),
], ids=["read-only place", "directory", "empty", "missing directory", "proc file",
        "bad extension", "no extension", "plot read-only", "plot directory"])
def test_run_checks_outputs_before_computing(good: Path, tmp_path: Path, no_computation: None,
                                             option: str, value: str, fragment: str) -> None:
    value = value.format(tmp=tmp_path)
    res = runner.invoke(app, ["run", str(good), "-q", option, value])
    assert res.exit_code == 2, (res.output, res.exception)
    line = one_error_line(res)
    assert option in line and fragment in line, line


def test_read_only_directory(good: Path, tmp_path: Path, no_computation: None) -> None:
    if os.geteuid() == 0:
        pytest.skip("root writes into read-only directories")
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        res = runner.invoke(app, ["run", str(good), "-q", "--json", str(ro / "r.json")])
        assert res.exit_code == 2 and "--json" in one_error_line(res)
    finally:
        ro.chmod(0o700)


def test_checking_an_output_leaves_no_file_behind(good: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", str(good), "-q", "--json", str(out), "--plot",
                              str(tmp_path / "r.svg")])
    assert res.exit_code == 0, res.output
    assert json.loads(out.read_text(encoding="utf-8"))["completed"] is True
    assert sorted(p.name for p in tmp_path.iterdir()) == ["good.toml", "r.json", "r.svg"]
    bad = tmp_path / "s.json"
    res = runner.invoke(app, ["run", str(tmp_path / "nope.toml"), "--json", str(bad)])
    assert res.exit_code == 2 and not bad.exists()


@pytest.mark.parametrize("args,option", [
    (["--json", "/proc/r.json"], "--json"),
    (["--json", "{tmp}"], "--json"),
    (["--runs", "/proc/runs"], "--runs"),
    (["--plots", "/proc/plots"], "--plots"),
    (["--runs", "{tmp}/file"], "--runs"),
])
def test_reproduce_checks_outputs_before_computing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   args: list[str], option: str) -> None:
    (tmp_path / "file").write_text("x", encoding="utf-8")
    calls: list[str] = []
    monkeypatch.setattr(thesis, "lookup_target", lambda name: _fake_target(calls))
    res = runner.invoke(app, ["reproduce", "fake", *[a.format(tmp=tmp_path) for a in args]])
    assert res.exit_code == 2, res.output
    assert option in one_error_line(res)
    assert calls == []


@pytest.mark.parametrize("args,option", [
    (["--json", "/proc/S.json"], "--json"),
    (["--plot", "{tmp}/S.nope"], "--plot"),
])
def test_contractive_set_checks_outputs_before_computing(tmp_path: Path, no_computation: None,
                                                         args: list[str], option: str) -> None:
    res = runner.invoke(app, ["contractive-set", str(EXAMPLES / "unstable-contractive-set.toml"),
                              *[a.format(tmp=tmp_path) for a in args]])
    assert res.exit_code == 2, res.output
    assert option in one_error_line(res)


def test_a_failing_plot_does_not_lose_the_json(good: Path, tmp_path: Path,
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(*a: Any, **k: Any) -> None:
        raise RuntimeError("the renderer died")
    monkeypatch.setattr("apmpc.plotting.plot_run", broken)
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", str(good), "-q", "--json", str(out), "--plot",
                              str(tmp_path / "r.png")])
    assert res.exit_code == 1, res.output
    assert "--plot" in res.output and "the renderer died" in res.output
    assert "Traceback" not in res.output
    assert json.loads(out.read_text(encoding="utf-8"))["completed"] is True


BELOW_A_FILE = [
    ("plots is a file", ["reproduce", "fake", "--plots", "{afile}"]),
    ("plots", ["reproduce", "fake", "--plots", "{afile}/figures"]),
    ("runs", ["reproduce", "fake", "--runs", "{afile}/a/b"]),
    ("reproduce json", ["reproduce", "fake", "--json", "{afile}/r.json"]),
    ("run json", ["run", "{good}", "--json", "{afile}/r.json"]),
    ("run plot", ["run", "{good}", "--plot", "{afile}/r.png"]),
    ("contractive-set json", ["contractive-set", "{good}", "--json", "{afile}/S.json"]),
    ("controller key-file", ["controller", "{good}", "--key-file", "{afile}/key"]),
    ("controller key-dir", ["controller", "{good}", "--key-dir", "{afile}/keys"]),
    ("controller log", ["controller", "{good}", "--key-file", "{key}", "--log",
                        "{afile}/c.jsonl"]),
    ("plant key-file", ["plant", "{good}", "--controller", "127.0.0.1:9", "--key-file",
                        "{afile}/key"]),
    ("plant log", ["plant", "{good}", "--controller", "127.0.0.1:9", "--key-file", "{key}",
                   "--log", "{afile}/p.jsonl"]),
    ("loadgen key-dir", ["loadgen", "{good}", "--controller", "127.0.0.1:9", "--key-dir",
                         "{afile}/keys"]),
    ("loadgen key-file", ["loadgen", "{good}", "--controller", "127.0.0.1:9", "--key-file",
                          "{afile}/key"]),
    ("controller-log", ["summarize", "--sessions", "--controller-log", "{afile}/c.jsonl"]),
]


@pytest.mark.parametrize("args", [b[1] for b in BELOW_A_FILE], ids=[b[0] for b in BELOW_A_FILE])
def test_a_path_option_below_a_file_names_the_option_and_the_file(
        good: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, no_computation: None,
        args: list[str]) -> None:
    """`--plots afile` and `--runs afile/x` used to say "Not a directory" (or show a
    traceback): every path option, to write or to read, whose path is below a file (or, for a
    directory, is one) is one line naming the option and the file, exit 2, before anything
    runs."""
    from apmpc.net import new_key_file
    afile = tmp_path / "afile"
    afile.write_text("x", encoding="utf-8")
    key = new_key_file(tmp_path / "key")
    calls: list[str] = []
    monkeypatch.setattr(thesis, "lookup_target", lambda name: _fake_target(calls))
    args = [a.format(afile=afile, good=good, key=key) for a in args]
    option = next(a for a in args if a.startswith("--") and "afile" in args[args.index(a) + 1])
    line = one_error_line(runner.invoke(app, args))
    assert line == f"error: {option}: {str(afile)!r} is a file, not a directory", line
    assert calls == [] and sorted(p.name for p in tmp_path.iterdir()) == [
        "afile", "good.toml", "key"]


# --- JSON encoding of non-finite numbers ---------------------------------------------------------

def test_non_finite_numbers_are_written_as_null() -> None:
    obj = {"a": math.nan, "b": [math.inf, 1.5, -math.inf], "c": np.float64("nan"),
           "d": np.array([1.0, np.inf]), "e": (np.float32(2.0), np.int64(3))}
    assert json.loads(dumps(obj)) == {"a": None, "b": [None, 1.5, None], "c": None,
                                      "d": [1.0, None], "e": [2.0, 3]}
    assert sanitize(np.float64("inf")) is None


def test_run_json_with_non_finite_values(good: Path, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from apmpc.loop.result import Result
    original = Result.to_dict

    def to_dict(self: Result) -> dict:
        d = original(self)
        d["metrics"]["cost"] = math.inf
        d["trajectory"]["x"][-1][0] = math.nan
        return d

    monkeypatch.setattr(Result, "to_dict", to_dict)
    out = tmp_path / "r.json"
    res = runner.invoke(app, ["run", str(good), "-q", "--json", str(out)])
    assert res.exit_code == 0, res.output
    text = out.read_text(encoding="utf-8")
    assert "NaN" not in text and "Infinity" not in text
    data = json.loads(text)
    assert data["metrics"]["cost"] is None and data["trajectory"]["x"][-1][0] is None


# --- property-based: ill-typed and out-of-range values in example scenarios -----------------

FUZZED = ["spring-mass-damper-periodic.toml", "unstable-contractive-set.toml",
          "cart-pendulum-lossy.toml", "spring-mass-damper-event-triggered.toml",
          "vanderpol-variable-horizon.toml"]
BOOLEAN_KEYS = {"verify", "input_affine", "allow_large", "adaptive_K_u"}
FREE_TEXT_KEYS = {"name", "description"}
NAME_KEYS = {"state_names", "input_names", "state_units", "input_units"}


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}"
                               for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict[str, Any]) -> str:
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for sec, table in data.items():
        if isinstance(table, dict):
            lines.append(f"[{sec}]")
            lines += [f"{json.dumps(str(k))} = {_toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def _leaves(obj: Any, path: tuple) -> list[tuple]:
    """Paths to every value (and to every element of arrays) under a section."""
    out = [path]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _leaves(v, (*path, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _leaves(v, (*path, i))
    return out


def _targets(data: dict[str, Any]) -> list[tuple]:
    paths = []
    for sec, table in data.items():
        if isinstance(table, dict):
            for key, v in table.items():
                if key in FREE_TEXT_KEYS or (sec == "plant" and key in ("dynamics",)):
                    continue
                paths += _leaves(v, (sec, key))
    return paths


def _set(data: dict[str, Any], path: tuple, value: Any) -> dict[str, Any]:
    data = json.loads(json.dumps(data))
    node = data
    for p in path[:-1]:
        node = node[p]
    node[path[-1]] = value
    return data


_text = st.text(alphabet="abcxyz-_ 0123456789.", min_size=0, max_size=8)
_huge = st.floats(min_value=1e101, max_value=1e300) | st.floats(min_value=-1e300,
                                                                  max_value=-1e101)
_tiny = st.floats(min_value=5e-324, max_value=1e-310)
_bad_value = st.one_of(
    _text,
    _huge,
    _tiny,
    st.just(math.nan),
    st.just(math.inf),
    st.just(-math.inf),
    st.booleans(),
    st.lists(_text, min_size=1, max_size=3),
    st.dictionaries(st.sampled_from(["zz", "H", "h", "qq"]), st.integers(0, 3), min_size=1,
                    max_size=2).filter(lambda d: set(d) != {"H", "h"}),
    st.integers(min_value=10**101, max_value=10**120),
)


def _is_bad(path: tuple, value: Any, original: Any) -> bool:
    """Whether ``value`` at ``path`` is certainly invalid (the generator draws a few values
    that are valid for particular keys: those are skipped)."""
    key = next((p for p in reversed(path) if isinstance(p, str)), "")
    if isinstance(value, bool) and key in BOOLEAN_KEYS:
        return False
    if (isinstance(value, list) and key in NAME_KEYS) or (
            isinstance(value, str) and NAME_KEYS & set(p for p in path if isinstance(p, str))):
        return False
    if isinstance(value, str) and isinstance(original, str) and value == original:
        return False
    return not (isinstance(value, str) and key == "norm" and value in ("2", "inf", "P"))


@pytest.mark.parametrize("example", FUZZED)
@settings(max_examples=int(os.environ.get("APMPC_FUZZ_EXAMPLES", "30")), deadline=None,
          derandomize=os.environ.get("APMPC_FUZZ_EXAMPLES") is None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(data=st.data())
def test_ill_typed_and_out_of_range_values_exit_2(example: str, data: st.DataObject) -> None:
    base = tomllib.loads((EXAMPLES / example).read_text(encoding="utf-8"))
    path = data.draw(st.sampled_from(_targets(base)), label="path")
    original: Any = base
    for p in path:
        original = original[p]
    value = data.draw(_bad_value, label="value")
    if not _is_bad(path, value, original):
        return
    with tempfile.TemporaryDirectory() as tmp:
        for py in EXAMPLES.glob("*.py"):
            shutil.copy(py, tmp)
        f = Path(tmp) / example
        f.write_text(to_toml(_set(base, path, value)), encoding="utf-8")
        res = runner.invoke(app, ["run", str(f), "-q"])
        assert res.exit_code == 2, (path, value, res.exit_code, res.output, res.exception)
        line = one_error_line(res)
        assert str(f) in line, line
