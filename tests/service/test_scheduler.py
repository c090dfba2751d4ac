"""The worker's iteration-level scheduler (`--max-batch`), in process on the real tiny policy: a mixed batch
answers what one frame at a time answers, a direct frame no longer waits for another frame's whole text, the
streams keep their order, and a client that leaves mid-batch stops only its own frame."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from bluevla.models.policy import Policy
from bluevla.models.types import Cancelled
from bluevla.service.metrics import ServiceMetrics
from bluevla.service.worker import InferenceWorker, Job

from serve_support import camera_frame, scrape, value, wire_frame

MIXED = [("language", 0.0), ("direct", 4.0), ("language", 12.25), ("gate", 7.0), ("language", 100.0),
         ("direct", 30.5), ("language", 3.0)]


@pytest.fixture(scope="module")
def policy(tiny_policy):
    return Policy(tiny_policy.model, tiny_policy.gate, max_new_tokens=24)


def started(policy, max_batch: int, metrics: ServiceMetrics | None = None) -> InferenceWorker:
    worker = InferenceWorker(metrics or ServiceMetrics(), queue_size=16, max_batch=max_batch)
    worker.start(lambda: policy)
    assert worker.ready.wait(120)
    return worker


def run(worker, scenario):
    try:
        return asyncio.run(scenario())
    finally:
        worker.stop()


def test_a_mixed_batch_answers_what_one_frame_at_a_time_answers(policy):
    frames = [wire_frame(camera_frame(i), mode, speed) for i, (mode, speed) in enumerate(MIXED)]
    alone = [policy.infer(f) for f in frames]
    metrics = ServiceMetrics()
    worker = started(policy, 8, metrics)

    async def scenario():
        loop = asyncio.get_running_loop()
        jobs = [Job(f, loop) for f in frames]
        for job in jobs:
            worker.submit(job)
        return await asyncio.gather(*(j.future for j in jobs))

    together = run(worker, scenario)
    for a, b in zip(alone, together):
        assert (a.branch, a.text, a.generated_tokens) == (b.branch, b.text, b.generated_tokens)
        np.testing.assert_allclose(b.route, a.route, atol=1e-5)
        np.testing.assert_allclose(b.speed_wps, a.speed_wps, atol=1e-5)
        np.testing.assert_allclose(b.hidden, a.hidden, atol=1e-5)
        assert b.gate_prob == pytest.approx(a.gate_prob, abs=1e-5)
    samples = scrape(metrics.render()[0].decode())
    steps = value(samples, "bluevla_batch_size_count", phase="decode")
    rows = value(samples, "bluevla_batch_size_sum", phase="decode")
    assert steps > 0 and rows / steps > 1.5  # language frames were decoded together, not one after another
    assert value(samples, "bluevla_scheduler_iterations_total") >= steps
    assert value(samples, "bluevla_queue_duration_seconds_count", branch="language") == sum(a.language for a in alone)
    assert value(samples, "bluevla_queue_duration_seconds_count", branch="direct") == sum(not a.language for a in alone)


@pytest.mark.parametrize("max_batch", [8, 1])
def test_a_direct_frame_does_not_wait_for_a_whole_text(policy, max_batch):
    worker = started(policy, max_batch)

    async def scenario():
        loop = asyncio.get_running_loop()
        talking = Job(wire_frame(camera_frame(1), "language"), loop, events=asyncio.Queue())
        worker.submit(talking)
        while (await talking.events.get())[0] != "token":  # the text has begun
            pass
        quick = Job(wire_frame(camera_frame(2), "direct"), loop)
        worker.submit(quick)
        first = await asyncio.wait({talking.future, quick.future}, return_when=asyncio.FIRST_COMPLETED)
        await asyncio.gather(talking.future, quick.future)
        return quick.future in first[0], (await talking.future).generated_tokens

    quick_first, tokens = run(worker, scenario)
    assert tokens == 24
    assert quick_first == (max_batch > 1)  # batched: between two decode steps; one at a time: after the text


def test_streams_keep_their_order_and_a_leaving_client_stops_only_its_frame(policy):
    worker = started(policy, 8)

    async def scenario():
        loop = asyncio.get_running_loop()
        jobs = [Job(wire_frame(camera_frame(i), "language", speed), loop, events=asyncio.Queue())
                for i, speed in enumerate((2.0, 14.5, 31.0))]
        for job in jobs:
            worker.submit(job)

        async def read(job, leave_after: int | None):
            kinds, pieces = [], []
            while (event := await job.events.get())[0] != "done":
                kinds.append(event[0])
                if event[0] == "token":
                    pieces.append(event[1])
                    if leave_after is not None and len(pieces) == leave_after:
                        job.cancel()  # this client goes away mid-text
            return kinds, pieces

        streams = await asyncio.gather(read(jobs[0], None), read(jobs[1], 3), read(jobs[2], None))
        outcomes = await asyncio.gather(*(j.future for j in jobs), return_exceptions=True)
        return streams, outcomes

    streams, outcomes = run(worker, scenario)
    assert isinstance(outcomes[1], Cancelled) and len(streams[1][1]) < 24
    for i in (0, 2):
        kinds, pieces = streams[i]
        assert kinds[0] == "gate" and set(kinds[1:]) == {"token"}
        assert "".join(pieces) == outcomes[i].text and outcomes[i].generated_tokens == 24
        alone = policy.infer(wire_frame(camera_frame(i), "language", (2.0, 14.5, 31.0)[i]))
        assert outcomes[i].text == alone.text
        np.testing.assert_allclose(outcomes[i].route, alone.route, atol=1e-5)
