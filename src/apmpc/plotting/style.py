"""The one style of every apmpc figure: fonts and sizes for a one- or two-column paper, a
colour-blind-safe palette with one colour per strategy, axis labels with units, the strip of
transmission marks under the data, legends outside the data, and the output format from the
file's suffix.

Every figure function of :mod:`apmpc.plotting` draws inside :func:`paper_style` and writes
with :func:`save`; the colours come from :func:`series_styles`, so that a strategy has the
same colour in every figure (Algorithm 3.1 blue, periodic MPC vermillion, ...).
"""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.colors import to_hex, to_rgb
from matplotlib.transforms import blended_transform_factory
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from matplotlib.typing import RcKeyType

#: Text widths of a paper, in inches: one column (IEEE 3.5 in) and two columns (7.16 in).
ONE_COLUMN = 3.5
TWO_COLUMN = 7.16

#: The Okabe-Ito palette (distinguishable with every common colour-vision deficiency).
OKABE_ITO = {"blue": "#0072B2", "vermillion": "#D55E00", "green": "#009E73",
             "orange": "#E69F00", "purple": "#CC79A7", "sky": "#56B4E9", "black": "#000000",
             "yellow": "#F0E442"}

#: One colour per strategy, matched against a series' label (lower case, first match wins):
#: the registry's strategy names and the thesis's algorithm numbers.  The periodic baseline is
#: black, so that it stands apart from every aperiodic scheme; the schemes that appear in one
#: table together (3.1 and 3.2; 3.1 and 4.2; 4.2, 5.1 and 5.2) have well-separated hues.
STRATEGY_COLORS: tuple[tuple[str, str], ...] = (
    (r"periodic", OKABE_ITO["black"]),
    (r"algorithm 3\.1|multiple-discretizations", OKABE_ITO["blue"]),
    (r"algorithm 3\.2|contractive-set", OKABE_ITO["green"]),
    (r"algorithm 4\.2|adaptive-samples", OKABE_ITO["vermillion"]),
    (r"algorithm 5\.1|intermittent-event", OKABE_ITO["purple"]),
    (r"algorithm 5\.2|variable-horizon", OKABE_ITO["sky"]),
    (r"event-triggered|self-triggered|feedback", OKABE_ITO["orange"]),
)

#: Colours of series that name no strategy, in order (the strategies' colours first unused).
CYCLE = tuple(OKABE_ITO[c] for c in ("blue", "vermillion", "green", "orange", "purple", "sky",
                                     "black"))

#: Line styles of the variants of one strategy (a second series of the same colour).
LINESTYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)))

#: Time axis label.
TIME_LABEL = "t [s]"

#: rcParams of every figure: serif text (STIX, like Times) at 8 pt, thin lines, light grid,
#: fonts embedded as TrueType in PDF (editable, accepted by publishers).
RC: dict[RcKeyType, Any] = {
    "font.family": "serif",
    "font.serif": ["STIXGeneral", "DejaVu Serif"],
    "mathtext.fontset": "stix",
    "font.size": 8.0,
    "axes.labelsize": 8.0,
    "axes.titlesize": 8.0,
    "figure.titlesize": 9.0,
    "xtick.labelsize": 7.0,
    "ytick.labelsize": 7.0,
    "legend.fontsize": 7.0,
    "legend.frameon": False,
    "lines.linewidth": 1.1,
    "lines.markersize": 4.0,
    "axes.linewidth": 0.6,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "grid.linewidth": 0.5,
    "xtick.major.width": 0.6,
    "ytick.major.width": 0.6,
    "xtick.direction": "out",
    "ytick.direction": "out",
    "axes.spines.top": False,
    "axes.spines.right": False,
    "pdf.fonttype": 42,
    "ps.fonttype": 42,
    "svg.fonttype": "path",
    "savefig.dpi": 300,
    "figure.dpi": 100,
}

#: The formats a figure is written in (the file's suffix decides).
FORMATS = ("png", "pdf", "svg")


@contextlib.contextmanager
def paper_style() -> Iterator[None]:
    """The rcParams of :data:`RC` for the figures made (and saved) inside the block."""
    with plt.rc_context(RC):
        yield


def label(name: str, unit: str | None = None) -> str:
    """An axis label: ``"position [m]"``, or the bare name without a unit."""
    return f"{name} [{unit}]" if unit else name


def labels(names: Sequence[str] | None, units: Sequence[str | None] | None, size: int,
           symbol: str) -> list[str]:
    """Axis labels of ``size`` states or inputs: the names (default ``symbol1..``) with their
    units where given."""
    names = list(names) if names else [f"{symbol}{i + 1}" for i in range(size)]
    units = list(units) if units else [None] * size
    return [label(n, u) for n, u in zip(names, units, strict=True)]


def strategy_color(text: str) -> str | None:
    """The colour of the strategy that ``text`` (a series label or strategy name) names, or
    None."""
    low = text.lower()
    for pattern, color in STRATEGY_COLORS:
        if re.search(pattern, low):
            return color
    return None


#: Shades of the variants of one strategy: the strategy's colour mixed with black (> 0) or
#: white (< 0), so that variants differ in lightness as well as in line style.
SHADES = (0.0, 0.45, -0.45, 0.7, -0.65)


def shade(color: str, amount: float) -> str:
    """``color`` mixed with black (``amount`` > 0) or white (< 0), as #rrggbb."""
    rgb = np.array(to_rgb(color))
    mixed = rgb * (1.0 - amount) if amount >= 0 else rgb + (1.0 - rgb) * -amount
    return to_hex(np.clip(mixed, 0.0, 1.0))


def series_styles(labels_: Sequence[str]) -> dict[str, tuple[str, Any]]:
    """``{label: (colour, linestyle)}``: each strategy its colour (:data:`STRATEGY_COLORS`),
    other series the unused colours of :data:`CYCLE` in turn, and the variants of one colour
    (e.g. "Algorithm 3.1" and "Algorithm 3.1 [printed P_f]") successive line styles and
    shades of it (:data:`SHADES`: darker, lighter, ...)."""
    out: dict[str, tuple[str, Any]] = {}
    named = {lab: strategy_color(lab) for lab in labels_}
    free = [c for c in CYCLE if c not in named.values()] or list(CYCLE)
    uses: dict[str, int] = {}
    k = 0
    for lab in labels_:
        color = named[lab]
        if color is None:
            color = free[k % len(free)]
            k += 1
        k_var = uses.get(color, 0)
        tone = SHADES[k_var % len(SHADES)]
        out[lab] = (shade(color, tone) if tone else color,
                    LINESTYLES[(k_var + k_var // len(SHADES)) % len(LINESTYLES)])
        uses[color] = k_var + 1
    return out


def transmission_strip(ax: Any, rows: Sequence[tuple[ArrayLike, str]
                                                | tuple[ArrayLike, str, Any]], *,
                       counts: bool = True) -> None:
    """Draw the transmission instants in their own thin axes ``ax`` (under the data, sharing
    its time axis): one row of ticks per run, top row first, in the run's colour, and the
    number of instants at the right end of each row.

    Parameters
    ----------
    ax : matplotlib.axes.Axes
        The strip's axes (nothing else is drawn in it).
    rows : sequence of (times, colour) or (times, colour, linestyle)
        Each run's transmission instants t_k, its colour and (optionally) its line style,
        shown as a short line right of the strip so that the variants of one colour can be
        told apart.
    counts : bool
        Write each row's number of instants right of the strip.
    """
    n = max(len(rows), 1)
    for k, row in enumerate(rows):
        times, color = row[0], row[1]
        ls = row[2] if len(row) > 2 else "-"
        y = n - 1 - k
        tk = np.asarray(times, float)
        ax.plot(tk, np.full_like(tk, y), linestyle="none", marker="|", color=color,
                markersize=5.0, markeredgewidth=0.8, gid="transmissions")
        if counts:
            trans = blended_transform_factory(ax.transAxes, ax.transData)
            ax.plot([1.006, 1.04], [y, y], color=color, linestyle=ls, linewidth=1.0,
                    transform=trans, clip_on=False, gid="strip-key")
            ax.annotate(f"{tk.size}", (1.045, y), xycoords=trans, va="center", ha="left",
                        fontsize=6.0, color=color, annotation_clip=False)
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_yticks([])
    ax.grid(False)
    ax.set_ylabel("$t_k$", rotation=0, ha="right", va="center")
    for side in ("left", "right", "top"):
        ax.spines[side].set_visible(False)
    ax.set_gid("transmission-strip")


def strip_inches(rows: int) -> float:
    """Height in inches of a transmission strip of ``rows`` runs (room for each row's count)."""
    return 0.12 + 0.11 * max(rows, 1)


def figure_legend(fig: Any, handles: Sequence[Any], labels_: Sequence[str], *,
                  ncols: int | None = None) -> Any:
    """One legend for the whole figure, under the axes (outside every data axes, so it
    covers no curve; the figure's title stays on top).  The figure must use the constrained
    layout."""
    if not handles:
        return None
    n = len(handles)
    cols = ncols or (n if n <= 3 else 2 if n == 4 else 3)
    return fig.legend(handles, labels_, loc="outside lower center", ncols=cols,
                      handlelength=2.4, columnspacing=1.4)


def figure_format(path: str | os.PathLike[str]) -> str:
    """The format a figure is written in: the file's suffix (``.png``, ``.pdf``, ``.svg``, or
    another that matplotlib writes); png when there is none."""
    ext = Path(path).suffix.lower().lstrip(".")
    return ext or "png"


def save(fig: Any, path: str | os.PathLike[str], *, metadata: Mapping[str, str] | None = None
         ) -> None:
    """Write ``fig`` in the format of the file's suffix (PNG at 300 dpi) and free it.  The
    bounding box is tight, so legends and marks outside the axes are kept."""
    fmt = figure_format(path)
    meta = dict(metadata or {})
    if fmt in ("pdf", "svg"):
        meta.setdefault("Creator", "apmpc")
    elif fmt == "png":
        meta.setdefault("Software", "apmpc")
    fig.savefig(path, format=fmt, bbox_inches="tight", pad_inches=0.02,
                metadata=meta or None)
    plt.close(fig)
