"""Keep-latest frame feeding for live or real-time sources: a reader thread keeps only the newest frame."""

from __future__ import annotations

import collections
import threading
from collections.abc import Iterator
from typing import Any


class LatestFrameFeeder:
    """Reads a source on a thread and keeps only the newest frame; counts the frames it overwrote.

    ``skipped``: how many frames were overwritten; ``stale``: their ``(index, timestamp)``, oldest
    first, for the consumer to log and pop (bounded: past ``STALE_LOG`` unread entries only the
    count grows); ``error``: what ended the reader thread, if anything did.
    """

    STALE_LOG = 10000

    def __init__(self, source, stop: threading.Event) -> None:
        self.source, self.stop = source, stop
        self._slot = None
        self._cond = threading.Condition()
        self._done = False
        self.skipped = 0
        self.stale: collections.deque[tuple[int, float]] = collections.deque(maxlen=self.STALE_LOG)
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name="frame-feeder", daemon=True)

    def _run(self) -> None:
        try:
            for frame in self.source:
                if self.stop.is_set():
                    break
                with self._cond:
                    if self._slot is not None:
                        self.skipped += 1  # processing is behind: the older frame is dropped
                        self.stale.append((self._slot.index, self._slot.timestamp))
                    self._slot = frame
                    self._cond.notify()
        except BaseException as exc:  # surfaced to the consumer; the stream ends cleanly
            self.error = exc
        finally:
            with self._cond:
                self._done = True
                self._cond.notify()

    def __iter__(self) -> Iterator[Any]:
        self._thread.start()
        while True:
            with self._cond:
                while self._slot is None and not self._done and not self.stop.is_set():
                    self._cond.wait(0.1)
                if self._slot is None:
                    return
                frame, self._slot = self._slot, None
            yield frame
