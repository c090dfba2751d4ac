"""The HTTP clients send a frame again, once, on a fresh connection when its connection failed before any reply
(a keep-alive connection the server closed as the request went out), and count it; a connection that drops once
the reply has begun is ConnectionLost and the frame is not sent again (it was served)."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest

from bluevla.clients.http_client import AsyncHttpPolicy, HttpPolicy
from bluevla.clients.policy_client import ConnectionLost
from bluevla.clients.protocol import loads_json, packb, parse_observation, unpackb

from standin_server import METADATA, reply_for


class Dropper:
    """HTTP/1.1 keep-alive on loopback. /readyz and /v1/info are answered; each POST /v1/act takes the next
    behaviour of `plan` (then "ok"): "close" reads the request and closes its connection without a byte of
    reply, "reset" closes it unread with SO_LINGER 0 (an RST), "partial" sends the headers and half the body."""

    def __init__(self, plan: list[str]):
        self.plan, self.posts = list(plan), 0
        self.peers: dict[str, list] = {"GET /v1/info": [], "POST": []}  # the client's (host, port) per request
        dropper = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):
                pass

            def _send(self, body: bytes, content_type: str, *, cut: bool = False) -> None:
                self.send_response(200)
                self.send_header("content-type", content_type)
                self.send_header("content-length", str(len(body)))
                self.end_headers()
                self.wfile.write(body[:len(body) // 2] if cut else body)

            def do_GET(self):
                dropper.peers.setdefault(f"GET {self.path}", []).append(self.client_address)
                self._send(b"{}" if self.path == "/readyz" else json.dumps(METADATA).encode(), "application/json")

            def do_POST(self):
                dropper.peers["POST"].append(self.client_address)
                dropper.posts += 1
                behaviour = dropper.plan.pop(0) if dropper.plan else "ok"
                if behaviour == "reset":
                    self.connection.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
                    self.close_connection = True
                    return
                data = self.rfile.read(int(self.headers["content-length"]))
                if behaviour == "close":
                    self.close_connection = True
                    return
                binary = "msgpack" in self.headers["content-type"]
                obs = parse_observation(unpackb(data) if binary else loads_json(data), from_json=not binary)
                reply = packb(reply_for(obs, True)) if binary else json.dumps(reply_for(obs, False)).encode()
                self._send(reply, "application/msgpack" if binary else "application/json",
                           cut=behaviour == "partial")
                if behaviour == "partial":
                    self.close_connection = True

        self.http = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.thread = threading.Thread(target=self.http.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.http.server_address[1]}"

    def close(self) -> None:
        self.http.shutdown()
        self.http.server_close()


@pytest.fixture()
def dropper(request):
    server = Dropper(request.param)
    yield server
    server.close()


def obs(frame: int) -> dict:
    return {"image": np.zeros((8, 16, 3), np.uint8), "speed": 1.0,
            "target_points": np.array([[5.0, 0.0], [10.0, 0.0]]), "mode": "direct", "frame": frame}


@pytest.mark.parametrize("dropper", [["close"], ["reset"]], indirect=True, ids=["closed", "reset"])
@pytest.mark.parametrize("fmt", ["msgpack", "json"])
def test_a_connection_dropped_before_any_reply_is_retried_once_on_a_fresh_one(dropper, fmt):
    with HttpPolicy(dropper.url, fmt=fmt, timeout_s=5.0) as policy:  # /v1/info leaves a pooled connection
        reply = policy.infer(obs(1))
        assert reply["frame"] == 1 and reply["route"].shape == (20, 2)
        assert policy.retries == 1 and dropper.posts == 2
        assert policy.infer(obs(2))["frame"] == 2 and policy.retries == 1  # the next frame goes straight through
    first, retry, _ = dropper.peers["POST"]
    assert first == dropper.peers["GET /v1/info"][0]  # the failed try went out on the pooled keep-alive connection
    assert retry != first  # the retry on a fresh one


@pytest.mark.parametrize("dropper", [["close", "close"]], indirect=True)
def test_the_retry_happens_once(dropper):
    with HttpPolicy(dropper.url, timeout_s=5.0) as policy:
        with pytest.raises(ConnectionLost, match="before any reply"):
            policy.infer(obs(1))
        assert policy.retries == 1 and dropper.posts == 2
        assert policy.infer(obs(2))["frame"] == 2


@pytest.mark.parametrize("dropper", [["partial"]], indirect=True)
def test_a_reply_cut_off_midway_is_not_sent_again(dropper):
    with HttpPolicy(dropper.url, timeout_s=5.0) as policy:
        with pytest.raises(ConnectionLost):
            policy.infer(obs(1))
        assert policy.retries == 0 and dropper.posts == 1  # it was served: never twice


@pytest.mark.parametrize("dropper", [["close", "ok", "partial"]], indirect=True)
def test_the_async_client_retries_the_same_way(dropper):
    async def run() -> tuple[dict, int, int]:
        policy = await AsyncHttpPolicy.open(dropper.url, timeout_s=5.0)
        try:
            reply = await policy.infer(obs(3))
            retries = policy.retries
            with pytest.raises(ConnectionLost):
                await policy.infer(obs(4))
            return reply, retries, policy.retries
        finally:
            await policy.close()

    reply, first, after = asyncio.run(run())
    assert reply["frame"] == 3 and first == 1 and after == 1 and dropper.posts == 3
