"""SIGTERM with work queued, on a real `bluevla serve` process on loopback: every accepted frame is answered 200,
readiness and new frames get a JSON 503 while it drains, a WebSocket gets its reply and then close 1001, and the
process exits 0."""

from __future__ import annotations

import signal
import threading
import time

import httpx
import pytest
import websockets.sync.client
from websockets.exceptions import ConnectionClosed

from bluevla.clients import protocol as P

from serve_support import MSGPACK, camera_frame, msgpack_body, scrape, serve_process, value

pytestmark = pytest.mark.slow
FRAME = camera_frame(2)
MODES = ["language", "direct", "direct", "direct", "direct"]  # the queue of the report


def _outstanding(base: str) -> float:
    samples = scrape(httpx.get(base + "/metrics", timeout=10).text)
    return value(samples, "bluevla_requests_running") + value(samples, "bluevla_requests_waiting")


def test_sigterm_drains_accepted_frames_and_exits_zero(tmp_path):
    # tiny: its 100-token language frames keep the queue full long enough to send SIGTERM into it
    args = ["serve", "--backbone", "tiny", "--queue-size", "8", "--drain-timeout-s", "60", "--log-level", "info"]
    with serve_process(args, tmp_path / "serve.log") as (base, proc, _):
        replies: list[httpx.Response] = []

        def post(mode: str) -> None:
            replies.append(httpx.post(base + "/v1/act", content=msgpack_body(FRAME, mode), headers=MSGPACK,
                                      timeout=120, trust_env=False))

        with websockets.sync.client.connect(base.replace("http://", "ws://") + "/v1/ws", max_size=None) as ws:
            ws.recv()  # metadata
            threads = [threading.Thread(target=post, args=(m,)) for m in MODES]
            for t in threads:
                t.start()
                time.sleep(0.05)  # in this order: the language frame runs, the direct ones queue
            ws.send(msgpack_body(FRAME, "direct", frame=7))
            deadline = time.monotonic() + 60
            while _outstanding(base) < len(MODES) + 1:  # all six accepted before the signal
                assert time.monotonic() < deadline, "frames never reached the worker"
                time.sleep(0.02)

            signalled = time.monotonic()
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.3)  # the signal is handled on the server's next loop turn
            ready = httpx.get(base + "/readyz", timeout=10, trust_env=False)
            late = httpx.post(base + "/v1/act", content=msgpack_body(FRAME, "direct"), headers=MSGPACK, timeout=10,
                              trust_env=False)
            reply = P.unpackb(ws.recv(timeout=120))
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=30)
            for t in threads:
                t.join(120)
            code = proc.wait(90)
            took = time.monotonic() - signalled

    assert ready.status_code == 503 and ready.json() == {"status": "draining"} and "retry-after" in ready.headers
    assert late.status_code == 503 and late.headers["retry-after"].isdigit()
    assert late.json()["error"]["kind"] == "shutting_down"
    assert sorted(r.status_code for r in replies) == [200] * len(MODES)  # nothing accepted was lost
    assert sorted(P.unpackb(r.content)["mode"] for r in replies) == sorted(MODES)
    assert reply["frame"] == 7 and reply["route"].shape == (20, 2)
    assert closed.value.rcvd is not None and closed.value.rcvd.code == 1001
    assert code == 0
    assert took < 60  # bounded by the drain timeout, not by a fixed grace
