"""Decision time of Algorithm 3.1 with a setpoint and with soft state constraints (issue 13).

1. **Setpoint.**  The two-zone plant of ``examples/two-zone-setpoints.toml`` held at y = 2
   (x_s = (4, 2), u_s = 2) under Algorithm 3.1, against the same scheme regulating the shifted
   problem to the origin from the same error x0 - x_s, in the same process and alternating
   run by run.  Both solve the same QPs at the same error states (the decisions are paired and
   checked to be the same).  A strategy steered to (x_s, u_s) does the work of one regulating
   to the origin (e = x - x_s, u = u_s + v at the packet's construction, both with x_s = u_s =
   0 about the origin); the certificate's target is the one addition.  Then the same decisions
   paired: the steered strategy, the regulating one and a second regulating one (an A/A
   comparison: the resolution of the measurement) answer each recorded state in turn, the
   order rotating.  Target: the paired median with a setpoint is no slower than without:
   ratio <= 1 to within the resolution |A/A ratio - 1| of the same measurement (two equal
   costs give a ratio on either side of 1); also reported: whether ratio <= 1 itself, and the
   median overhead per decision.
2. **Setpoint steps.**  :class:`apmpc.Tracking` with a step, against the steered scheme, on
   the decisions before the step (what the wrapper adds; reported, no target).
3. **Soft rows.**  The cart of ``examples/cart-wall-soft.toml`` from a state where the hard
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
    target = scenario_from_dict(tracked).strategy.target   # (4, 2), 2 to within rounding:
    x_s, u_s = target.x, target.u                           # the very same shifted problem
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


def answered_in_turn(answer: dict[str, tuple[object, object]],
                     states: list[tuple[float, np.ndarray]], repeats: int
                     ) -> dict[str, np.ndarray]:
    """Wall times of ``strategy.decide(t, x - shift)`` for every (name: (strategy, shift)) of
    ``answer`` at every recorded (t, x), each state answered by all in turn, the order rotating
    from repeat to repeat (so that all see the same machine load); every strategy reset at
    the start of a repeat."""
    import time
    names = list(answer)
    times: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        for strategy, _ in answer.values():
            strategy.reset()
        order = names[r % len(names):] + names[:r % len(names)]
        for t, x in states:
            for name in order:
                strategy, shift = answer[name]
                t0 = time.perf_counter()
                strategy.decide(t, x - shift)
                times[name].append(time.perf_counter() - t0)
    return {name: np.array(v) for name, v in times.items()}


def paired(repeats: int) -> dict:
    """The setpoint case decision by decision: the steered strategy and two regulating ones
    answer the same recorded states in turn (``decide(t, x)`` against ``decide(t, x - x_s)``),
    the order rotating, so all see the same machine load; the ratio of medians, the median of
    the per-decision ratios, and the same for the two regulating ones (A/A)."""
    tracked_data, regulated_data = setpoint_cases()
    a = scenario_from_dict(tracked_data)
    b, c = scenario_from_dict(regulated_data), scenario_from_dict(regulated_data)
    run = a.run()
    x_s = a.strategy.target.x
    states = [(d["t"], np.array(d["x"])) for d in run.decisions]
    times = answered_in_turn({"a": (a.strategy, 0.0), "b": (b.strategy, x_s),
                              "c": (c.strategy, x_s)}, states, repeats)
    ta, tb, tc = times["a"], times["b"], times["c"]
    sa, sb, sc = summary(ta), summary(tb), summary(tc)
    row = {"case": "setpoint, paired decisions (Algorithm 3.1, two-zone)", "with_setpoint": sa,
           "without": sb, "without_again": sc, "ratio_median": sa["median"] / sb["median"],
           "median_of_paired_ratios": float(np.median(ta / tb)),
           "aa_ratio_median": sc["median"] / sb["median"],
           "aa_median_of_paired_ratios": float(np.median(tc / tb)),
           "overhead_median_s": float(np.median(ta - tb))}
    print(f"paired: with setpoint  {ms(sa)}")
    print(f"        without        {ms(sb)}")
    print(f"        without (A/A)  {ms(sc)}")
    print(f"        ratio of medians {row['ratio_median']:.3f} (A/A "
          f"{row['aa_ratio_median']:.3f}), median paired ratio "
          f"{row['median_of_paired_ratios']:.3f} (A/A {row['aa_median_of_paired_ratios']:.3f}),"
          f" overhead {1e6 * row['overhead_median_s']:.1f} us per decision")
    return row


def steps(repeats: int) -> dict:
    """Setpoint steps: the same decisions before the first step (y = 2 up to t = 39) answered
    by :class:`apmpc.Tracking` (a step to y = 3 at t = 39) and by the steered scheme alone,
    alternately; what the wrapper adds (the segment lookup, the cap of the next report at the
    step).  No target: the ratio is reported."""
    tracked_data, _ = setpoint_cases()
    stepped = copy.deepcopy(tracked_data)
    stepped["reference"]["steps"] = [{"t": 39.0, "y": [3.0]}]
    a, w = scenario_from_dict(tracked_data), scenario_from_dict(stepped)
    states = [(d["t"], np.array(d["x"])) for d in a.run().decisions if d["t"] < 39.0]
    times = answered_in_turn({"steered": (a.strategy, 0.0), "tracking": (w.strategy, 0.0)},
                             states, repeats)
    ts, tw = times["steered"], times["tracking"]
    sw, ss = summary(tw), summary(ts)
    row = {"case": "setpoint steps (Tracking) against the steered scheme", "tracking": sw,
           "steered": ss, "ratio_median": sw["median"] / ss["median"],
           "overhead_median_s": float(np.median(tw - ts))}
    print(f"steps:  Tracking       {ms(sw)}")
    print(f"        steered scheme {ms(ss)}")
    print(f"        ratio of medians {row['ratio_median']:.3f}, overhead "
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
    rows += [pair, steps(2 * repeats)]
    # two strategies doing the same work differ by the A/A ratio's distance from 1: a ratio
    # within it is no slower to what the measurement resolves
    resolution = abs(pair["aa_ratio_median"] - 1.0)
    out = {"machine": machine(), "repeats": repeats, "rows": rows,
           "targets": {"setpoint_no_slower": pair["ratio_median"] <= 1.0 + resolution,
                       "ratio_at_most_1": pair["ratio_median"] <= 1.0,
                       "a_a_resolution": resolution,
                       "overhead_per_decision_s": pair["overhead_median_s"]}}
    print("targets:", out["targets"])
    write_results("setpoints", out)


if __name__ == "__main__":
    main()
