"""Record and compare apmpc's observable behaviour, for refactorings that must not change it.

``record DIR`` runs every shipped scenario (``apmpc list``: ``thesis:*`` and ``example:*``) with
``apmpc run --json`` and every thesis target with ``apmpc reproduce --json --runs``, through the
command line only, so that a snapshot taken before a restructuring and one taken after it compare
the same public surface.

``compare BEFORE AFTER`` walks the two snapshots' JSON files side by side: every number must agree
to ``--rtol`` (default 1e-9) relative, every string, boolean and null exactly, every list in
length. Wall-clock measurements (decision and solve times, wall times) are skipped: they are the
only values that are allowed to differ. It exits 1 and lists the first differences otherwise.

Usage::

    python tools/behaviour_snapshot.py record /tmp/before      # on the old tree
    python tools/behaviour_snapshot.py record /tmp/after       # on the new tree
    python tools/behaviour_snapshot.py compare /tmp/before /tmp/after
"""

from __future__ import annotations

import argparse
import json
import math
import re
import subprocess
import sys
import time
from pathlib import Path

#: Keys whose values are wall-clock measurements: never compared.
TIMING_KEYS = re.compile(
    r"(decision_time|solve_time|wall_time|wall_time_s|seconds|elapsed|"
    r"mean_decision_time|decision_time_mean|decision_time_std|decision_times|solve_times|"
    r"timing|build_time|"
    r"time_per_decision|"
    # whether a contractive set came from the cache (the cache's state when the snapshot was
    # taken, not what was computed: the first snapshot fills the cache the second one reads)
    r"from_cache)"
)
#: Files whose values at these paths are wall-clock measurements (Table 3.5 is a table of
#: decision times, and its verdict lists the ones that differ from the thesis's).
TIMING_PATHS = {"reproduce_table-3.5.json": re.compile(r"^\.(results|verdict\.differing)"),
                # its verdict's reason quotes the mean decision times of the sweep
                "reproduce_fig-3.6.json": re.compile(r"^\.verdict\.reason$")}


def _apmpc(*args: str) -> list[str]:
    return [sys.executable, "-m", "apmpc", *args]


def _names() -> tuple[list[str], list[str]]:
    """The scenarios and thesis targets, as ``apmpc list`` shows them."""
    text = subprocess.run(
        _apmpc("list"), capture_output=True, text=True, check=True,
        env=None,
    ).stdout
    scenarios = sorted(set(re.findall(r"apmpc run ((?:thesis|example):[A-Za-z0-9.\-]+)", text)))
    targets = sorted(set(re.findall(r"apmpc reproduce ([a-z0-9.\-]+)", text)) - {"all"})
    return scenarios, targets


def record(out: Path, only: str | None) -> int:
    out.mkdir(parents=True, exist_ok=True)
    scenarios, targets = _names()
    jobs = [("run", s) for s in scenarios] + [("reproduce", t) for t in targets]
    if only:
        jobs = [job for job in jobs if re.search(only, job[1])]
    failed = 0
    for kind, name in jobs:
        stem = name.replace(":", "_")
        start = time.monotonic()
        if kind == "run":
            cmd = _apmpc("run", name, "--json", str(out / f"run_{stem}.json"), "--quiet")
        else:
            runs = out / f"runs_{stem}"
            cmd = _apmpc("reproduce", name, "--json", str(out / f"reproduce_{stem}.json"),
                         "--runs", str(runs))
        proc = subprocess.run(cmd, capture_output=True, text=True)
        (out / f"{kind}_{stem}.status").write_text(f"{proc.returncode}\n")
        if proc.returncode not in (0, 1):
            failed += 1
            (out / f"{kind}_{stem}.stderr").write_text(proc.stderr)
        print(f"{kind:9s} {name:40s} exit {proc.returncode}  {time.monotonic() - start:6.1f} s",
              flush=True)
    return 1 if failed else 0


def _diff(a: object, b: object, path: str, rtol: float, out: list[str],
          skip: re.Pattern[str] | None = None) -> None:
    if skip is not None and skip.match(path):
        return
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            if TIMING_KEYS.fullmatch(key):
                continue
            if key not in a or key not in b:
                out.append(f"{path}.{key}: only in {'after' if key in b else 'before'}")
                continue
            _diff(a[key], b[key], f"{path}.{key}", rtol, out, skip)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{path}: length {len(a)} before, {len(b)} after")
            return
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _diff(x, y, f"{path}[{i}]", rtol, out, skip)
    elif (isinstance(a, (int, float)) and isinstance(b, (int, float))
          and not isinstance(a, bool) and not isinstance(b, bool)):
        if a == b:
            return
        if not (math.isfinite(a) and math.isfinite(b)) or (
                abs(a - b) > rtol * max(abs(a), abs(b)) + 1e-300):
            out.append(f"{path}: {a!r} before, {b!r} after")
    elif a != b:
        out.append(f"{path}: {str(a)[:80]!r} before, {str(b)[:80]!r} after")


def compare(before: Path, after: Path, rtol: float) -> int:
    names = sorted({p.relative_to(before) for p in before.rglob("*")
                    if p.suffix in (".json", ".status")})
    problems = 0
    for rel in names:
        other = after / rel
        if not other.exists():
            print(f"{rel}: missing after")
            problems += 1
            continue
        if rel.suffix == ".status":
            if (before / rel).read_text() != other.read_text():
                print(f"{rel}: exit status differs")
                problems += 1
            continue
        diffs: list[str] = []
        _diff(json.loads((before / rel).read_text()), json.loads(other.read_text()),
              "", rtol, diffs, TIMING_PATHS.get(rel.name))
        if diffs:
            problems += 1
            print(f"{rel}: {len(diffs)} differences")
            for line in diffs[:8]:
                print("    " + line)
    print(f"{len(names)} files compared, {problems} differ (rtol {rtol:g}, timings skipped)")
    return 1 if problems else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    rec = sub.add_parser("record", help="run every scenario and target into DIR")
    rec.add_argument("dir", type=Path)
    rec.add_argument("--only", help="regular expression: record only the matching names")
    cmp_ = sub.add_parser("compare", help="compare two snapshots")
    cmp_.add_argument("before", type=Path)
    cmp_.add_argument("after", type=Path)
    cmp_.add_argument("--rtol", type=float, default=1e-9)
    args = parser.parse_args()
    if args.command == "record":
        return record(args.dir, args.only)
    return compare(args.before, args.after, args.rtol)


if __name__ == "__main__":
    sys.exit(main())
