"""Slow and surplus clients, caught where uvicorn reads the socket. uvicorn waits for a request's line and headers
without a time limit (its keep-alive timer only runs between requests, and any byte cancels it), so a client that
opens a connection and sends a header byte now and then holds a socket and a slot forever. This wraps uvicorn's
HTTP protocol class (httptools, or h11 where httptools is not installed) so that:

- a connection beyond `--max-connections` (HTTP and WebSocket connections together) is answered 503
  `too_many_connections` with `Retry-After` as soon as it is accepted, and closed: it is never read;
- a request's line and headers must be complete within `--header-timeout-s` of the connection opening, or of the
  first byte after the previous response; else the connection is answered 408 `header_timeout` (closed silently
  when nothing of a request came) and closed.

The body has its own bound in the route that reads it (`--body-timeout-s`, routes_act.py); idle time between
requests is uvicorn's keep-alive timeout (`--keep-alive-timeout-s`). A WebSocket's handshake headers are bounded
here like any request's; once upgraded, the session belongs to uvicorn's WebSocket protocol.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Callable
from http import HTTPStatus
from typing import Any

from bluevla.clients.protocol import error_to_wire


def error_response(status: int, kind: str, message: str, *, field: str | None = None,
                   retry_after_s: int | None = None) -> bytes:
    """A whole HTTP/1.1 response carrying the service's JSON error body, with `connection: close`."""
    body = json.dumps(error_to_wire(kind, message, field=field, status=status)).encode()
    head = [f"HTTP/1.1 {status} {HTTPStatus(status).phrase}", "content-type: application/json",
            f"content-length: {len(body)}", "connection: close"]
    if retry_after_s is not None:
        head.append(f"retry-after: {retry_after_s}")
    return ("\r\n".join(head) + "\r\n\r\n").encode() + body


def default_base() -> type[asyncio.Protocol]:
    """uvicorn's own choice of HTTP protocol: httptools when installed, else h11."""
    from uvicorn.protocols.http.auto import AutoHTTPProtocol

    return AutoHTTPProtocol


def guarded_protocol(
    base: type[asyncio.Protocol] | None = None,
    *,
    max_connections: int,
    header_timeout_s: float,
    retry_after_s: int = 1,
    on_refused: Callable[[str], None] | None = None,
) -> type[asyncio.Protocol]:
    """`base` (uvicorn's HttpToolsProtocol or H11Protocol) with the connection cap and the header timeout.
    `on_refused(reason)` is called on the event loop for each connection refused (too_many_connections) or timed
    out (header_timeout), for the metrics."""
    base = base or default_base()
    too_many = error_response(
        503, "too_many_connections", f"the server holds its limit of {max_connections} open connections "
        "(--max-connections); retry later", retry_after_s=retry_after_s)
    too_slow = error_response(
        408, "header_timeout", f"headers: the request line and headers did not arrive within {header_timeout_s:g} s "
        "(--header-timeout-s)", field="headers")

    def refused(reason: str) -> None:
        if on_refused is not None:
            on_refused(reason)

    class Guarded(base):  # type: ignore[misc, valid-type]
        # Both of uvicorn's HTTP/1.1 protocols keep `connections` (the server's set of open connections, each
        # WebSocket's too), `transport`, `loop`, and `cycle`, which they replace by a new request-response cycle
        # when a request's headers are complete: that replacement is what disarms the timer.
        _header_timer: asyncio.TimerHandle | None = None
        _request_bytes = False  # bytes of a request whose headers are not complete yet have arrived

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            if len(self.connections) > max_connections:  # this one included
                transport.write(too_many)
                transport.close()
                refused("too_many_connections")
                return
            self._arm()

        def data_received(self, data: bytes) -> None:
            cycle = self.cycle
            super().data_received(data)
            if self.transport.get_protocol() is not self:  # upgraded: the WebSocket protocol owns it now
                self._disarm()
            elif self.cycle is not cycle:  # headers complete: the route runs, the body is its to bound
                self._disarm()
            elif cycle is None or cycle.response_complete:  # between requests: the next one has begun
                self._request_bytes = True
                if self._header_timer is None:
                    self._arm()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm()
            super().connection_lost(exc)

        def _arm(self) -> None:
            self._header_timer = self.loop.call_later(header_timeout_s, self._headers_too_slow)

        def _disarm(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None
            self._request_bytes = False

        def _headers_too_slow(self) -> None:
            self._header_timer = None
            if self.transport.is_closing():
                return
            if self._request_bytes:  # a connection that sent nothing of a request gets no reply, only the close
                self.transport.write(too_slow)
            self.transport.close()
            refused("header_timeout")

    Guarded.__name__ = Guarded.__qualname__ = f"Guarded{base.__name__}"
    return Guarded


def protocol_for(settings: Any, app: Any = None, base: type[asyncio.Protocol] | None = None) -> type:
    """The guarded protocol class for `bluevla serve`'s settings; refusals counted on `app`'s metrics if it has
    them (bluevla_requests_rejected_total{reason})."""
    state = getattr(getattr(app, "state", None), "service", None)
    on_refused = state.metrics.reject if state is not None else None
    return guarded_protocol(base, max_connections=settings.max_connections,
                            header_timeout_s=settings.header_timeout_s, retry_after_s=settings.retry_after_s,
                            on_refused=on_refused)
