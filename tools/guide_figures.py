"""Draw the figures of the user guide (docs/guide/) from real runs.

    .venv/bin/python tools/guide_figures.py [--out docs/figures]

writes ``guide-timeline-dc-motor.svg``: the shaft angle of the DC motor example
(``example:dc-motor``) under periodic MPC and under Algorithm 3.1, with every transmission
instant of each run as a tick in its own strip under the states.  The runs are simulated here,
so the figure is what the code does today.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from apmpc.scenario.loading import load_scenario

ROOT = Path(__file__).resolve().parents[1]

#: The runs of the timeline: label, scenario, overrides.
RUNS = (
    ("periodic MPC (every 0.05 s)", "example:dc-motor", ["controller.strategy=periodic"]),
    ("Algorithm 3.1 (M = 10)", "example:dc-motor", []),
)


def timeline(out: Path) -> Path:
    """The DC motor's angle and speed under both runs, and their transmission instants."""
    results = [(label, load_scenario(name, overrides=ov).run()) for label, name, ov in RUNS]
    plt.rcParams.update({"svg.hashsalt": "apmpc-guide", "font.size": 9})
    fig, axes = plt.subplots(3, 1, figsize=(7.0, 4.6), sharex=True,
                             gridspec_kw={"height_ratios": [2.2, 2.2, 1.0]})
    colours = ("tab:gray", "tab:blue")
    for (label, res), colour in zip(results, colours, strict=True):
        x = np.asarray(res.x, float)
        axes[0].plot(res.t, x[:, 0], color=colour, label=label)
        axes[1].plot(res.t, x[:, 1], color=colour)
    axes[0].set_ylabel("angle (rad)")
    axes[1].set_ylabel("speed (rad/s)")
    axes[0].legend(loc="upper right", frameon=False)
    strip = axes[2]
    for row, ((_label, res), colour) in enumerate(zip(results, colours, strict=True)):
        times = np.asarray(res.report_times, float)
        strip.vlines(times, row + 0.15, row + 0.85, color=colour, linewidth=1.0)
        strip.text(1.01, row + 0.5, f"{res.metrics['transmissions']} transmissions",
                   transform=strip.get_yaxis_transform(), va="center", fontsize=8,
                   color=colour)
    strip.set_ylim(0, len(results))
    strip.set_yticks([0.5 + i for i in range(len(results))],
                     ["periodic", "Alg. 3.1"])
    strip.set_xlabel("time (s)")
    strip.set_xlim(0, float(results[0][1].t[-1]))
    for ax in axes:
        ax.spines[["top", "right"]].set_visible(False)
    fig.align_ylabels(axes)
    fig.tight_layout()
    path = out / "guide-timeline-dc-motor.svg"
    fig.savefig(path, metadata={"Date": None})
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "figures",
                        help="directory of the SVG files (default docs/figures)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    print(timeline(args.out))


if __name__ == "__main__":
    main()
