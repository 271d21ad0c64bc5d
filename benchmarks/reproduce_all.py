"""``apmpc reproduce all``: the serial path against the sweep engine, in the same run, and
whether their outputs are equal (issue 29).

Each mode runs in a fresh process (``--child``), so that neither finds the other's runs in its
cache and both pay the imports: (a) **serial**, every target and run one after the other in
that process (:func:`apmpc.thesis.run_targets` without an executor, the path of ``apmpc
reproduce all`` until now); (b) **engine**, :func:`apmpc.study.reproduce` with its default
:class:`~apmpc.study.engine.Engine` (a LocalCluster of the cores, started when the rule says it
pays; its start is in the wall time).  The figures are not drawn in either (the figures' data
are the JSON's).  Reported: each mode's wall time per repeat (median and range over the
repeats; the modes alternate, the engine first in the first repeat), the engine's start, each
target's time to done, the load averages before and after each run, and whether the outputs
are equal (:func:`apmpc.study.reproduce.comparable`: everything but the wall-clock
measurements), with the differing targets if not.

The machine has 2 cores shared with whatever else runs (load averages recorded): the numbers
are this machine's on this day; nothing here is asserted.

Run:  ``python benchmarks/reproduce_all.py [--repeats N] [--targets a,b,...]``; results go to
benchmarks/results/reproduce_all.json.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _stats import machine, write_results


def child(mode: str, names: list[str], out: Path) -> None:
    """One mode's reproduction; its outputs and timings to ``out``."""
    from apmpc import thesis
    from apmpc._json import sanitize
    from apmpc.study import Engine, reproduce
    t0 = time.perf_counter()
    chosen = thesis.targets() if not names else [thesis.lookup_target(n) for n in names]
    done: dict[str, float] = {}
    results = []
    engine = Engine()
    try:
        for res in reproduce(chosen, thesis.TargetOptions(), engine=engine,
                             serial=mode == "serial"):
            done[res.target] = round(time.perf_counter() - t0, 2)
            results.append(sanitize(res.to_dict()))
    finally:
        startup = engine.startup_s
        engine.close()
    out.write_text(json.dumps({"results": results, "done_at_s": done,
                               "engine_startup_s": round(startup, 2),
                               "wall_s": time.perf_counter() - t0}, default=str))


def run_mode(mode: str, names: list[str], tmp: Path) -> dict[str, Any]:
    out = tmp / f"{mode}.json"
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    cmd = [sys.executable, __file__, "--child", mode, "--out", str(out)]
    if names:
        cmd += ["--targets", ",".join(names)]
    subprocess.run(cmd, check=True)
    wall = time.perf_counter() - t0
    data = json.loads(out.read_text())
    return {"wall_s": round(wall, 2), "engine_startup_s": data["engine_startup_s"],
            "done_at_s": data["done_at_s"], "load_before": load_before,
            "load_after": os.getloadavg(), "results": data["results"]}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--targets", default="")
    ap.add_argument("--child", choices=("serial", "engine"))
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()
    names = [n for n in args.targets.split(",") if n]
    if args.child:
        child(args.child, names, args.out)
        return
    from apmpc.study.reproduce import comparable
    rounds: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            modes = ("engine", "serial") if k % 2 == 0 else ("serial", "engine")
            got: dict[str, dict[str, Any]] = {}
            for m in modes:
                got[m] = run_mode(m, names, Path(tmp))
                print(f"round {k + 1}: {m} {got[m]['wall_s']:.1f} s (load before "
                      f"{got[m]['load_before']}, after {got[m]['load_after']})", flush=True)
            a = [comparable(r) for r in got["serial"]["results"]]
            b = [comparable(r) for r in got["engine"]["results"]]
            differing = [x["target"] for x, y in zip(a, b, strict=True) if x != y]
            rounds.append({"order": list(modes), "equal_outputs": a == b and len(a) == len(b),
                           "differing_targets": differing,
                           **{m: {k2: v for k2, v in got[m].items() if k2 != "results"}
                              for m in modes}})
            print(f"round {k + 1}: serial {got['serial']['wall_s']:.1f} s, engine "
                  f"{got['engine']['wall_s']:.1f} s (start {got['engine']['engine_startup_s']}"
                  f" s), equal outputs: {rounds[-1]['equal_outputs']} {differing or ''}")
    walls = {m: [r[m]["wall_s"] for r in rounds] for m in ("serial", "engine")}
    out = {"machine": machine(), "command": "python benchmarks/reproduce_all.py "
           + " ".join(sys.argv[1:]), "targets": names or "all",
           "summary": {m: {"median_s": sorted(v)[len(v) // 2], "min_s": min(v),
                           "max_s": max(v), "n": len(v)} for m, v in walls.items()},
           "equal_outputs": all(r["equal_outputs"] for r in rounds), "rounds": rounds}
    print(json.dumps(out["summary"]))
    write_results("reproduce_all", out)


if __name__ == "__main__":
    main()
