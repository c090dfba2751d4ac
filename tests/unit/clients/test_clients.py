"""The HTTP and WebSocket clients against a loopback stand-in server (tests/unit/standin_server.py): timeouts,
reconnects, in-band errors and decoding. The real service is exercised by tests/e2e."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from bluevla.clients.http_client import AsyncHttpPolicy, HttpPolicy
from bluevla.clients.policy_client import (
    ReplyTimeout,
    ServerError,
    ServerUnavailable,
    http_base,
    wait_for_ready,
    ws_endpoint,
)
from bluevla.clients.protocol import error_to_wire
from bluevla.clients.ws_client import AsyncWebsocketPolicy, WebsocketPolicy

from standin_server import DROP, LATE_S, SLOW, StandIn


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
    assert reply["language"] is True and reply["frame"] == 3 and reply["server_timing"]["total_ms"] == 40.0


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
        from bluevla.clients.policy_client import decode_reply

        decode_reply(body)
    assert err.value.kind == "overloaded" and err.value.status == 503
