"""/v1/ws: openpi's websocket policy-server protocol. On connect the server sends a msgpack metadata dict; then
each binary msgpack observation gets one binary msgpack result, in order. A bad observation gets an in-band error
and the session goes on: by default a text frame holding the JSON error body (openpi's client raises on text
frames), or with `?errors=msgpack` a binary msgpack `{"error": {...}}`."""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from typing import Any

from fastapi import APIRouter, WebSocket
from starlette.websockets import WebSocketDisconnect

from bluevla.clients.protocol import ProtocolError, packb
from bluevla.service.transport import (
    build_reply,
    check_size,
    describe_error,
    parse_body,
    start_deadline,
    to_frame,
)
from bluevla.service.worker import Job

router = APIRouter()
log = logging.getLogger("bluevla.ws")
_READY_POLL_S = 0.05
GOING_AWAY = 1001  # RFC 6455: the server is going down; the client should reconnect elsewhere or later


async def _send_error(ws: WebSocket, state: Any, exc: BaseException, rid: str, as_msgpack: bool) -> None:
    _, body, headers = describe_error(state, exc, rid)
    if "Retry-After" in headers:
        body["error"]["retry_after_s"] = int(headers["Retry-After"])
    if as_msgpack:
        await ws.send_bytes(packb(body))
    else:
        await ws.send_text(json.dumps(body))


@router.websocket("/v1/ws")
async def policy_socket(ws: WebSocket, errors: str = "text") -> None:
    state = ws.app.state.service
    await ws.accept()
    while not state.ready:  # a client may connect while the model loads: it waits for the metadata
        if state.draining.is_set():
            await ws.close(code=GOING_AWAY, reason="server shutting down")
            return
        if state.worker is None or state.worker.failure is not None:
            await ws.close(code=1011, reason="the policy failed to load")
            return
        await asyncio.sleep(_READY_POLL_S)
    state.ws_sessions += 1  # a drain waits for this session's last reply and close
    try:
        await _session(ws, state, as_msgpack=errors == "msgpack")
    finally:
        state.ws_sessions -= 1


async def _session(ws: WebSocket, state: Any, *, as_msgpack: bool) -> None:
    await ws.send_bytes(packb(state.metadata().model_dump()))
    loop = asyncio.get_running_loop()
    pending: asyncio.Future | None = None  # the client's next message (its receive may start while a frame runs)
    draining = asyncio.ensure_future(state.draining.wait())
    try:
        while True:
            if pending is None:
                pending = asyncio.ensure_future(ws.receive())
            # Idle, a drain closes the session at once; a message that already arrived is answered first (with
            # a 503, as the worker admits nothing now) and the close comes on the next turn.
            await asyncio.wait({pending, draining}, return_when=asyncio.FIRST_COMPLETED)
            if not pending.done():
                await ws.close(code=GOING_AWAY, reason="server shutting down")
                return
            message, pending = pending.result(), None
            if message["type"] == "websocket.disconnect":
                return
            received, rid = time.monotonic(), uuid.uuid4().hex
            try:
                data = message.get("bytes")
                if data is None:
                    raise ProtocolError("malformed_msgpack", "text frames are not observations; send msgpack as "
                                                             "a binary frame", status=400)
                check_size(len(data), state.settings.max_body_bytes)
                obs = parse_body(data, state.settings, binary=True)
                del message, data  # the observation holds what it needs: the message bytes go now
                job = Job(to_frame(obs, rid), loop, request_id=rid, received=received,
                          deadline=start_deadline(received, state.settings, obs.deadline_ms))
                state.worker.submit(job)
                pending = asyncio.ensure_future(ws.receive())  # notices a disconnect while the frame runs
                # a drain does not interrupt this wait: a frame the worker accepted is answered before the close
                done, _ = await asyncio.wait({job.future, pending}, return_when=asyncio.FIRST_COMPLETED)
                if pending in done and pending.result()["type"] == "websocket.disconnect" and not job.future.done():
                    job.cancel()
                    state.metrics.disconnect()
                    return
                decision = await job.future
            except Exception as exc:  # in-band error, the session continues
                await _send_error(ws, state, exc, rid, as_msgpack)
                continue
            state.metrics.observe_frame(decision, job.elapsed_s())
            await ws.send_bytes(packb(build_reply(job, decision, binary=True)))
    except WebSocketDisconnect:
        return
    except (RuntimeError, OSError) as exc:  # sending to a socket the client already closed
        log.debug("websocket closed while sending: %s", exc)
    finally:
        draining.cancel()
        if pending is not None:
            pending.cancel()
