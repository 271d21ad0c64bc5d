"""Regenerate the headline figure of many loops on one channel and print the numbers the README
("Many loops on one channel") and docs/guide/many-loops.md quote.

    .venv/bin/python tools/capacity_figure.py [--loops 1:60] [--seeds 3] [--out docs/figures]
    .venv/bin/python tools/capacity_figure.py --from ANSWER.json [--out docs/figures]

The first form runs ``apmpc capacity example:ten-motors --loops 1:60 --seeds 3`` (minutes: it
prints its wall time), writes ``loops-that-fit.png`` and ``loops-that-fit.json`` into
``--out`` (the JSON keeps every loop's row, as ``apmpc capacity --json`` writes it, only at
the counts the table quotes), and prints the guide's table; the second re-draws the figure
and prints the table from an answer already written by ``apmpc capacity --json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
NETWORK = "example:ten-motors"

#: How the guide names each strategy (its [controller] keys are the network file's).
LABELS = {
    "periodic": "periodic MPC (delta = 0.05)",
    "event-triggered-feedback": "event-triggered feedback (Chapter 2)",
    "multiple-discretizations": "Algorithm 3.1 (M = 10)",
    "contractive-set": "Algorithm 3.2 (M = 10, lambda = 0.95)",
}


def run_capacity(loops: str, seeds: int, answer: Path, figure: Path) -> float:
    """Run the search through the CLI; its wall time in seconds."""
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "apmpc", "capacity", NETWORK, "--loops", loops,
                    "--seeds", str(seeds), "--json", str(answer), "--plot", str(figure)],
                   check=True)
    return time.perf_counter() - t0


def slim(doc: dict[str, Any]) -> dict[str, Any]:
    """The answer with every loop's row only at the counts the table quotes (the count that
    fits and the first that does not); what broke, per seed, is kept at every count."""
    out = json.loads(json.dumps(doc))
    for res in out["strategies"].values():
        quoted = {res["fits"], (res["first_failure"] or {}).get("count")}
        for run in res["runs"]:
            for cell in run["cells"] if run["count"] not in quoted else ():
                cell.pop("loops", None)
    return out


def _checks(c: dict[str, int] | None) -> str:
    if c is None:
        return "none stated"
    return (f"held {c['held']}, violated under a fault {c['violated_under_fault']}, "
            f"violated with no fault {c['violated_no_fault']}")


def _reasons(run: dict[str, Any]) -> str:
    """What broke at a count, over its seeds: how many loop runs broke each rule."""
    rows = [r for c in run["cells"] for r in c.get("loops", [])]
    total = len(rows)
    parts = []
    refused = [b for c in run["cells"] for b in c["broke"] if b.startswith(("refused",
                                                                              "failed"))]
    if refused:
        parts.append(refused[0])
    rules = (
        ("did not complete", lambda r: not r["completed"]),
        ("did not converge", lambda r: r["convergence_time"] is None),
        ("converged later than 2x alone",
         lambda r: r["convergence_ratio"] is not None and r["convergence_ratio"] > 2.0),
        ("left the constraints", lambda r: r["max_constraint_violation"] > 1e-6),
        ("missed deadlines", lambda r: r["deadline_misses"] > 0),
        ("ran on the fallback more than 10 % of the time",
         lambda r: r["fallback_share"] > 0.1))
    for text, broke in rules:
        hit = [r for r in rows if broke(r)]
        if hit:
            extra = ""
            if text == "left the constraints":
                extra = f" (by up to {max(r['max_constraint_violation'] for r in hit):.3g})"
            elif text == "ran on the fallback more than 10 % of the time":
                worst = max(hit, key=lambda r: r["fallback_share"])
                extra = (f" (up to {100 * worst['fallback_share']:.0f} %: "
                         f"{worst['fallbacks']} fallbacks, {worst['fallback_time']:.2f} s, "
                         f"{worst.get('lost', '?')} messages lost)")
            elif text == "converged later than 2x alone":
                extra = f" (up to {max(r['convergence_ratio'] for r in hit):.2f}x)"
            parts.append(f"{len(hit)} of {total} {text}{extra}")
    return "; ".join(parts) or "-"


def table(doc: dict[str, Any]) -> str:
    """The guide's table (markdown) and the README's sentence."""
    lines = ["| strategy | loops that fit | at that count: convergence / alone, cost / alone, "
             "fallback (worst loop) | theorem checks at that count | what broke with one "
             "loop more (loop runs over the seeds) |", "| --- | ---: | --- | --- | --- |"]
    strategies = doc["strategies"]
    for name, res in strategies.items():
        fit = res["at_fit"]
        first = res["first_failure"]
        at = "-" if fit is None else (
            f"{fit['convergence_ratio']:.2f}x, {fit['cost_ratio']:.2f}x, "
            f"{100 * fit['fallback_share']:.1f} %")
        failing = None if first is None else next(r for r in res["runs"]
                                                  if r["count"] == first["count"])
        broke = "-" if failing is None else (f"{failing['count']} loop"
                                             f"{'s' if failing['count'] > 1 else ''}: "
                                             f"{_reasons(failing)}")
        lines.append(f"| {LABELS.get(name, name)} | {res['fits']} | {at} | "
                     f"{_checks(None if fit is None else fit['theorem_checks'])} | {broke} |")
    lines.append("")
    for name, res in strategies.items():
        lines.append(f"{LABELS.get(name, name)}: over every run tried: "
                     f"{_checks(res['theorem_checks'])}")
    base = strategies.get("periodic", {}).get("fits")
    if base:
        lines.append("")
        lines.append("ratios to periodic MPC: " + ", ".join(
            f"{LABELS.get(n, n)} {r['fits'] / base:.1f}x" for n, r in strategies.items()
            if n != "periodic" and r["fits"]))
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--loops", default="1:60")
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--from", dest="answer", type=Path, default=None,
                        help="an answer written by apmpc capacity --json (no new run)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures")
    args = parser.parse_args()
    figure, slim_json = args.out / "loops-that-fit.png", args.out / "loops-that-fit.json"
    if args.answer is None:
        with tempfile.TemporaryDirectory() as tmp:
            full = Path(tmp) / "answer.json"
            wall = run_capacity(args.loops, args.seeds, full, figure)
            doc = json.loads(full.read_text())
        print(f"wall time: {wall / 60:.1f} min")
    else:
        doc = json.loads(args.answer.read_text())
        from apmpc.plotting import plot_capacity
        ch = doc["channel"]
        plot_capacity({k: v["fits"] for k, v in doc["strategies"].items()}, str(figure),
                      title=f"{doc['name']}: loops that fit ({ch['mac']}, "
                      f"{ch['capacity']:g} B/s, {doc['seeds']} seeds)")
    slim_json.write_text(json.dumps(slim(doc), indent=1) + "\n")
    print(table(doc))


if __name__ == "__main__":
    main()
