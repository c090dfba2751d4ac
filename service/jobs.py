"""One frame's journey through the worker, and the reasons a frame is refused without running.

A job may be claimed exactly once: by the worker when it starts the frame, or by the deadline timer on the event
loop when the frame's start deadline passes while it still waits. The claim is what makes "no frame starts after
its deadline" hold even though the two sides run on different threads.
"""

from __future__ import annotations

import asyncio
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bluevla.models.types import Frame


class QueueFull(Exception):
    """The bounded queue has no room: answer 429 with Retry-After."""


class NotReady(Exception):
    """The policy is not loaded and warmed up yet: answer 503."""


class ShuttingDown(Exception):
    """The server is draining: new frames are refused, and frames the drain timeout left unfinished are failed
    with this (answer a JSON 503 with Retry-After, so a client moves to another replica)."""


class DeadlineExceeded(Exception):
    """The frame could not start before its deadline (the client's, or --max-queue-delay-ms): answer 503 with
    Retry-After at once, because a driving decision that arrives late is of no use to the car."""


@dataclass
class Job:
    """One frame in flight. `events` (streaming only) receives ("gate", p, language), ("token", piece) ... and
    finally ("done",), always in that order (call_soon_threadsafe keeps the worker's order)."""

    frame: Frame
    loop: asyncio.AbstractEventLoop
    request_id: str = field(default_factory=lambda: uuid.uuid4().hex)
    received: float = field(default_factory=time.monotonic)  # monotonic seconds when the request arrived
    events: asyncio.Queue | None = None
    future: asyncio.Future = field(init=False)  # resolves to a Decision, or raises
    started: float | None = None  # monotonic seconds when the worker took it
    _cancel: threading.Event = field(default_factory=threading.Event)
    cancel_error: BaseException | None = None  # what the client hears when the server (not the client) cancelled
    deadline: float | None = None  # monotonic seconds by which the frame must start; None: no deadline
    estimate_s: float = 0.0  # expected service time when it was queued (the backlog estimate)
    _claimed: str | None = None  # "started" (the worker) or "expired" (the deadline timer); set once
    _claim_lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        self.future = self.loop.create_future()
        # a client that left never reads its future: mark the exception seen so asyncio does not warn
        self.future.add_done_callback(lambda f: f.cancelled() or f.exception())

    def cancel(self, error: BaseException | None = None) -> None:
        """Stop this job's work; `error` is the answer its client gets (None: the client left, nobody hears)."""
        if error is not None and self.cancel_error is None:
            self.cancel_error = error
        self._cancel.set()

    def claim(self, by: str) -> bool:
        """Take the job for `by` ("started" or "expired"); False when the other side took it first."""
        with self._claim_lock:
            if self._claimed is not None:
                return False
            self._claimed = by
            return True

    @property
    def expired(self) -> bool:
        return self._claimed == "expired"

    def expire(self) -> None:
        """The deadline timer (event loop): answer now unless the worker has started the frame."""
        if self.claim("expired"):
            self._resolve(error=DeadlineExceeded("the frame could not start before its deadline"))

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def elapsed_s(self) -> float:
        """Seconds since the request arrived (the request-duration metric)."""
        return time.monotonic() - self.received

    def queue_ms(self) -> float:
        return 1000.0 * ((self.started or time.monotonic()) - self.received)

    def _post(self, fn: Callable, *args: Any) -> None:
        """Hand something to the event loop from the worker thread (the loop may be gone at shutdown)."""
        try:
            self.loop.call_soon_threadsafe(fn, *args)
        except RuntimeError:
            pass

    def _emit(self, *event: Any) -> None:
        if self.events is not None:
            self._post(self.events.put_nowait, event)

    def _resolve(self, result: Any = None, error: BaseException | None = None) -> None:
        def settle() -> None:
            if self.future.done():
                return
            if error is not None:
                self.future.set_exception(error)
            else:
                self.future.set_result(result)

        self._post(settle)
        self._emit("done")  # after every gate/token event: the stream reader stops here
