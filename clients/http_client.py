"""HTTP client for POST /v1/act: msgpack (numpy arrays as openpi encodes them) or JSON (image as base64 PNG/JPEG).

`HttpPolicy` (blocking, for simulators and the CARLA agent) and `AsyncHttpPolicy` (asyncio, for the load
test) behave the same: wait for /readyz on open, a per-reply timeout after which the connection pool is thrown
away and rebuilt, and one transparent retry in two cases where the frame cannot have been served: the server
could not be reached at all (after waiting for it to be ready again), or the connection failed before any reply
arrived, as a pooled keep-alive connection does when the server closed it just as the request went out (sent
again at once on a fresh connection, counted in `retries`). A connection that drops once the reply has begun is
`ConnectionLost`, never resent: that frame was served.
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
    auth_headers,
    decode_reply,
    encode_request,
    frame_of,
    http_base,
    info_from,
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


# the connection closed or reset before the response's status line and headers had arrived
_BEFORE_REPLY = (httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError)


class _NoReply(Exception):
    """The request failed on its connection before any reply: the server did not take the frame."""


def _configure(client, url: str, fmt: str, timeout_s: float, ready_timeout_s: float, api_key: str | None) -> None:
    """The settings both HTTP clients share: base URL, body format, timeouts, the API key header."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: expected msgpack or json, got {fmt!r}")
    client.base_url, client.fmt, client.timeout_s = http_base(url), fmt, timeout_s
    client.ready_timeout_s, client._headers = ready_timeout_s, auth_headers(api_key)


class HttpPolicy(PolicyClient):
    """Blocking HTTP policy client."""

    def __init__(self, url: str, *, fmt: str = "msgpack", timeout_s: float = 30.0, ready_timeout_s: float = 60.0,
                 api_key: str | None = None):
        """`api_key`: for a server started with --api-key (default: $BLUEVLA_API_KEY, if set)."""
        _configure(self, url, fmt, timeout_s, ready_timeout_s, api_key)
        wait_for_ready(self.base_url, ready_timeout_s)
        self._client = self._open()
        self.metadata = info_from(self._client.get(INFO_PATH))
        self.reconnects = 0
        self.retries = 0  # frames sent again on a fresh connection after one failed before any reply

    def _open(self) -> httpx.Client:
        return httpx.Client(base_url=self.base_url, timeout=_timeout(self.timeout_s), trust_env=False,
                            headers=self._headers)

    def _reopen(self) -> None:
        self._client.close()
        self._client = self._open()
        self.reconnects += 1

    def _post(self, body: bytes, headers: dict[str, str]) -> httpx.Response:
        request = self._client.build_request("POST", ACT_PATH, content=body, headers=headers)
        try:
            response = self._client.send(request, stream=True)  # returns once the status line and headers are in
        except _BEFORE_REPLY as exc:
            raise _NoReply(str(exc) or type(exc).__name__) from exc
        try:
            response.read()
        finally:
            response.close()
        return response

    def infer(self, obs: dict) -> dict:
        body, content_type = encode_request(obs, self.fmt)
        headers = {"content-type": content_type, "accept": content_type}
        for attempt in (0, 1):
            try:
                return decode_response(self._post(body, headers), frame_of(obs))
            except httpx.TimeoutException as exc:
                self._reopen()  # the late reply dies with the old connection
                raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
            except httpx.ConnectError as exc:  # never reached the server: safe to send again once it is back
                self._reopen()
                if attempt:
                    raise ServerUnavailable(f"{self.base_url} unreachable: {exc}") from exc
                wait_for_ready(self.base_url, self.ready_timeout_s)
            except _NoReply as exc:  # not served: send it again at once, on a fresh connection
                self._reopen()
                if attempt:
                    raise ConnectionLost(f"connection dropped before any reply, twice: {exc}") from exc
                self.retries += 1
            except httpx.TransportError as exc:  # the reply had begun: the frame was served, never resend it
                self._reopen()
                raise ConnectionLost(f"connection dropped while the reply came in: {exc}") from exc
        raise AssertionError("unreachable")

    def close(self) -> None:
        self._client.close()


class AsyncHttpPolicy:
    """asyncio HTTP policy client; open with `await AsyncHttpPolicy.open(url)`."""

    def __init__(self, url: str, *, fmt: str = "msgpack", timeout_s: float = 30.0, ready_timeout_s: float = 60.0,
                 api_key: str | None = None):
        """`api_key`: for a server started with --api-key (default: $BLUEVLA_API_KEY, if set)."""
        _configure(self, url, fmt, timeout_s, ready_timeout_s, api_key)
        self._client = self._new_client()
        self.metadata: dict[str, Any] = {}
        self.reconnects = 0
        self.retries = 0  # frames sent again on a fresh connection after one failed before any reply

    def _new_client(self) -> httpx.AsyncClient:
        return httpx.AsyncClient(base_url=self.base_url, timeout=_timeout(self.timeout_s), trust_env=False,
                                 headers=self._headers)

    @classmethod
    async def open(cls, url: str, **kwargs: Any) -> AsyncHttpPolicy:
        policy = cls(url, **kwargs)
        await wait_for_ready_async(policy.base_url, policy.ready_timeout_s)
        policy.metadata = info_from(await policy._client.get(INFO_PATH))
        return policy

    async def _reopen(self) -> None:
        await self._client.aclose()
        self._client = self._new_client()
        self.reconnects += 1

    async def _post(self, body: bytes, headers: dict[str, str]) -> httpx.Response:
        request = self._client.build_request("POST", ACT_PATH, content=body, headers=headers)
        try:
            response = await self._client.send(request, stream=True)
        except _BEFORE_REPLY as exc:
            raise _NoReply(str(exc) or type(exc).__name__) from exc
        try:
            await response.aread()
        finally:
            await response.aclose()
        return response

    async def infer(self, obs: dict, *, encoded: tuple[bytes, str] | None = None) -> dict:
        """`encoded` lets a caller pass a pre-encoded body (the load test encodes each frame once)."""
        body, content_type = encoded or encode_request(obs, self.fmt)
        headers = {"content-type": content_type, "accept": content_type}
        for attempt in (0, 1):
            try:
                return decode_response(await self._post(body, headers), frame_of(obs))
            except httpx.TimeoutException as exc:
                await self._reopen()
                raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
            except httpx.ConnectError as exc:
                await self._reopen()
                if attempt:
                    raise ServerUnavailable(f"{self.base_url} unreachable: {exc}") from exc
                await wait_for_ready_async(self.base_url, self.ready_timeout_s)
            except _NoReply as exc:
                await self._reopen()
                if attempt:
                    raise ConnectionLost(f"connection dropped before any reply, twice: {exc}") from exc
                self.retries += 1
            except httpx.TransportError as exc:
                await self._reopen()
                raise ConnectionLost(f"connection dropped while the reply came in: {exc}") from exc
        raise AssertionError("unreachable")

    def reset(self) -> None:
        """Nothing to reset server-side."""

    async def close(self) -> None:
        await self._client.aclose()
