"""Decision time of Algorithm 3.1 with a setpoint and with soft state constraints (issue 13).

1. **Setpoint.**  The two-zone plant of ``examples/two-zone-setpoints.toml`` held at y = 2
   (x_s = (4, 2), u_s = 2) under Algorithm 3.1, against the same scheme regulating the shifted
   problem to the origin from the same error x0 - x_s, in the same process and alternating
   run by run.  Both solve the same QPs at the same error states (the decisions are paired and
   checked to be the same); the difference is what tracking adds per decision: the segment
   lookup, e = x - x_s, and the packet's translation to plant coordinates.  Then the same
   decisions paired: the two strategies answer each recorded state alternately.  Target: the
   paired median with a setpoint is no slower than without (ratio <= 1); also reported:
   whether the ratio lies within the spread (p90 / median), and the median overhead.
2. **Soft rows.**  The cart of ``examples/cart-wall-soft.toml`` from a state where the hard
   problem is feasible, with the position limit hard and soft: the soft QP has N_i slacks more
   per pattern.  No target: the ratio is reported.

Run: ``python benchmarks/setpoints.py [--quick]``; results in benchmarks/results/setpoints.json.
"""

from __future__ import annotations

import argparse
import copy
import tomllib

import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import scenario_from_dict
from apmpc.scenario.loading import EXAMPLES_DIR


def _decisions(data: dict) -> tuple[list[float], list[float]]:
    res = scenario_from_dict(data).run()
    return ([d["decision_time"] for d in res.decisions],
            [d["certificate"]["pattern"] for d in res.decisions])


def setpoint_cases() -> tuple[dict, dict]:
    data = tomllib.loads((EXAMPLES_DIR / "two-zone-setpoints.toml").read_text())
    data["reference"] = {"y": [2.0]}                 # one setpoint: the decisions pair up
    data["simulation"] = {"x0": [0.0, 0.0], "duration": 40.0, "convergence_radius": 0.01}
    tracked = copy.deepcopy(data)
    regulated = copy.deepcopy(data)
    regulated.pop("reference")
    x_s, u_s = np.array([4.0, 2.0]), np.array([2.0])
    c = regulated["constraints"]
    regulated["constraints"] = {"u_min": (np.array(c["u_min"]) - u_s).tolist(),
                                "u_max": (np.array(c["u_max"]) - u_s).tolist(),
                                "x_min": (np.array(c["x_min"]) - x_s).tolist(),
                                "x_max": (np.array(c["x_max"]) - x_s).tolist()}
    regulated["simulation"]["x0"] = (-x_s).tolist()
    return tracked, regulated


def soft_cases() -> tuple[dict, dict]:
    data = tomllib.loads((EXAMPLES_DIR / "cart-wall-soft.toml").read_text())
    data["simulation"]["x0"] = [0.0, 1.0]              # the hard problem is feasible here
    hard = copy.deepcopy(data)
    hard["constraints"].pop("soft")
    return data, hard


def compare(name: str, a: dict, b: dict, repeats: int, labels: tuple[str, str]) -> dict:
    ta: list[float] = []
    tb: list[float] = []
    same = True
    for _ in range(repeats):                           # alternate: the same machine load
        xa, pa = _decisions(a)
        xb, pb = _decisions(b)
        ta += xa
        tb += xb
        same &= pa == pb
    sa, sb = summary(ta), summary(tb)
    row = {"case": name, labels[0]: sa, labels[1]: sb,
           "ratio_median": sa["median"] / sb["median"], "same_patterns": same}
    print(f"{name}: {labels[0]} {ms(sa)}")
    print(f"{' ' * len(name)}  {labels[1]} {ms(sb)}")
    print(f"{' ' * len(name)}  ratio of medians {row['ratio_median']:.3f}; same patterns "
          f"{same}")
    return row


def paired(repeats: int) -> dict:
    """The setpoint case decision by decision: the tracked strategy and the regulating one
    answer the same recorded states alternately (``decide(t, x)`` against ``decide(t, x -
    x_s)``), so both see the same machine load; the ratio of medians and the median of the
    per-decision ratios."""
    import time
    tracked_data, regulated_data = setpoint_cases()
    a, b = scenario_from_dict(tracked_data), scenario_from_dict(regulated_data)
    run = a.run()
    x_s = a.strategy.segments[0].x_s
    states = [(d["t"], np.array(d["x"])) for d in run.decisions]
    ta, tb = [], []

    def timed(strategy: object, t: float, x: np.ndarray) -> float:
        t0 = time.perf_counter()
        strategy.decide(t, x)
        return time.perf_counter() - t0

    for r in range(repeats):
        a.strategy.reset()
        b.strategy.reset()
        for t, x in states:
            if r % 2:                                  # either goes first, half the time
                tb.append(timed(b.strategy, t, x - x_s))
                ta.append(timed(a.strategy, t, x))
            else:
                ta.append(timed(a.strategy, t, x))
                tb.append(timed(b.strategy, t, x - x_s))
    sa, sb = summary(ta), summary(tb)
    ratios = np.array(ta) / np.array(tb)
    row = {"case": "setpoint, paired decisions (Algorithm 3.1, two-zone)", "with_setpoint": sa,
           "without": sb, "ratio_median": sa["median"] / sb["median"],
           "median_of_paired_ratios": float(np.median(ratios)),
           "overhead_median_s": float(np.median(np.array(ta) - np.array(tb)))}
    print(f"paired: with setpoint {ms(sa)}")
    print(f"        without      {ms(sb)}")
    print(f"        ratio of medians {row['ratio_median']:.3f}, median paired ratio "
          f"{row['median_of_paired_ratios']:.3f}, overhead "
          f"{1e6 * row['overhead_median_s']:.1f} us per decision")
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats instead of 15")
    args = ap.parse_args()
    repeats = 3 if args.quick else 15
    for case in (*setpoint_cases(), *soft_cases()):   # warm-up: imports, first builds
        _decisions(case)
    rows = [compare("setpoint (Algorithm 3.1, two-zone)", *setpoint_cases(), repeats,
                    ("with_setpoint", "without")),
            compare("soft rows (Algorithm 3.1, cart-wall)", *soft_cases(), repeats,
                    ("soft", "hard"))]
    pair = paired(2 * repeats)
    rows.append(pair)
    spread = pair["without"]["p90"] / pair["without"]["median"]
    out = {"machine": machine(), "repeats": repeats, "rows": rows,
           "targets": {"setpoint_no_slower": pair["ratio_median"] <= 1.0,
                       "setpoint_within_the_spread": pair["ratio_median"] <= spread,
                       "overhead_per_decision_s": pair["overhead_median_s"]}}
    print("targets:", out["targets"])
    write_results("setpoints", out)


if __name__ == "__main__":
    main()
