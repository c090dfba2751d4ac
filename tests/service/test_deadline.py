"""Deadlines: a frame that cannot start in time is answered at once with 503 deadline_exceeded and never reaches
the model; Retry-After comes from the measured backlog."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from fastapi.testclient import TestClient

from bluevla.service.app import create_app
from bluevla.service.metrics import ServiceMetrics
from bluevla.service.settings import Settings
from bluevla.service.transport import start_deadline
from bluevla.service.worker import DeadlineExceeded, InferenceWorker, Job

from serve_support import MSGPACK, HeldPolicy, msgpack_body, scrape, until, value, wait_ready, wire_frame


def test_a_queued_frame_past_its_deadline_is_answered_then_and_never_runs(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    app = create_app(Settings(queue_size=4), held)
    state = app.state.service
    with TestClient(app) as c:
        wait_ready(c)
        held.infer_may_run.clear()
        results = {}

        def post(name: str, body: bytes, headers: dict) -> None:
            sent = time.monotonic()
            results[name] = (c.post("/v1/act", content=body, headers=MSGPACK | headers), time.monotonic() - sent)

        running = threading.Thread(target=post, args=("running", msgpack_body(frame), {}))
        running.start()
        until(lambda: state.metrics.running._value.get() == 1)
        # nothing measured yet, so the admission estimate lets both in; the timers answer them
        late = [threading.Thread(target=post, args=("header", msgpack_body(frame), {"x-deadline-ms": "300"})),
                threading.Thread(target=post, args=("field", msgpack_body(frame, deadline_ms=300.0), {}))]
        for t in late:
            t.start()
        for t in late:
            t.join(30)
        held.infer_may_run.set()
        running.join(60)
        samples = scrape(c.get("/metrics").text)
        bad = c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK | {"x-deadline-ms": "soon"})

    assert results["running"][0].status_code == 200
    for name in ("header", "field"):
        r, took = results[name]
        assert r.status_code == 503 and r.json()["error"]["kind"] == "deadline_exceeded", name
        assert r.headers["retry-after"].isdigit() and 0.25 < took < 5.0, (name, took)  # at the deadline
    assert held.infer_calls == 1  # the two late frames never started
    assert value(samples, "bluevla_requests_rejected_total", reason="deadline") == 2
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "x-deadline-ms"


def test_admission_refuses_at_once_when_the_measured_backlog_ends_after_the_deadline(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    held.infer_may_run.clear()
    worker = InferenceWorker(ServiceMetrics(), queue_size=4, max_batch=1)  # one running, the other queued
    worker.start(lambda: held)
    assert worker.ready.wait(120)
    worker.times.observe("direct", False, 2.0)  # as if direct frames had taken 2 s each

    async def scenario():
        loop = asyncio.get_running_loop()
        jobs = [Job(wire_frame(frame), loop) for _ in range(2)]
        for job in jobs:
            worker.submit(job)  # no deadline: accepted
        while held.infer_calls == 0:
            await asyncio.sleep(0.01)
        assert 3.0 < worker.backlog_s() <= 4.0  # the running frame's rest + one queued, 2 s each
        now = time.monotonic()
        with pytest.raises(DeadlineExceeded):
            worker.submit(Job(wire_frame(frame), loop, received=now, deadline=now + 1.0))
        roomy = Job(wire_frame(frame), loop, received=now, deadline=now + 30.0)
        worker.submit(roomy)  # fits: admitted
        held.infer_may_run.set()
        await asyncio.gather(*(j.future for j in [*jobs, roomy]))

    try:
        asyncio.run(scenario())
    finally:
        worker.stop()
    assert held.infer_calls == 3


def test_retry_after_follows_the_backlog_not_a_constant(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    app = create_app(Settings(queue_size=1, retry_after_s=1), held)
    state = app.state.service
    with TestClient(app) as c:
        wait_ready(c)
        state.worker.times.observe("direct", False, 4.0)
        held.infer_may_run.clear()
        threads = [threading.Thread(target=lambda: c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK))
                   for _ in range(2)]
        threads[0].start()
        until(lambda: state.metrics.running._value.get() == 1)
        threads[1].start()
        until(lambda: state.metrics.waiting._value.get() == 1)
        refused = c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK)
        held.infer_may_run.set()
        for t in threads:
            t.join(60)
    assert refused.status_code == 429
    assert 6 <= int(refused.headers["retry-after"]) <= 8  # ~4 s left of the running frame + 4 s queued


def test_the_tightest_deadline_wins():
    s = Settings(max_queue_delay_ms=500)
    assert start_deadline(10.0, s, None, None) == pytest.approx(10.5)
    assert start_deadline(10.0, s, 200.0, 900.0) == pytest.approx(10.2)
    assert start_deadline(10.0, Settings(), None, None) is None
