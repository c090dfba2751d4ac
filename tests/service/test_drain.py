"""A drain whose timeout runs out: what the worker could not finish is answered with a JSON 503, not dropped."""

from __future__ import annotations

import threading

from fastapi.testclient import TestClient

from bluevla.service.app import create_app
from bluevla.service.drain import drain
from bluevla.service.settings import Settings

from serve_support import MSGPACK, HeldPolicy, msgpack_body, until, wait_ready


def test_a_drain_that_times_out_answers_the_rest_with_json_503(tiny_policy, frame):
    held = HeldPolicy(tiny_policy)
    # one frame at a time: the batched scheduler admits every frame already queued when it wakes, so with three
    # posts racing it could start all three together (running 3, waiting 0: a CI run saw it); this test needs one
    # running and two queued
    app = create_app(Settings(queue_size=4, retry_after_s=3, max_batch=1), held)
    state = app.state.service
    with TestClient(app) as c:
        wait_ready(c)
        held.infer_may_run.clear()
        results = []

        def post(mode: str) -> None:
            results.append(c.post("/v1/act", content=msgpack_body(frame, mode), headers=MSGPACK))

        threads = [threading.Thread(target=post, args=(m,)) for m in ("language", "direct", "direct")]
        for t in threads:
            t.start()
        until(lambda: state.metrics.running._value.get() == 1 and state.metrics.waiting._value.get() == 2)
        reports = []
        drainer = threading.Thread(target=lambda: reports.append(c.portal.call(drain, state, 0.2)))
        drainer.start()
        until(lambda: state.metrics.waiting._value.get() == 0)  # the queued two are failed after 0.2 s
        held.infer_may_run.set()  # the running frame now sees its cancel flag at its first stage
        drainer.join(30)
        for t in threads:
            t.join(30)
        assert c.get("/readyz").status_code == 503

    assert reports[0]["finished"] is False and reports[0]["failed"] == 3
    assert [r.status_code for r in results] == [503, 503, 503]
    for r in results:
        assert r.json()["error"]["kind"] == "shutting_down" and r.headers["retry-after"] == "3"
    assert held.infer_calls == 1  # the queued frames never reached the model
