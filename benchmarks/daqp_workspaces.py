"""One DAQP workspace per session, or one per worker shared by the sessions (issue 29, item 2):
what each costs a solve.

A DAQP workspace holds the problem's factorisations (M = A R^-1, R^-1: for Problem 3.1 of
Example 3.2 with 100 inputs and 400 rows, about 0.3 MiB) and the working set of its last
solve, from which the next solve starts (with its LDL factors, built up constraint by
constraint).  apmpc gives every session a workspace per QP of its own (:meth:`apmpc.ocp.
linear_qp.SampledDataQP.session`), so that a session decides bit for bit as a strategy built
anew.  A workspace shared by the sessions of a worker could still make each solve independent
of the others' only by restoring the session's own working set before every solve
(``Model.update(sense=...)``, the flags read off the multipliers of the session's previous
solve), which factorises the working set again, every time.

For each scenario the closed loop is run once, recording every QP solve of Problem 3.1 (its
data and its solution).  The solves are then replayed on DAQP workspaces set up as apmpc sets
them up, in two ways, ``--repeats`` times each: **carry** (one workspace per QP, the working
set carried over from its previous solve: what apmpc does) and **restore** (the working set
restored from the flags before each solve: what a shared workspace needs).  Reported: the
mean time per solve of each replay (median, min and max over the repeats), DAQP's
iterations, and whether every replayed solution equals the recorded one bit for bit.

Run: ``python benchmarks/daqp_workspaces.py [--repeats 10]``; results in
benchmarks/results/daqp_workspaces.json.
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import daqp
import numpy as np
from _stats import machine, summary, write_results

from apmpc.numerics import qp_backends
from apmpc.scenario.loading import load_scenario

SCENARIOS = {
    "example:cart-pendulum-self-triggered": "Algorithm 3.1, Example 3.2 (M = 30): no row active",
    "example:cart-pendulum-periodic": "periodic MPC, Example 3.2: no row active",
    "example:two-zone-setpoints": "Algorithm 3.1 with setpoints: a few rows active",
    "example:cart-wall-soft": "Algorithm 3.1 with soft state rows: many rows active",
}
ACTIVE, LOWER = 1, 2                     # DAQP's constraint flags (daqp/include/constants.h)


def record(name: str) -> tuple[dict[int, tuple[Any, ...]], list[tuple[Any, ...]]]:
    """The scenario's closed loop, with every fast-path DAQP solve recorded: the set-up data
    of each workspace, and per solve (workspace, f, lo, hi, H or None, x)."""
    setups: dict[int, tuple[Any, ...]] = {}
    solves: list[tuple[Any, ...]] = []
    original = qp_backends.DAQPSolver.resolve

    def spy(self: Any, f: Any, lo: Any, hi: Any, H: Any = None) -> Any:
        fast = self._model is not None and not (self.is_lp or self.has_bounds)
        if fast and id(self) not in setups:     # (the solver kept: its id stays its own)
            setups[id(self)] = (self._dense_H().copy(), self._dense_A().copy(), self.f.copy(),
                                self._bu.copy(), self._bl.copy(), dict(self._model.settings),
                                self)
        res = original(self, f, lo, hi, H)
        if fast:
            solves.append((id(self), f.copy(), lo.copy(), hi.copy(),
                           None if H is None else H.copy(), res.x.copy()))
        return res

    qp_backends.DAQPSolver.resolve = spy
    try:
        load_scenario(name).run()
    finally:
        qp_backends.DAQPSolver.resolve = original
    return setups, solves


def flags(lam: np.ndarray) -> np.ndarray | None:
    """The working set a solve ended with, as DAQP's flags (None: empty)."""
    if not np.count_nonzero(lam):
        return None
    out = (lam != 0).astype(np.intc)
    out[lam < 0] |= LOWER
    return out


def replay(setups: dict[int, tuple[Any, ...]], solves: list[tuple[Any, ...]], restore: bool
           ) -> tuple[float, int, bool]:
    """(seconds per solve, iterations, every x equal to the recorded one)."""
    models, cold, last = {}, {}, {}
    for key, (H, A, f, bu, bl, settings, _) in setups.items():
        m = daqp.Model()
        m.setup(H, f, A, bu, bl, np.zeros(bu.size, dtype=np.intc))
        m.settings = settings
        models[key], cold[key] = m, np.zeros(bu.size, dtype=np.intc)
    iterations, equal = 0, True
    t0 = time.perf_counter()
    for key, f, lo, hi, H, x in solves:
        kw: dict[str, Any] = {"f": f, "bupper": hi, "blower": lo}
        if H is not None:
            kw["H"] = H
        if restore:
            start = last.get(key)
            kw["sense"] = cold[key] if start is None else start
        m = models[key]
        m.update(**kw)
        xx, _, _, info = m.solve()
        if restore:
            last[key] = flags(info["lam"])
        iterations += info["iterations"]
        equal = equal and np.array_equal(xx, x)
    return (time.perf_counter() - t0) / max(len(solves), 1), iterations, equal


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    rows = {}
    for name, label in SCENARIOS.items():
        setups, solves = record(name)
        row: dict[str, Any] = {"label": label, "solves": len(solves), "workspaces": len(setups)}
        for mode in ("carry", "restore"):
            runs = [replay(setups, solves, mode == "restore") for _ in range(args.repeats)]
            row[mode] = {"per_solve": summary([r[0] for r in runs]), "iterations": runs[0][1],
                         "bit_identical_to_recorded": all(r[2] for r in runs)}
        row["restore_over_carry"] = (row["restore"]["per_solve"]["median"]
                                     / row["carry"]["per_solve"]["median"])
        rows[name] = row
        print(f"{label}: {len(solves)} solves; carry "
              f"{1e6 * row['carry']['per_solve']['median']:.1f} us, restore "
              f"{1e6 * row['restore']['per_solve']['median']:.1f} us per solve "
              f"(x{row['restore_over_carry']:.2f}); iterations {row['carry']['iterations']} "
              f"and {row['restore']['iterations']}; bit-identical to the recorded (carried) "
              f"solves: carry {row['carry']['bit_identical_to_recorded']}, restore "
              f"{row['restore']['bit_identical_to_recorded']}")
    write_results("daqp_workspaces", {"machine": machine(), "repeats": args.repeats,
                                      "scenarios": rows})


if __name__ == "__main__":
    main()
