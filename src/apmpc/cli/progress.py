"""The progress display of every command, on stderr: live rich lines on a terminal (a run's
simulated time, an activity with its elapsed time, a reproduction's targets and its ETA, a
sweep's cells, the network processes' status line), plain lines with the elapsed time
otherwise (never mixed into what a pipe reads on stdout).
"""

from __future__ import annotations

import math
import sys
import time
from typing import Any

from rich.markup import escape
from rich.progress import (
    BarColumn,
    Progress,
    ProgressColumn,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text

from . import output as ui


def clock(seconds: float) -> str:
    """A duration as h:mm:ss."""
    s = max(0, round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class EtaColumn(TimeRemainingColumn):
    """"ETA h:mm:ss": the task's own estimate (field ``eta``, seconds) or rich's from its
    speed; nothing for a task without a total."""

    def render(self, task: Any) -> Text:
        eta = task.fields.get("eta")
        if eta is not None:
            return Text(f"ETA {clock(eta)}", style="progress.remaining")
        if task.total is None:
            return Text("")
        return Text("ETA ", style="progress.remaining") + super().render(task)


class ElapsedColumn(TimeElapsedColumn):
    """"elapsed h:mm:ss"."""

    def render(self, task: Any) -> Text:
        return Text("elapsed ", style="progress.elapsed") + super().render(task)


class _Display:
    """What every display below shares: live bars on the error console (transient: they
    vanish when stopped, leaving the plain lines), plain lines stamped with the seconds
    elapsed, and the time since the display was made."""

    def __init__(self) -> None:
        self.t0 = time.perf_counter()
        self.progress: Progress | None = None

    def _live(self, *columns: ProgressColumn) -> Progress:
        """Start the live bars with these columns."""
        self.progress = Progress(*columns, console=ui.err, transient=True)
        self.progress.start()
        return self.progress

    def stop(self) -> None:
        """Remove the live bars."""
        if self.progress is not None:
            self.progress.stop()
            self.progress = None

    def elapsed(self) -> float:
        """Seconds since the display was made."""
        return time.perf_counter() - self.t0

    @staticmethod
    def _stamped(since: float, label: str, text: str) -> None:
        """A plain line "  [  12.3 s] label: text", the seconds counted from ``since``."""
        ui.err.print(f"  [{time.perf_counter() - since:7.1f} s] {label}: {text}",
                     markup=False, highlight=False, soft_wrap=True)


class RunProgress(_Display):
    """A run's simulated time against its duration, as a bar on a terminal that appears only
    when the run takes more than ``delay`` seconds (nothing otherwise)."""

    def __init__(self, label: str, delay: float = 2.0, enabled: bool = True):
        super().__init__()
        self.label = label
        self.delay = delay
        self.enabled = enabled and ui.err.is_terminal
        self.task: Any = None

    def __call__(self, t: float, total: float) -> None:
        if not self.enabled:
            return
        bars = self.progress
        if bars is None:
            if self.elapsed() < self.delay:
                return
            bars = self._live(TextColumn("{task.description}"), BarColumn(),
                              TextColumn("t = {task.completed:.2f} / {task.total:g}"),
                              ElapsedColumn(), EtaColumn())
            self.task = bars.add_task(self.label, total=total)
        bars.update(self.task, completed=t)

    def close(self) -> None:
        self.stop()


class Activity(_Display):
    """What a long command is doing, with the elapsed time, on stderr: a live line (spinner,
    text, elapsed time) on a terminal, plain lines "  [  12.3 s] label: text" otherwise."""

    def __init__(self, label: str):
        super().__init__()
        self.label = label
        if ui.err.is_terminal:
            self.task = self._live(SpinnerColumn(), TextColumn("{task.description}"),
                                   TimeElapsedColumn()).add_task(escape(label), total=None)

    def __call__(self, text: str) -> None:
        if self.progress is not None:
            self.progress.update(self.task, description=escape(f"{self.label}: {text}"))
        else:
            self._stamped(self.t0, self.label, text)

    def close(self, summary: str | None = None) -> None:
        """Remove the live line; ``summary`` is printed as a last plain line."""
        self.stop()
        if summary is not None:
            self._stamped(self.t0, self.label, summary)


class Reproduction(_Display):
    """``apmpc reproduce``'s progress on stderr.  On a terminal, two live bars: the target
    (for several targets the count done and the whole reproduction's ETA) with its elapsed
    time, and the current run (simulated time against its duration) with its elapsed time
    and ETA.  Otherwise plain lines "  [  12.3 s] target: running label", and "done in" each
    target (with the time left for several).

    The ETA is the targets' own estimates (:attr:`apmpc.thesis.Target.seconds`, measured on
    the reference machine) of what is left, scaled by how fast this machine has been so far
    against them (the time taken over the estimates of the targets done)."""

    def __init__(self, targets: list[Any]):
        super().__init__()
        self.names = [tg.name for tg in targets]
        known = [tg.seconds for tg in targets if tg.seconds is not None]
        fill = sum(known) / len(known) if known else 1.0
        self.estimates = [tg.seconds if tg.seconds is not None else fill for tg in targets]
        self.t_target = self.t0
        self.done = 0
        self.taken = 0.0                   # wall time of the targets done
        self.current = False               # a target is running
        self.name = ""

    def estimate(self) -> float:
        """The whole reproduction's estimate on the reference machine, seconds."""
        return sum(self.estimates)

    def _eta(self) -> float | None:
        if len(self.names) < 2:
            return None
        spent = sum(self.estimates[:self.done])
        speed = self.taken / spent if spent > 1.0 else 1.0
        left = sum(self.estimates[self.done + self.current:]) * speed
        if self.current:                   # what the current target has left
            left += max(0.0, self.estimates[self.done] * speed
                        - (time.perf_counter() - self.t_target))
        return left

    def start(self, name: str) -> None:
        """A target starts."""
        self.name, self.t_target, self.current = name, time.perf_counter(), True
        if self.done == 0 and len(self.names) > 1:
            from ..thesis import ESTIMATES_MEASURED_ON
            self._line(f"{len(self.names)} targets, estimated {clock(self.estimate())} on "
                       f"{ESTIMATES_MEASURED_ON}; the ETA follows this machine's pace")
        if not ui.err.is_terminal:
            return
        bars = self._live(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(),
                          TextColumn("{task.fields[count]}"), ElapsedColumn(), EtaColumn())
        n = len(self.names)
        count = f"target {self.done + 1} of {n}" if n > 1 else ""
        self.head = bars.add_task(escape(name), total=n if n > 1 else None,
                                  completed=self.done, count=count, eta=self._eta())
        self.run = bars.add_task("", total=None, count="", visible=False)

    def running(self, label: str) -> None:
        """A run of the target starts."""
        if self.progress is None:
            self._line(f"running {label}")
            return
        self.progress.update(self.head, eta=self._eta())
        self.progress.reset(self.run, total=None, description=escape(f"  {label}"), count="",
                            visible=True)

    def simulated(self, t: float, total: float) -> None:
        """The current run reached simulated time ``t`` of ``total``."""
        if self.progress is not None:
            self.progress.update(self.head, eta=self._eta())
            self.progress.update(self.run, total=total, completed=t,
                                 count=f"t = {t:.1f} / {total:g} s")

    def finish(self) -> float:
        """The target ended: its wall time (printed with the time left)."""
        self.stop()
        wall = time.perf_counter() - self.t_target
        self.done += 1
        self.taken += wall
        self.current = False
        eta = self._eta()
        self._line(f"done in {wall:.1f} s" + (
            f" ({self.done} of {len(self.names)} targets; ETA {clock(eta)})"
            if eta is not None and self.done < len(self.names) else ""))
        return wall

    def _line(self, text: str) -> None:
        self._stamped(self.t_target, self.name, text)


class SweepProgress(_Display):
    """Cells done / failed / remaining on stderr: a bar on a terminal, else a line at every
    tenth of the sweep."""

    def __init__(self, label: str, enabled: bool = True):
        super().__init__()
        self.label, self.enabled = label, enabled
        self.task: Any = None
        self.step = -1

    def __call__(self, ok: int, failed: int, total: int) -> None:
        if not self.enabled:
            return
        fields: dict[str, Any] = {"ok": ok, "failed": failed, "remaining": total - ok - failed}
        if ui.err.is_terminal:
            bars = self.progress
            if bars is None:
                bars = self._live(TextColumn("{task.description}"), BarColumn(),
                                  TextColumn("{task.fields[ok]} done, {task.fields[failed]} "
                                             "failed, {task.fields[remaining]} remaining"),
                                  TimeElapsedColumn(), TimeRemainingColumn())
                self.task = bars.add_task(escape(self.label), total=total, **fields)
            bars.update(self.task, completed=ok + failed, **fields)
        elif (step := 10 * (ok + failed) // max(total, 1)) != self.step:
            self.step = step
            ui.err.print(f"  {self.label}: {ok} done, {failed} failed, {fields['remaining']} "
                         "remaining", markup=False, highlight=False, soft_wrap=True)

    def close(self) -> None:
        self.stop()


class StatusLine:
    """A live status line on stderr: rewritten in place on a terminal (at most every 0.2 s),
    a line every ``every`` seconds otherwise; the last state is printed by :meth:`close`."""

    def __init__(self, enabled: bool = True, every: float = 5.0):
        self.enabled = enabled
        self.tty = ui.err.is_terminal
        self.every = 0.2 if self.tty else every
        self._last = -math.inf
        self._text = ""
        self._status: Any = None

    def __call__(self, status: Any) -> None:
        if not self.enabled:
            return
        self._status = status
        now = time.monotonic()
        if now - self._last >= self.every:
            self._last = now
            self._show()

    def _show(self) -> None:
        self._text = self._status.line()
        if self.tty:
            sys.stderr.write("\r\x1b[2K" + self._text)
            sys.stderr.flush()
        else:
            ui.err.print(self._text, markup=False, highlight=False)

    def close(self) -> None:
        if self.enabled and self._status is not None:
            self._show()
            if self.tty:
                sys.stderr.write("\n")

    def notice(self, text: str) -> None:
        """A message an operator must see (also with --quiet), on a line of its own."""
        if self.enabled and self.tty and self._text:
            sys.stderr.write("\r\x1b[2K")
            sys.stderr.flush()
        ui.err.print(f"warning: {text}", markup=False, highlight=False, soft_wrap=True)
        if self.enabled and self.tty and self._text:
            sys.stderr.write(self._text)
            sys.stderr.flush()
