"""What the HTTP and WebSocket clients share: the policy contract, typed errors, URLs, wait-for-ready, replies.

The contract is openpi's: `infer(obs) -> dict`, `reset()`, plus `metadata` (the server's info dict) and
`close()`. An observation is a dict of the wire keys (`image`, `speed`, `target_points`, optional `mode`,
`route_id`, `frame`, `ego`, `record`); the reply dict has `route` (20, 2) and `speed_wps` (10, 2) as float32
arrays, `text`, `gate_prob`, `language`, `branch`, `mode`, `server_timing` (ms), `request_id`.

Timeouts: a reply that has not arrived after `timeout_s` raises `ReplyTimeout`, and the session (HTTP
connection pool or WebSocket) is closed and reopened, so the late reply can never be read as the answer to a
later frame. Where the caller sent a `frame` number, the reply's echo is checked too.
"""

from __future__ import annotations

import abc
import asyncio
import json
import os
import time
from typing import Any
from urllib.parse import urlsplit, urlunsplit

import httpx

from bluevla.clients.protocol import (
    CONTENT_TYPE_JSON,
    CONTENT_TYPE_MSGPACK,
    ProtocolError,
    observation_to_wire,
    packb,
    parse_result,
)

WS_PATH = "/v1/ws"
ACT_PATH = "/v1/act"
INFO_PATH = "/v1/info"
API_KEY_ENV = "BLUEVLA_API_KEY"


def info_from(response: httpx.Response) -> dict[str, Any]:
    """GET /v1/info's body; a refused key is a clear ServerError (kind unauthorized), not a metadata dict."""
    if response.status_code in (401, 403):
        raise ServerError("unauthorized", f"{response.request.url} answered {response.status_code}: the server needs "
                          f"its API key (api_key=..., or ${API_KEY_ENV})", status=response.status_code)
    response.raise_for_status()
    return response.json()


def auth_headers(api_key: str | None = None) -> dict[str, str]:
    """The Authorization header for a server started with --api-key: the key given, else $BLUEVLA_API_KEY (an
    environment variable, because a flag would show the key in the process list), else none."""
    key = api_key if api_key is not None else os.environ.get(API_KEY_ENV, "")
    return {"Authorization": f"Bearer {key.strip()}"} if key.strip() else {}
READY_PATH = "/readyz"
FORMATS = ("msgpack", "json")  # HTTP body encodings
_OPTIONAL_KEYS = ("route_id", "frame", "seed", "ego", "record")


class ClientError(Exception):
    """Base of every client-side failure; `kind` is a short label for error counters."""

    kind = "client_error"


class ServerError(ClientError):
    """The server answered with an error body (in-band on WebSocket, 4xx/5xx on HTTP)."""

    def __init__(self, kind: str, message: str, *, status: int | None = None, field: str | None = None):
        super().__init__(message)
        self.kind = kind  # the server's error kind, e.g. invalid_field, overloaded
        self.status = status
        self.field = field


class ReplyTimeout(ClientError):
    kind = "timeout"


class ServerUnavailable(ClientError):
    """Not ready (or not reachable) within the wait-for-ready budget."""

    kind = "unavailable"


class ConnectionLost(ClientError):
    """The connection dropped after the frame was sent; the frame may or may not have been served."""

    kind = "connection_lost"


class StaleReply(ClientError):
    """A reply answered another frame than the one just sent (the session is reopened)."""

    kind = "stale_reply"


class PolicyClient(abc.ABC):
    """openpi's policy contract, over the network."""

    metadata: dict[str, Any]

    @abc.abstractmethod
    def infer(self, obs: dict) -> dict:
        """One observation → one reply dict (raises a ClientError subclass on failure)."""

    def reset(self) -> None:
        """Episode boundary. The service keeps no per-episode state, so there is nothing to tell it."""

    def close(self) -> None:
        """Release the connection."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def http_base(url: str) -> str:
    """'http(s)://host:port' from any of http://host:port[/...], ws(s)://host:port[/v1/ws]."""
    parts = urlsplit(url if "://" in url else f"http://{url}")
    scheme = {"ws": "http", "wss": "https"}.get(parts.scheme, parts.scheme)
    if scheme not in ("http", "https") or not parts.netloc:
        raise ValueError(f"--url: expected http://HOST:PORT or ws://HOST:PORT/v1/ws, got {url!r}")
    return urlunsplit((scheme, parts.netloc, "", "", ""))


def ws_endpoint(url: str) -> str:
    """'ws(s)://host:port/v1/ws' from a base URL (a ws URL with a path is kept as given)."""
    parts = urlsplit(url if "://" in url else f"http://{url}")
    if parts.scheme in ("ws", "wss") and parts.path not in ("", "/"):
        return url
    base = urlsplit(http_base(url))
    return urlunsplit(({"http": "ws", "https": "wss"}[base.scheme], base.netloc, WS_PATH, "", ""))


def _ready_status(response: httpx.Response) -> bool:
    return response.status_code == 200


def wait_for_ready(url: str, timeout_s: float = 60.0, poll_s: float = 0.25) -> None:
    """Poll GET /readyz until 200; ServerUnavailable after `timeout_s` (connection refused counts as not yet)."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    with httpx.Client(base_url=http_base(url), timeout=min(5.0, max(timeout_s, 0.1)), trust_env=False) as client:
        while True:
            try:
                response = client.get(READY_PATH)
                if _ready_status(response):
                    return
                last = f"HTTP {response.status_code}"
            except httpx.HTTPError as exc:
                last = type(exc).__name__
            if time.monotonic() >= deadline:
                raise ServerUnavailable(f"{http_base(url)}{READY_PATH} not ready after {timeout_s:.0f} s ({last})")
            time.sleep(poll_s)


async def wait_for_ready_async(url: str, timeout_s: float = 60.0, poll_s: float = 0.25) -> None:
    """`wait_for_ready` for asyncio callers."""
    deadline = time.monotonic() + timeout_s
    last = "no answer"
    timeout = min(5.0, max(timeout_s, 0.1))
    async with httpx.AsyncClient(base_url=http_base(url), timeout=timeout, trust_env=False) as client:
        while True:
            try:
                response = await client.get(READY_PATH)
                if _ready_status(response):
                    return
                last = f"HTTP {response.status_code}"
            except httpx.HTTPError as exc:
                last = type(exc).__name__
            if time.monotonic() >= deadline:
                raise ServerUnavailable(f"{http_base(url)}{READY_PATH} not ready after {timeout_s:.0f} s ({last})")
            await asyncio.sleep(poll_s)


def decode_reply(obj: Any, sent_frame: int | None = None) -> dict:
    """A decoded reply body → the reply dict (arrays float32). Error bodies raise ServerError."""
    if not isinstance(obj, dict):
        raise ServerError("bad_reply", f"reply is not a map ({type(obj).__name__})")
    try:
        result = parse_result(obj)
    except ProtocolError as exc:
        raise ServerError(exc.kind, str(exc), status=exc.status, field=exc.field) from None
    except (KeyError, TypeError, ValueError) as exc:
        raise ServerError("bad_reply", f"reply does not match the protocol ({exc})") from None
    if sent_frame is not None and result.frame is not None and result.frame != sent_frame:
        raise StaleReply(f"reply for frame {result.frame} arrived while waiting for frame {sent_frame}")
    return result.model_dump()


def frame_of(obs: dict) -> int | None:
    frame = obs.get("frame")
    return int(frame) if frame is not None else None


def encode_request(obs: dict, fmt: str) -> tuple[bytes, str]:
    """An observation dict → (body, content type)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: expected msgpack or json, got {fmt!r}")
    for key in ("image", "speed", "target_points"):
        if key not in obs:
            raise ValueError(f"{key}: missing from the observation")
    binary = fmt == "msgpack"
    body = observation_to_wire(
        obs["image"], obs["speed"], obs["target_points"], mode=obs.get("mode", "gate"), binary=binary,
        **{k: obs.get(k) for k in _OPTIONAL_KEYS},
    )
    if binary:
        return packb(body), CONTENT_TYPE_MSGPACK
    return json.dumps(body).encode(), CONTENT_TYPE_JSON
