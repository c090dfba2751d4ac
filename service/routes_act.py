"""POST /v1/act: one frame per request, JSON or msgpack, the reply in the request's format; ?stream=true answers
with Server-Sent Events: `gate` (the decision) first, then `text` pieces as generated, then `action`."""

from __future__ import annotations

import asyncio
import json
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, Response, StreamingResponse
from starlette.requests import ClientDisconnect

from bluevla.clients.protocol import CONTENT_TYPE_MSGPACK, ProtocolError, branch_name, packb
from bluevla.service.openapi import ACT_REQUEST, ACT_RESPONSES
from bluevla.service.transport import (
    ClientGone,
    body_is_msgpack,
    build_reply,
    check_size,
    describe_error,
    parse_body,
    parse_deadline_header,
    request_id,
    start_deadline,
    to_frame,
    wait_for_job,
)
from bluevla.service.worker import Job

router = APIRouter()


async def _read_body(request: Request, limit: int, timeout_s: float) -> bytes:
    """The whole body, within `limit` bytes and `timeout_s` seconds (a body trickled in at 10 B/s is refused with
    408 naming body, not waited for: the headers' own bound is in service/connections.py)."""
    declared = request.headers.get("content-length", "")
    if declared.isascii() and declared.isdigit():  # str.isdigit alone takes "²", which int() refuses
        check_size(int(declared), limit)  # refuse before reading a byte
    body = bytearray()
    try:
        async with asyncio.timeout(timeout_s):
            async for chunk in request.stream():
                body += chunk
                check_size(len(body), limit)
    except ClientDisconnect:  # the client left halfway through its body
        raise ClientGone() from None
    except TimeoutError:
        raise ProtocolError("body_timeout", f"{len(body)} bytes arrived in {timeout_s:g} s, not the whole body "
                                            "(--body-timeout-s)", field="body", status=408) from None
    return bytes(body)


async def _http_disconnect(request: Request) -> None:
    """Returns when the client closes the connection (the body has been read already)."""
    while (await request.receive())["type"] != "http.disconnect":
        pass


def _error_response(state: Any, exc: BaseException, rid: str) -> JSONResponse:
    status, body, headers = describe_error(state, exc, rid)
    if status == 408:  # the rest of a body that took too long may still be coming: not a next request
        headers = {**headers, "Connection": "close"}
    return JSONResponse(body, status_code=status, headers={"X-Request-ID": rid, **headers})


def _wants_stream(request: Request) -> bool:
    """?stream=true|1|yes|on (or false|0|no|off); anything else is named in a 422."""
    raw = request.query_params.get("stream")
    if raw is None or raw.lower() in ("false", "0", "no", "off", ""):
        return False
    if raw.lower() in ("true", "1", "yes", "on"):
        return True
    raise ProtocolError("invalid_field", f"must be true or false, got {ascii(raw[:40])}", field="stream")


@router.post("/v1/act", responses=ACT_RESPONSES, openapi_extra=ACT_REQUEST)
async def act(request: Request) -> Response:
    """One observation in, one decision out: JSON (image base64) or msgpack (openpi's msgpack-numpy), the reply
    in the request's format. Every refusal is the error body naming the field."""
    received = time.monotonic()
    state = request.app.state.service
    rid = request_id(request.headers.get("x-request-id"))
    try:
        stream = _wants_stream(request)
        header_deadline = parse_deadline_header(request.headers.get("x-deadline-ms"))
        binary = body_is_msgpack(request.headers.get("content-type"))
        body = await _read_body(request, state.settings.max_body_bytes, state.settings.body_timeout_s)
        obs = parse_body(body, state.settings, binary=binary)
        del body
        loop = asyncio.get_running_loop()
        job = Job(to_frame(obs, rid), loop, request_id=rid, received=received,
                  events=asyncio.Queue() if stream else None,
                  deadline=start_deadline(received, state.settings, header_deadline, obs.deadline_ms))
        state.worker.submit(job)
        if stream:
            return await _stream(state, request, job)
        decision = await wait_for_job(state, job, _http_disconnect(request))
    except ClientGone:
        return Response(status_code=499)  # nobody is listening; the status only shows in the access log
    except Exception as exc:  # every failure becomes a counted JSON error
        return _error_response(state, exc, rid)
    state.metrics.observe_frame(decision, job.elapsed_s())
    reply = build_reply(job, decision, binary=binary)
    headers = {"X-Request-ID": rid}
    if binary:
        return Response(packb(reply), media_type=CONTENT_TYPE_MSGPACK, headers=headers)
    return JSONResponse(reply, headers=headers)


def _sse(event: str, data: dict[str, Any]) -> bytes:
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n".encode()


async def _stream(state: Any, request: Request, job: Job) -> Response:
    # Hold the response until the gate has spoken, so a frame that fails before it (an image that does not
    # decode) still gets a plain 4xx JSON error instead of an event stream.
    getter = asyncio.ensure_future(job.events.get())
    gone = asyncio.ensure_future(_http_disconnect(request))
    try:
        done, _ = await asyncio.wait({getter, gone}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        gone.cancel()
    if getter not in done:
        getter.cancel()
        job.cancel()
        state.metrics.disconnect()
        return Response(status_code=499)
    first = getter.result()
    if first[0] == "done":  # failed (or was cancelled) before the gate
        error = job.future.exception() or RuntimeError("the policy answered without calling on_gate")
        return _error_response(state, error, job.request_id)

    async def events() -> AsyncIterator[bytes]:
        finished = False
        try:
            _, prob, language = first
            yield _sse("gate", {"gate_prob": prob, "language": language,
                                "branch": branch_name(language), "mode": job.frame.mode,
                                "threshold": state.worker.info.threshold, "request_id": job.request_id})
            while (event := await job.events.get())[0] != "done":
                if event[0] == "token":
                    yield _sse("text", {"piece": event[1]})
            finished = True
            try:
                decision = job.future.result()
            except Exception as exc:  # failed after the gate: the error is the last event
                _, body, _ = describe_error(state, exc, job.request_id)
                yield _sse("error", body)
                return
            state.metrics.observe_frame(decision, job.elapsed_s())
            yield _sse("action", build_reply(job, decision, binary=False))
        finally:
            if not finished:  # the client went away mid-stream: stop generating for it
                job.cancel()
                state.metrics.disconnect()

    headers = {"X-Request-ID": job.request_id, "Cache-Control": "no-cache", "X-Accel-Buffering": "no"}
    return StreamingResponse(events(), media_type="text/event-stream", headers=headers)
