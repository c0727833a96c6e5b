"""Deadlines for onnxruntime runs: a run that overruns is told to stop (`RunOptions.terminate`).

onnxruntime checks the flag between kernels, so a graph that loops or is simply too costly stops
within about one kernel of its deadline, and the thread that ran it is free for the next batch
instead of every later frame queueing behind it. One watcher thread serves every run.
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import onnxruntime as ort

from strm.bundle.errors import STRMError

__all__ = ["InferenceTimeout", "run_with_deadline"]


class InferenceTimeout(STRMError):
    """A graph ran past its deadline and was stopped."""

    def __init__(self, what: str, timeout_s: float):
        self.timeout_s = timeout_s
        super().__init__(f"{what} ran past its deadline of {timeout_s:.3g} s and was stopped")


def is_terminated(exc: BaseException) -> bool:
    """onnxruntime's error for a run whose terminate flag was set (it raises an untyped error)."""
    return "terminate flag" in str(exc)


class RunWatchdog:
    def __init__(self) -> None:
        self._heap: list[tuple[float, int, ort.RunOptions]] = []
        self._ids = itertools.count()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None

    @contextmanager
    def deadline(self, timeout_s: float | None) -> Iterator[ort.RunOptions | None]:
        """RunOptions to pass to `session.run`, terminated `timeout_s` from now (None: no deadline)."""
        if timeout_s is None:
            yield None
            return
        opts = ort.RunOptions()
        entry = (time.monotonic() + timeout_s, next(self._ids), opts)
        with self._cond:
            heapq.heappush(self._heap, entry)
            if self._thread is None:
                self._thread = threading.Thread(target=self._watch, name="onnx-deadlines", daemon=True)
                self._thread.start()
            self._cond.notify()
        try:
            yield opts
        finally:
            with self._cond:  # done in time: forget it (a stale entry would only set a flag nobody reads)
                try:
                    self._heap.remove(entry)
                    heapq.heapify(self._heap)
                except ValueError:
                    pass

    def _watch(self) -> None:
        with self._cond:
            while True:
                if not self._heap:
                    self._cond.wait()
                    continue
                due, _, opts = self._heap[0]
                wait = due - time.monotonic()
                if wait > 0:
                    self._cond.wait(wait)
                    continue
                heapq.heappop(self._heap)
                opts.terminate = True


WATCHDOG = RunWatchdog()


def run_with_deadline(session: ort.InferenceSession, outputs, feeds: dict, timeout_s: float | None, what: str):
    """`session.run`, stopped with InferenceTimeout once it passes `timeout_s`."""
    with WATCHDOG.deadline(timeout_s) as opts:
        try:
            return session.run(outputs, feeds, opts)
        except Exception as exc:
            if opts is not None and timeout_s is not None and opts.terminate and is_terminated(exc):
                raise InferenceTimeout(what, timeout_s) from None
            raise
