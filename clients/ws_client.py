"""WebSocket client for /v1/ws, openpi's policy-server protocol: the server sends a msgpack metadata dict on
connect, then answers each msgpack observation with one msgpack result (errors in-band: a text frame or an
`{"error": ...}` map, after which the connection stays usable).

Replies are strictly in order on one connection, so a reply that missed its timeout would otherwise be read as
the answer to the next frame: on a timeout the connection is closed and a fresh one opened before the next frame.
A connection that dropped is reopened (after /readyz answers) on the next `infer`; a frame whose send failed
because the connection was already gone is sent again on the new one (it never reached the server).
"""

from __future__ import annotations

import asyncio
import inspect
import json
from typing import Any

import websockets
import websockets.asyncio.client
import websockets.sync.client
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidURI

from bluevla.clients.policy_client import (
    API_KEY_ENV,
    ConnectionLost,
    PolicyClient,
    ReplyTimeout,
    ServerError,
    ServerUnavailable,
    StaleReply,
    auth_headers,
    decode_reply,
    encode_request,
    frame_of,
    http_base,
    wait_for_ready,
    wait_for_ready_async,
    ws_endpoint,
)
from bluevla.clients.protocol import ProtocolError, unpackb

# No proxy (all traffic stays on the URL given), no compression (frames are already dense), no size cap
# (a 1024×512 RGB frame is 1.5 MB), no keep-alive pings (the reply timeout is the liveness check).
_CONNECT_OPTIONS: dict[str, Any] = {"compression": None, "max_size": None, "proxy": None, "ping_interval": None}
# websockets >= 16 wants `legacy=True` to return the connection itself from a plain (non-`with`) sync connect.
_SYNC_OPTIONS = {**_CONNECT_OPTIONS, **(
    {"legacy": True} if "legacy" in inspect.signature(websockets.sync.client.connect).parameters else {})}


def _decode_message(message: bytes | str, sent_frame: int | None) -> dict:
    if isinstance(message, str):  # in-band error as text (openpi's convention)
        try:
            body = json.loads(message)
        except ValueError:
            raise ServerError("server_error", message[:500]) from None
        return decode_reply(body if isinstance(body, dict) else {"error": {"message": message}}, sent_frame)
    try:
        body = unpackb(message)
    except ProtocolError as exc:
        raise ServerError("bad_reply", str(exc)) from None
    return decode_reply(body, sent_frame)


def _refused(uri: str, exc: BaseException) -> Exception:
    """A handshake answered 401/403 is the API key (ServerError unauthorized); anything else: not reachable."""
    status = getattr(getattr(exc, "response", None), "status_code", None)
    if status in (401, 403):
        return ServerError("unauthorized", f"{uri} answered {status}: the server needs its API key (api_key=..., "
                           f"or ${API_KEY_ENV}), or this Origin is not allowed", status=status)
    return ServerUnavailable(f"cannot open {uri}: {exc}")


def _decode_metadata(message: bytes | str) -> dict:
    if isinstance(message, str):
        raise ServerError("server_error", f"expected a msgpack metadata dict on connect, got text: {message[:200]}")
    metadata = unpackb(message)
    if not isinstance(metadata, dict):
        raise ServerError("bad_reply", f"metadata is not a map ({type(metadata).__name__})")
    return metadata


class WebsocketPolicy(PolicyClient):
    """Blocking WebSocket policy client (one connection, one frame in flight)."""

    def __init__(self, url: str, *, timeout_s: float = 30.0, ready_timeout_s: float = 60.0,
                 ready_url: str | None = None, api_key: str | None = None):
        """`ready_url`: where /readyz lives when not on the WebSocket's host:port (default: the same)."""
        self.uri, self.base_url = ws_endpoint(url), http_base(ready_url or url)
        self.timeout_s, self.ready_timeout_s = timeout_s, ready_timeout_s
        self._headers = auth_headers(api_key)  # for a server started with --api-key (default: $BLUEVLA_API_KEY)
        self._ws: websockets.sync.client.ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = -1  # the first connect is not a reconnect
        self.retries = 0  # frames sent again on a new connection because the old one was gone before the send
        self._connect()

    def _connect(self) -> None:
        wait_for_ready(self.base_url, self.ready_timeout_s)
        try:
            ws = websockets.sync.client.connect(self.uri, open_timeout=self.timeout_s,
                                               additional_headers=self._headers, **_SYNC_OPTIONS)
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise _refused(self.uri, exc) from exc
        try:
            self.metadata = _decode_metadata(ws.recv(timeout=self.timeout_s))
        except (TimeoutError, ConnectionClosed, ServerError) as exc:
            ws.close()
            raise ServerUnavailable(f"{self.uri}: no metadata on connect ({exc})") from exc
        self._ws = ws
        self.reconnects += 1

    def _drop(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def infer(self, obs: dict) -> dict:
        data, _ = encode_request(obs, "msgpack")
        if self._ws is None:
            self._connect()
        try:
            self._ws.send(data)
        except ConnectionClosed:  # gone before this frame: it never reached the server
            self._drop()
            self._connect()
            self.retries += 1
            self._ws.send(data)
        try:
            message = self._ws.recv(timeout=self.timeout_s)
        except TimeoutError as exc:
            self._drop()  # the late reply must not answer the next frame
            raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
        except ConnectionClosed as exc:
            self._drop()
            raise ConnectionLost(f"connection closed while waiting for the reply: {exc}") from exc
        try:
            return _decode_message(message, frame_of(obs))
        except StaleReply:
            self._drop()
            raise

    def close(self) -> None:
        self._drop()


class AsyncWebsocketPolicy:
    """asyncio WebSocket policy client; open with `await AsyncWebsocketPolicy.open(url)`."""

    def __init__(self, url: str, *, timeout_s: float = 30.0, ready_timeout_s: float = 60.0,
                 ready_url: str | None = None, api_key: str | None = None):
        self.uri, self.base_url = ws_endpoint(url), http_base(ready_url or url)
        self.timeout_s, self.ready_timeout_s = timeout_s, ready_timeout_s
        self._headers = auth_headers(api_key)  # for a server started with --api-key (default: $BLUEVLA_API_KEY)
        self._ws: websockets.asyncio.client.ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self.reconnects = -1
        self.retries = 0

    @classmethod
    async def open(cls, url: str, **kwargs: Any) -> AsyncWebsocketPolicy:
        policy = cls(url, **kwargs)
        await policy._connect()
        return policy

    async def _connect(self) -> None:
        await wait_for_ready_async(self.base_url, self.ready_timeout_s)
        try:
            ws = await websockets.asyncio.client.connect(self.uri, open_timeout=self.timeout_s,
                                                        additional_headers=self._headers, **_CONNECT_OPTIONS)
        except (OSError, InvalidHandshake, InvalidURI, TimeoutError) as exc:
            raise _refused(self.uri, exc) from exc
        try:
            self.metadata = _decode_metadata(await asyncio.wait_for(ws.recv(), self.timeout_s))
        except (TimeoutError, ConnectionClosed, ServerError) as exc:
            await ws.close()
            raise ServerUnavailable(f"{self.uri}: no metadata on connect ({exc})") from exc
        self._ws = ws
        self.reconnects += 1

    async def _drop(self) -> None:
        if self._ws is not None:
            ws, self._ws = self._ws, None
            await ws.close()

    async def infer(self, obs: dict, *, encoded: tuple[bytes, str] | None = None) -> dict:
        """`encoded` lets a caller pass a pre-encoded msgpack body (the load test encodes each frame once)."""
        data = encoded[0] if encoded else encode_request(obs, "msgpack")[0]
        if self._ws is None:
            await self._connect()
        try:
            await self._ws.send(data)
        except ConnectionClosed:
            await self._drop()
            await self._connect()
            self.retries += 1
            await self._ws.send(data)
        try:
            message = await asyncio.wait_for(self._ws.recv(), self.timeout_s)
        except TimeoutError as exc:
            await self._drop()
            raise ReplyTimeout(f"no reply within {self.timeout_s:.1f} s") from exc
        except ConnectionClosed as exc:
            await self._drop()
            raise ConnectionLost(f"connection closed while waiting for the reply: {exc}") from exc
        try:
            return _decode_message(message, frame_of(obs))
        except StaleReply:
            await self._drop()
            raise

    def reset(self) -> None:
        """Nothing to reset server-side."""

    async def close(self) -> None:
        await self._drop()
