"""Shared helpers of the benchmarks: robust summaries and the machine's facts."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
from collections.abc import Sequence
from importlib import metadata
from pathlib import Path

import numpy as np


def summary(samples: Sequence[float]) -> dict[str, float]:
    """median, p10, p90, max and count of wall times in seconds."""
    a = np.asarray(samples, float)
    return {"n": int(a.size), "median": float(np.median(a)), "p10": float(np.percentile(a, 10)),
            "p90": float(np.percentile(a, 90)), "max": float(a.max()), "mean": float(a.mean())}


def ms(stats: dict[str, float]) -> str:
    """'median 0.052 ms (p10 0.041, p90 0.083, max 0.31; n = 301)'."""
    return (f"median {1e3 * stats['median']:.3g} ms (p10 {1e3 * stats['p10']:.3g}, "
            f"p90 {1e3 * stats['p90']:.3g}, max {1e3 * stats['max']:.3g}; n = {stats['n']})")


def machine() -> dict[str, object]:
    """Python, platform, cores and the versions of the numerical packages."""
    versions = {}
    for pkg in ("numpy", "scipy", "casadi", "daqp", "osqp", "piqp", "clarabel", "highspy",
                "cvxpy", "apmpc"):
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[pkg] = metadata.version(pkg)
    return {"python": sys.version.split()[0], "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "versions": versions}


def write_results(name: str, out: dict[str, object]) -> Path:
    """Write a benchmark's figures to results/NAME.json and say where."""
    path = Path(__file__).parent / "results" / f"{name}.json"
    path.write_text(json.dumps(out, indent=1, default=float))
    print(f"written {path}")
    return path


CLK_TCK = os.sysconf("SC_CLK_TCK")


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (/proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def process_rss_kib(pid: int) -> int:
    """Resident memory of process ``pid`` in KiB (-1 when /proc does not say)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1])
    return -1


def stop_process(proc: subprocess.Popen, grace: float) -> None:
    """SIGINT (apmpc's processes then write their 'end' event), then kill after ``grace`` s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
