"""HTTP client for POST /v1/act: msgpack (numpy arrays as openpi encodes them) or JSON (image as base64 PNG/JPEG).

`HttpPolicy` (blocking, for simulators and the CARLA agent) and `AsyncHttpPolicy` (asyncio, for the load
test) behave the same: wait for /readyz on open, a per-reply timeout after which the connection pool is thrown
away and rebuilt, and one transparent retry when the server could not be reached at all (after waiting for it
to be ready again: the request never left, so it cannot be served twice).
"""

from __future__ import annotations

import json
from typing import Any

import httpx

from bluevla.clients.policy_client import (
    ACT_PATH,
    FORMATS,
    INFO_PATH,
    ConnectionLost,
    PolicyClient,
    ReplyTimeout,
    ServerError,
    ServerUnavailable,
    decode_reply,
    encode_request,
    frame_of,
    http_base,
    wait_for_ready,
    wait_for_ready_async,
)
from bluevla.clients.protocol import ProtocolError, unpackb


def decode_response(response: httpx.Response, sent_frame: int | None) -> dict:
    """An HTTP response → reply dict; error statuses raise ServerError with the server's message."""
    content_type = response.headers.get("content-type", "").split(";")[0].strip()
    try:
        body: Any = unpackb(response.content) if "msgpack" in content_type else json.loads(response.content or b"{}")
    except (ProtocolError, ValueError):
        body = None
    if response.status_code >= 400:
        err = body.get("error", {}) if isinstance(body, dict) else {}
        if not isinstance(err, dict):  # e.g. FastAPI's {"detail": ...}
            err = {}
        message = err.get("message") or (body.get("detail") if isinstance(body, dict) else None) or response.text[:200]
        raise ServerError(err.get("kind", f"http_{response.status_code}"), str(message),
                          status=response.status_code, field=err.get("field"))
    if body is None:
        raise ServerError("bad_reply", f"reply body is neither msgpack nor JSON ({content_type or 'no content type'})")
    return decode_reply(body, sent_frame)


def _timeout(timeout_s: float) -> httpx.Timeout:
    return httpx.Timeout(timeout_s, connect=min(timeout_s, 10.0))


class HttpPolicy(PolicyClient):
    """Blocking HTTP policy client."""

    def __init__(self, url: str, *, fmt: str = "msgpack", timeout_s: float = 30.0, ready_timeout_s: float = 60.0):
        if fmt not in FORMATS:
            raise ValueError(f"--format: expected msgpack or json, got {fmt!r}")
        self.base_url, self.fmt, self.timeout_s, self.ready_timeout_s = http_base(url), fmt, timeout_s, ready_timeout_s
        wait_for_ready(self.base_url, ready_timeout_s)
        self._client = self._open()
        self.metadata = self._client.get(INFO_PATH).json()
        self.reconnects = 0

    def _open(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=_timeout(self.timeout_s), trust_env=False)

    def _reopen(self) -> None:
        self._client.close()
        self._client = self._open()
        self.reconnects += 1

    def infer(self, obs: dict) -> dict:
        body, content_type = encode_request(obs, self.fmt)
        headers = {"content-type": content_type, "accept": content_type}
        for attempt in (0, 1):
            try:
                response = self._client.post(ACT_PATH, content=body, headers=headers)
                return decode_response(response, frame_of(obs))
            except httpx.TimeoutException as exc:
                self._reopen()  # the late reply dies with the old connection
                raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
            except httpx.ConnectError as exc:  # never reached the server: safe to send again once it is back
                self._reopen()
                if attempt:
                    raise ServerUnavailable(f"{self.base_url} unreachable: {exc}") from exc
                wait_for_ready(self.base_url, self.ready_timeout_s)
            except httpx.TransportError as exc:
                self._reopen()
                raise ConnectionLost(f"connection dropped while waiting for the reply: {exc}") from exc
        raise AssertionError("unreachable")

    def close(self) -> None:
        self._client.close()


class AsyncHttpPolicy:
    """asyncio HTTP policy client; open with `await AsyncHttpPolicy.open(url)`."""

    def __init__(self, url: str, *, fmt: str = "msgpack", timeout_s: float = 30.0, ready_timeout_s: float = 60.0):
        if fmt not in FORMATS:
            raise ValueError(f"--format: expected msgpack or json, got {fmt!r}")
        self.base_url, self.fmt, self.timeout_s, self.ready_timeout_s = http_base(url), fmt, timeout_s, ready_timeout_s
        self._client = self._new_client()
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0

    def _new_client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(base_url=self.base_url, timeout=_timeout(self.timeout_s), trust_env=False)

    @classmethod
    async def open(cls, url: str, **kwargs: Any) -> AsyncHttpPolicy:
        policy = cls(url, **kwargs)
        await wait_for_ready_async(policy.base_url, policy.ready_timeout_s)
        policy.metadata = (await policy._client.get(INFO_PATH)).json()
        return policy

    async def _reopen(self) -> None:
        await self._client.aclose()
        self._client = self._new_client()
        self.reconnects += 1

    async def infer(self, obs: dict, *, encoded: tuple[bytes, str] | None = None) -> dict:
        """`encoded` lets a caller pass a pre-encoded body (the load test encodes each frame once)."""
        body, content_type = encoded or encode_request(obs, self.fmt)
        headers = {"content-type": content_type, "accept": content_type}
        for attempt in (0, 1):
            try:
                response = await self._client.post(ACT_PATH, content=body, headers=headers)
                return decode_response(response, frame_of(obs))
            except httpx.TimeoutException as exc:
                await self._reopen()
                raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
            except httpx.ConnectError as exc:
                await self._reopen()
                if attempt:
                    raise ServerUnavailable(f"{self.base_url} unreachable: {exc}") from exc
                await wait_for_ready_async(self.base_url, self.ready_timeout_s)
            except httpx.TransportError as exc:
                await self._reopen()
                raise ConnectionLost(f"connection dropped while waiting for the reply: {exc}") from exc
        raise AssertionError("unreachable")

    def reset(self) -> None:
        """Nothing to reset server-side."""

    async def close(self) -> None:
        await self._client.aclose()
