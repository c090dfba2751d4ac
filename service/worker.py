"""The one inference worker: a thread that owns the policy and takes frames from a bounded queue.

Frames are scheduled in this one place (where cross-session batching would go), the event loop never runs
model code, and a full queue is refused at once (`QueueFull` → 429) instead of letting latency grow. Each job
carries a cancel flag that the route sets when its client goes away; the policy polls it between stages and
tokens (`cancelled=`), and a job cancelled while still queued is skipped without touching the model.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from bluevla.clients.protocol import ProtocolError, clean_message
from bluevla.models.types import Cancelled, Decision, ModelInfo, Policy
from bluevla.service.backlog import ServiceTimes
from bluevla.service.jobs import DeadlineExceeded, Job, NotReady, QueueFull, ShuttingDown
from bluevla.service.metrics import ServiceMetrics

__all__ = ["DeadlineExceeded", "InferenceWorker", "Job", "NotReady", "QueueFull", "ShuttingDown", "input_error"]

log = logging.getLogger("bluevla.worker")
_INPUT_FIELDS = ("image", "speed", "target_points", "mode", "ego")


def input_error(exc: ValueError) -> ProtocolError:
    """The policy's ValueError("<field>: ...") → ProtocolError naming that field (422)."""
    text = clean_message(str(exc))  # e.g. PIL's "cannot identify image file <_io.BytesIO object at 0x…>"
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
        self.times = ServiceTimes()  # measured per-branch service seconds
        self._queued_s = 0.0  # sum of the queued jobs' estimates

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
        estimate = self.times.estimate(job.frame.mode)
        with self._lock:
            if self._queue.full():
                raise QueueFull(f"{self._queue.maxsize} frames already waiting")
            if job.deadline is not None:
                start = time.monotonic() + self._backlog_locked()
                if start > job.deadline:  # refused now rather than when the deadline has passed
                    raise DeadlineExceeded(f"the frame would start in about {start - job.received:.2f} s, after "
                                           f"its deadline of {job.deadline - job.received:.2f} s")
            job.estimate_s = estimate
            self._queue.put_nowait(job)  # cannot be full: only submit puts, under this lock
            self._outstanding += 1
            self._queued_s += estimate
        self.metrics.waiting.inc()
        if job.deadline is not None:  # answer at the deadline even if the estimate was wrong
            timer = job.loop.call_later(max(0.0, job.deadline - time.monotonic()), job.expire)
            job.future.add_done_callback(lambda _: timer.cancel())

    def _backlog_locked(self) -> float:
        running = self._running
        left = 0.0
        if running is not None and running.started is not None:
            left = max(0.0, running.estimate_s - (time.monotonic() - running.started))
        return self._queued_s + left

    def backlog_s(self) -> float:
        """Expected seconds until the work already accepted is done (queued estimates + the running rest)."""
        with self._lock:
            return self._backlog_locked()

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

    def _dequeued(self, job: Job) -> None:
        with self._lock:
            self._queued_s = max(0.0, self._queued_s - job.estimate_s)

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
                self._dequeued(job)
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
            self._dequeued(job)
            if job.deadline is not None and time.monotonic() > job.deadline:
                job.expire()  # the timer had not fired yet: it is late all the same, and never starts
            if job.expired:  # already answered deadline_exceeded
                self._answered()
                continue
            # its client left while it waited (or the server cancelled it), or the deadline timer just took it
            if job.cancelled or not job.claim("started"):
                job._resolve(error=job.cancel_error or Cancelled())
                self._answered()
                continue
            job.started = time.monotonic()
            with self._lock:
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
            if decision is not None:
                self.times.observe(job.frame.mode, decision.language, time.monotonic() - job.started)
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
