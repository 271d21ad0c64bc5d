"""Host timings of the generated C plant node: ``node_on_datagram`` (envelope, HMAC-SHA256,
replay and time windows, decoding, the plant's checks, receive) and ``node_step`` (the node's
rules and the input), and ``node_poll_report`` (encoding and sealing a report).

For Algorithm 3.1 on Example 3.2 (4 states, tau_d = 0.1), the event-triggered rule (2.3)
on the spring-mass-damper and output feedback (dc-motor-encoder.toml: the node's steady-state
Kalman filter, sampled every 0.01 s, its estimate propagated exactly between samples with a
matrix exponential at every step), a closed loop is recorded with the Python plant node (the
scenario's model propagated exactly, the scenario's controller answering at once): every
datagram the node receives and every step (its time and measured state, or the sensor's y).
A small C driver (compiled with the node, ``-O2``) replays the recording ``--repeat`` times on
fresh nodes and times every call with ``clock_gettime`` -- no Python in the measured path.
On a Cortex-M4F the doubles are software floating point: these host figures say what each
call does, not what it costs on the board (docs/guide/microcontroller.md).

Run: ``python benchmarks/c_node.py [--quick]``; results in benchmarks/results/c_node.json.
"""

from __future__ import annotations

import argparse
import struct
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _stats import machine, summary, write_results

from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.engine import ModelDrive
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.sensing import ObservedDrive
from apmpc.loop.wire import encode
from apmpc.net.secure import Sealer
from apmpc.nodegen import NodeSpec, generate_node, node_spec
from apmpc.nodegen.host import c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, Scenario, load_scenario

EPOCH = 1.9e9
KEY = b"0123456789abcdef0123456789abcdef"
DRIVER = r"""
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "apmpc_node.h"
static double ns(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t);
                         return t.tv_sec * 1e9 + t.tv_nsec; }
#if APMPC_ESTIMATOR
#define MEASURED APMPC_P
#else
#define MEASURED APMPC_N
#endif
static apmpc_node node;
int main(int argc, char **argv) {
    FILE *f = fopen(argv[1], "rb"); long size; unsigned char *rec, *p, *end;
    int repeat = atoi(argv[2]), r; const char *names[3] = {"on_datagram", "step", "poll"};
    static unsigned char out[APMPC_REPORT_DATAGRAM];
    fseek(f, 0, SEEK_END); size = ftell(f); fseek(f, 0, SEEK_SET);
    rec = malloc(size); if (fread(rec, 1, size, f) != (size_t)size) return 1; fclose(f);
    for (r = 0; r < repeat; ++r) {
        node_init(&node, (const unsigned char *)"0123456789abcdef0123456789abcdef", 32, 0, 0,
                  1, 1.9e9);
        for (p = rec, end = rec + size; p < end;) {
            int kind = *p++; double t, t0, t1, x[MEASURED], u[APMPC_M]; unsigned len; size_t n;
            memcpy(&t, p, 8); p += 8;
            if (kind == 0) {
                memcpy(&len, p, 4); p += 4;
                t0 = ns(); node_on_datagram(&node, p, len, t, 1.9e9 + t); t1 = ns();
                p += len;
            } else {
                memcpy(x, p, sizeof x); p += sizeof x;
                t0 = ns(); node_step(&node, t, x, u); t1 = ns();
                printf("%s %.0f\n", names[1], t1 - t0);
                t0 = ns();
                while (node_poll_report(&node, out, sizeof out, &n, 1.9e9 + t)) {
                    t1 = ns(); printf("%s %.0f\n", names[2], t1 - t0); t0 = ns();
                }
                continue;
            }
            printf("%s %.0f\n", names[kind], t1 - t0);
        }
    }
    return 0;
}
"""


def record(example: str, duration: float) -> tuple[bytes, tuple[Scenario, NodeSpec]]:
    """The closed loop of ``example`` as driver records: (0, t, datagram) for a received
    packet, (1, t, x) for a step."""
    sc = load_scenario(EXAMPLES_DIR / example, overrides=[f"simulation.duration={duration}"])
    spec = node_spec(sc)
    est = sc.estimator
    node = PlantNode(sc.model.n, sc.model.m, Ledger(), timeout=spec.timeout, backoff=2.0,
                     max_backoff=8.0, input_box=sc.strategy.plant_constraints.input_box(),
                     sample_period=None if est is None else est.sensor.period)
    ctrl = ControllerNode(sc.strategy, Ledger())
    sealer = Sealer(KEY, session=7)
    truth = ModelDrive(sc.model, sc.x0, np.asarray(sc.strategy.Q, float),
                       np.asarray(sc.strategy.R, float), sc.output_step, None, {}, sc.reltol)
    drive: ModelDrive | ObservedDrive = truth
    measured: list[np.ndarray] = []
    if est is not None:                 # the node sees x^; the C node is given y
        correct = est.correct

        def recording(j: int, x_prior: np.ndarray, u: np.ndarray, y: np.ndarray) -> np.ndarray:
            measured.append(np.array(y, float))
            return correct(j, x_prior, u, y)

        est.correct = recording         # type: ignore[method-assign]
        drive = ObservedDrive(truth, est.sensor, est, Ledger(), m=sc.model.m, x_hat0=sc.x_hat0)
    out = bytearray()
    inbox: list[bytes] = []
    t, x, law, used = 0.0, drive.x, None, 0
    reports = [node.initial_report(0.0, x)]
    while True:
        for dg in inbox:
            out += struct.pack("<Bd", 0, t) + struct.pack("<I", len(dg)) + dg
        inbox = []
        if law is not None:
            node.applied(law.value(t, x))
        while (rep := node.act(t, x)) is not None:
            reports.append(rep)
        given = x if est is None else (measured[used] if len(measured) > used
                                       else np.full(est.sensor.p, np.nan))
        used = len(measured)
        out += struct.pack("<Bd", 1, t) + np.asarray(given, "<f8").tobytes()
        for rep in reports:
            packet = ctrl.receive(rep, t)
            if packet is not None:
                inbox.append(sealer.seal(encode(packet), sent_at=EPOCH + t))
                node.receive(packet, t)
        reports = []
        law, t_law = node.law(t)
        if t >= sc.duration - 1e-10:
            return bytes(out), (sc, spec)
        t_next = t if inbox else min(t_law, node.next_action(), drive.next_wake(t), sc.duration)
        drive.set_law(t, law)
        x = drive.advance(t_next)
        t = t_next


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    repeat = 20 if args.quick else 200
    results: dict[str, Any] = {"machine": machine(), "repeat": repeat}
    cc = c_compiler()
    if cc is None:
        raise SystemExit("no C compiler")
    for name, example, duration in (("algorithm-3.1", "cart-pendulum-self-triggered.toml", 10.0),
                                    ("event-triggered", "spring-mass-damper-event-triggered.toml",
                                     5.0),
                                    ("kalman-filter", "dc-motor-encoder.toml", 3.0)):
        recs, (sc, spec) = record(example, duration)
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            generate_node(sc, d, spec=spec)
            (d / "driver.c").write_text(DRIVER)
            (d / "records.bin").write_bytes(recs)
            subprocess.run([cc, "-std=c99", "-D_POSIX_C_SOURCE=200809L", "-O2",
                            "-ffp-contract=off", "-o", str(d / "driver"), str(d / "driver.c"),
                            str(d / "apmpc_node.c"), str(d / "sha256.c"), "-lm"], check=True)
            lines = subprocess.run([str(d / "driver"), str(d / "records.bin"), str(repeat)],
                                   capture_output=True, text=True, check=True).stdout.split()
        times: dict[str, list[float]] = {}
        for what, value in zip(lines[::2], lines[1::2], strict=True):
            times.setdefault(what, []).append(1e-9 * float(value))
        results[name] = {what: summary(v) for what, v in times.items()}
        for what, v in results[name].items():
            print(f"{name:16s} node_{what:12s} median {1e6 * v['median']:7.2f} us  p10 "
                  f"{1e6 * v['p10']:6.2f}  p90 {1e6 * v['p90']:6.2f}  max "
                  f"{1e6 * v['max']:7.2f}  n = {v['n']}")
    write_results("c_node", results)


if __name__ == "__main__":
    main()
