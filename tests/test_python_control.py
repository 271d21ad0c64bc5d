"""python-control interop: a named ``control.StateSpace`` is a plant of every strategy that
takes a linear one, its state and input names reach the run's result, frame and figure, and
the run comes back to python-control as a ``TimeResponseData``."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

import apmpc
from apmpc import Constraints, InputError
from apmpc.numerics.lipschitz import lipschitz_phi

control = pytest.importorskip("control")

STATES, INPUTS, OUTPUTS = ["position", "velocity"], ["force"], ["measured position"]
Q, R = np.eye(2), [[0.1]]
X0 = [1.0, 0.5]
U = {"u_min": -5.0, "u_max": 5.0}


def _system(dt: float = 0) -> Any:
    """The spring-mass-damper (3.19) with m = k = 1, c = 0.2, named as python-control names."""
    return control.ss([[0.0, 1.0], [-1.0, -0.2]], [[0.0], [1.0]], [[1.0, 0.0]], [[0.0]], dt,
                      states=STATES, inputs=INPUTS, outputs=OUTPUTS, name="spring")


def _chapter5(sys: Any, cls: type, **rule: Any) -> apmpc.Strategy:
    cons = Constraints(2, 1, **U)
    terminal = apmpc.continuous_terminal(sys, Q, R, cons)          # Lemma 5.1's
    L_phi = lipschitz_phi(apmpc.from_control(sys), -np.ones(2), np.ones(2), norm="P",
                          P=terminal.P).value
    return cls(sys, Q, R, T0=4.0, delta=0.2, constraints=cons, terminal=terminal, alpha=0.8,
               L_phi=L_phi, **rule)


#: Every strategy that takes a linear plant, built from the StateSpace itself.
LINEAR: dict[str, Callable[[Any], apmpc.Strategy]] = {
    "periodic (Problem 3.1)": lambda s: apmpc.PeriodicLinearMPC(
        s, Q, R, horizon=2.0, delta=0.2, constraints=Constraints(2, 1, **U)),
    "periodic (Problem 4.1)": lambda s: apmpc.PeriodicNonlinearMPC(
        s, Q, R, horizon=2.0, delta=0.2, constraints=Constraints(2, 1, **U)),
    "Algorithm 3.1": lambda s: apmpc.MultipleDiscretizations(
        s, Q, R, horizon=2.0, delta=0.2, M=3, constraints=Constraints(2, 1, **U)),
    "Algorithm 3.2": lambda s: apmpc.ContractiveSetMPC(
        s, Q, R, delta=0.2, M=3, lam=0.95,
        constraints=Constraints(2, 1, x_min=[-3, -3], x_max=[3, 3], **U)),
    "Chapter 2 event-triggered": lambda s: apmpc.EventTriggeredFeedback(
        s, Q, R, constraints=Constraints(2, 1, **U)),
    "Chapter 2 self-triggered": lambda s: apmpc.SelfTriggeredFeedback(
        s, Q, R, constraints=Constraints(2, 1, **U)),
    "Algorithm 4.2": lambda s: apmpc.AdaptiveSamples(
        s, Q, R, horizon=2.0, delta=0.1, constraints=Constraints(2, 1, du_max=20.0, **U)),
    "Algorithm 5.1": lambda s: _chapter5(s, apmpc.IntermittentEventMPC),
    "Algorithm 5.2": lambda s: _chapter5(s, apmpc.SelfTriggeredVariableHorizonMPC),
}


@pytest.mark.parametrize("build", list(LINEAR.values()), ids=list(LINEAR))
def test_a_named_state_space_runs_every_linear_strategy_and_keeps_its_names(
        build: Callable[[Any], apmpc.Strategy]) -> None:
    """The strategy's plant is the StateSpace's (A, B, C), under its names; the run of the
    StateSpace itself records them, and its frame's columns are them."""
    sys = _system()
    strategy = build(sys)
    model = strategy.model
    assert isinstance(model, apmpc.LinearModel)
    assert np.array_equal(model.A, sys.A) and np.array_equal(model.B, sys.B)
    assert np.array_equal(model.C, sys.C)
    assert (model.name, model.state_names, model.input_names, model.output_names) == (
        "spring", STATES, INPUTS, OUTPUTS)
    result = apmpc.simulate(sys, strategy, X0, 2.0)
    assert result.metrics["transmissions"] >= 1
    assert result.settings["state_names"] == STATES
    assert result.settings["input_names"] == INPUTS
    assert result.names() == (STATES, INPUTS)
    frame = result.to_pandas()
    assert [*STATES, *INPUTS] == [c for c in frame.columns if c in (*STATES, *INPUTS)]
    assert np.array_equal(frame[STATES].to_numpy(), result.x)


def test_the_names_survive_json_and_label_the_figure(tmp_path: Any) -> None:
    """Saved and read back, the result keeps the StateSpace's names; the figure's axes are
    labelled with them."""
    sys = _system()
    result = apmpc.simulate(sys, apmpc.SelfTriggeredFeedback(sys, Q, R), X0, 2.0)
    again = apmpc.Result.from_json(result.to_json())
    assert again.names() == (STATES, INPUTS)
    fig = again.plot(tmp_path / "run.png")
    labels = " ".join(ax.get_ylabel() + " " + " ".join(t.get_text() for t in
                                                        ax.get_legend().get_texts())
                      if ax.get_legend() else ax.get_ylabel() for ax in fig.axes)
    for name in (*STATES, *INPUTS):
        assert name in labels, (name, labels)
    assert (tmp_path / "run.png").stat().st_size > 0


def test_the_run_goes_back_to_python_control() -> None:
    """Result.to_control_timeresponse is python-control's TimeResponseData of the run: the
    same samples, the StateSpace's labels; from it python-control's own simulation of the
    closed loop's inputs reproduces the states (the exact propagation of the plant)."""
    sys = _system()
    strategy = apmpc.PeriodicLinearMPC(sys, Q, R, horizon=2.0, delta=0.2,
                                       constraints=Constraints(2, 1, **U))
    result = apmpc.simulate(sys, strategy, X0, 2.0)
    resp = result.to_control_timeresponse()
    assert isinstance(resp, control.TimeResponseData)
    assert resp.state_labels == STATES and resp.input_labels == INPUTS
    assert np.array_equal(resp.time, result.t)
    assert np.array_equal(np.asarray(resp.states), result.x.T)
    assert np.array_equal(np.atleast_2d(resp.inputs), result.u.T)
    # the plant under the recorded (piecewise-constant) input, simulated by python-control
    # on a grid fine enough for its linear interpolation of u to be the hold
    t_fine = np.linspace(0.0, 0.2, 2001)
    u_fine = np.full(t_fine.size, result.u[0, 0])
    back = control.forced_response(sys, t_fine, u_fine, X0, return_x=True)
    j = int(np.argmin(np.abs(result.t - 0.2)))
    assert np.allclose(back.states[:, -1], result.x[j], atol=1e-6)


def test_from_control_and_the_errors_name_what_to_do() -> None:
    """from_control keeps the names; a discrete-time system is refused by the model layer and
    by each strategy with a message saying which needs the continuous plant; a direct
    feedthrough needs C; something else is no plant."""
    model = apmpc.from_control(_system())
    assert (model.state_names, model.input_names, model.output_names) == (
        STATES, INPUTS, OUTPUTS)
    assert apmpc.from_control(_system(), name="other").name == "other"
    unnamed = apmpc.from_control(control.ss([[0.0, 1.0], [-1.0, -0.2]], [[0.0], [1.0]],
                                            [[1.0, 0.0]], [[0.0]]))
    assert unnamed.name == "linear"                   # python-control's "sys[N]" is not kept
    with pytest.raises(InputError, match="discrete-time") as info:
        apmpc.SelfTriggeredFeedback(_system(dt=0.1), Q, R)
    assert info.value.key == "model" and "self-triggered-feedback" in str(info.value)
    with pytest.raises(InputError, match=r"Algorithm 4\.2 needs the continuous-time"):
        apmpc.AdaptiveSamples(_system(dt=0.1), Q, R, horizon=2.0, delta=0.1,
                              constraints=Constraints(2, 1, du_max=1.0))
    with pytest.raises(InputError, match="discrete-time") as info:
        apmpc.from_control(_system(dt=0.1))
    assert info.value.key == "A"
    feedthrough = control.ss(_system().A, _system().B, [[1.0, 0.0]], [[0.5]])
    with pytest.raises(InputError, match="feedthrough") as info:
        apmpc.from_control(feedthrough)
    assert info.value.key == "D"
    assert apmpc.from_control(feedthrough, C=[[1.0, 0.0]]).p == 1
    with pytest.raises(InputError, match="StateSpace") as info:
        apmpc.EventTriggeredFeedback("plant", Q, R)
    assert info.value.key == "model"
