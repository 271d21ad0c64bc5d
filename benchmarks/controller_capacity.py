"""Capacity of one controller process serving many plants: the answer latency (median and p99)
against the number of plants N, and the N where the p99 crosses delta/2 (issue 15, part 4).

The controller is a separate process, ``python -m apmpc controller SCENARIO --listen
127.0.0.1:0 --key-dir D --max-sessions NMAX --session-timeout 900 --idle-timeout 900 -q --log
L`` (its default behaviour: it writes its log), stopped in a ``finally`` (SIGINT, then
SIGKILL).  The plants are emulated in this process by :class:`apmpc.net.loadgen.LoadGenerator`
(what ``apmpc loadgen`` runs): each with its own UDP socket, plant id, key (``D/ID.key``) and
session, sending real version-2 datagrams; each reports every base interval delta = 0.1 s of
wall time (the most a plant reports when nothing is lost: for Algorithm 3.1, which reports
every i_k delta, a worst case), at its own random phase within the interval, replaying the
states of the scenario's simulated closed loop at its decisions from a random starting point
(``t`` shifted per cycle, so that the strategy sees report times and states of a run of its
own).  The latency of a report is the wall time from just before its datagram is sent to when
the answering packet has been opened and decoded (``time.monotonic``, both in this process).

Scenarios: ``example:cart-pendulum-periodic`` (Example 3.2, periodic MPC, N_p = 100) and
``example:cart-pendulum-self-triggered`` (Example 3.2, Algorithm 3.1, M = 30, bisection).

For N = 1, 2, 4, 8, ... up to ``--max-plants`` and ending at it (default 256; e.g. 256, then
400): the plants beyond the previous level
are added and each waits for its first answer (its session's strategy is built in the
controller's worker thread, one at a time), then the controller's worker builds the spare
strategy for a next session; neither is measured (a build competes with the decisions for the
interpreter and the cores).  Then ``--windows`` consecutive windows of ``--seconds`` each
(default 3 of 4 s; ``--quick``: 2 of 2 s and at most 64 plants) are measured.  Reported per N:
the latencies pooled over the windows (median, p10, p90, p99, max), the median and the range of
the per-window p99, the reports without an answer within 2 s, the lateness of this process's
sends against their schedule (p99: whether the load generator kept up), the CPU share of the
controller process and of this process over the windows (``/proc``), the controller's decision
times in the windows (its log), its resident memory, and the load average.  The levels stop at
the first N whose pooled p99 exceeds delta/2 (or whose unanswered share exceeds 5 %).
``capacity``: the largest N measured with p99 <= delta/2, the first beyond, and the crossing
interpolated in log2 N between them.  Then the same from the largest N within, the controller
run with ``--no-log`` (``no_log``; skipped with ``--no-check``): how much of the cost of a
report is its log.

``--cadence scheme``: each plant reports at the replayed run's own intervals instead (t_{k+1}
- t_k of its decisions: for Algorithm 3.1 every i_k delta, what its plants send when nothing is
lost; for periodic MPC still every delta), results in
benchmarks/results/controller_capacity_scheme.json.

``--workers 1,2`` (default): each scenario is measured with the controller run with each
``--workers`` count in turn (issue 29, part 3: N worker processes behind the one port with
SO_REUSEPORT); the CPU share and the memory are those of the controller process and its
workers together (``controller_rss_kib`` counts the pages the workers share copy-on-write in
each, ``controller_pss_kib`` once), the decision times those of every worker's log.
``against_n``: median and p99 answer latency per N, one pair of columns per worker count.

Everything goes to 127.0.0.1 only, every load is bounded in count and time.  The machine has 2
cores shared by this process, the controller and whatever else runs: the numbers are this
machine's on this day, with their spread; nothing here is asserted.

Run:  ``python benchmarks/controller_capacity.py [--quick] [--max-plants N] [--workers 1,2]
[--cadence base|scheme] [--only periodic|alg31]``; results go to
benchmarks/results/controller_capacity.json (``_scheme`` with the scheme's cadence).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from _stats import (
    machine,
    process_cpu_s,
    process_rss_kib,
    stop_process,
    summary,
    write_results,
)

from apmpc.net import load_key, new_key_file
from apmpc.net.loadgen import CADENCES, LoadGenerator, replay_of
from apmpc.scenario.loading import load_scenario

SCENARIOS = {"periodic": "example:cart-pendulum-periodic",
             "alg31": "example:cart-pendulum-self-triggered"}
LABELS = {"periodic": "periodic MPC, Example 3.2 (N_p = 100)",
          "alg31": "Algorithm 3.1, Example 3.2 (M = 30, bisection)"}


def stats(samples: list[float]) -> dict[str, float] | None:
    """_stats.summary plus p99 (None for no samples)."""
    if not samples:
        return None
    out = summary(samples)
    out["p99"] = float(np.percentile(np.asarray(samples, float), 99))
    return out


def loadavg() -> list[float]:
    return [float(v) for v in Path("/proc/loadavg").read_text().split()[:3]]


def children(pid: int) -> list[int]:
    """The child processes of ``pid`` (the workers of ``apmpc controller --workers``)."""
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def pss_kib(pid: int) -> int:
    """Proportional set size of ``pid`` in KiB (its shared pages divided among the processes
    that share them: the workers' copy-on-write pages counted once); -1 unknown."""
    try:
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith("Pss:"):
                return int(line.split()[1])
    except OSError:
        pass
    return -1


class Controller:
    """``apmpc controller`` as a subprocess (with ``--workers``: its worker processes too);
    its stderr goes to a file."""

    def __init__(self, scenario: str, keys: Path, log: Path, max_sessions: int,
                 no_log: bool = False, workers: int = 1):
        env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1",
               "PYTHONUNBUFFERED": "1"}
        self.err = log.with_suffix(".stderr")
        with self.err.open("wb") as fh:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "apmpc", "controller", scenario, "--listen",
                 "127.0.0.1:0", "--key-dir", str(keys), "--max-sessions", str(max_sessions),
                 "--session-timeout", "900", "--idle-timeout", "900", "-q",
                 "--workers", str(workers),
                 *(["--no-log"] if no_log else ["--log", str(log)])],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=fh, env=env)
        deadline = time.monotonic() + 120.0
        while True:
            text = self.err.read_text(errors="replace")
            m = re.search(r"listening\s+on\s+(\S+):(\d+)\s", text)
            if m and (workers == 1 or len(children(self.proc.pid)) == workers):
                self.address = (m.group(1), int(m.group(2)))
                return
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the controller did not start: {text}")
            time.sleep(0.05)

    def pids(self) -> list[int]:
        return [self.proc.pid, *children(self.proc.pid)]

    def cpu_s(self) -> float:
        """User + system CPU seconds of the process and its workers so far."""
        return sum(process_cpu_s(pid) for pid in self.pids())

    def rss_kib(self) -> int:
        """Resident memory of the process and its workers (shared pages counted in each)."""
        return sum(process_rss_kib(pid) for pid in self.pids())

    def pss_kib(self) -> int:
        """Proportional set size of the process and its workers (shared pages once)."""
        return sum(pss_kib(pid) for pid in self.pids())

    def stop(self) -> None:
        """SIGINT (the controller writes its 'end' event), then kill after 30 s."""
        stop_process(self.proc, 30)


class LogTail:
    """The controller's logs (one per worker), read incrementally: the events of interest
    among the new lines (a line still being written is left for the next read)."""

    KINDS = ("decision", "session-start", "spare-ready")

    def __init__(self, paths: list[Path]):
        self.paths = paths
        self.offset = dict.fromkeys(paths, 0)
        self.last: dict[Path, dict[str, float]] = {p: {} for p in paths}

    def read(self) -> list[dict[str, Any]]:
        out = []
        for path in self.paths:
            if not path.exists():
                continue
            with path.open("rb") as fh:
                fh.seek(self.offset[path])
                data = fh.read()
            end = data.rfind(b"\n") + 1
            self.offset[path] += end
            for line in data[:end].decode("utf-8").splitlines():
                if line.startswith(tuple(f'{{"event": "{k}"' for k in self.KINDS)):
                    e = json.loads(line)
                    self.last[path][e["event"]] = e["wall"]
                    out.append(e)
        return out


async def spare_built(tail: LogTail, timeout: float) -> float:
    """Wait until every worker of the controller has built the spare strategy for a next
    session (after its last session took the previous one): its build thread is idle again.
    The wait."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        tail.read()
        if all(last.get("spare-ready", -math.inf) > last.get("session-start", -math.inf)
               or "session-start" not in last for last in tail.last.values()):
            break
        await asyncio.sleep(0.2)
    return time.monotonic() - t0


async def capacity(name: str, max_plants: int, seconds: float, windows: int,
                   tmp: Path, no_log: bool = False, start: int = 1,
                   workers: int = 1, cadence: str = "base") -> dict[str, Any]:
    scenario = SCENARIOS[name]
    sc = load_scenario(scenario)
    delta = float(sc.strategy.base_interval)
    t0 = time.perf_counter()
    replay = replay_of(sc)
    print(f"{LABELS[name]}: delta = {delta:g} s, replaying {replay.t.size} reports of the "
          f"simulated run ({time.perf_counter() - t0:.1f} s to simulate)", flush=True)
    tmp.mkdir(exist_ok=True)
    keys = tmp / f"keys-{name}-w{workers}"
    keys.mkdir(mode=0o700)
    ring = [(i, load_key(new_key_file(keys / f"{i}.key"))) for i in range(1, max_plants + 1)]
    log = tmp / f"controller-{name}-w{workers}.jsonl"
    logs = [log] + [log.with_name(f"{log.stem}.w{i}{log.suffix}") for i in range(1, workers)]
    ctrl = Controller(scenario, keys, log, max_plants, no_log, workers)
    tail = LogTail(logs) if not no_log else None
    gen = LoadGenerator(sc, ctrl.address, ring, replay=replay, seed=7, cadence=cadence)
    levels: list[dict[str, Any]] = []
    rss0 = ctrl.rss_kib()
    try:
        n = start
        while n <= max_plants:
            new = await gen.add(n - len(gen.plants))
            w0 = time.monotonic()
            missing = await gen.warm_up(new, 120.0 + 5.0 * len(new))
            warm = time.monotonic() - w0
            spare = await spare_built(tail, 120.0) if tail is not None else None
            if tail is not None:
                tail.read()
            cpu0, own0, wall0, time0 = ctrl.cpu_s(), time.process_time(), time.monotonic(), \
                time.time()
            got = await gen.measure(seconds, windows)
            span = seconds * windows
            cpu = (ctrl.cpu_s() - cpu0) / (time.monotonic() - wall0)
            own = (time.process_time() - own0) / (time.monotonic() - wall0)
            lat = [d for w in got for d in w.latencies]
            p99s = [float(np.percentile(w.latencies, 99)) for w in got if w.latencies]
            sent = sum(len(w.latencies) + w.unanswered for w in got)
            unanswered = sum(w.unanswered for w in got)
            spans = [(time0 + i * seconds, time0 + (i + 1) * seconds) for i in range(windows)]
            decided = ([float(e["decision_time"]) for e in tail.read()
                        if e["event"] == "decision" and any(a <= e["wall"] < b
                                                           for a, b in spans)]
                       if tail is not None else [])
            level = {
                "plants": n, "warm_up_s": warm, "spare_wait_s": spare,
                "never_answered": missing,
                "reports": sent, "unanswered": unanswered,
                "latency": stats(lat),
                "window_p99": {"median": float(np.median(p99s)) if p99s else None,
                               "min": min(p99s, default=None), "max": max(p99s, default=None)},
                "send_lag_p99": float(np.percentile([d for w in got for d in w.send_lag], 99)),
                "controller_cpu_share": cpu, "loadgen_cpu_share": own,
                "decision_time": stats(decided),
                "controller_rss_kib": ctrl.rss_kib(), "controller_pss_kib": ctrl.pss_kib(),
                "loadavg": loadavg(),
                "measured_s": span}
            levels.append(level)
            s = level["latency"]
            print(f"  N = {n:4d}: latency median {1e3 * s['median']:.3g} ms, p99 "
                  f"{1e3 * s['p99']:.3g} ms (windows {1e3 * min(p99s):.3g}-"
                  f"{1e3 * max(p99s):.3g}), max {1e3 * s['max']:.3g} ms; unanswered "
                  f"{unanswered}/{sent}; controller CPU {100 * cpu:.0f} %, load generator "
                  f"{100 * own:.0f} %, send lag p99 {1e3 * level['send_lag_p99']:.2g} ms; "
                  f"warm-up {warm:.1f} s" if s else f"  N = {n}: no answers", flush=True)
            if s is None or s["p99"] > delta / 2 or unanswered > 0.05 * max(sent, 1):
                break
            n = n * 2 if n * 2 <= max_plants or n == max_plants else max_plants
    finally:
        gen.close()
        ctrl.stop()
    end = [] if no_log else [json.loads(line) for path in logs
                             for line in path.read_text().splitlines()
                             if line.startswith('{"event": "end"')]
    within = [lv["plants"] for lv in levels if lv["latency"]
              and lv["latency"]["p99"] <= delta / 2]
    beyond = [lv for lv in levels if not lv["latency"] or lv["latency"]["p99"] > delta / 2]
    crossing = None
    if within and beyond and beyond[0]["latency"]:
        lo = next(lv for lv in levels if lv["plants"] == max(within))
        hi = beyond[0]
        y0, y1 = lo["latency"]["p99"], hi["latency"]["p99"]
        x0, x1 = math.log2(lo["plants"]), math.log2(hi["plants"])
        frac = (delta / 2 - y0) / (y1 - y0) if y1 > y0 else 1.0
        crossing = 2 ** (x0 + frac * (x1 - x0))
    return {"scenario": scenario, "label": LABELS[name], "delta": delta, "workers": workers,
            "threshold_s": delta / 2, "replayed_reports": int(replay.t.size),
            "levels": levels, "controller_rss_kib_start": rss0,
            "controller_end": end or None,
            "capacity": {"largest_within": max(within, default=None),
                         "first_beyond": beyond[0]["plants"] if beyond else None,
                         "crossing_estimate": crossing,
                         "note": None if beyond else
                         f"p99 stayed within delta/2 up to --max-plants {max_plants}"}}


def against_n(runs: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """Median and p99 answer latency (ms) per N, one column pair per worker count."""
    rows: dict[int, dict[str, Any]] = {}
    for w, run in runs.items():
        for lv in run["levels"]:
            row = rows.setdefault(lv["plants"], {"plants": lv["plants"]})
            lat = lv["latency"]
            row[f"w{w}_median_ms"] = None if lat is None else 1e3 * lat["median"]
            row[f"w{w}_p99_ms"] = None if lat is None else 1e3 * lat["p99"]
            row[f"w{w}_cpu_share"] = lv["controller_cpu_share"]
    return [rows[n] for n in sorted(rows)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="2 windows of 2 s, at most 64 plants")
    ap.add_argument("--max-plants", type=int, default=None)
    ap.add_argument("--seconds", type=float, default=None, help="length of a window")
    ap.add_argument("--windows", type=int, default=None, help="windows per level")
    ap.add_argument("--only", choices=sorted(SCENARIOS), default=None)
    ap.add_argument("--workers", default="1,2",
                    help="comma-separated worker counts of the controller (--workers), each "
                         "measured in turn (default 1,2)")
    ap.add_argument("--cadence", choices=CADENCES, default="base",
                    help="base: every plant reports every delta (default, a worst case for "
                         "Algorithm 3.1); scheme: at the replayed run's intervals "
                         "(results/controller_capacity_scheme.json)")
    ap.add_argument("--no-check", action="store_true",
                    help="skip the check without the controller's log")
    args = ap.parse_args()
    max_plants = args.max_plants or (64 if args.quick else 256)
    seconds = args.seconds or (2.0 if args.quick else 4.0)
    windows = args.windows or (2 if args.quick else 3)
    counts = [int(w) for w in args.workers.split(",")]
    out: dict[str, Any] = {"machine": machine(), "load_before": loadavg(),
                           "settings": {"max_plants": max_plants, "window_s": seconds,
                                        "windows": windows, "answer_timeout_s": 2.0,
                                        "quick": args.quick, "workers": counts,
                                        "cadence": args.cadence}}
    with tempfile.TemporaryDirectory(prefix="apmpc-capacity-") as tmp:
        for name in ([args.only] if args.only else list(SCENARIOS)):
            runs: dict[str, dict[str, Any]] = {}
            for w in counts:
                print(f"--workers {w}", flush=True)
                run = runs[str(w)] = asyncio.run(capacity(name, max_plants, seconds, windows,
                                                          Path(tmp), workers=w,
                                                          cadence=args.cadence))
                cap = run["capacity"]
                est = cap["crossing_estimate"]
                print(f"{LABELS[name]}, --workers {w}: p99 <= delta/2 up to N = "
                      f"{cap['largest_within']}, beyond at N = {cap['first_beyond']} "
                      f"(crossing ~ {'-' if est is None else f'{est:.0f}'})", flush=True)
                if not args.no_check and cap["largest_within"]:
                    # the same from the last level within, the controller without its log:
                    # how much of the per-report cost is the log
                    print("  the same without the controller's log (--no-log):", flush=True)
                    run["no_log"] = asyncio.run(capacity(
                        name, max_plants, seconds, windows, Path(tmp) / "no-log",
                        no_log=True, start=cap["largest_within"], workers=w,
                        cadence=args.cadence))
            out[name] = {"workers": runs, "against_n": against_n(runs)}
    out["load_after"] = loadavg()
    write_results("controller_capacity" + ("" if args.cadence == "base" else "_scheme"), out)


if __name__ == "__main__":
    main()
