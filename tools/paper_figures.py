"""Write the three figures apmpc would put in a paper, as PDF (vector, fonts embedded) and PNG:

- ``paper-table-3.2``: the runs of Table 3.2 (Example 3.2, the cart-pendulum with l = 2):
  Algorithm 3.1 and periodic MPC, each with the sampled-data LQR P_f and with the printed P_f
  (3.22); the four states and the force, with the transmission instants in a strip under them;
- ``paper-fig-3.11``: the lambda-contractive sets of Example 3.3 (Fig. 3.11) for lambda = 1,
  0.9, 0.8 inside X;
- ``paper-unicycle-path``: the unicycle of Example 4.2 under Algorithm 4.2 and periodic MPC
  (delta = 0.1): its path in the plane, its states against time and the transmission instants.

Every axis carries the model's state names and units (``apmpc.models.plants``), time is
"t [s]", the transmission marks are in their own strip (none is drawn over a curve), and the
legends are under the axes.  The figures have no title (the caption says it).

Usage::

    .venv/bin/python tools/paper_figures.py                 # into docs/figures/
    .venv/bin/python tools/paper_figures.py --out /tmp/figs --formats pdf png svg
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path

from apmpc.models import spring_mass_damper
from apmpc.numerics.discretization import zoh
from apmpc.plotting import plot_comparison, plot_sets, plot_vehicle_path, style
from apmpc.scenario.loading import scenario_from_dict
from apmpc.scenario.thesis_examples import ALG_4_2_EX_4_2, example
from apmpc.sets import Polytope
from apmpc.sets.contractive import lambda_contractive_set
from apmpc.thesis import TargetOptions, lookup_target

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "docs" / "figures"


def table_3_2(paths: Sequence[Path]) -> None:
    """Every run of Table 3.2 (the target's four rows) overlaid."""
    res = lookup_target("table-3.2").run(TargetOptions())
    runs = {label.replace("[printed P_f]", "(printed $P_f$)"): run
            for label, run in res.runs.items()}
    for path in paths:
        plot_comparison(runs, str(path), width=style.TWO_COLUMN, panel_height=0.8)


def fig_3_11(paths: Sequence[Path]) -> None:
    """The lambda-contractive sets of Example 3.3 (cached on disk after the first run)."""
    plant = spring_mass_damper()
    A, B = zoh(plant.A, plant.B, 0.2)
    X = Polytope.from_bounds([-4.0, -4.0], [4.0, 4.0])
    U = Polytope.from_bounds([-2.0], [2.0])
    sets = {lam: lambda_contractive_set(A, B, X, U, lam, delta=0.2) for lam in (1.0, 0.9, 0.8)}
    for path in paths:
        plot_sets({rf"$S$ ($\lambda$ = {lam:g})": cs.S for lam, cs in sets.items()}, str(path),
                  outer=X, outer_label="$X$", state_names=plant.state_names,
                  state_units=plant.state_units)


def unicycle_path(paths: Sequence[Path]) -> None:
    """Example 4.2: Algorithm 4.2 (Table 4.2's first row) and periodic MPC every 0.1."""
    alg = scenario_from_dict(example("example-4.2", ALG_4_2_EX_4_2),
                             source="<example-4.2>").run()
    periodic = scenario_from_dict(example("example-4.2"), source="<example-4.2>").run()
    for path in paths:
        plot_vehicle_path({"Algorithm 4.2": alg, "Periodic (0.1)": periodic}, str(path),
                          state_names=["x", "y", r"$\theta$"])


FIGURES = {"paper-table-3.2": table_3_2, "paper-fig-3.11": fig_3_11,
           "paper-unicycle-path": unicycle_path}


def main(argv: Sequence[str] | None = None) -> int:
    """Write the figures; the exit status is 0 when all were written."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory")
    parser.add_argument("--formats", nargs="+", default=["pdf", "png"],
                        choices=list(style.FORMATS), help="file formats (default pdf png)")
    parser.add_argument("--only", nargs="+", choices=list(FIGURES), help="some figures only")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    for name in args.only or FIGURES:
        t0 = time.perf_counter()
        paths = [args.out / f"{name}.{fmt}" for fmt in args.formats]
        FIGURES[name](paths)
        print(f"{name}: {', '.join(str(p) for p in paths)} ({time.perf_counter() - t0:.1f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
