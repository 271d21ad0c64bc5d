"""Network files: several loops on one shared medium (``apmpc network``, ``apmpc capacity``).

A network file names the medium and the loops on it::

    name = "ten-motors"
    duration = 10.0                 # optional: default the first loop's scenario duration
    allow_large = false             # optional: run more loops than the size budget
                                    # (MAX_LOOPS, the [[loop]] counts summed)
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
    unset = ["estimator"]           # optional: dotted keys (or sections) of the scenario removed
    x0 = [[1, 0], [0.5, 0]]         # optional: one initial state per copy
    jitter = 0.1                    # else: x0 * (1 + jitter u), u uniform in [-1, 1]^n, seeded
    seed = 0

Validated like a scenario file: every key is checked, a key given twice in two spellings
(the quoted ``"uplink.loss"`` and the dotted ``uplink.loss`` or a sub-table; ``[[loop]]
strategy`` and its ``controller.strategy``; two names of one strategy in ``[strategies]``) is
an error, a ``[[loop]] scenario`` that is a network file is refused, and every message names
the network file and, for a loop, its ``[[loop]] N`` (and the scenario file and key when the
loop's scenario refuses).  A loop's ``unset`` keys are removed from its scenario before its
``strategy``, ``controller`` and ``x0`` go over it
(:func:`~apmpc.scenario.overrides.unset_keys`: a removed key that the loop also gives, or one
inside a key it gives, is an error; ``unset = ["controller"]`` with ``controller = {...}``
replaces the scenario's ``[controller]`` table).  The size budget, like the scenario's
(``[simulation] allow_large``), is at most :data:`MAX_LOOPS` loops in all (and at most that
many at ``apmpc capacity``'s largest count) unless ``allow_large = true``
(``--allow-large``).

Each copy is the loop's scenario built on its own
(:func:`~apmpc.scenario.build.scenario_from_dict` with the overrides), its ``[channel]``
replaced by the shared medium
(:mod:`apmpc.loop.medium`).  With ``tau_d = "mac"`` every strategy that compensates a delay
(Remarks 3.2 and 4.4: the ``tau_d`` key of Algorithms 3.1 and 4.2) gets the TDMA round-trip
bound 2 (F + s) unless its own ``tau_d`` is given.

:func:`apmpc.scenario.capacity.capacity` finds, per strategy, the largest number of copies
that fits on every one of several seeds (:meth:`Network.run`: each seed draws the losses, the
backoffs and the jitter of x0 afresh): every loop completes, keeps its constraints, misses no
deadline, runs on its fallback law at most 10 % of the time and converges within twice the
time it takes alone on an ideal channel (:func:`~apmpc.scenario.capacity.loops_fit`,
:meth:`Network.references`).
"""

from __future__ import annotations

import copy
import functools
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import as_matrix, boolean, in_interval, positive_int, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError
from ..loop.channel import Channel
from ..loop.controller_node import InitialDecisionFailed
from ..loop.engine import retry_timeout
from ..loop.many_loops import NetworkRun, SharedLink, run_loops
from ..loop.medium import MACS, Medium, mac_keys, make_medium
from ..loop.protocol import StateReport
from ..loop.simulation import ClosedLoop, SimulationOptions
from ..loop.wire import encode
from . import registry, schema
from .build import Scenario, scenario_from_dict
from .channels import build_channels, channel_keys
from .checks import check_keys as _check_keys
from .checks import section
from .overrides import apply_overrides, controller_for, unset_keys
from .read import EXAMPLE_PREFIX, EXAMPLES_DIR
from .read import read_file as _read

#: The single-loop references of :meth:`Network.references`, by scenario table.
_REFERENCES: dict[str, dict[str, Any]] = {}

# The keys of a network file: the schema's (apmpc.scenario.schema.NETWORK).
NETWORK_KEYS = schema.network_keys("")
MEDIUM_KEYS = schema.network_keys("channel")
LOOP_KEYS = schema.network_keys("loop")
#: Size budget of a network: loops in all (the ``[[loop]]`` counts summed; at ``apmpc
#: capacity``, its largest count times the ``[[loop]]`` entries), as the scenario's
#: :data:`~apmpc.scenario.sections.BUDGET`: more are refused unless ``allow_large = true``.
MAX_LOOPS = 1000


def run_seed(seed: int, run: int) -> int:
    """The seed of a random stream in the run seeded ``run`` (:meth:`Network.run`): ``seed``
    itself in run 0, else one drawn from ``numpy.random.SeedSequence([seed, run])``."""
    if run == 0:
        return seed
    return int(np.random.SeedSequence([seed, run]).generate_state(1, np.uint64)[0] >> 1)


@dataclass
class LoopEntry:
    """One ``[[loop]]`` of a network file: a scenario and how many copies of it."""

    index: int
    data: dict[str, Any]
    source: str
    base: Path | None
    count: int
    ref: str = ""
    """The ``scenario`` key as the network file writes it (for messages)."""
    strategy: str | None = None
    controller: dict[str, Any] = field(default_factory=dict)
    x0: np.ndarray | None = None
    jitter: float = 0.1
    seed: int = 0

    @property
    def where(self) -> str:
        return f"[[loop]] {self.index + 1}"

    def located(self, exc: InputError, medium: tuple[str, str] | None = None) -> InputError:
        """An error of this loop's scenario located in the network file: the key
        ``[[loop]] N (SCENARIO) KEY`` (``[[loop]] N controller.K`` or ``[[loop]] N x0`` for
        a key this entry gives), or, when ``medium`` = (key, what) is given and the scenario
        refuses the tau_d the medium gave it, that ``[channel]`` key."""
        key = exc.key or ""
        if medium is not None and key == "[controller] tau_d":
            return InputError(f"{medium[1]}, which {self.where} ({self.ref}) refuses: "
                              f"{exc.message}", key=medium[0])
        head = key.removeprefix("[controller] ").partition(".")[0]
        if key.startswith("[controller] ") and head in self.controller:
            return InputError(exc.message, key=f"{self.where} controller.{key[13:]}")
        if key == "[simulation] x0" and self.x0 is not None:
            return InputError(exc.message, key=f"{self.where} x0")
        if key.startswith(self.where):
            return InputError(exc.message, key=key)
        return InputError(exc.message, key=f"{self.where} ({self.ref}) {key}".rstrip())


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
    duration_given: bool = False
    """The file gives ``duration`` (else it is the first loop's scenario's, and
    :func:`~apmpc.scenario.capacity.capacity` lengthens it to 3 times the loops' single-loop
    convergence time)."""
    allow_large: bool = False
    """More than :data:`MAX_LOOPS` loops may run (the file's ``allow_large``)."""
    report_timeout: float | None = None
    """``[channel] timeout``: every loop's report retransmission timeout (None:
    :meth:`timeout`)."""
    mac_options: dict[str, Any] = field(default_factory=dict)
    """The ``[channel]`` keys of a plug-in MAC beyond ``slot`` and ``window`` (its entry's
    ``keys``), passed to its build."""

    def medium(self, loops: int, seed: int = 0) -> tuple[Medium, Channel]:
        """The shared medium for ``loops`` loops (its losses and propagation delay those of
        the ``[channel]`` keys' uplink), and the channel whose ``compute_delay`` delays every
        packet's submission (the downlink's); ``seed``: the run's seed (:meth:`run`)."""
        table = copy.deepcopy(self.channel_table)
        if seed:
            for sub in (table, table.get("uplink"), table.get("downlink")):
                if isinstance(sub, dict) and (sub is table or "seed" in sub):
                    sub["seed"] = run_seed(sub.get("seed", 0), seed)
        with section("channel"):
            link, down, _ = build_channels(table, self.base)
            return make_medium(self.mac, capacity=self.capacity, loops=loops, slot=self.slot,
                               window=self.window, seed=link.seed, channel=link,
                               **self.mac_options), down

    def _copy_data(self, entry: LoopEntry, strategy: str | None, tau_d: float
                   ) -> tuple[dict[str, Any], bool]:
        """A copy's scenario table, and whether its ``tau_d`` is the medium's."""
        data = copy.deepcopy(entry.data)
        data.pop("channel", None)              # the shared medium replaces the loop's channel
        with section("controller"):
            ctl = controller_for(data.get("controller"), strategy or entry.strategy,
                                 self.strategy_keys)
            ctl.update(entry.controller)
            if "strategy" not in ctl:
                raise InputError("is required", key="strategy")
            medium = tau_d > 0 and "tau_d" not in ctl and \
                "tau_d" in registry.lookup(ctl["strategy"], key="strategy").keys
        if medium:
            ctl["tau_d"] = tau_d
        data["controller"] = ctl
        return data, medium

    def _medium_tau_d(self, loops: int, tau_d: float) -> tuple[str, str]:
        """The ``[channel]`` key that gave the strategies ``tau_d``, and what it is."""
        if self.tau_d == "mac":
            return ("[channel] slot",
                    f"expected a shorter slot: the TDMA round trip it gives the strategies "
                    f"(tau_d = \"mac\"), tau_d = 2 (F + s) = 2 ({loops} + 1) x {self.slot:g} s "
                    f"= {tau_d:.4g} s")
        return ("[channel] tau_d", f"expected a smaller delay bound: tau_d = {tau_d:g} s")

    def _x0s(self, entry: LoopEntry, count: int, x0: Sequence[float] | np.ndarray,
             seed: int = 0) -> list[np.ndarray]:
        base = np.asarray(x0, float)
        if entry.x0 is not None:
            if count > entry.x0.shape[0]:
                raise InputError(f"gives {entry.x0.shape[0]} initial states for {count} copies",
                                 key=f"{entry.where} x0", source=self.source)
            return [entry.x0[j] for j in range(count)]
        rng = np.random.default_rng(run_seed(entry.seed, seed))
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

    def _copies(self, entry: LoopEntry, count: int, data: dict[str, Any], seed: int,
                progress: Callable[[str], None] | None = None,
                done: tuple[int, int] = (0, 0)) -> list[Scenario]:
        """The scenarios of ``count`` copies of ``entry`` built from ``data``, each with its
        initial state (:meth:`_x0s`); ``progress`` hears "built k of N loops" after each
        (``done``: the loops built before these, and N)."""
        first = scenario_from_dict(data, source=entry.source, base=entry.base,
                                   progress=progress)
        out = []
        for j, x0 in enumerate(self._x0s(entry, count, first.x0, seed)):
            if j == 0 and np.array_equal(x0, first.x0):
                out.append(first)
            else:
                copy_data = copy.deepcopy(data)
                copy_data.setdefault("simulation", {})["x0"] = x0.tolist()
                out.append(scenario_from_dict(copy_data, source=entry.source, base=entry.base))
            if progress is not None:
                progress(f"built {done[0] + len(out)} of {done[1]} loops")
        return out

    def build(self, count: int | None = None, strategy: str | None = None,
              progress: Callable[[str], None] | None = None, seed: int = 0
              ) -> tuple[list[Scenario], Medium, Channel]:
        """The scenarios of every copy and the medium of one run (``count``: copies of every
        ``[[loop]]`` instead of its own count; ``strategy``: every copy's strategy; ``seed``:
        the run's seed, :meth:`run`; ``progress``: one-line reports of the building, "built
        k of N loops").  Errors name the network file and the ``[[loop]] N``."""
        counts = [count or e.count for e in self.entries]
        total = sum(counts)
        try:
            tau_d = self.round_trip_bound(total)
            scenarios: list[Scenario] = []
            for entry, n in zip(self.entries, counts, strict=True):
                try:
                    data, medium = self._copy_data(entry, strategy, tau_d)
                    copies = self._copies(entry, n, data, seed, progress,
                                          (len(scenarios), total))
                except InputError as exc:
                    raise entry.located(exc, self._medium_tau_d(total, tau_d) if medium
                                        else None) from None
                for sc in copies:
                    sc.name = f"{sc.name}#{len(scenarios) + 1}"
                    scenarios.append(sc)
            return scenarios, *self.medium(total, seed)
        except InputError as exc:
            raise exc.located(source=self.source) from None

    def references(self, count: int | None = None, strategy: str | None = None,
                   seed: int = 0) -> list[dict[str, Any]]:
        """Each copy of the run :meth:`build` makes, alone on an ideal channel: its scenario
        with the copy's initial state, no ``[channel]`` and no ``tau_d`` from the medium,
        simulated over its scenario's duration, doubled up to three times until it converges.
        One dict per copy: ``convergence_time`` (None: not even in 8 durations), ``cost``,
        ``duration``.  Each distinct loop is simulated once per process (cached by its
        scenario table)."""
        out = []
        for entry in self.entries:
            try:
                data = self._copy_data(entry, strategy, 0.0)[0]
                first = scenario_from_dict(data, source=entry.source, base=entry.base)
            except InputError as exc:
                raise entry.located(exc).located(source=self.source) from None
            for x0 in self._x0s(entry, count or entry.count, first.x0, seed):
                copy_data = copy.deepcopy(data)
                copy_data.setdefault("simulation", {})["x0"] = x0.tolist()
                key = json.dumps({"source": entry.source, "data": copy_data}, sort_keys=True,
                                 default=str)
                if key not in _REFERENCES:
                    sc = scenario_from_dict(copy_data, source=entry.source, base=entry.base)
                    res = sc.run()
                    for _ in range(3):
                        if res.metrics["convergence_time"] is not None:
                            break
                        sc.duration *= 2.0
                        res = sc.run()
                    _REFERENCES[key] = {"convergence_time": res.metrics["convergence_time"],
                                        "cost": res.metrics["cost"], "duration": sc.duration}
                out.append(dict(_REFERENCES[key]))
        return out

    def run_duration(self, references: Sequence[dict[str, Any]]) -> float:
        """The duration of a capacity run: the file's ``duration`` when it gives one, else
        the longer of the first loop's scenario's and 3 times the slowest single-loop
        convergence time of ``references`` (:meth:`references`)."""
        if self.duration_given:
            return self.duration
        times = [r["convergence_time"] for r in references if r["convergence_time"]]
        return max([self.duration, *(3.0 * t for t in times)])

    def run(self, count: int | None = None, strategy: str | None = None,
            progress: Callable[[float, float], None] | None = None, seed: int = 0,
            duration: float | None = None, building: Callable[[str], None] | None = None
            ) -> NetworkRun:
        """Build and run every loop on the shared medium (:func:`apmpc.loop.many_loops.run_loops`).

        Parameters
        ----------
        count, strategy : optional
            As :meth:`build`.
        seed : int
            The run's seed: 0 runs the file as it is; another seed draws every random
            stream of the run afresh (:func:`run_seed`): the losses of ``[channel]`` (its
            ``seed``, and those of ``[channel.uplink]`` / ``[channel.downlink]``), CSMA's
            backoffs and every ``[[loop]]``'s jitter of x0.
        duration : float, optional
            Instead of the file's.
        progress : callable, optional
            ``progress(t, duration)`` during the run (:func:`~apmpc.loop.many_loops.run_loops`).
        building : callable, optional
            One-line reports while the loops are built (:meth:`build`).

        Raises
        ------
        InputError
            Bad input, or a loop whose first decision fails (naming the network file, the
            ``[[loop]] N`` and its scenario's key).
        """
        scenarios, medium, compute = self.build(count, strategy, building, seed=seed)
        owners = [e for e in self.entries for _ in range(count or e.count)]
        duration = self.duration if duration is None else duration
        loops = []
        for i, sc in enumerate(scenarios):
            timeout = self.report_timeout if self.report_timeout is not None else \
                self.timeout(sc, medium, len(scenarios))
            loops.append(ClosedLoop(
                sc.model, sc.strategy, sc.x0, duration,
                link=functools.partial(SharedLink, i, medium, compute=compute),
                timeout=timeout, options=SimulationOptions(
                    disturbance=sc.disturbance, output_step=sc.output_step,
                    convergence_radius=sc.convergence_radius, reltol=sc.reltol,
                    scenario=sc.name, strict_start=True, sensor=sc.sensor,
                    estimator=sc.estimator, x_hat0=sc.x_hat0,
                    settings={"scenario_file": sc.source, "network": self.source,
                              "medium": medium.describe()})))
        try:
            with section("channel"):           # a datagram longer than the TDMA slot
                return run_loops(loops, medium, duration, progress)
        except InputError as exc:
            raise exc.located(source=self.source) from None
        except InitialDecisionFailed as exc:
            i = next(i for i, loop in enumerate(loops)
                     if not loop.completed or not loop.controller.decisions)
            raise owners[i].located(scenarios[i].initial_failure(exc)).located(
                source=self.source) from None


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


def _given_twice(table: dict[str, Any], prefix: str = "") -> None:
    """Refuse a quoted dotted key (``"uplink.loss"``) whose dotted spelling (``uplink.loss``,
    or ``loss`` of the sub-table ``[...uplink]``) is given too: TOML keeps both, and one would
    silently win (the rule of :func:`~apmpc.scenario.solver_choice.solver_options`, "given twice").
    ``prefix``: where ``table`` is ("", "[channel] ", "[[loop]] 1 controller.")."""
    for key, value in table.items():
        if "." in key:
            node: Any = table
            for part in key.split("."):
                node = node.get(part, _MISSING) if isinstance(node, dict) else _MISSING
            if node is not _MISSING:
                raise InputError(f"is given twice (as the quoted name {key!r} and as the "
                                 f"dotted key or sub-table {key}); give it once",
                                 key=f"{prefix}{key}")
        if isinstance(value, dict):
            _given_twice(value, f"{prefix}{key}." if prefix else f"[{key}] ")
        elif isinstance(value, list):
            for j, item in enumerate(value):
                if isinstance(item, dict):
                    _given_twice(item, f"{prefix}{key}[{j}]." if prefix
                                 else f"[[{key}]] {j + 1} ")


_MISSING = object()


def _network(data: dict[str, Any], source: str, base: Path | None) -> Network:
    _given_twice(data)
    _check_keys(data, NETWORK_KEYS, "(top level)")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise InputError("expected a string", key="name")
    allow_large = boolean(data.get("allow_large", False), "allow_large")
    table = data.get("channel")
    if not isinstance(table, dict):
        raise InputError("the shared medium is required: capacity, mac, ...", key="[channel]")
    own = tuple(k for k in mac_keys() if k not in MEDIUM_KEYS)     # a plug-in MAC's keys
    _check_keys(table, (*MEDIUM_KEYS, *own, *channel_keys()), "[channel]")
    medium_keys = {k: table[k] for k in MEDIUM_KEYS if k in table}
    mac_options = {k: table[k] for k in own if k in table}
    rest = {k: v for k, v in table.items() if k not in MEDIUM_KEYS and k not in own}
    with section("channel"):
        if "capacity" not in medium_keys:
            raise InputError("is required (bytes per second)", key="capacity")
        capacity = positive_scalar(medium_keys["capacity"], "capacity")
        mac = MACS.choice(medium_keys.get("mac", "priority"), "mac").name
        slot = (positive_scalar(medium_keys["slot"], "slot") if "slot" in medium_keys
                else None)
        window = positive_int(medium_keys.get("window", 8), "window")
        bound = make_medium(mac, capacity=capacity, loops=1, slot=slot, window=window,
                            **mac_options).worst_case_delay()     # the MAC's own checks
        tau_d = medium_keys.get("tau_d", "mac" if bound is not None else 0.0)
        if tau_d == "mac" and bound is None:
            raise InputError(f"\"mac\" needs a MAC with a worst-case delay (tdma), not {mac}",
                             key="tau_d")
        if tau_d != "mac":
            tau_d = positive_scalar(tau_d, "tau_d", allow_zero=True)
        timeout = build_channels(rest, base)[2]        # validated once, here
    loops = data.get("loop")
    if not isinstance(loops, list) or not loops:
        raise InputError("at least one [[loop]] with a scenario is required", key="[[loop]]")
    total = 0
    for i, item in enumerate(loops):           # the budget before any scenario is read
        count = item.get("count", 1) if isinstance(item, dict) else 1
        total += positive_int(count, f"[[loop]] {i + 1} count")
        if total > MAX_LOOPS and not allow_large:
            raise InputError(f"makes {total} loops in all, over the size budget (loops <= "
                             f"{MAX_LOOPS}), which keeps a run within memory and time; set "
                             "allow_large = true (top level) to run it anyway",
                             key=f"[[loop]] {i + 1} count")
    entries = [_entry(i, item, base, source) for i, item in enumerate(loops)]
    strategy_keys = data.get("strategies", {})
    if not isinstance(strategy_keys, dict) or not all(isinstance(v, dict)
                                                      for v in strategy_keys.values()):
        raise InputError("expected a table of strategy names, each with a table of "
                         "[controller] keys", key="[strategies]")
    named: dict[str, str] = {}
    for key in strategy_keys:
        info = registry.lookup(key, key=f"[strategies] {key}")
        if info.name in named:
            raise InputError(f"is given twice (as {named[info.name]!r} and as {key!r}, two "
                             f"names of the strategy {info.name!r}); give it once",
                             key=f"[strategies] {key}")
        named[info.name] = key
    duration = (positive_scalar(data["duration"], "duration") if "duration" in data
                else positive_scalar(entries[0].data.get("simulation", {}).get("duration"),
                                     "duration"))
    return Network(name=name, source=source, duration=duration, mac=mac, capacity=capacity,
                   slot=slot, window=window, tau_d=tau_d, channel_table=rest, entries=entries,
                   base=base, strategy_keys=strategy_keys, duration_given="duration" in data,
                   allow_large=allow_large, report_timeout=timeout, mac_options=mac_options)


def _entry(i: int, item: Any, base: Path | None, network: str) -> LoopEntry:
    where = f"[[loop]] {i + 1}"
    item = _check_keys(item, LOOP_KEYS, where)
    if "scenario" not in item or not isinstance(item["scenario"], str):
        raise InputError("is required: a scenario file (relative to the network file) or "
                         "example:NAME", key=f"{where} scenario")
    ref = item["scenario"]
    path: str | Path = ref if ref.startswith(("example:", "thesis:")) or base is None \
        else base / ref
    try:
        data, source, scenario_base = _read(path)
    except InputError as exc:
        raise InputError(f"{ref}: {exc.message}", key=f"{where} scenario") from None
    if "loop" in data:
        itself = Path(path).resolve() == Path(network).resolve() \
            if isinstance(path, Path) else False
        raise InputError(f"{ref} is a network file, not a scenario"
                         + (" (this network file itself)" if itself else "")
                         + "; expected a scenario file or example:NAME", key=f"{where} scenario")
    count = positive_int(item.get("count", 1), f"{where} count")
    strategy = item.get("strategy")
    if strategy is not None:
        registry.lookup(strategy, key=f"{where} strategy")
    controller = item.get("controller", {})
    if not isinstance(controller, dict):
        raise InputError("expected a table of [controller] keys", key=f"{where} controller")
    if strategy is not None and "strategy" in controller:
        raise InputError(f"is given twice (as strategy = {strategy!r} and as controller."
                         f"strategy = {controller['strategy']!r}); give it once",
                         key=f"{where} strategy")
    x0 = None
    if "x0" in item:
        x0 = as_matrix(item["x0"], f"{where} x0")
    given = {**{f"controller.{k}": f"{where} controller" for k in controller},
             **({"controller.strategy": f"{where} strategy"} if strategy is not None else {}),
             **({"simulation.x0": f"{where} x0"} if x0 is not None else {})}
    removed = unset_keys(item.get("unset", []), f"{where} unset", given)
    if removed:
        data = apply_overrides(data, dict.fromkeys(removed), key=f"{where} unset")
    jitter = in_interval(item.get("jitter", 0.1), f"{where} jitter", 0.0, 1.0, closed="[]")
    return LoopEntry(index=i, data=data, source=source, base=scenario_base, count=count,
                     ref=ref, strategy=strategy, controller=controller, x0=x0, jitter=jitter,
                     seed=seed_value(item.get("seed", i), f"{where} seed"))
