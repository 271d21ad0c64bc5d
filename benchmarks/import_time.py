"""Start-up time: ``import apmpc``, ``apmpc --version`` and the first use of the library in
fresh interpreters (issue 29).

Every run of ``apmpc``, every Dask worker and every controller process pays the import of the
package.  For each command the script starts ``--runs`` fresh subprocesses (default 7) and
reports the median and spread of their wall time and of their CPU time (user + system, from
``os.wait4``: on this shared 2-core machine the wall time also counts the time spent waiting
for a core), then runs ``python -X importtime`` once per command and lists the modules with the
largest cumulative import time, and which of the heavy packages each command loaded.

``import apmpc`` binds its names on first use (PEP 562), so the third command,
``from apmpc import load_scenario, simulate``, is what a script or ``apmpc run`` pays before its
first line of work.  Each command is measured in two modes: ``cached``, with the bytecode of
the source tree cached (in a temporary ``PYTHONPYCACHEPREFIX``, filled by one unmeasured run),
as in an installed wheel; and ``compiled``, with ``PYTHONDONTWRITEBYTECODE=1``, so that
apmpc's modules are compiled from source at every start (the development container's setting
for the editable install; third-party packages have their bytecode either way).

``--baseline SRC`` measures another source tree in the same run (e.g. a pristine copy of an
older commit, ``git archive HEAD src | tar -x -C /tmp/base`` and ``--baseline /tmp/base/src``),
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
import tempfile
import time
from pathlib import Path

from _stats import machine, summary, write_results

SRC = Path(__file__).resolve().parents[1] / "src"
COMMANDS = {
    "import apmpc": ["-c", "import apmpc"],
    "apmpc --version": ["-c", "import sys; from apmpc.cli import main; sys.argv[1:] = "
                              "['--version']; main()"],
    "first use": ["-c", "from apmpc import load_scenario, simulate"],
}
HEAVY = ("numpy", "scipy.linalg", "scipy.signal", "scipy.stats", "scipy.optimize",
         "scipy.integrate", "scipy.spatial", "casadi", "dask", "pandas", "pyarrow", "plotly",
         "matplotlib")
TARGETS = {"import apmpc": 0.8, "apmpc --version": 0.5}
MODES = {"cached": "bytecode cached (a temporary PYTHONPYCACHEPREFIX, filled by one unmeasured "
                   "run), as in an installed wheel",
         "compiled": "PYTHONDONTWRITEBYTECODE=1: apmpc's sources compiled at every start"}


def env_for(src: Path, mode: str, cache: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["PYTHONPATH"] = str(src)
    if mode == "cached":
        env["PYTHONPYCACHEPREFIX"] = str(cache / src.resolve().as_posix().strip("/"))
    else:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    return env


def one_run(args: list[str], env: dict[str, str]) -> tuple[float, float]:
    """(wall, cpu) seconds of one fresh interpreter."""
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        raise RuntimeError(f"{args} exited {proc.returncode}")
    return wall, usage.ru_utime + usage.ru_stime


def breakdown(args: list[str], env: dict[str, str], top: int = 10
              ) -> tuple[list[dict[str, object]], dict[str, bool]]:
    """The modules with the largest cumulative import time under ``-X importtime``, and which
    of :data:`HEAVY` the command imported."""
    proc = subprocess.run([sys.executable, "-X", "importtime", *args], env=env,
                          capture_output=True, text=True, check=True)
    rows = []
    for line in proc.stderr.splitlines():
        m = re.match(r"import time:\s+(\d+) \|\s+(\d+) \|( *)(\S+)", line)
        if m:
            rows.append({"module": m.group(4), "self_s": int(m.group(1)) * 1e-6,
                         "cumulative_s": int(m.group(2)) * 1e-6,
                         "depth": len(m.group(3)) // 2})
    names = {r["module"] for r in rows}
    rows.sort(key=lambda r: -r["cumulative_s"])
    return rows[:top], {m: m in names for m in HEAVY}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=7)
    ap.add_argument("--baseline", type=Path, help="another source tree, measured alternately")
    args = ap.parse_args()
    trees = {"this_tree": SRC, **({"baseline": args.baseline} if args.baseline else {})}
    samples = {tree: {mode: {cmd: ([], []) for cmd in COMMANDS} for mode in MODES}
               for tree in trees}
    with tempfile.TemporaryDirectory(prefix="apmpc-pycache-") as tmp:
        envs = {(tree, mode): env_for(src, mode, Path(tmp))
                for tree, src in trees.items() for mode in MODES}
        for tree in trees:      # fill the bytecode caches
            for argv in COMMANDS.values():
                one_run(argv, envs[tree, "cached"])
        for _ in range(args.runs):
            for cmd, argv in COMMANDS.items():
                for mode in MODES:
                    for tree in trees:
                        wall, cpu = one_run(argv, envs[tree, mode])
                        samples[tree][mode][cmd][0].append(wall)
                        samples[tree][mode][cmd][1].append(cpu)
        out: dict[str, object] = {"machine": machine(), "load_average": os.getloadavg(),
                                  "runs": args.runs, "targets_s": TARGETS, "modes": MODES,
                                  "baseline_source": None if args.baseline is None
                                  else str(args.baseline)}
        for tree in trees:
            rec: dict[str, dict[str, object]] = {mode: {} for mode in MODES}
            rec["importtime_top_cached"], rec["heavy_modules_loaded"] = {}, {}
            for mode in MODES:
                for cmd in COMMANDS:
                    wall, cpu = (summary(s) for s in samples[tree][mode][cmd])
                    rec[mode][cmd] = {"wall": wall, "cpu": cpu}
                    print(f"{tree:9s} {mode:8s} {cmd:16s} wall median {wall['median']:.3f} s "
                          f"(p10 {wall['p10']:.3f}, p90 {wall['p90']:.3f})  cpu median "
                          f"{cpu['median']:.3f} s (p10 {cpu['p10']:.3f}, p90 {cpu['p90']:.3f})")
            for cmd, argv in COMMANDS.items():
                rec["importtime_top_cached"][cmd], rec["heavy_modules_loaded"][cmd] = breakdown(
                    argv, envs[tree, "cached"])
            out[tree] = rec
    this = out["this_tree"]
    for kind in ("cpu", "wall"):
        out[f"targets_met_{kind}_median"] = {
            mode: {cmd: this[mode][cmd][kind]["median"] <= limit      # type: ignore[index]
                   for cmd, limit in TARGETS.items()} for mode in MODES}
    print("targets (cpu):", out["targets_met_cpu_median"], " (wall):",
          out["targets_met_wall_median"])
    write_results("import_time", out)


if __name__ == "__main__":
    main()
