"""Readiness, the bounded queue (429 at once), and cancellation, with the real tiny policy held by a test."""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
from fastapi.testclient import TestClient

from bluevla.models.types import Cancelled
from bluevla.service.app import create_app
from bluevla.service.metrics import ServiceMetrics
from bluevla.service.settings import Settings
from bluevla.service.worker import InferenceWorker, Job

from serve_support import MSGPACK, HeldPolicy, msgpack_body, scrape, until, value, wait_ready, wire_frame


def test_readyz_waits_for_warmup_and_a_full_queue_answers_429_at_once(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    held.warmup_may_run.clear()
    app = create_app(Settings(queue_size=1, retry_after_s=2), held)
    with TestClient(app) as c:
        r = c.get("/readyz")
        assert r.status_code == 503 and r.json()["status"] == "loading" and r.headers["retry-after"] == "2"
        assert c.get("/healthz").status_code == 200
        early = c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK)
        assert early.status_code == 503 and early.json()["error"]["kind"] == "not_ready"
        assert c.get("/v1/info").status_code == 503
        held.warmup_may_run.set()
        wait_ready(c)

        held.infer_may_run.clear()
        metrics = app.state.service.metrics
        results = []

        def post() -> None:
            results.append(c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK))

        running = threading.Thread(target=post)
        running.start()
        until(lambda: metrics.running._value.get() == 1)
        queued = threading.Thread(target=post)
        queued.start()
        until(lambda: metrics.waiting._value.get() == 1)
        started = time.monotonic()
        refused = c.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK)
        assert time.monotonic() - started < 2.0  # answered at once, not after the frames ahead of it
        assert refused.status_code == 429 and refused.headers["retry-after"] == "2"
        assert refused.json()["error"]["kind"] == "queue_full"
        with c.websocket_connect("/v1/ws") as ws:  # the WebSocket is refused the same way, in band
            ws.receive_bytes()
            ws.send_bytes(msgpack_body(frame))
            assert '"queue_full"' in ws.receive_text()
        held.infer_may_run.set()
        running.join(60)
        queued.join(60)
        assert [r.status_code for r in results] == [200, 200]
        samples = scrape(c.get("/metrics").text)
        assert value(samples, "bluevla_requests_rejected_total", reason="queue_full") == 2
        assert value(samples, "bluevla_requests_rejected_total", reason="not_ready") == 1


def test_cancelled_jobs_stop_queued_or_mid_generation(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    held.infer_may_run.clear()
    worker = InferenceWorker(ServiceMetrics(), queue_size=2, max_batch=1)  # one at a time: the second waits queued
    worker.start(lambda: held)
    assert worker.ready.wait(120)

    async def scenario():
        loop = asyncio.get_running_loop()
        first, second = Job(wire_frame(frame, "direct"), loop), Job(wire_frame(frame, "direct"), loop)
        worker.submit(first)
        worker.submit(second)
        while held.infer_calls == 0:
            await asyncio.sleep(0.01)
        second.cancel()  # its client left while it waited
        held.infer_may_run.set()
        assert (await first.future).route.shape == (20, 2)
        with pytest.raises(Cancelled):
            await second.future
        assert held.infer_calls == 1  # the cancelled frame never reached the model

        talking = Job(wire_frame(frame, "language"), loop, events=asyncio.Queue())
        worker.submit(talking)
        kinds = []
        while (event := await talking.events.get())[0] != "done":
            kinds.append(event[0])
            if event[0] == "token":
                talking.cancel()  # the client went away mid-generation
        with pytest.raises(Cancelled):
            await talking.future
        assert kinds[0] == "gate" and kinds.count("token") < tiny_policy.max_new_tokens

    try:
        asyncio.run(scenario())
    finally:
        worker.stop()
