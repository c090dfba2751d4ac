"""Slow and surplus clients against a real uvicorn server on loopback (service/connections.py and the body timeout
in routes_act.py): connections that never finish their headers, a body trickled in at 10 B/s and connections past
the cap are each closed within their bound, while a good client's frame is served meanwhile. Run over both of
uvicorn's HTTP/1.1 protocols (httptools, and h11 where httptools is not installed)."""

from __future__ import annotations

import json
import select
import socket
import threading
import time
from typing import Any

import httpx
import pytest

from bluevla.service.app import create_app
from bluevla.service.settings import Settings

from serve_support import MSGPACK, Prewarmed, camera_frame, free_port, live_server, msgpack_body, scrape, value

HEADER_S = BODY_S = 1.0  # short bounds, so each test takes seconds
KEEP_ALIVE_S = 0.5
MAX_CONNECTIONS = 32
SLACK_S = 3.0  # a closed connection must be seen closed within its bound plus this (a loaded 2-core machine)
BODY = msgpack_body(camera_frame(3))


def _bases() -> list[Any]:
    from uvicorn.protocols.http.h11_impl import H11Protocol

    bases = [pytest.param(H11Protocol, id="h11")]
    try:
        from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
    except ImportError:
        return bases
    return [pytest.param(HttpToolsProtocol, id="httptools"), *bases]


@pytest.fixture(scope="module", params=_bases())
def server(request, tiny_policy):
    settings = Settings(port=free_port(), max_connections=MAX_CONNECTIONS, header_timeout_s=HEADER_S,
                        body_timeout_s=BODY_S, keep_alive_timeout_s=KEEP_ALIVE_S, log_level="warning")
    with live_server(create_app(settings, Prewarmed(tiny_policy)), settings, http_base=request.param) as base:
        yield base


def _connect(base: str) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", int(base.rsplit(":", 1)[1])), timeout=5)
    sock.setblocking(False)
    return sock


def _until_closed(socks: list[socket.socket], within_s: float, trickle: list[socket.socket] = ()) -> dict:
    """Read every socket until the server closes it, sending one byte a tenth of a second on `trickle` meanwhile;
    returns {socket: (seconds until closed, bytes received)} for those closed within `within_s`."""
    started = time.monotonic()
    got = {s: bytearray() for s in socks}
    closed: dict[socket.socket, tuple[float, bytes]] = {}
    next_trickle = started
    while len(closed) < len(socks) and time.monotonic() - started < within_s:
        if time.monotonic() >= next_trickle:
            for s in trickle:
                if s not in closed:
                    try:
                        s.send(b"a")
                    except OSError:  # the server closed it; the read below sees that
                        pass
            next_trickle += 0.1
        ready, _, _ = select.select([s for s in socks if s not in closed], [], [], 0.05)
        for s in ready:
            try:
                data = s.recv(65536)
            except ConnectionResetError:
                data = b""
            if data:
                got[s] += data
            else:
                closed[s] = (time.monotonic() - started, bytes(got[s]))
    return closed


def _error_of(response: bytes) -> tuple[int, dict]:
    head, _, body = response.partition(b"\r\n\r\n")
    return int(head.split()[1]), json.loads(body)["error"]


def test_slow_headers_and_a_slow_body_are_dropped_while_a_good_client_is_served(server):
    with httpx.Client(base_url=server, timeout=60, trust_env=False) as http:
        started = time.monotonic()
        assert http.post("/v1/act", content=BODY, headers=MSGPACK).status_code == 200
        alone_s = time.monotonic() - started  # the same frame with no slow client around, for the report
        before = scrape(http.get("/metrics").text)
        silent = [_connect(server) for _ in range(10)]  # connect, send nothing
        slowloris = [_connect(server) for _ in range(10)]  # a request line, then a header byte every 0.1 s
        for s in slowloris:
            s.send(b"POST /v1/act HTTP/1.1\r\nHost: t\r\nX-Pad: ")
        slow_body = _connect(server)  # whole headers, then the body at 10 B/s
        slow_body.send(b"POST /v1/act HTTP/1.1\r\nHost: t\r\nContent-Type: application/msgpack\r\n"
                       b"Content-Length: 1000\r\n\r\n")
        good: dict[str, Any] = {}

        def good_client() -> None:  # while the slow ones hold their connections
            started = time.monotonic()
            r = http.post("/v1/act", content=BODY, headers=MSGPACK)
            good.update(status=r.status_code, seconds=time.monotonic() - started)
            started = time.monotonic()
            good.update(healthz=http.get("/healthz").status_code, healthz_s=time.monotonic() - started)

        thread = threading.Thread(target=good_client)
        thread.start()
        closed = _until_closed([*silent, *slowloris, slow_body], HEADER_S + SLACK_S, [*slowloris, slow_body])
        thread.join(60)
        after = scrape(http.get("/metrics").text)
    for s in [*silent, *slowloris, slow_body]:
        s.close()
    assert len(closed) == 21, f"{21 - len(closed)} connections still open after {HEADER_S + SLACK_S} s"
    assert all(closed[s][1] == b"" and closed[s][0] >= HEADER_S - 0.1 for s in silent)  # nothing asked, no reply
    for s in slowloris:
        status, error = _error_of(closed[s][1])
        assert (status, error["kind"], error["field"]) == (408, "header_timeout", "headers"), error
    status, error = _error_of(closed[slow_body][1])
    assert (status, error["kind"], error["field"]) == (408, "body_timeout", "body"), error
    assert error["message"].startswith("body: ") and BODY_S - 0.1 <= closed[slow_body][0]
    assert good["status"] == 200 and good["healthz"] == 200, good
    assert value(after, "bluevla_requests_rejected_total", reason="header_timeout") - value(
        before, "bluevla_requests_rejected_total", reason="header_timeout") == 20
    assert value(after, "bluevla_requests_rejected_total", reason="body_timeout") - value(
        before, "bluevla_requests_rejected_total", reason="body_timeout") == 1
    print(f"\nslow connections closed after {min(t for t, _ in closed.values()):.2f}–"
          f"{max(t for t, _ in closed.values()):.2f} s; good frame {good['seconds']:.2f} s meanwhile "
          f"({alone_s:.2f} s alone), /healthz {1000 * good['healthz_s']:.0f} ms")


def test_connections_past_the_cap_are_refused_at_once_and_the_cap_frees(server):
    idle = [_connect(server) for _ in range(MAX_CONNECTIONS)]
    try:
        time.sleep(0.2)  # all accepted by the server
        with httpx.Client(base_url=server, timeout=10, trust_env=False) as http:
            started = time.monotonic()
            r = http.get("/healthz")
            took = time.monotonic() - started
        assert r.status_code == 503 and r.json()["error"]["kind"] == "too_many_connections", r.text
        assert r.headers["retry-after"] == "1" and took < HEADER_S, took
        assert len(_until_closed(idle, HEADER_S + SLACK_S)) == MAX_CONNECTIONS  # the header timeout frees them
        with httpx.Client(base_url=server, timeout=10, trust_env=False) as http:
            assert http.get("/healthz").status_code == 200
    finally:
        for s in idle:
            s.close()


def test_keep_alive_ends_idle_connections_and_the_next_request_has_its_own_header_bound(server):
    idle, started_next = _connect(server), _connect(server)
    for s in (idle, started_next):
        s.send(b"GET /healthz HTTP/1.1\r\nHost: t\r\n\r\n")
    time.sleep(0.2)
    started_next.send(b"GET /healthz HTTP/1.1\r\nHost: t\r\n")  # a second request begun, never finished
    closed = _until_closed([idle, started_next], HEADER_S + SLACK_S, [started_next])
    idle.close()
    started_next.close()
    assert set(closed) == {idle, started_next}
    assert closed[idle][0] < HEADER_S and closed[idle][1].startswith(b"HTTP/1.1 200")  # keep-alive: 0.5 s
    first, _, second = closed[started_next][1].partition(b"HTTP/1.1 408")
    assert first.startswith(b"HTTP/1.1 200") and b"header_timeout" in second
    assert closed[started_next][0] >= HEADER_S - 0.3  # the begun request had its header bound, not keep-alive
