"""The one inference worker: a thread that owns the policy and takes frames from a bounded queue.

Frames are scheduled in this one place (where cross-session batching would go), the event loop never runs
model code, and a full queue is refused at once (`QueueFull` → 429) instead of letting latency grow. Each job
carries a cancel flag that the route sets when its client goes away; the policy polls it between stages and
tokens (`cancelled=`), and a job cancelled while still queued is skipped without touching the model.
"""

from __future__ import annotations

import asyncio
import logging
import queue
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from bluevla.clients.protocol import ProtocolError
from bluevla.models.types import Cancelled, Decision, Frame, ModelInfo, Policy
from bluevla.service.metrics import ServiceMetrics

log = logging.getLogger("bluevla.worker")
_INPUT_FIELDS = ("image", "speed", "target_points", "mode", "ego")


class QueueFull(Exception):
    """The bounded queue has no room: answer 429 with Retry-After."""


class NotReady(Exception):
    """The policy is not loaded and warmed up yet: answer 503."""


class ShuttingDown(Exception):
    """The server is draining: new frames are refused, and frames the drain timeout left unfinished are failed
    with this (answer a JSON 503 with Retry-After, so a client moves to another replica)."""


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

    def __post_init__(self) -> None:
        self.future = self.loop.create_future()
        # a client that left never reads its future: mark the exception seen so asyncio does not warn
        self.future.add_done_callback(lambda f: f.cancelled() or f.exception())

    def cancel(self, error: BaseException | None = None) -> None:
        """Stop this job's work; `error` is the answer its client gets (None: the client left, nobody hears)."""
        if error is not None and self.cancel_error is None:
            self.cancel_error = error
        self._cancel.set()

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


def input_error(exc: ValueError) -> ProtocolError:
    """The policy's ValueError("<field>: ...") → ProtocolError naming that field (422)."""
    text = str(exc)
    name = text.split(":", 1)[0].strip()
    if name in _INPUT_FIELDS:
        kind = "invalid_image" if name == "image" else "invalid_field"
        return ProtocolError(kind, text.split(":", 1)[1].strip(), field=name)
    return ProtocolError("invalid_field", text)


class InferenceWorker:
    """Owns the policy on one thread. `start(load)` loads and warms up there; `ready` is set after warm-up."""

    def __init__(self, metrics: ServiceMetrics, queue_size: int):
        self.metrics = metrics
        self._queue: queue.Queue[Job | None] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self.policy: Policy | None = None
        self.info: ModelInfo | None = None  # set once loaded and warmed up
        self.ready = threading.Event()
        self.failure: BaseException | None = None  # why loading or warm-up failed
        self.admitting = True  # False once a drain began: submit refuses with ShuttingDown
        self._running: Job | None = None  # the job the worker thread holds now
        # frames submitted and not yet answered; a counter under a lock, because "queue empty and nothing
        # running" read from another thread has a gap between the worker's get() and its taking the job
        self._outstanding = 0
        self._lock = threading.Lock()

    def start(self, load: Callable[[], Policy], on_failure: Callable[[BaseException], None] | None = None) -> None:
        def run() -> None:
            try:
                policy = load()
                policy.warmup()  # one frame through every branch, before /readyz says 200
                self.policy, self.info = policy, policy.info()
                self.metrics.set_model(self.info.backbone, self.info.gate.sha256, float(policy.threshold))
            except BaseException as exc:  # reported through /readyz and the start-up log
                log.exception("loading or warming up the policy failed")
                self.failure = exc
                if on_failure is not None:
                    on_failure(exc)
                return
            self.ready.set()
            self._serve()

        self._thread = threading.Thread(target=run, name="bluevla-inference", daemon=True)
        self._thread.start()

    def submit(self, job: Job) -> None:
        if not self.admitting:
            raise ShuttingDown("the server is shutting down and takes no new frames")
        if not self.ready.is_set():
            raise NotReady("the policy is still loading or warming up" if self.failure is None
                           else f"the policy failed to load: {self.failure}")
        with self._lock:
            try:
                self._queue.put_nowait(job)
            except queue.Full:
                raise QueueFull(f"{self._queue.maxsize} frames already waiting") from None
            self._outstanding += 1
        self.metrics.waiting.inc()

    def stop_admitting(self) -> None:
        """The drain's first step: from now on submit raises ShuttingDown; queued and running frames go on."""
        self.admitting = False

    def idle(self) -> bool:
        """Nothing queued and nothing running: a drain is complete."""
        with self._lock:
            return self._outstanding == 0

    def _answered(self) -> None:
        with self._lock:
            self._outstanding -= 1

    def fail_pending(self) -> int:
        """The drain timed out: answer every queued frame with ShuttingDown and stop the running one (its client
        gets ShuttingDown too, once the policy notices the cancel flag). Returns how many frames were failed."""
        failed = self._fail_queued()
        running = self._running
        if running is not None:
            running.cancel(ShuttingDown("the server shut down while this frame ran"))
            failed += 1
        return failed

    def _fail_queued(self) -> int:
        failed = 0
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                return failed
            if job is not None:
                self.metrics.waiting.dec()
                job._resolve(error=ShuttingDown("the server shut down before this frame could run"))
                self._answered()
                failed += 1

    def stop(self, timeout: float = 30.0) -> None:
        """Finish the frame in hand, fail the queued ones (their clients get a 503), join the thread. After a
        drain nothing is left to fail; without one (tests, a failed start) this is the whole shutdown."""
        self.admitting = False
        self._fail_queued()
        if self._thread is not None and self._thread.is_alive():
            try:
                self._queue.put(None, timeout=timeout)
            except queue.Full:
                pass
            self._thread.join(timeout)
        close = getattr(self.policy, "close", None)  # a recording policy flushes its last shard
        if close is not None:
            close()

    def _serve(self) -> None:
        while True:
            job = self._queue.get()
            if job is None:
                return
            self.metrics.waiting.dec()
            if job.cancelled:  # its client left while it waited (or the server cancelled it)
                job._resolve(error=job.cancel_error or Cancelled())
                self._answered()
                continue
            job.started = time.monotonic()
            self._running = job
            self.metrics.running.inc()
            decision, error = None, None
            try:
                decision = self._infer(job)
            except Cancelled as exc:
                error = job.cancel_error or exc
            except ValueError as exc:
                error = input_error(exc)
            except Exception as exc:  # one bad frame must not kill the worker
                log.exception("inference failed for request %s", job.request_id)
                error = exc
            # not running any more before anyone hears the answer: a scrape right after a reply reads 0
            self.metrics.running.dec()
            self._running = None
            job._resolve(decision, error=error) if error is None else job._resolve(error=error)
            self._answered()

    def _infer(self, job: Job) -> Decision:
        assert self.policy is not None
        return self.policy.infer(
            job.frame,
            on_gate=lambda p, language: job._emit("gate", float(p), bool(language)),
            on_token=(lambda piece: job._emit("token", piece)) if job.events is not None else None,
            cancelled=lambda: job.cancelled,
        )
