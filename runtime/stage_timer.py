"""Wall time per named stage: the one way the runtime keeps stage timings (docs/design.md, "Timings").

A :class:`StageTimer` belongs to one frame (its preparation stages) or one pair (fusion, matching,
LGR, ICP, acceptance). Stages accumulate: a stage that runs twice (a frame prepared again at another
model scale) adds up. A stream asks a frame's timer what ran since a :meth:`StageTimer.mark`, so the
frame's earlier work is not counted again in a later frame's result.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import contextmanager


class StageTimer:
    """Milliseconds per stage name, in the order stages first ran."""

    def __init__(self) -> None:
        self._events: list[tuple[str, float]] = []  # (stage, ms) in the order they ran

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """Time the ``with`` block as stage ``name`` (also when it raises: the time was spent)."""
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.add(name, (time.perf_counter() - t0) * 1e3)

    def add(self, name: str, ms: float) -> None:
        """Record ``ms`` milliseconds of stage ``name`` (measured elsewhere)."""
        self._events.append((name, float(ms)))

    def add_all(self, stages: dict[str, float]) -> None:
        """Record every stage of a ``{name: ms}`` mapping."""
        for name, ms in stages.items():
            self.add(name, ms)

    def mark(self) -> int:
        """A position in this timer's history, for :meth:`since`."""
        return len(self._events)

    def since(self, mark: int = 0) -> dict[str, float]:
        """``{stage: ms}`` of the stages recorded after ``mark`` (all of them by default)."""
        totals: dict[str, float] = {}
        for name, ms in self._events[mark:]:
            totals[name] = totals.get(name, 0.0) + ms
        return totals

    @property
    def ms(self) -> dict[str, float]:
        """``{stage: ms}`` of every stage recorded."""
        return self.since(0)


def pair_timings(pair: dict[str, float], ref: dict[str, float], src: dict[str, float]) -> dict[str, float]:
    """One flat ``{stage: ms}`` for a pair: the frames' stages as ``ref_<stage>`` / ``src_<stage>``,
    then the pair's own (the keys of ``timings_ms`` in every output)."""
    return {**{f"ref_{k}": v for k, v in ref.items()}, **{f"src_{k}": v for k, v in src.items()}, **pair}
