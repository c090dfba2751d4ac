"""Memory stays bounded per connection: a small file that decodes to a huge image is refused from its header
(413 naming image) before any decoding, and a WebSocket client pushing big messages faster than frames are served
is held back by TCP (the server reads one message ahead, no more). Peak RSS of this process, which runs the
server, is measured from /proc (VmHWM, reset through clear_refs)."""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import pytest
import websockets.sync.client
from fastapi.testclient import TestClient
from websockets.exceptions import ConnectionClosedError

from bluevla.clients import protocol as P
from bluevla.service.app import create_app
from bluevla.service.settings import Settings

from bad_inputs import jpeg_declaring, png_of_zeros
from serve_support import (
    JSON,
    MSGPACK,
    TARGET_POINTS,
    HeldPolicy,
    camera_frame,
    free_port,
    live_server,
    msgpack_body,
    until,
    wait_ready,
)

FRAME = camera_frame(0)
BOUND_MB = 100  # what one connection may add to the server's peak RSS, whatever it sends
WS_LIMIT = 8 * 1024 * 1024  # the default body limit


def _status_mb(key: str) -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1]) / 1024
    raise AssertionError(f"{key} not in /proc/self/status")


class PeakRss:
    """Growth of this process's peak RSS over a block, in MB."""

    def __enter__(self) -> PeakRss:
        try:
            Path("/proc/self/clear_refs").write_text("5")  # resets VmHWM to the current RSS
        except OSError:
            pytest.skip("cannot reset the peak RSS here (/proc/self/clear_refs)")
        self.start = _status_mb("VmRSS")
        return self

    def __exit__(self, *exc) -> None:
        self.grown = _status_mb("VmHWM") - self.start


@pytest.fixture(scope="module")
def big_png() -> bytes:
    png = png_of_zeros(8192, 8192)  # 200 MB of pixels
    assert len(png) < 300 * 1024
    return png


@pytest.mark.parametrize("encoding", ["msgpack", "json"])
def test_a_small_png_of_8192_squared_is_refused_from_its_header(client, big_png, encoding):
    body = P.observation_to_wire(big_png, 4.0, TARGET_POINTS, mode="direct", binary=encoding == "msgpack")
    content = P.packb(body) if encoding == "msgpack" else json.dumps(body).encode()
    with PeakRss() as rss:
        started = time.monotonic()
        r = client.post("/v1/act", content=content, headers=MSGPACK if encoding == "msgpack" else JSON)
        took = time.monotonic() - started
    error = r.json()["error"]
    assert r.status_code == 413 and (error["kind"], error["field"]) == ("image_too_large", "image")
    assert "8192×8192" in error["message"] and "16000000" in error["message"]
    assert rss.grown < BOUND_MB, rss.grown  # decoding it costs +800 MB and about a second
    assert took < 5.0


def test_a_jpeg_header_claiming_8192_squared_is_refused_over_the_websocket_too(client):
    with client.websocket_connect("/v1/ws") as ws:
        ws.receive_bytes()
        with PeakRss() as rss:
            ws.send_bytes(P.packb(P.observation_to_wire(jpeg_declaring(8192, 8192), 4.0, TARGET_POINTS)))
            error = json.loads(ws.receive_text())["error"]
        assert (error["kind"], error["field"], error["status"]) == ("image_too_large", "image", 413)
        ws.send_bytes(msgpack_body(FRAME, frame=1))
        assert P.unpackb(ws.receive_bytes())["frame"] == 1
    assert rss.grown < BOUND_MB, rss.grown


def test_pixel_cap_is_a_setting(tiny_policy):
    app = create_app(Settings(max_image_pixels=64 * 64), tiny_policy)
    with TestClient(app) as c:
        wait_ready(c)
        assert c.get("/v1/info").json()["max_image_pixels"] == 64 * 64
        small = P.encode_png(FRAME[:64, :64])
        ok = c.post("/v1/act", content=P.packb(P.observation_to_wire(small, 4.0, TARGET_POINTS, mode="direct")),
                    headers=MSGPACK)
        assert ok.status_code == 200
        over = c.post("/v1/act", content=msgpack_body(FRAME[:64, :65]), headers=MSGPACK)  # arrays count too
        assert over.status_code == 413 and over.json()["error"]["field"] == "image"


@pytest.fixture()
def live(tiny_policy):
    """A real uvicorn server (with `bluevla serve`'s WebSocket limits) on loopback in this process, its policy
    held on demand; yields (ws URL, HeldPolicy)."""
    held = HeldPolicy(tiny_policy)
    settings = Settings(port=free_port(), max_body_bytes=WS_LIMIT, log_level="warning")
    with live_server(create_app(settings, held), settings) as base:
        try:
            yield base.replace("http://", "ws://") + "/v1/ws", held
        finally:
            held.infer_may_run.set()  # before the server stops: its shutdown waits for the held frame


def test_a_websocket_client_pushing_big_messages_is_held_back_by_tcp(live):
    url, held = live
    big = P.packb({"pad": b"\x00" * (WS_LIMIT - 64 * 1024), "image": FRAME[:8, :8], "speed": float("nan"),
                   "target_points": TARGET_POINTS})  # ~8 MiB each; cheap to refuse once read (speed is NaN)
    sent = []
    with websockets.sync.client.connect(url, max_size=None, compression=None) as ws:
        ws.recv()  # metadata
        held.infer_may_run.clear()
        ws.send(msgpack_body(FRAME, frame=0))
        until(lambda: held.infer_calls == 1)  # the worker holds frame 0

        def push() -> None:
            for i in range(10):
                ws.send(big)
                sent.append(i)

        pusher = threading.Thread(target=push, daemon=True)
        with PeakRss() as rss:
            pusher.start()
            time.sleep(2.0)  # plenty for 80 MB over loopback, were the server reading it
            stalled_at = len(sent)
        held.infer_may_run.set()
        replies = [ws.recv(timeout=120) for _ in range(11)]
        pusher.join(60)
    # one in the session, one in uvicorn, the rest in loopback socket buffers (their size varies: 6 seen); without
    # backpressure all 10 go through at once
    assert stalled_at <= 7, stalled_at
    assert rss.grown < BOUND_MB, rss.grown
    assert P.unpackb(replies[0])["frame"] == 0
    assert all(json.loads(r)["error"]["field"] == "speed" for r in replies[1:]) and len(sent) == 10


def test_a_websocket_message_over_the_body_limit_closes_with_1009(live):
    url, held = live
    held.infer_may_run.set()
    with websockets.sync.client.connect(url, max_size=None, compression=None) as ws:
        ws.recv()
        with pytest.raises(ConnectionClosedError) as closed:  # raised by the send, or by the recv after it
            ws.send(b"\x00" * (WS_LIMIT + 1))
            ws.recv(timeout=30)
    # The server closes with 1009 (message too big) mid-message; when the client is still sending, the server's
    # TCP reset can discard that close frame before the client reads it, so it may arrive or not: never another.
    assert closed.value.rcvd is None or closed.value.rcvd.code == 1009
    with websockets.sync.client.connect(url, max_size=None, compression=None) as ws:  # and the next one is served
        ws.recv()
        ws.send(msgpack_body(FRAME, frame=7))
        assert P.unpackb(ws.recv(timeout=120))["frame"] == 7
