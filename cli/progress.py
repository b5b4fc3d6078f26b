"""Progress of long work, on a terminal and in a log.

On a terminal: a rich progress bar (done / total, elapsed, remaining). Anywhere else (CI logs, nohup,
a pipe) a bar draws nothing, so a long run would look dead: then a plain line goes to stderr at
most every :data:`LOG_EVERY_S` seconds and at the end, with the count, the rate and the ETA.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator

LOG_EVERY_S = 30.0

Report = Callable[[int, "int | None"], None]


class _LogLines:
    """``report(done, total)`` -> an occasional ``label: done/total units, rate/s, ETA`` line on ``stream``."""

    def __init__(self, label: str, unit: str, stream, every_s: float, start: int = 0) -> None:
        self.label, self.unit, self.stream, self.every_s = label, unit, stream, every_s
        self.t0 = time.monotonic()
        self.last = -float("inf")
        self.done, self.total = start, None
        self.start = start  # done before this run (a resumed job): not part of its rate

    def __call__(self, done: int, total: int | None = None) -> None:
        self.done, self.total = int(done), total
        now = time.monotonic()
        if now - self.last >= self.every_s or (total is not None and done >= total and done > 0):
            self.last = now
            self.stream.write(self.line(now) + "\n")
            self.stream.flush()

    def line(self, now: float) -> str:
        elapsed = now - self.t0
        rate = (self.done - self.start) / elapsed if elapsed > 0 else 0.0
        count = f"{self.done}/{self.total}" if self.total else f"{self.done}"
        text = f"{self.label}: {count} {self.unit}, {rate:.2f}/s, {elapsed:.0f} s elapsed"
        if self.total and rate > 0 and self.done < self.total:
            text += f", ETA {(self.total - self.done) / rate:.0f} s"
        return text


@contextlib.contextmanager
def progress(
    label: str, unit: str = "items", console=None, every_s: float = LOG_EVERY_S, start: int = 0
) -> Iterator[Report]:
    """Yield ``report(done, total)``: a progress bar on a terminal, occasional log lines elsewhere.

    Args:
        label: what is being done ("registering pairs").
        unit: what ``done`` counts ("pairs").
        console: the rich console of the bar (default: stderr).
        start: what was done before (a resumed job): the rate and the ETA count only what follows.
    """
    from rich.console import Console
    from rich.markup import escape
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    console = console or Console(stderr=True)
    if not console.is_terminal:
        yield _LogLines(label, unit, sys.stderr, every_s, start)
        return
    with Progress(
        TextColumn(escape(label)),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=True,
    ) as bar:
        task = bar.add_task(unit, total=None)
        yield lambda done, total=None: bar.update(task, completed=done, total=total)
