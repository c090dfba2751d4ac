"""The one inference worker: a thread that owns the policy and schedules every frame, from a bounded queue.

Frames are scheduled in this one place, the event loop never runs model code, and a full queue is refused at
once (`QueueFull` → 429) instead of letting latency grow. The schedule is iteration-level (`--max-batch N`):
each iteration (a) admits the frames that arrived, up to N in flight, through preprocess → vision → prefill →
gate together (`Policy.begin`), and a direct frame leaves right there; (b) runs ONE decode step for every
language frame in flight as one batched forward (`bluevla.models.batching.DecodeBatch`); a language frame leaves
after EOS or its token budget and its action pass. New frames get in between decode steps, so no frame waits
for another frame's whole text. `--max-batch 1` (or a policy that cannot batch its decode, the reference
strategy) runs one frame from start to finish at a time, as before.

Each job carries a cancel flag that the route sets when its client goes away; it is polled between stages and
before every decode step, and a job cancelled while still queued is skipped without touching the model.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Callable

from bluevla.clients.protocol import ProtocolError, clean_message
from bluevla.models.types import Cancelled, Decision, ModelInfo, Policy, branch_name
from bluevla.service.backlog import ServiceTimes
from bluevla.service.jobs import DeadlineExceeded, Job, NotReady, QueueFull, ShuttingDown
from bluevla.service.metrics import ServiceMetrics

__all__ = ["DeadlineExceeded", "InferenceWorker", "Job", "NotReady", "QueueFull", "ShuttingDown", "input_error"]

log = logging.getLogger("bluevla.worker")
# While language frames are decoding, every second spent admitting new frames (vision + prefill) is paid back with
# this many seconds of decode steps before the next admission. A direct frame then waits at most about a third of an
# admission longer than it would alone, and a steady stream of direct frames cannot starve a language frame: it
# keeps about a quarter of the worker.
DECODE_SHARE = 0.3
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

    def __init__(self, metrics: ServiceMetrics, queue_size: int, *, max_batch: int = 8):
        if max_batch < 1:
            raise ValueError(f"max_batch: must be at least 1, got {max_batch}")
        self.metrics = metrics
        self.max_batch = max_batch
        self._queue: queue.Queue[Job | None] = queue.Queue(maxsize=queue_size)
        self._thread: threading.Thread | None = None
        self.policy: Policy | None = None
        self.info: ModelInfo | None = None  # set once loaded and warmed up
        self.ready = threading.Event()
        self.failure: BaseException | None = None  # why loading or warm-up failed
        self.admitting = True  # False once a drain began: submit refuses with ShuttingDown
        self._running: list[Job] = []  # the jobs the worker thread holds now (admitted, not yet answered)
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
        now = time.monotonic()
        # frames in flight progress together: the longest rest bounds when they are all done
        left = max((max(0.0, j.estimate_s - (now - j.started)) for j in self._running if j.started is not None),
                   default=0.0)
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
        with self._lock:
            running = list(self._running)
        for job in running:
            job.cancel(ShuttingDown("the server shut down while this frame ran"))
        return failed + len(running)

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

    # ---- the worker thread: the scheduler

    def _serve(self) -> None:
        policy = self.policy
        assert policy is not None
        batch = policy.decode_batch() if self.max_batch > 1 and getattr(policy, "batches_decode", False) else None
        stopping = False
        owed_s = 0.0  # decode time the language frames are owed for admissions they waited through
        while True:
            in_flight = len(batch) if batch is not None else 0
            if batch is None:
                room = 1
            elif in_flight and owed_s > 0:
                room = 0  # decode first: admissions may not starve the frames already talking
            else:
                room = self.max_batch - in_flight
            jobs, stopping = self._take(room, block=in_flight == 0, stopping=stopping)
            if jobs or in_flight:
                self.metrics.scheduler_iterations.inc()
            if batch is None:
                for job in jobs:
                    self._run_whole(job)
            elif jobs:
                start = time.perf_counter()
                self._admit(jobs, batch)
                if in_flight:
                    owed_s += DECODE_SHARE * (time.perf_counter() - start)
            if batch is not None and len(batch):
                start = time.perf_counter()
                self._decode_step(batch)
                owed_s = max(0.0, owed_s - (time.perf_counter() - start))
            elif stopping:
                return
            else:
                owed_s = 0.0

    def _take(self, room: int, *, block: bool, stopping: bool) -> tuple[list[Job], bool]:
        """Up to `room` queued frames that may start (blocking for the first when nothing is in flight). Frames
        past their deadline, or whose client left while they waited, are answered here and never start. The
        stop sentinel ends taking: returns (jobs, True)."""
        jobs: list[Job] = []
        while len(jobs) < room and not stopping:
            try:
                job = self._queue.get(block=block and not jobs)
            except queue.Empty:
                break
            if job is None:
                return jobs, True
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
                self._running.append(job)
            self.metrics.running.inc()
            jobs.append(job)
        return jobs, stopping

    def _run_whole(self, job: Job) -> None:
        """One frame from start to finish (`--max-batch 1`, or a policy that cannot batch)."""
        assert self.policy is not None
        try:
            decision = self.policy.infer(
                job.frame,
                on_gate=self._on_gate(job),
                on_token=self._on_token(job),
                cancelled=lambda: job.cancelled,
            )
        except Exception as exc:
            self._done(job, error=exc)
            return
        self._done(job, decision)

    def _admit(self, jobs: list[Job], batch) -> None:
        """New frames through the stages up to the gate, together; direct frames are answered at once,
        language frames join the decode batch."""
        assert self.policy is not None
        self.metrics.batch_size.labels(phase="prefill").observe(len(jobs))
        try:
            runs = self.policy.begin(
                [j.frame for j in jobs],
                on_gate=[self._on_gate(j) for j in jobs],
                cancelled=[(lambda j=j: j.cancelled) for j in jobs],
            )
        except Exception as exc:  # a failure of the shared vision pass fails every frame in it
            for job in jobs:
                self._done(job, error=exc)
            return
        for job, run in zip(jobs, runs):
            if isinstance(run, BaseException):
                self._done(job, error=run)
                continue
            self.metrics.queue_time.labels(branch=branch_name(run.language)).observe(job.started - job.received)
            if run.language:
                try:
                    row = batch.add(run, on_token=self._on_token(job), tag=job)
                except Exception as exc:
                    self._done(job, error=exc)
                    continue
                if not row.done:
                    continue  # decoding: answered when it leaves the batch
            self._finish(job, run)

    def _decode_step(self, batch) -> None:
        """One token for every language frame in flight; the ones that finished get their answer."""
        stopped = [r for r in batch.rows if r.tag.cancelled]
        if stopped:
            batch.remove(stopped)
            for row in stopped:
                self._done(row.tag, error=Cancelled())
        if not len(batch):
            return
        self.metrics.batch_size.labels(phase="decode").observe(len(batch))
        try:
            finished = batch.step()
        except Exception as exc:  # a failed batched step fails every frame in it; the worker goes on
            rows = list(batch.rows)
            batch.remove(rows)
            for row in rows:
                self._done(row.tag, error=exc)
            return
        for row in finished:
            self._finish(row.tag, row.run)

    def _finish(self, job: Job, run) -> None:
        assert self.policy is not None
        try:
            decision = self.policy.finish(run)
        except Exception as exc:
            self._done(job, error=exc)
            return
        self._done(job, decision)

    def _done(self, job: Job, decision: Decision | None = None, *, error: BaseException | None = None) -> None:
        """Answer one admitted frame: its Decision, or its error mapped for the client."""
        if error is not None:
            if isinstance(error, Cancelled):
                error = job.cancel_error or error
            elif isinstance(error, ValueError):
                error = input_error(error)
            else:  # one bad frame must not kill the worker
                log.error("inference failed for request %s", job.request_id, exc_info=error)
        if decision is not None and job.started is not None:
            self.times.observe(job.frame.mode, decision.language, time.monotonic() - job.started)
        # not running any more before anyone hears the answer: a scrape right after a reply reads 0
        self.metrics.running.dec()
        with self._lock:
            self._running = [j for j in self._running if j is not job]
        job._resolve(decision, error=error) if error is None else job._resolve(error=error)
        self._answered()

    @staticmethod
    def _on_gate(job: Job):
        return lambda p, language: job._emit("gate", float(p), bool(language))

    @staticmethod
    def _on_token(job: Job):
        return (lambda piece: job._emit("token", piece)) if job.events is not None else None
