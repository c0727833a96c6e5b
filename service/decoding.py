"""Frames are decoded here, before the inference queue: off the event loop and off the inference workers.

A JPEG's decoding cost is its pixels, whatever its bytes: 2 KB of flat colour can claim 4096x3072.
Decoded in the shared batch, one tenant's such frames would sit in front of every other tenant's
frames on that worker. Here each principal decodes at most `per_principal` frames at once on a shared
pool, and holds at most `bytes_per_principal` of decoded pixels in the pipeline (all principals
together at most `max_bytes`), so one tenant's costly frames wait for its own earlier frames, never
in front of another's. An attachment's frames still reach the queue in their order.
"""

from __future__ import annotations

import asyncio
import functools
import os
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

from service import images
from service.errors import FrameDeadlineExceeded
from service.frames import VIEW_PX, Admitted
from strm.bundle.errors import STRMError

__all__ = ["DecodeStage", "decoded_bytes", "prepare"]


def decoded_bytes(header: images.FrameHeader, size: tuple[int, int] | None = None) -> int:
    h, w = images.decoded_shape(header, _needed(size))
    return w * h * 3


def _needed(size: tuple[int, int] | None) -> tuple[int, int] | None:
    """What a frame must keep when decoded: the model's input and the view (the longer side VIEW_PX)."""
    return None if size is None else (max(size[0], VIEW_PX), max(size[1], VIEW_PX))


def prepare(data: bytes, header: images.FrameHeader, size: tuple[int, int] | None) -> tuple[np.ndarray, np.ndarray]:
    """The frame decoded and brought to its model's input size (w, h) as `Runtime.preprocess` would bring
    it (INTER_AREA: the same pixels; a large JPEG decoded reduced first, images.decode), and its small
    view; None: the size is not known, keep it whole."""
    rgb = images.decode(data, header, _needed(size))
    view = images.shrink(rgb, VIEW_PX)
    if size is not None and rgb.shape[1::-1] != tuple(size):
        rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
    return rgb, view


def _yield_to_inference(nice: int) -> None:
    """Decoding threads run at a lower scheduling priority than the inference workers (Linux: a thread's
    own nice value), so a flood of costly frames being decoded takes the cores only when inference
    leaves them idle; a small frame's decode is short either way."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (AttributeError, OSError):  # not Linux, or not allowed: the same priority as the rest
        pass


class DecodeStage:
    """Used on the event loop only (its counters need no lock); the decoding itself runs on `workers` threads."""

    def __init__(self, workers: int, per_principal: int, bytes_per_principal: int, max_bytes: int,
                 enqueue: Callable[[Admitted], None], fail: Callable[[Admitted, STRMError], None],
                 input_size: Callable[[Admitted], tuple[int, int] | None] = lambda job: None, nice: int = 5):
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="strm-decode",
                                       initializer=_yield_to_inference, initargs=(nice,))
        self.per_principal, self.bytes_per_principal, self.max_bytes = per_principal, bytes_per_principal, max_bytes
        self.enqueue, self.fail, self.input_size = enqueue, fail, input_size
        self._decoding: dict[str, int] = defaultdict(int)
        self._held: dict[str, int] = defaultdict(int)  # decoded bytes in the pipeline, per principal
        self._total = 0
        self._waiters: list[asyncio.Future] = []  # frames waiting for room, woken at every release
        self._tails: dict[int, asyncio.Future] = {}  # attachment id -> its newest frame's decode task

    @property
    def saturated(self) -> bool:
        """Decoded frames fill (nearly) all the room there is: new frames wait to be decoded."""
        return self._total >= 0.9 * self.max_bytes

    def _forget_tail(self, key, task: asyncio.Task) -> None:
        """A stream's last decode is done: forget it, unless a later one has taken its place."""
        if self._tails.get(key) is task:
            self._tails.pop(key, None)

    def submit(self, job: Admitted) -> None:
        """Decode `job` after the attachment's previous frame, then hand it to `enqueue`."""
        key = id(job.att)
        before = self._tails.get(key)
        task = asyncio.ensure_future(self._run(job, before))
        self._tails[key] = task
        task.add_done_callback(functools.partial(self._forget_tail, key))

    async def _run(self, job: Admitted, before: asyncio.Future | None) -> None:
        if before is not None:
            await asyncio.wait([before])  # order within the attachment; its outcome is its own
        principal, input_size = job.att.principal, self.input_size(job)
        size = decoded_bytes(job.header, input_size)
        size = min(size, self.bytes_per_principal)  # one frame over the share still gets in, alone
        try:
            while not (self._fits(principal, size) or job.future.done()):
                await self._changed()
            if job.future.done():  # cancelled, or answered while it waited
                return
            self._decoding[principal] += 1
            self._held[principal] += size
            self._total += size
            job.future.add_done_callback(lambda _f: self._release(principal, size))
            try:
                if time.monotonic() > job.deadline:
                    raise FrameDeadlineExceeded(f"frame {job.frame.sequence} waited past its deadline to be decoded")
                rgb, view = await asyncio.get_running_loop().run_in_executor(
                    self.pool, prepare, job.frame.data, job.header, input_size)
            finally:
                self._decoding[principal] -= 1
                self._wake()
            if not job.future.done():
                self.enqueue(job.with_rgb(rgb, view))
        except STRMError as exc:
            if not job.future.done():
                self.fail(job, exc)

    def _fits(self, principal: str, size: int) -> bool:
        if self._decoding[principal] >= self.per_principal:
            return False
        if self._held[principal] and self._held[principal] + size > self.bytes_per_principal:
            return False
        return not self._total or self._total + size <= self.max_bytes

    def _release(self, principal: str, size: int) -> None:
        self._held[principal] -= size
        self._total -= size
        if not self._held[principal]:
            del self._held[principal]
        self._wake()

    def _changed(self) -> asyncio.Future:
        """A future that resolves at the next release of a decode slot or of decoded bytes."""
        waiter = asyncio.get_running_loop().create_future()
        self._waiters.append(waiter)
        return waiter

    def _wake(self) -> None:
        waiters, self._waiters = self._waiters, []
        for waiter in waiters:
            if not waiter.done():
                waiter.set_result(None)

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)
