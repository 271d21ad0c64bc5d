"""Closed-loop Monte Carlo of an output-feedback example (issue 26): the estimation error bound
and the tightened state constraints of Algorithm 3.1, over many runs of the whole loop.

The example is ``example:dc-motor-encoder`` (the DC motor measuring its shaft angle only,
y = angle + v every 0.01 s, a steady-state Kalman filter at the plant node, Algorithm 3.1 with
M = 10, 6 s: 601 sensor samples) with its speed bound made active, |speed| <= 1.2 rad/s (the
run without a speed bound reaches 1.59): the QPs then ride the tightened bound, and the
tightening is what keeps the true speed inside X.  Every run goes through apmpc's public API:
the scenario is built once per worker process (:func:`apmpc.scenario_from_dict`), and each run
is that scenario with its own sensor noise, Kalman filter and prior
(:meth:`apmpc.scenario.loading.Scenario.run`).

Run i draws the prior's error e^-_0 = x(t_0) - x^-_0 inside the prior bound ||e||_2 <= e0_max
(the example's ``initial_error`` = 0.02): runs i = 0, 4, 8, ... at the 8 compass points of the
sphere ||e|| = e0_max (the axes and the diagonals, in turn), i = 1, 5, ... elsewhere on the
sphere, the other half uniformly inside the ball; the true x(t_0) is the example's [1, 0] and
the prior x^-_0 = x(t_0) - e^-_0.

* ``bounded``: uniform encoder noise |v_j| <= 0.01 (the example's), seeded per run; every other
  run at the extremes, v_j = +-0.01 with a random sign.  Counted: the samples (and runs) whose
  true error ||x(t_j) - x^_j||_2 exceeds the reported deterministic bound b_j
  (``metrics.estimation.error_bound.per_sample``), and the runs whose TRUE state leaves X at a
  recorded instant (the 0.01 s output grid and every event).  ``bounded.untightened``: the same
  runs (same priors, same noise) with :meth:`apmpc.Constraints.tightened` replaced by the
  identity, so that the QPs keep the estimate in X itself: how many runs' true state then
  leaves X.
* ``gaussian``: encoder noise v_j ~ N(0, 0.005^2), ``use_chance_bound = true``: the filter's
  chance bound over the run's 601 samples (failing with probability at most 0.01 over the run,
  a union bound) is Algorithm 3.1's e_max.  Counted: the runs whose error leaves the chance
  bound at least once, as a fraction with its Clopper-Pearson 95 % interval, against the stated
  0.01; and the runs whose true state leaves X.

The result is one flat JSON object (stable dotted keys, read by the documentation's claims
check) written to ``docs/measurements/output-feedback-monte-carlo.json``.

Usage::

    .venv/bin/python tools/output_feedback_monte_carlo.py            # 2000 runs, 2 workers
    .venv/bin/python tools/output_feedback_monte_carlo.py --runs 40 --workers 1 --out /tmp/mc.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
import tomllib
from collections.abc import Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np

import apmpc
from apmpc.models.constraints import Constraints
from apmpc.models.measurement import MeasurementNoise, Sensor
from apmpc.numerics.estimation import KalmanFilter
from apmpc.scenario.loading import EXAMPLES_DIR, Scenario

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "docs" / "measurements" / "output-feedback-monte-carlo.json"
EXAMPLE = "example:dc-motor-encoder"
SPEED_BOUND = 1.2
GAUSSIAN_STD = 0.005
CI_LEVEL = 0.95
VARIANTS = ("bounded", "untightened", "gaussian")
#: The tolerance of ``metrics.estimation.within_bound``: an error above b_j (1 + 1e-9) + 1e-12
#: exceeds the bound.
RTOL, ATOL = 1e-9, 1e-12


def scenario_table(variant: str) -> dict[str, Any]:
    """The example's table with the speed bound active, for one variant (``bounded`` and
    ``untightened``: the example's uniform noise; ``gaussian``: Gaussian noise and the chance
    bound opted in to)."""
    data = tomllib.loads((EXAMPLES_DIR / "dc-motor-encoder.toml").read_text(encoding="utf-8"))
    data["constraints"]["x_min"] = [-2.0, -SPEED_BOUND]
    data["constraints"]["x_max"] = [2.0, SPEED_BOUND]
    if variant == "gaussian":
        data["measurement"]["noise"] = {"kind": "gaussian", "std": GAUSSIAN_STD, "seed": 0}
        data["estimator"]["use_chance_bound"] = True
    return data


def build(variant: str) -> Scenario:
    """The variant's scenario (``untightened``: built with the tightening replaced by the
    identity, so that its QPs keep the estimate in X itself)."""
    data = scenario_table(variant)
    if variant != "untightened":
        return apmpc.scenario_from_dict(data, source=EXAMPLE, base=EXAMPLES_DIR)
    with mock.patch.object(Constraints, "tightened", lambda self, radius: self):
        return apmpc.scenario_from_dict(data, source=EXAMPLE, base=EXAMPLES_DIR)


class ExtremeNoise(MeasurementNoise):
    """Uniform noise pushed to its bound: v_j = +-bound, the sign of the uniform sample."""

    def sample(self, j: int) -> np.ndarray:
        return np.sign(super().sample(j)) * self.level


def prior_error(i: int, radius: float, rng: np.random.Generator) -> np.ndarray:
    """Run i's e^-_0 (the module docstring: compass points, the sphere, the ball)."""
    if i % 4 == 0:
        angle = (i // 4 % 8) * math.pi / 4.0
        return radius * np.array([math.cos(angle), math.sin(angle)])
    direction = rng.normal(size=2)
    direction /= np.linalg.norm(direction)
    return direction * (radius if i % 4 == 1 else radius * math.sqrt(rng.uniform()))


def run_once(sc: Scenario, variant: str, i: int, seed: int) -> dict[str, Any]:
    """Run i of a variant: its prior, noise and filter on the variant's scenario, and what it
    counts."""
    rng = np.random.default_rng([seed, i])
    kf0 = sc.estimator
    assert isinstance(kf0, KalmanFilter) and sc.sensor is not None
    e0 = prior_error(i, float(kf0.initial_error), rng)
    noise_seed = seed * 1_000_000 + i
    if variant == "gaussian":
        noise: MeasurementNoise = MeasurementNoise("gaussian", 1, GAUSSIAN_STD, seed=noise_seed)
    else:
        cls = ExtremeNoise if i % 2 == 0 else MeasurementNoise
        noise = cls("uniform", 1, sc.sensor.noise.level, seed=noise_seed)
    sensor = Sensor(sc.sensor.C, sc.sensor.period, noise)
    kf = KalmanFilter(sc.model, sensor, process_noise=kf0.W, initial_error=kf0.initial_error,
                      use_chance_bound=kf0.use_chance_bound, probability=kf0.probability)
    r = dataclasses.replace(sc, sensor=sensor, estimator=kf, x_hat0=sc.x0 - e0).run()
    te = r.estimates["t"]
    k = np.searchsorted(r.t, te - 1e-9)
    assert np.allclose(r.t[k], te, atol=1e-9), "a sensor sample is not a recorded instant"
    errors = np.linalg.norm(r.x[k] - r.estimates["x_hat"], axis=1)
    bound = np.asarray(r.metrics["estimation"]["error_bound"]["per_sample"])
    above = errors > bound * (1.0 + RTOL) + ATOL
    lo, hi = sc.strategy.plant_constraints.hard_state_box()
    violation = float(max(0.0, np.max(r.x - hi), np.max(lo - r.x)))
    return {"variant": variant, "i": i, "seed": seed,
            "completed": bool(r.completed and not r.failures),
            "samples": int(errors.size), "exceedances": int(np.sum(above)),
            "error_over_bound": float(np.max(errors / bound)),
            "violation": violation,
            "theorem_violations": int(r.metrics["theorem_checks"]["violated_no_fault"]),
            "transmissions": int(r.metrics["transmissions"]),
            "e_max": float(sc.strategy.state_error),
            "probability": r.metrics["estimation"]["error_bound"]["probability"],
            "union_samples": r.metrics["estimation"]["error_bound"]["samples"],
            "tightening": float(sc.strategy.tightening)}


_BUILT: dict[str, Scenario] = {}


def run_chunk(variant: str, indices: Sequence[int], seed: int) -> list[dict[str, Any]]:
    """Runs ``indices`` of a variant, on the variant's scenario built once per process."""
    from threadpoolctl import threadpool_limits
    with threadpool_limits(limits=1, user_api="blas"):     # small matrices: one BLAS thread
        if variant not in _BUILT:
            _BUILT[variant] = build(variant)
        return [run_once(_BUILT[variant], variant, i, seed) for i in indices]


def clopper_pearson(k: int, n: int, level: float = CI_LEVEL) -> tuple[float, float]:
    """The exact binomial (Clopper-Pearson) interval of k successes in n trials."""
    from scipy.stats import beta
    a = (1.0 - level) / 2.0
    lo = 0.0 if k == 0 else float(beta.ppf(a, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(1.0 - a, k + 1, n - k))
    return lo, hi


def _chunks(runs: int, size: int) -> Iterable[list[int]]:
    for start in range(0, runs, size):
        yield list(range(start, min(start + size, runs)))


def _read_rows(path: Path | None, seed: int) -> list[dict[str, Any]]:
    """The rows already in a checkpoint file (one JSON row a line) of this seed."""
    if path is None or not path.exists():
        return []
    rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip()]
    return [r for r in rows if r.get("seed") == seed]


def monte_carlo(runs: int = 2000, *, workers: int = 2, seed: int = 0,
                variants: Sequence[str] = VARIANTS, chunk: int = 20,
                rows_file: Path | None = None) -> dict[str, Any]:
    """``runs`` closed-loop runs of each variant (``workers`` processes; 1: in this process)
    and the flat summary of the module docstring.  With ``rows_file`` every finished chunk's
    rows are appended to it as they come, and the runs already there are not run again (a
    stopped measurement resumes)."""
    rows = [r for r in _read_rows(rows_file, seed) if r["variant"] in variants
            and r["i"] < runs]
    done = {(r["variant"], r["i"]) for r in rows}
    jobs = [(v, [i for i in c if (v, i) not in done]) for c in _chunks(runs, chunk)
            for v in variants]
    jobs = [(v, c) for v, c in jobs if c]
    start = time.perf_counter()

    def keep(part: list[dict[str, Any]]) -> None:
        rows.extend(part)
        if rows_file is not None:
            with rows_file.open("a", encoding="utf-8") as f:
                f.writelines(json.dumps(r) + "\n" for r in part)
        print(f"{len(rows)} of {runs * len(variants)} runs, "
              f"{time.perf_counter() - start:.0f} s", file=sys.stderr, flush=True)

    if workers <= 1:
        for v, c in jobs:
            keep(run_chunk(v, c, seed))
    else:
        os.environ.setdefault("OMP_NUM_THREADS", "1")       # the workers' BLAS: one thread
        with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
            for future in as_completed([pool.submit(run_chunk, v, c, seed) for v, c in jobs]):
                keep(future.result())
    rows.sort(key=lambda r: (r["variant"], r["i"]))
    wall = time.perf_counter() - start
    out: dict[str, Any] = {
        "scenario": EXAMPLE,
        "scenario.change": f"[constraints] |speed| <= {SPEED_BOUND} (x_min = [-2, "
                           f"-{SPEED_BOUND}], x_max = [2, {SPEED_BOUND}]): the speed bound "
                           "active",
        "strategy": "multiple-discretizations (Algorithm 3.1)",
        "seed": seed, "runs": runs,
        "samples_per_run": rows[0]["samples"] if rows else None,
        "e0_max": float(scenario_table("bounded")["estimator"]["initial_error"]),
        "e0_draws": "e^-_0 = x(t_0) - x^-_0 with ||e^-_0||_2 <= e0_max: a quarter of the runs "
                    "at the 8 compass points of the sphere, a quarter elsewhere on it, half "
                    "uniformly inside the ball",
        "X_checked_at": "every recorded instant: the 0.01 s output grid and every event",
    }
    by = {v: [r for r in rows if r["variant"] == v] for v in variants}
    for v, part in by.items():
        if not part:
            continue
        key = "bounded.untightened" if v == "untightened" else v
        outside = [r for r in part if r["violation"] > 0.0]
        exceeding = [r for r in part if r["exceedances"] > 0]
        out |= {f"{key}.runs": len(part),
                f"{key}.runs_failed": sum(not r["completed"] for r in part),
                f"{key}.e_max": part[0]["e_max"],
                f"{key}.state_tightening": part[0]["tightening"] if v != "untightened" else 0.0,
                f"{key}.samples_checked": sum(r["samples"] for r in part),
                f"{key}.exceedances": sum(r["exceedances"] for r in part),
                f"{key}.runs_exceeding": len(exceeding),
                f"{key}.max_error_over_bound": max(r["error_over_bound"] for r in part),
                f"{key}.true_state_outside_X": len(outside),
                f"{key}.max_state_violation": max(r["violation"] for r in part),
                f"{key}.theorem_violations_no_fault": sum(r["theorem_violations"]
                                                          for r in part),
                f"{key}.median_transmissions": float(np.median([r["transmissions"]
                                                                for r in part]))}
        if v == "bounded":
            out["bounded.noise"] = ("uniform |v_j| <= 0.01, seeded per run; every other run at "
                                    "the extremes v_j = +-0.01")
            out["bounded.bound_kind"] = "deterministic"
        if v == "untightened":
            out["bounded.untightened.how"] = ("the same runs with Constraints.tightened "
                                              "replaced by the identity")
        if v == "gaussian":
            n, k = len(part), len(exceeding)
            lo, hi = clopper_pearson(k, n)
            out |= {"gaussian.noise": f"gaussian std {GAUSSIAN_STD}, seeded per run",
                    "gaussian.bound_kind": "chance",
                    "gaussian.probability": part[0]["probability"],
                    "gaussian.union_over_samples": part[0]["union_samples"],
                    "gaussian.fraction_exceeding": k / n, "gaussian.ci_level": CI_LEVEL,
                    "gaussian.ci_low": lo, "gaussian.ci_high": hi}
    out |= {"machine": f"{platform.machine()} {platform.processor() or 'cpu'}, "
                       f"{os.cpu_count()} cores, {platform.system()} {platform.release()}",
            "python": platform.python_version(), "apmpc": apmpc.__version__,
            "workers": workers,
            "command": "python tools/output_feedback_monte_carlo.py --runs "
                       f"{runs} --workers {workers} --seed {seed}",
            "wall_time_s": round(wall, 1),
            "date_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=2000)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=OUT)
    parser.add_argument("--rows", type=Path, default=None,
                        help="checkpoint file of the finished runs (resumes a stopped run)")
    args = parser.parse_args(argv)
    result = monte_carlo(args.runs, workers=args.workers, seed=args.seed,
                         rows_file=args.rows)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
