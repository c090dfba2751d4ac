"""The HTTP and WebSocket clients against a stand-in server that speaks the wire protocol on loopback.

The stand-in answers with fixed waypoints (the policy is not under test here: the clients' timeouts, reconnects
and decoding are) and can be told per frame to answer late (speed == SLOW) or to drop the connection
(speed == DROP). The real service is exercised by tests/e2e.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import websockets.sync.server

from clients.http_client import AsyncHttpPolicy, HttpPolicy
from clients.policy_client import (
    ReplyTimeout,
    ServerError,
    ServerUnavailable,
    http_base,
    wait_for_ready,
    ws_endpoint,
)
from clients.protocol import error_to_wire, loads_json, packb, parse_observation, unpackb
from clients.ws_client import AsyncWebsocketPolicy, WebsocketPolicy

SLOW, DROP = 99.0, 77.0
LATE_S = 0.8  # how late a SLOW reply comes; client timeouts in these tests are 0.3 s
METADATA = {"server": "stand-in", "backbone": "none", "image_size": [8, 16], "gate_kind": "none",
            "gate_sha256": None, "threshold": 0.5, "hidden_size": 4}


def reply_for(obs, binary: bool) -> dict:
    route = np.tile(np.array([[1.0, 0.0]], np.float32), (20, 1)).cumsum(axis=0)  # (20, 2)
    wps = np.tile(np.array([[0.5, 0.0]], np.float32), (10, 1)).cumsum(axis=0)
    reply = {"route": route if binary else route.tolist(), "speed_wps": wps if binary else wps.tolist(),
             "text": "", "gate_prob": 0.1, "language": obs.mode == "language", "branch": "direct", "mode": obs.mode,
             "server_timing": {"total_ms": 1.0}, "request_id": "x"}
    if obs.frame is not None:
        reply["frame"] = obs.frame
    return reply


class StandIn:
    """HTTP (/readyz, /v1/info, /v1/act) and WebSocket stand-ins on two loopback ports."""

    def __init__(self, not_ready_polls: int = 0):
        self.not_ready_polls = not_ready_polls
        self.acts = 0
        stand_in = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _send(self, status: int, body: bytes, content_type: str) -> None:
                self.send_response(status)
                self.send_header("content-type", content_type)
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                if self.path == "/readyz":
                    ready = stand_in.not_ready_polls <= 0
                    stand_in.not_ready_polls -= 1
                    self._send(200 if ready else 503, b"{}", "application/json")
                else:
                    self._send(200, json.dumps(METADATA).encode(), "application/json")

            def do_POST(self):
                data = self.rfile.read(int(self.headers["content-length"]))
                binary = "msgpack" in self.headers["content-type"]
                try:
                    obs = parse_observation(unpackb(data) if binary else loads_json(data), from_json=not binary)
                except ValueError as exc:
                    self._send(exc.status, json.dumps(exc.to_wire()).encode(), "application/json")
                    return
                stand_in.acts += 1
                if obs.speed == SLOW:
                    time.sleep(LATE_S)
                reply = reply_for(obs, binary)
                if binary:
                    self._send(200, packb(reply), "application/msgpack")
                else:
                    self._send(200, json.dumps(reply).encode(), "application/json")

        def ws_handler(conn):
            conn.send(packb(METADATA))
            for message in conn:
                try:
                    obs = parse_observation(unpackb(message))
                except ValueError as exc:
                    conn.send(json.dumps(exc.to_wire()))  # in-band text error; the connection stays open
                    continue
                if obs.speed == DROP:
                    return
                if obs.speed == SLOW:
                    time.sleep(LATE_S)
                try:
                    conn.send(packb(reply_for(obs, True)))
                except websockets.exceptions.ConnectionClosed:
                    return

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.ws = websockets.sync.server.serve(ws_handler, "127.0.0.1", 0, compression=None, max_size=None)
        self._threads = [threading.Thread(target=self.http.serve_forever, args=(0.05,), daemon=True),
                         threading.Thread(target=self.ws.serve_forever, daemon=True)]
        for t in self._threads:
            t.start()
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}"
        # the WebSocket stand-in listens on its own port; /readyz is asked of the HTTP one
        self.ws_port = self.ws.socket.getsockname()[1]

    def close(self) -> None:
        self.http.shutdown()
        self.http.server_close()
        self.ws.shutdown()


@pytest.fixture()
def stand_in():
    server = StandIn()
    yield server
    server.close()


def obs(frame: int, speed: float = 1.0, mode: str = "gate") -> dict:
    return {"image": np.zeros((8, 16, 3), np.uint8), "speed": speed,
            "target_points": np.array([[5.0, 0.0], [10.0, 0.0]]), "mode": mode, "frame": frame}


def _ws(server: StandIn, **kwargs) -> WebsocketPolicy:
    """The stand-in's WebSocket listens on its own port; readiness is asked of its HTTP port."""
    return WebsocketPolicy(f"ws://127.0.0.1:{server.ws_port}/v1/ws", ready_url=server.url, **kwargs)


def test_urls():
    assert http_base("ws://127.0.0.1:8000/v1/ws") == "http://127.0.0.1:8000"
    assert ws_endpoint("http://127.0.0.1:8000") == "ws://127.0.0.1:8000/v1/ws"
    assert ws_endpoint("127.0.0.1:8000") == "ws://127.0.0.1:8000/v1/ws"
    with pytest.raises(ValueError, match="--url"):
        http_base("ftp://x")


@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_http_round_trip(stand_in, fmt):
    with HttpPolicy(stand_in.url, fmt=fmt) as policy:
        assert policy.metadata["backbone"] == "none"
        reply = policy.infer(obs(3, mode="language"))
    assert reply["route"].shape == (20, 2) and reply["route"].dtype == np.float32
    assert reply["speed_wps"].shape == (10, 2)
    assert reply["language"] is True and reply["frame"] == 3 and reply["server_timing"]["total_ms"] == 1.0


def test_http_timeout_reopens_and_next_frame_gets_its_own_reply(stand_in):
    with HttpPolicy(stand_in.url, timeout_s=0.3) as policy:
        with pytest.raises(ReplyTimeout):
            policy.infer(obs(1, speed=SLOW))
        assert policy.reconnects == 1
        assert policy.infer(obs(2))["frame"] == 2


def test_http_error_names_the_field(stand_in):
    with HttpPolicy(stand_in.url) as policy:
        bad = obs(0)
        bad["target_points"] = np.zeros((3, 2))
        with pytest.raises(ServerError) as err:
            policy.infer(bad)
    assert err.value.status == 422 and err.value.field == "target_points"


def test_wait_for_ready_polls_until_200():
    server = StandIn(not_ready_polls=3)
    try:
        wait_for_ready(server.url, timeout_s=5.0, poll_s=0.01)
        assert server.not_ready_polls < 0
    finally:
        server.close()
    with pytest.raises(ServerUnavailable, match="readyz"):
        wait_for_ready(server.url, timeout_s=0.2, poll_s=0.05)  # closed: refused until the deadline


def test_ws_metadata_round_trip_and_in_band_error(stand_in):
    policy = _ws(stand_in)
    try:
        assert policy.metadata["server"] == "stand-in"
        bad = obs(0)
        bad["mode"] = "nonsense"
        with pytest.raises(ServerError, match="mode"):
            policy.infer(bad)
        assert policy.infer(obs(5))["frame"] == 5  # same connection still usable
        assert policy.reconnects == 0
    finally:
        policy.close()


def test_ws_late_reply_is_never_read_as_the_next_frames(stand_in):
    policy = _ws(stand_in, timeout_s=0.3)
    try:
        with pytest.raises(ReplyTimeout):
            policy.infer(obs(1, speed=SLOW))
        time.sleep(LATE_S)  # the late reply for frame 1 would be waiting on the old connection by now
        assert policy.infer(obs(2))["frame"] == 2
        assert policy.reconnects == 1
    finally:
        policy.close()


def test_ws_reconnects_after_the_server_drops(stand_in):
    policy = _ws(stand_in)
    try:
        with pytest.raises(Exception) as err:
            policy.infer(obs(1, speed=DROP))
        assert getattr(err.value, "kind", "") == "connection_lost"
        assert policy.infer(obs(2))["frame"] == 2
        assert policy.reconnects == 1
    finally:
        policy.close()


def test_async_clients_time_out_and_recover(stand_in):
    async def run() -> tuple[int, int]:
        http = await AsyncHttpPolicy.open(stand_in.url, timeout_s=0.3)
        ws = await AsyncWebsocketPolicy.open(f"ws://127.0.0.1:{stand_in.ws_port}/v1/ws", ready_url=stand_in.url,
                                             timeout_s=0.3)
        try:
            for client in (http, ws):
                with pytest.raises(ReplyTimeout):
                    await client.infer(obs(1, speed=SLOW))
            await asyncio.sleep(LATE_S)
            return (await http.infer(obs(2)))["frame"], (await ws.infer(obs(3)))["frame"]
        finally:
            await http.close()
            await ws.close()

    assert asyncio.run(run()) == (2, 3)


def test_error_body_shape_matches_protocol():
    body = error_to_wire("overloaded", "queue full", status=503)
    with pytest.raises(ServerError) as err:
        from clients.policy_client import decode_reply

        decode_reply(body)
    assert err.value.kind == "overloaded" and err.value.status == 503
