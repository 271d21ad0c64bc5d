"""Size of the generated C plant node on a Cortex-M4F, per example scenario and per rule.

For every example scenario whose node can be generated (``apmpc codegen-node``), the core
(``apmpc_node.c``, ``sha256.c``) with the board-agnostic main ``node_board.c`` (its hooks as
empty stubs, no start-up code or vector table) is cross-compiled with Debian's
``gcc-arm-none-eabi``: ``-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os``,
newlib-nano, ``-ffunction-sections -Wl,--gc-sections``.  Reported: ``.text``, ``.rodata``,
``.data``, ``.bss``, flash (text + rodata + data), RAM (data + bss) and the worst stack depth
from ``main`` (the call graphs of ``-fstack-usage -fcallgraph-info=su``; libgcc's soft-double
routines and libm are compiled without it and add their own small frames).  The doubles of the
wire format are IEEE binary64 on the M4F's single-precision FPU, so double arithmetic is
libgcc's software floating point.

Then what each plan and rule costs: the Algorithm 3.1 node of Example 3.2 (4 states)
generated with more kinds enabled than its strategy emits (GridTrajectory, RelativeErrorRule,
PredictionErrorRule) -- the flash each one adds.

And what each estimator costs (output feedback): the DC motor of dc-motor.toml measuring its
angle only (dc-motor-encoder.toml) with the steady-state Kalman filter, the time-varying one
and a Luenberger observer, beside the same node measuring its state (dc-motor.toml); and the
extended Kalman filter (its CasADi-generated RK4 step and Jacobian, ``apmpc_ekf.c``, linked
in) on the pendulum of pendulum-adaptive-samples.toml measuring its angle only, beside that
example's node (``examples``), which measures its state.

Target (issue 31): an Algorithm 3.1 node of a 4-state plant in <= 32 KiB of flash and <= 8 KiB
of RAM (static RAM and stack).

Usage::

    .venv/bin/python tools/c_node_size.py            # writes docs/measurements/c-node-size.json
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "measurements" / "c-node-size.json"
FLASH_TARGET, RAM_TARGET = 32 * 1024, 8 * 1024
ALG31 = "cart-pendulum-self-triggered.toml"


def measure(sc, spec, directory: Path) -> dict:
    from apmpc.nodegen import generate_node
    from apmpc.nodegen.host import board_size
    generate_node(sc, directory, spec=spec)
    size = board_size(directory)
    return {"n": spec.n, "m": spec.m, "plans": list(spec.plans), "rules": list(spec.rules),
            "max_payload": spec.max_payload, **size,
            "ram_with_stack": size["ram"] + size["stack"]}


def estimator_scenarios() -> dict:
    """The DC motor measured (dc-motor.toml) and through its encoder with each estimator; the
    pendulum through its angle with the EKF."""
    import tomllib

    from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario, scenario_from_dict
    base = tomllib.loads((EXAMPLES_DIR / "dc-motor-encoder.toml").read_text())
    pendulum = tomllib.loads((EXAMPLES_DIR / "pendulum-adaptive-samples.toml").read_text())
    pendulum["plant"]["C"] = [[1.0, 0.0]]
    pendulum["measurement"] = {"period": 0.01, "noise": {"kind": "uniform", "bound": 0.002,
                                                         "seed": 2}}
    pendulum["estimator"] = {"kind": "ekf", "x0": [1.0, 0.0]}

    def variant(estimator: dict, drop: tuple[str, ...] = ()):
        data = {k: dict(v) if isinstance(v, dict) else v for k, v in base.items()}
        data["estimator"] = {**data["estimator"], **estimator}
        for key in drop:
            data["plant"].pop(key)
        return scenario_from_dict(data, source="dc-motor-encoder", base=EXAMPLES_DIR)

    return {
        "state measured (dc-motor.toml)": load_scenario(EXAMPLES_DIR / "dc-motor.toml"),
        "steady-state Kalman filter (dc-motor-encoder.toml)": variant({}),
        "time-varying Kalman filter": variant({"time_varying": True}),
        "Luenberger observer": variant({"kind": "luenberger", "poles": [0.5, 0.6]},
                                       drop=("process_noise",)),
        "extended Kalman filter (pendulum-adaptive-samples.toml, angle only)":
            scenario_from_dict(pendulum, source="pendulum-ekf", base=EXAMPLES_DIR),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    from apmpc.errors import InputError
    from apmpc.nodegen import node_spec
    from apmpc.nodegen.host import arm_compiler
    from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario
    if arm_compiler() is None:
        print("arm-none-eabi-gcc is not installed (apt-get install gcc-arm-none-eabi)",
              file=sys.stderr)
        return 1
    version = subprocess.run(["arm-none-eabi-gcc", "--version"], capture_output=True,
                             text=True, check=True).stdout.splitlines()[0]
    examples: dict[str, dict[str, Any]] = {}
    refused: dict[str, str] = {}
    rules: dict[str, dict[str, Any]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for path in sorted(EXAMPLES_DIR.glob("*.toml")):
            sc = load_scenario(path)
            try:
                spec = node_spec(sc)
            except InputError as exc:
                refused[path.name] = exc.one_line()
                continue
            examples[path.name] = row = measure(sc, spec, Path(tmp) / path.stem)
            print(f"{path.name:45s} flash {row['flash']:6d}  RAM {row['ram']:5d}  stack "
                  f"{row['stack']:4d}", flush=True)
        sc = load_scenario(EXAMPLES_DIR / ALG31)
        base = node_spec(sc)
        variants = {
            "as generated (SampleAndHold, LocalFeedback, HoldLast; ReportAt, NoReport)": base,
            "+ GridTrajectory": replace(base, plans=(*base.plans, "grid")),
            "+ RelativeErrorRule": replace(base, rules=(*base.rules, "relative-error")),
            "+ PredictionErrorRule": replace(base, rules=(*base.rules, "prediction-error")),
            "every plan and rule": replace(base, plans=(*base.plans, "grid"), rules=(
                *base.rules, "relative-error", "prediction-error")),
        }
        for name, spec in variants.items():
            rules[name] = measure(sc, spec, Path(tmp) / f"variant{len(rules)}")
        estimators: dict[str, dict[str, Any]] = {}
        for name, sc in estimator_scenarios().items():
            estimators[name] = measure(sc, node_spec(sc), Path(tmp) / f"est{len(estimators)}")
            print(f"{name:45s} flash {estimators[name]['flash']:6d}  RAM "
                  f"{estimators[name]['ram']:5d}", flush=True)
    alg31 = examples[ALG31]
    doc = {
        "what": "apmpc codegen-node on a Cortex-M4F: node_board.c + apmpc_node.c + sha256.c "
                "(+ apmpc_ekf.c with the EKF)",
        "compiler": version,
        "flags": "-mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -Os "
                 "-ffunction-sections -fdata-sections --specs=nano.specs -ffp-contract=off "
                 "-Wl,--gc-sections -nostartfiles",
        "host": platform.platform(),
        "command": "python tools/c_node_size.py",
        "target": {"scenario": ALG31, "flash": FLASH_TARGET, "ram": RAM_TARGET,
                   "flash_ok": alg31["flash"] <= FLASH_TARGET,
                   "ram_ok": alg31["ram_with_stack"] <= RAM_TARGET},
        "examples": examples, "refused": refused, "rule_costs": rules,
        "estimator_costs": estimators}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    print(f"Algorithm 3.1, 4 states: flash {alg31['flash']} B (target {FLASH_TARGET}), RAM "
          f"{alg31['ram']} B + stack {alg31['stack']} B (target {RAM_TARGET}); "
          f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
