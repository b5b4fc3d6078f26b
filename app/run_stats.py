"""The counters of one ``run``: what ``summary.json`` reports besides the bundle, source and folder,
and :class:`SourceDrops`, which turns the frames a source dropped into ``frames.jsonl`` records.

Every frame that did not make a trajectory line is counted once, by cause, in ``dropped``:

* ``bad_frame``: reached the run but could not be used (an ``InputError``: no valid depth, no camera);
* ``error``: reached the run and failed with an unexpected error (logged with its traceback);
* ``unwritten``: registered, but its outputs could not be written (disk full; the stream stops);
* ``source_skipped``: the source could not decode it (``FrameSource.skip_bad`` / ``bad_frames``);
* ``source_lost``: the device lost it (sequence-number gaps, a partial frame at a disconnect:
  ``FrameSource.dropped_frames``);
* ``stale``: overwritten by a newer frame while processing was behind (keep-latest feeding).
"""

from __future__ import annotations

import collections
import dataclasses
from dataclasses import dataclass, field
from typing import Any

DROP_CAUSES = ("bad_frame", "error", "unwritten", "source_skipped", "source_lost", "stale")


@dataclass
class RunStats:
    frames_in: int = 0
    processed: int = 0
    registered: int = 0
    tracked: int = 0  # of the registered: by a verified motion prediction (runtime/tracking.py)
    failed: int = 0
    bad_frames: int = 0
    errors: int = 0
    skipped_latest: int = 0
    unwritten: int = 0
    over_budget: int = 0
    keyframes: int = 0
    wall_s: float = 0.0
    latency_ms_sum: float = 0.0
    latency_ms_max: float = 0.0
    stopped_by: str = "end of stream"
    failure: str | None = None  # why the stream failed (source lost, outputs not writable), or None
    source_stats: dict[str, int] = field(default_factory=dict)

    def fail(self, reason: str) -> None:
        """The stream stops because of ``reason`` and has failed (``run`` exits 1)."""
        self.stopped_by = self.failure = reason

    def snapshot(self) -> RunStats:
        return dataclasses.replace(self, source_stats=dict(self.source_stats))

    def restore(self, snapshot: RunStats) -> None:
        """Undo the counting since ``snapshot`` (a frame whose outputs did not land); keeps ``stopped_by``."""
        for f in dataclasses.fields(self):
            if f.name != "stopped_by":
                setattr(self, f.name, getattr(snapshot, f.name))

    def dropped(self) -> dict[str, int]:
        """Frames without a trajectory line, by cause (module docstring)."""
        return {
            "bad_frame": self.bad_frames,
            "error": self.errors,
            "unwritten": self.unwritten,
            "source_skipped": int(self.source_stats.get("bad_frames", 0)),
            "source_lost": int(self.source_stats.get("dropped_frames", 0)),
            "stale": self.skipped_latest,
        }

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["fps"] = self.processed / self.wall_s if self.wall_s > 0 else 0.0
        d["latency_ms_mean"] = self.latency_ms_sum / self.processed if self.processed else 0.0
        d["dropped"] = dropped = self.dropped()
        d["dropped_total"] = sum(dropped.values())
        if d["failure"] is None and not self.processed:
            causes = ", ".join(f"{n} {cause}" for cause, n in dropped.items() if n) or "the source gave none"
            d["failure"] = f"no frame was processed ({causes})"
        d["ok"] = d["failure"] is None
        return d


class SourceDrops:
    """The frames dropped before they reached the run, as ``frames.jsonl`` records (``status: dropped``).

    ``source.skip_bad(what, why, index)`` is observed call by call (it runs on the feeder's thread for live
    sources: events are queued and written by the run loop); ``source.dropped_frames`` is a counter
    only, so its growth becomes one record with a ``count``; the feeder hands over the index and
    timestamp of every stale frame. :meth:`final_records` adds a ``count`` record for what a counter
    holds beyond the observed events, so the records always add up to the summary's counts.
    """

    def __init__(self, source: Any, feeder: Any = None) -> None:
        self.source, self.feeder = source, feeder
        self._skips: collections.deque[tuple[int | None, str]] = collections.deque()  # (index, reason)
        self._written = dict.fromkeys(("source_skipped", "source_lost", "stale"), 0)
        self._observing = False
        original = getattr(source, "skip_bad", None)
        if callable(original):

            def skip_bad(what: str, why: str, index: int | None = None) -> None:
                original(what, why, index)
                self._skips.append((index, f"{what}: {why}"))  # after the count: the counter never lags a record

            try:
                source.skip_bad = skip_bad  # shadows the method for this source only, until final_records
                self._observing = True
            except AttributeError:  # a source that takes no attributes: counts only
                pass

    def _record(self, cause: str, count: int = 1, **fields: Any) -> dict[str, Any]:
        self._written[cause] += count
        return {**fields, "status": "dropped", "dropped": cause, **({"count": count} if count != 1 else {})}

    def records(self) -> list[dict[str, Any]]:
        """The drops seen since the last call, oldest first."""
        out = []
        while self._skips:  # keyed by index like every frame's record (None: a frame the source never numbered)
            index, reason = self._skips.popleft()
            out.append(self._record("source_skipped", index=index, reason=reason))
        stale = getattr(self.feeder, "stale", None)
        while stale:
            index, timestamp = stale.popleft()
            out.append(self._record("stale", index=int(index), timestamp=float(timestamp)))
        lost = int(getattr(self.source, "dropped_frames", 0)) - self._written["source_lost"]
        if lost > 0:
            out.append(self._record("source_lost", lost, reason="lost by the device (sequence gap or disconnect)"))
        return out

    def final_records(self) -> list[dict[str, Any]]:
        """:meth:`records`, plus one ``count`` record per counter that holds more than was reported.

        Called once the source is closed; the source's own ``skip_bad`` is restored.
        """
        if self._observing:
            vars(self.source).pop("skip_bad", None)
            self._observing = False
        out = self.records()
        totals = {
            "source_skipped": int(getattr(self.source, "bad_frames", 0)),
            "stale": int(getattr(self.feeder, "skipped", 0)),
        }
        for cause, total in totals.items():
            if total > self._written[cause]:
                out.append(self._record(cause, total - self._written[cause], reason="counted without details"))
        return out
