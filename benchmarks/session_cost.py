"""What one more plant session costs the controller (issue 29, item 2): build time and memory.

For each linear scheme the scenario is loaded and its closed loop run once (the reports
``(t_k, x_k)`` every session then replays).  Then, in a fresh subprocess per measurement:

* **rebuild** (before issue 29): every session's strategy built anew from the scenario's
  table, ``scenario_from_dict(deepcopy(data))`` -- what ``fresh_strategy`` did;
* **session** (after): ``Strategy.session()`` of the scenario's strategy, sharing its
  matrices and set-ups, with per-session state and solver workspaces of its own (the DAQP
  workspace of a pattern of Problem 3.1 is set up at the session's first solve of it).

Reported per session: the build time (median, p10, p90), and the growth of the process's
resident set (psutil RSS) per session right after the builds, after each session's first
decision, and after each replayed the whole run (the workspaces a session sets up as it goes).
Targets: a new session under 1 ms and under 0.5 MiB.

``--baseline SRC`` also measures the rebuild on another source tree (e.g. ``git archive HEAD
src`` of the commit before, unpacked), in a subprocess with ``PYTHONPATH=SRC``.

Run: ``python benchmarks/session_cost.py [--quick] [--baseline SRC]``; results in
benchmarks/results/session_cost.json.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import subprocess
import sys
import time

import numpy as np
import psutil
from _stats import machine, ms, summary, write_results

SCENARIOS = {
    "algorithm-3.1 (Example 3.2, M = 30)": (
        "thesis:example-3.2", {"controller.strategy": "multiple-discretizations",
                               "controller.M": 30}),
    "periodic (Example 3.2)": ("thesis:example-3.2", {}),
    "algorithm-3.2 (Example 3.3, M = 10)": ("thesis:example-3.3", {}),
    "self-triggered feedback": ("example:spring-mass-damper-self-triggered", {}),
}
MIB = 2.0 ** 20


def measure(key: str, mode: str, count: int) -> dict[str, object]:
    """Build ``count`` strategies for new sessions of one scenario (``mode`` rebuild or
    session) and replay the scenario's run on each; times and RSS growth per session."""
    from apmpc.scenario.loading import load_scenario, scenario_from_dict
    name, overrides = SCENARIOS[key]
    scenario = load_scenario(name, overrides=dict(overrides))
    run = scenario.run()
    reports = [(d["t"], np.array(d["x"], float)) for d in run.decisions]
    template = scenario.strategy
    process = psutil.Process()
    rss0 = process.memory_info().rss
    times, strategies = [], []
    for _ in range(count):
        t0 = time.perf_counter()
        if mode == "session":
            strategy = template.session()
        else:
            strategy = scenario_from_dict(copy.deepcopy(scenario.data),
                                          source=scenario.source).strategy
        times.append(time.perf_counter() - t0)
        strategies.append(strategy)
    rss_built = process.memory_info().rss
    for strategy in strategies:
        strategy.decide(*reports[0])
    rss_first = process.memory_info().rss
    for strategy in strategies:
        for t, x in reports[1:]:
            strategy.decide(t, x)
    rss_run = process.memory_info().rss
    return {"sessions": count, "decisions_per_session": len(reports), "build": summary(times),
            "rss_per_session_mib": {"built": (rss_built - rss0) / count / MIB,
                                    "after_first_decision": (rss_first - rss0) / count / MIB,
                                    "after_run": (rss_run - rss0) / count / MIB}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer sessions")
    parser.add_argument("--baseline", metavar="SRC", help="also rebuild with this source tree")
    parser.add_argument("--one", nargs=3, metavar=("KEY", "MODE", "COUNT"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        key, mode, count = args.one
        print(json.dumps(measure(key, mode, int(count))))
        return
    counts = {"rebuild": 2 if args.quick else 6, "session": 20 if args.quick else 100}
    modes = [(mode, mode, count, None) for mode, count in counts.items()]
    if args.baseline:
        modes.insert(0, ("rebuild-baseline", "rebuild", counts["rebuild"], args.baseline))
    out: dict[str, object] = {"machine": machine(), "command": " ".join(sys.argv),
                              "baseline": args.baseline, "scenarios": {}}
    for key in SCENARIOS:
        row = {}
        for label, mode, count, src in modes:
            env = None if src is None else {**os.environ, "PYTHONPATH": src}
            done = subprocess.run([sys.executable, __file__, "--one", key, mode, str(count)],
                                  capture_output=True, text=True, check=True, env=env)
            row[label] = json.loads(done.stdout.strip().splitlines()[-1])
            rss = row[label]["rss_per_session_mib"]
            print(f"{key}, {label}: build {ms(row[label]['build'])}; RSS per session "
                  f"{rss['built']:.3f} MiB built, {rss['after_first_decision']:.3f} after "
                  f"the first decision, {rss['after_run']:.3f} after the run", flush=True)
        out["scenarios"][key] = row                              # type: ignore[index]
    write_results("session_cost", out)


if __name__ == "__main__":
    main()
