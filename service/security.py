"""Who may call the service: an optional API key on `/v1/*` (and `/metrics` with --protect-metrics), and an Origin
allow-list for WebSocket handshakes, so a web page a driver happens to open cannot drive the car's policy.

A pure ASGI middleware: it sees HTTP requests and WebSocket handshakes alike, before any route runs. `/healthz`
and `/readyz` stay open, because orchestrators probe them without credentials.
"""

from __future__ import annotations

import hmac
import json
from typing import Any

from starlette.datastructures import Headers

from bluevla.clients.protocol import error_to_wire

# "Bearer KEY" (RFC 6750) and "Api-Key KEY" (what openpi's WebsocketClientPolicy sends)
_SCHEMES = ("bearer", "api-key")
_CHALLENGE = 'Bearer realm="bluevla", Api-Key realm="bluevla"'


def _key_from(header: str | None) -> bytes | None:
    if not header:
        return None
    scheme, _, key = header.strip().partition(" ")
    if scheme.lower() not in _SCHEMES or not key.strip():
        return None
    return key.strip().encode()


class AccessGuard:
    """ASGI middleware: the API key check and the WebSocket Origin check."""

    def __init__(self, app: Any, *, api_key: str | None, protect_metrics: bool, allowed_origins: list[str]):
        self.app = app
        self._key = api_key.encode() if api_key else None
        self._protect_metrics = protect_metrics
        self._origins = frozenset(o.rstrip("/").lower() for o in allowed_origins)

    def _protected(self, path: str) -> bool:
        return path.startswith("/v1/") or (self._protect_metrics and path == "/metrics")

    def _authorized(self, headers: Headers) -> bool:
        given = _key_from(headers.get("authorization"))
        # compare_digest: the time taken does not tell an attacker how much of a guess was right
        return given is not None and hmac.compare_digest(given, self._key)

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        if scope["type"] == "websocket":
            origin = headers.get("origin")
            # a browser always sends Origin; programs (openpi's client, websockets, the sim) usually do not
            if origin is not None and origin.rstrip("/").lower() not in self._origins:
                await _deny(scope, receive, send, 403, "forbidden_origin",
                            "this Origin may not open a WebSocket here (see --allow-origin)", "origin")
                return
        if self._key is not None and self._protected(scope["path"]) and not self._authorized(headers):
            await _deny(scope, receive, send, 401, "unauthorized",
                        "send the API key as 'Authorization: Bearer KEY' or 'Authorization: Api-Key KEY'",
                        "authorization")
            return
        await self.app(scope, receive, send)


async def _deny(scope: dict, receive: Any, send: Any, status: int, kind: str, message: str, field: str) -> None:
    body = json.dumps(error_to_wire(kind, f"{field}: {message}", field=field, status=status)).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if status == 401:
        headers.append((b"www-authenticate", _CHALLENGE.encode()))
    if scope["type"] == "http":
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": body})
        return
    await receive()  # websocket.connect
    if "websocket.http.response" in scope.get("extensions", {}):  # the handshake answered with a real status
        await send({"type": "websocket.http.response.start", "status": status, "headers": headers})
        await send({"type": "websocket.http.response.body", "body": body})
    else:  # a server without the extension: refuse the handshake (it answers 403)
        await send({"type": "websocket.close", "code": 1008})
