"""Start-up time: ``import apmpc`` and ``apmpc --version`` in fresh interpreters (issue 29).

Every run of ``apmpc``, every Dask worker and every controller process pays the import of the
package.  For each command the script starts ``--runs`` fresh subprocesses (default 7) and
reports the median and spread of their wall time and of their CPU time (user + system, from
``os.wait4``: on this shared 2-core machine the wall time also counts the time spent waiting
for a core), then runs ``python -X importtime`` once and lists the modules with the largest
cumulative import time, and which of the heavy optional packages ``import apmpc`` loaded.

``--baseline SRC`` measures another source tree in the same run (e.g. a pristine copy of an
older commit, ``git archive HEAD | tar -x -C /tmp/base`` and ``--baseline /tmp/base/src``),
alternating run by run with this one, through ``PYTHONPATH``.  The console script ``apmpc``
is run as ``python -c "from apmpc.cli import main; main()" --version`` so that both trees are
measured the same way.  Targets: ``apmpc --version`` <= 0.5 s, ``import apmpc`` <= 0.8 s.

Run: ``python benchmarks/import_time.py [--runs N] [--baseline SRC]``; results in
benchmarks/results/import_time.json.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from _stats import machine, summary, write_results

SRC = Path(__file__).resolve().parents[1] / "src"
COMMANDS = {
    "import apmpc": ["-c", "import apmpc"],
    "apmpc --version": ["-c", "import sys; from apmpc.cli import main; sys.argv[1:] = "
                              "['--version']; main()"],
}
HEAVY = ("scipy.signal", "scipy.stats", "scipy.optimize", "scipy.integrate", "scipy.spatial",
         "dask", "pandas", "pyarrow", "plotly", "matplotlib", "casadi", "scipy.linalg")
TARGETS = {"import apmpc": 0.8, "apmpc --version": 0.5}


def env_for(src: Path) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(src)}


def one_run(args: list[str], src: Path) -> tuple[float, float]:
    """(wall, cpu) seconds of one fresh interpreter."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, *args], env=env_for(src),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{args} exited {proc.returncode}")
    return wall, usage.ru_utime + usage.ru_stime


def breakdown(src: Path, top: int = 15) -> list[dict[str, object]]:
    """The modules with the largest cumulative import time under ``-X importtime``."""
    proc = subprocess.run([sys.executable, "-X", "importtime", "-c", "import apmpc"],
                          env=env_for(src), capture_output=True, text=True, check=True)
    rows = []
    for line in proc.stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", line)
        if m:
            rows.append({"module": m.group(4), "self_s": int(m.group(1)) * 1e-6,
                         "cumulative_s": int(m.group(2)) * 1e-6,
                         "depth": len(m.group(3)) // 2})
    rows.sort(key=lambda r: -r["cumulative_s"])
    return rows[:top]


def loaded(src: Path) -> dict[str, bool]:
    code = ("import sys, apmpc; print(' '.join(m for m in " + repr(HEAVY)
            + " if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], env=env_for(src), capture_output=True,
                         text=True, check=True).stdout.split()
    return {m: m in out for m in HEAVY}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--baseline", type=Path, help="another source tree, measured alternately")
    args = ap.parse_args()
    trees = {"this_tree": SRC, **({"baseline": args.baseline} if args.baseline else {})}
    samples = {tree: {cmd: ([], []) for cmd in COMMANDS} for tree in trees}
    for _ in range(args.runs):
        for cmd, argv in COMMANDS.items():
            for tree, src in trees.items():
                wall, cpu = one_run(argv, src)
                samples[tree][cmd][0].append(wall)
                samples[tree][cmd][1].append(cpu)
    out: dict[str, object] = {"machine": machine(), "load_average": os.getloadavg(),
                              "runs": args.runs, "targets_s": TARGETS,
                              "baseline_source": None if args.baseline is None
                              else str(args.baseline)}
    for tree, src in trees.items():
        rec: dict[str, object] = {}
        for cmd in COMMANDS:
            wall, cpu = samples[tree][cmd]
            rec[cmd] = {"wall": summary(wall), "cpu": summary(cpu)}
            print(f"{tree:9s} {cmd:16s} wall median {summary(wall)['median']:.3f} s "
                  f"(p10 {summary(wall)['p10']:.3f}, p90 {summary(wall)['p90']:.3f})  "
                  f"cpu median {summary(cpu)['median']:.3f} s "
                  f"(p10 {summary(cpu)['p10']:.3f}, p90 {summary(cpu)['p90']:.3f})")
        rec["importtime_top"] = breakdown(src)
        rec["heavy_modules_loaded_by_import_apmpc"] = loaded(src)
        out[tree] = rec
    this = out["this_tree"]
    out["targets_met_cpu_median"] = {cmd: this[cmd]["cpu"]["median"] <= limit   # type: ignore[index]
                                     for cmd, limit in TARGETS.items()}
    out["targets_met_wall_median"] = {cmd: this[cmd]["wall"]["median"] <= limit  # type: ignore[index]
                                      for cmd, limit in TARGETS.items()}
    print("targets (cpu):", out["targets_met_cpu_median"], " (wall):",
          out["targets_met_wall_median"])
    write_results("import_time", out)


if __name__ == "__main__":
    main()
