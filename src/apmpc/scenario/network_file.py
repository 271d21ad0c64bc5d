"""Network files: several loops on one shared medium (``apmpc network``, ``apmpc capacity``).

A network file names the medium and the loops on it::

    name = "ten-motors"
    duration = 10.0                 # optional: default the first loop's scenario duration
    [channel]                       # the shared medium
    capacity = 20000                # bytes per second of scenario time
    mac = "tdma"                    # "tdma" | "priority" | "csma"
    slot = 0.005                    # TDMA slot / CSMA contention slot (seconds)
    window = 8                      # CSMA backoff window (slots)
    tau_d = "mac"                   # the strategies' delay bound: "mac" (TDMA's worst-case
                                    # round trip, the default for TDMA) or a number (default 0)
    loss = 0.02                     # any [channel] key of a scenario: loss model, delay, seed
    seed = 1
    [strategies]                    # optional: [controller] keys for a strategy named by
    contractive-set = {M = 8, lambda = 0.95}   # `strategy` or `apmpc capacity --strategies`
    [[loop]]
    scenario = "../dc-motor.toml"   # relative to this file, or example:NAME
    count = 10                      # copies (default 1)
    strategy = "multiple-discretizations"   # optional: another strategy for these copies
    controller = {M = 8}            # optional: [controller] keys over the scenario's
    x0 = [[1, 0], [0.5, 0]]         # optional: one initial state per copy
    jitter = 0.1                    # else: x0 * (1 + jitter u), u uniform in [-1, 1]^n, seeded
    seed = 0

Each copy is the loop's scenario built on its own
(:func:`~apmpc.scenario.loading.scenario_from_dict` with the overrides), its ``[channel]``
replaced by the shared medium
(:mod:`apmpc.loop.medium`).  With ``tau_d = "mac"`` every strategy that compensates a delay
(Remarks 3.2 and 4.4: the ``tau_d`` key of Algorithms 3.1 and 4.2) gets the TDMA round-trip
bound 2 (F + s) unless its own ``tau_d`` is given.  :func:`capacity` finds, per strategy, the
largest number of copies that fits.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import as_matrix, in_interval, positive_int, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError
from ..loop.channel import Channel
from ..loop.controller_node import InitialDecisionFailed
from ..loop.engine import retry_timeout
from ..loop.many_loops import NetworkRun, SharedLink, run_loops
from ..loop.medium import MACS, Medium, make_medium
from ..loop.protocol import StateReport
from ..loop.simulation import ClosedLoop
from ..loop.wire import encode
from . import registry
from .loading import (
    EXAMPLE_PREFIX,
    EXAMPLES_DIR,
    Scenario,
    _check_keys,
    _read,
    build_channels,
    scenario_from_dict,
    section,
)
from .overrides import controller_for

NETWORK_KEYS = ("name", "description", "duration", "channel", "loop", "strategies")
MEDIUM_KEYS = ("capacity", "mac", "slot", "window", "tau_d")
LOOP_KEYS = ("scenario", "count", "strategy", "controller", "x0", "jitter", "seed")


@dataclass
class LoopEntry:
    """One ``[[loop]]`` of a network file: a scenario and how many copies of it."""

    index: int
    data: dict[str, Any]
    source: str
    base: Path | None
    count: int
    strategy: str | None = None
    controller: dict[str, Any] = field(default_factory=dict)
    x0: np.ndarray | None = None
    jitter: float = 0.1
    seed: int = 0

    @property
    def where(self) -> str:
        return f"[[loop]] {self.index + 1}"


@dataclass
class Network:
    """A validated network file: the medium's settings and the loops (see the module
    docstring); :meth:`build` makes the loops and the medium of one run, :meth:`run` runs it."""

    name: str
    source: str
    duration: float
    mac: str
    capacity: float
    slot: float | None
    window: int
    tau_d: float | str
    channel_table: dict[str, Any]
    entries: list[LoopEntry]
    base: Path | None = None
    strategy_keys: dict[str, dict[str, Any]] = field(default_factory=dict)

    def medium(self, loops: int) -> tuple[Medium, Channel]:
        """The shared medium for ``loops`` loops (its losses and propagation delay those of
        the ``[channel]`` keys' uplink), and the channel whose ``compute_delay`` delays every
        packet's submission (the downlink's)."""
        with section("channel"):
            link, down, _ = build_channels(self.channel_table, self.base)
            return make_medium(self.mac, capacity=self.capacity, loops=loops, slot=self.slot,
                               window=self.window, seed=link.seed, channel=link), down

    def _copy_data(self, entry: LoopEntry, strategy: str | None, tau_d: float) -> dict[str, Any]:
        data = copy.deepcopy(entry.data)
        data.pop("channel", None)              # the shared medium replaces the loop's channel
        ctl = controller_for(data.get("controller"), strategy or entry.strategy,
                             self.strategy_keys)
        ctl.update(entry.controller)
        if tau_d > 0 and "tau_d" in registry.lookup(ctl["strategy"]).keys:
            ctl.setdefault("tau_d", tau_d)
        data["controller"] = ctl
        return data

    def _x0s(self, entry: LoopEntry, count: int, x0: Sequence[float]) -> list[np.ndarray]:
        base = np.asarray(x0, float)
        if entry.x0 is not None:
            if count > entry.x0.shape[0]:
                raise InputError(f"gives {entry.x0.shape[0]} initial states for {count} copies",
                                 key=f"{entry.where} x0", source=self.source)
            return [entry.x0[j] for j in range(count)]
        rng = np.random.default_rng(entry.seed)
        out = [base.copy()]
        for _ in range(count - 1):
            out.append(base * (1.0 + entry.jitter * rng.uniform(-1.0, 1.0, base.size)))
        return out

    def round_trip_bound(self, loops: int) -> float:
        """The tau_d the strategies get: ``tau_d`` as given, or TDMA's 2 (F + s) for "mac"."""
        if self.tau_d != "mac":
            return float(self.tau_d)
        bound = self.medium(loops)[0].worst_case_delay()
        return 0.0 if bound is None else 2.0 * bound

    def timeout(self, scenario: Scenario, medium: Medium, loops: int) -> float:
        """A loop's report retransmission timeout on the shared medium: the loop's own
        (:func:`~apmpc.loop.engine.retry_timeout`), at least twice the MAC's round-trip bound,
        and at least twice the time every loop takes to exchange one report and one packet
        (a packet taken as twice a report's size): shorter, retries of a busy medium's
        delayed answers would flood it."""
        report = len(encode(StateReport(0, 0.0, np.zeros(scenario.model.n), "scheduled")))
        exchange = loops * medium.airtime(3 * report)
        return max(retry_timeout(medium.channel, medium.channel, scenario.strategy),
                   2.0 * self.round_trip_bound(loops), 2.0 * exchange)

    def build(self, count: int | None = None, strategy: str | None = None,
              progress: Callable[[str], None] | None = None
              ) -> tuple[list[Scenario], Medium, Channel]:
        """The scenarios of every copy and the medium of one run (``count``: copies of every
        ``[[loop]]`` instead of its own count; ``strategy``: every copy's strategy)."""
        counts = [count or e.count for e in self.entries]
        total = sum(counts)
        tau_d = self.round_trip_bound(total)
        scenarios: list[Scenario] = []
        for entry, n in zip(self.entries, counts, strict=True):
            data = self._copy_data(entry, strategy, tau_d)
            first = scenario_from_dict(data, source=entry.source, base=entry.base,
                                       progress=progress)
            for j, x0 in enumerate(self._x0s(entry, n, first.x0)):
                if j == 0:
                    sc = first
                else:
                    copy_data = copy.deepcopy(data)
                    copy_data["simulation"]["x0"] = x0.tolist()
                    sc = scenario_from_dict(copy_data, source=entry.source, base=entry.base)
                sc.name = f"{sc.name}#{len(scenarios) + 1}"
                scenarios.append(sc)
        return scenarios, *self.medium(total)

    def run(self, count: int | None = None, strategy: str | None = None,
            progress: Callable[[float, float], None] | None = None) -> NetworkRun:
        """Build and run every loop on the shared medium (:func:`apmpc.loop.many_loops.run_loops`).

        Raises
        ------
        InputError
            Bad input, or a loop whose first decision fails (naming its scenario's key).
        """
        scenarios, medium, compute = self.build(count, strategy)
        loops = []
        for i, sc in enumerate(scenarios):
            timeout = sc.timeout if sc.timeout is not None else self.timeout(sc, medium,
                                                                              len(scenarios))
            loops.append(ClosedLoop(
                sc.model, sc.strategy, sc.x0, self.duration,
                link=lambda controller, ledger, i=i: SharedLink(i, medium, controller, ledger,
                                                                compute),
                timeout=timeout, disturbance=sc.disturbance, output_step=sc.output_step,
                convergence_radius=sc.convergence_radius, reltol=sc.reltol, scenario=sc.name,
                strict_start=True, sensor=sc.sensor, estimator=sc.estimator, x_hat0=sc.x_hat0,
                settings={"scenario_file": sc.source, "network": self.source,
                          "medium": medium.describe()}))
        try:
            with section("channel"):           # a datagram longer than the TDMA slot
                return run_loops(loops, medium, self.duration, progress)
        except InitialDecisionFailed as exc:
            failed = next(sc for sc, loop in zip(scenarios, loops, strict=True)
                          if not loop.completed or not loop.controller.decisions)
            raise failed.initial_failure(exc) from None


#: Where the shipped network files are (``example:NAME`` names NAME.toml there).
NETWORKS_DIR = EXAMPLES_DIR / "networks"


def example_networks() -> dict[str, Path]:
    """The network files shipped with the package: ``{"example:NAME": path}``."""
    return {f"{EXAMPLE_PREFIX}{p.stem}": p for p in sorted(NETWORKS_DIR.glob("*.toml"))}


def load_network(path: str | Path) -> Network:
    """Read and validate a network file (module docstring): a path, or ``example:NAME`` for
    one shipped with the package (:func:`example_networks`)."""
    if str(path).startswith(EXAMPLE_PREFIX):
        shipped = example_networks()
        if str(path) not in shipped:
            raise InputError(f"no such example network; expected one of "
                             f"{', '.join(shipped)}", source=str(path))
        path = shipped[str(path)]
    data, source, base = _read(path)
    try:
        return _network(data, source, base)
    except InputError as exc:
        raise exc.located(source=source) from None


def _network(data: dict[str, Any], source: str, base: Path | None) -> Network:
    _check_keys(data, NETWORK_KEYS, "(top level)")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise InputError("expected a string", key="name")
    table = data.get("channel")
    if not isinstance(table, dict):
        raise InputError("the shared medium is required: capacity, mac, ...", key="[channel]")
    medium_keys = {k: table[k] for k in MEDIUM_KEYS if k in table}
    rest = {k: v for k, v in table.items() if k not in MEDIUM_KEYS}
    with section("channel"):
        if "capacity" not in medium_keys:
            raise InputError("is required (bytes per second)", key="capacity")
        capacity = positive_scalar(medium_keys["capacity"], "capacity")
        mac = medium_keys.get("mac", "priority")
        if mac not in MACS:
            raise InputError(f"unknown MAC {mac!r}; expected one of "
                             f"{', '.join(repr(m) for m in MACS)}", key="mac")
        slot = (positive_scalar(medium_keys["slot"], "slot") if "slot" in medium_keys
                else None)
        if mac in ("tdma", "csma") and slot is None:
            raise InputError(f"the {mac} MAC needs a slot length (seconds)", key="slot")
        window = positive_int(medium_keys.get("window", 8), "window")
        tau_d = medium_keys.get("tau_d", "mac" if mac == "tdma" else 0.0)
        if tau_d == "mac" and mac != "tdma":
            raise InputError(f"\"mac\" needs a MAC with a worst-case delay (tdma), not {mac}",
                             key="tau_d")
        if tau_d != "mac":
            tau_d = positive_scalar(tau_d, "tau_d", allow_zero=True)
        build_channels(rest, base)             # validated once, here
    loops = data.get("loop")
    if not isinstance(loops, list) or not loops:
        raise InputError("at least one [[loop]] with a scenario is required", key="[[loop]]")
    entries = [_entry(i, item, base) for i, item in enumerate(loops)]
    strategy_keys = data.get("strategies", {})
    if not isinstance(strategy_keys, dict) or not all(isinstance(v, dict)
                                                      for v in strategy_keys.values()):
        raise InputError("expected a table of strategy names, each with a table of "
                         "[controller] keys", key="[strategies]")
    for key in strategy_keys:
        registry.lookup(key, key=f"[strategies] {key}")
    duration = (positive_scalar(data["duration"], "duration") if "duration" in data
                else positive_scalar(entries[0].data.get("simulation", {}).get("duration"),
                                     "duration"))
    return Network(name=name, source=source, duration=duration, mac=mac, capacity=capacity,
                   slot=slot, window=window, tau_d=tau_d, channel_table=rest, entries=entries,
                   base=base, strategy_keys=strategy_keys)


def _entry(i: int, item: Any, base: Path | None) -> LoopEntry:
    where = f"[[loop]] {i + 1}"
    item = _check_keys(item, LOOP_KEYS, where)
    if "scenario" not in item or not isinstance(item["scenario"], str):
        raise InputError("is required: a scenario file (relative to the network file) or "
                         "example:NAME", key=f"{where} scenario")
    ref = item["scenario"]
    path: str | Path = ref if ref.startswith(("example:", "thesis:")) or base is None \
        else base / ref
    data, source, scenario_base = _read(path)
    count = positive_int(item.get("count", 1), "count") if "count" in item else 1
    strategy = item.get("strategy")
    if strategy is not None:
        registry.lookup(strategy, key=f"{where} strategy")
    controller = item.get("controller", {})
    if not isinstance(controller, dict):
        raise InputError("expected a table of [controller] keys", key=f"{where} controller")
    x0 = None
    if "x0" in item:
        x0 = as_matrix(item["x0"], f"{where} x0")
    jitter = in_interval(item.get("jitter", 0.1), "jitter", 0.0, 1.0, closed="[]")
    return LoopEntry(index=i, data=data, source=source, base=scenario_base, count=count,
                     strategy=strategy, controller=controller, x0=x0, jitter=jitter,
                     seed=seed_value(item.get("seed", i), "seed"))


def loops_fit(run: NetworkRun, violation_tol: float = 1e-6) -> tuple[bool, list[str]]:
    """Whether every loop of ``run`` converged, kept its constraints and met its deadlines; and
    what broke, loop by loop, when not."""
    broke = []
    per_loop = run.channel["per_loop"]
    for i, res in enumerate(run.results):
        why = []
        if not res.completed:
            why.append("failed: " + "; ".join(f["reason"] for f in res.failures[:1]))
        if res.metrics["convergence_time"] is None:
            why.append("did not converge")
        if res.metrics["max_constraint_violation"] > violation_tol:
            why.append(f"constraint violation {res.metrics['max_constraint_violation']:.3g}")
        if per_loop[i]["deadline_misses"]:
            why.append(f"{per_loop[i]['deadline_misses']} deadline misses")
        if why:
            broke.append(f"{res.scenario}: {', '.join(why)}")
    return not broke, broke


def capacity(network: Network, strategies: Sequence[str], lo: int, hi: int,
             progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """For every strategy, the largest number of copies of every ``[[loop]]`` in [lo, hi] for
    which every loop fits (:func:`loops_fit`), by bisection (the property is taken to be
    monotone in the count), and what broke first at the smallest count that does not fit.

    Returns
    -------
    dict
        ``{strategy: {"fits": N (0: not even lo), "first_failure": {"count", "broke"} or None,
        "runs": [{"count", "fits", "transmissions", "utilisation"}]}}``.
    """
    if not 1 <= lo <= hi:
        raise InputError(f"expected 1 <= lo <= hi, got {lo}:{hi}", key="--loops")
    out: dict[str, Any] = {}
    for name in strategies:
        registry.lookup(name, key="--strategies")
        runs: dict[int, tuple[bool, list[str], NetworkRun]] = {}

        def fits(n: int, name: str = name, runs: dict = runs) -> bool:
            if n not in runs:
                run = network.run(count=n, strategy=name)
                ok, broke = loops_fit(run)
                runs[n] = (ok, broke, run)
                if progress is not None:
                    progress(f"{name}: {n} loops {'fit' if ok else 'do not fit'}")
            return runs[n][0]

        if not fits(lo):
            best = 0
        elif fits(hi):
            best = hi
        else:
            a, b = lo, hi                      # fits(a), not fits(b)
            while b - a > 1:
                mid = (a + b) // 2
                a, b = (mid, b) if fits(mid) else (a, mid)
            best = a
        failing = [n for n, (ok, _, _) in sorted(runs.items()) if not ok]
        out[name] = {
            "fits": best,
            "first_failure": ({"count": failing[0], "broke": runs[failing[0]][1]}
                              if failing else None),
            "runs": [{"count": n, "fits": ok,
                      "transmissions": sum(r.metrics["transmissions"] for r in run.results),
                      "utilisation": run.channel["utilisation"]["mean"],
                      "deadline_misses": run.channel["deadline_misses"]}
                     for n, (ok, _, run) in sorted(runs.items())],
        }
    return out
