"""What HTTP, SSE and WebSocket share: body → Observation → the model's Frame, decision → reply with
server_timing, exception → counted error (status, body, headers). The routes only frame these."""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid
from collections.abc import Awaitable
from typing import Any

from bluevla.clients.protocol import (
    MSGPACK_CONTENT_TYPES,
    Observation,
    ProtocolError,
    error_to_wire,
    loads_json,
    parse_observation,
    result_to_wire,
    unpackb,
)
from bluevla.models.types import Cancelled, Decision, EgoState, Frame, FrameTags
from bluevla.service.worker import Job, NotReady, QueueFull, ShuttingDown

log = logging.getLogger("bluevla.transport")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
REJECTED_KINDS = ("body_too_large", "unsupported_media_type")  # counted as rejections, not errors


class ClientGone(Exception):
    """The client disconnected while its frame waited or ran; the work was cancelled, nobody gets a reply."""


def request_id(header: str | None) -> str:
    """The client's X-Request-ID when it is a sane token, else a fresh one."""
    return header if header and _REQUEST_ID.match(header) else uuid.uuid4().hex


def body_is_msgpack(content_type: str | None) -> bool:
    """Content-Type → True for msgpack, False for JSON; anything else is 415."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media in MSGPACK_CONTENT_TYPES:
        return True
    if media == "application/json" or media.endswith("+json"):
        return False
    raise ProtocolError("unsupported_media_type",
                        f"{media or '(none)'} is not supported; send application/json or application/msgpack",
                        field="content-type", status=415)


def check_size(n_bytes: int, limit: int) -> None:
    if n_bytes > limit:
        raise ProtocolError("body_too_large", f"body of {n_bytes} bytes exceeds the limit of {limit} bytes",
                            status=413)


def parse_body(body: bytes, *, binary: bool, record_enabled: bool) -> Observation:
    obs = parse_observation(unpackb(body, strict=False) if binary else loads_json(body), from_json=not binary)
    if obs.record and not record_enabled:
        raise ProtocolError("invalid_field", "this server was started without --record DIR; nothing would be "
                                             "recorded", field="record")
    return obs


def to_frame(obs: Observation, request_id: str) -> Frame:
    """The validated observation as the model's typed input (the wire already checked every field)."""
    e = obs.ego
    ego = None if e is None else EgoState(x=e.x, y=e.y, yaw=e.yaw, speed=e.speed, acceleration=e.acceleration,
                                          steer=e.steer)
    tags = FrameTags(request_id=request_id, route_id=obs.route_id, seed=obs.seed, frame=obs.frame, record=obs.record)
    return Frame(obs.image, obs.speed, obs.target_points, mode=obs.mode, ego=ego, tags=tags)


def build_reply(job: Job, decision: Decision, *, binary: bool) -> dict[str, Any]:
    """The result dict; server_timing = the policy's stage ms + queue wait + the whole server time."""
    timing = {f"{stage}_ms": round(float(ms), 3) for stage, ms in decision.timings.as_dict().items()}
    timing["queue_ms"] = round(job.queue_ms(), 3)
    timing["request_ms"] = round(1000.0 * (time.monotonic() - job.received), 3)
    tags = job.frame.tags
    return result_to_wire(decision, job.request_id, binary=binary, server_timing=timing,
                          route_id=tags.route_id, frame=tags.frame)


async def wait_for_job(state: Any, job: Job, disconnected: Awaitable[Any] | None) -> Any:
    """The job's Decision; if `disconnected` finishes first the job is cancelled and ClientGone raised."""
    watcher = asyncio.ensure_future(disconnected) if disconnected is not None else None
    try:
        if watcher is None:
            return await job.future
        done, _ = await asyncio.wait({job.future, watcher}, return_when=asyncio.FIRST_COMPLETED)
        if job.future in done:
            return job.future.result()
        job.cancel()
        state.metrics.disconnect()
        raise ClientGone()
    except asyncio.CancelledError:  # the server is stopping this request: stop its work too
        job.cancel()
        raise
    finally:
        if watcher is not None:
            watcher.cancel()


def describe_error(state: Any, exc: BaseException, rid: str | None) -> tuple[int, dict[str, Any], dict[str, str]]:
    """Count `exc` and turn it into (HTTP status, error body, extra headers)."""
    metrics, retry = state.metrics, str(state.settings.retry_after_s)
    if isinstance(exc, ProtocolError):
        if exc.kind in REJECTED_KINDS:
            metrics.reject(exc.kind)
        else:
            metrics.error(exc.kind)
        return exc.status, exc.to_wire(rid), {}
    if isinstance(exc, QueueFull):
        metrics.reject("queue_full")
        return 429, error_to_wire("queue_full", f"server busy: {exc}; retry after {retry} s", status=429,
                                  request_id=rid), {"Retry-After": retry}
    if isinstance(exc, NotReady):
        metrics.reject("not_ready")
        return 503, error_to_wire("not_ready", str(exc), status=503, request_id=rid), {"Retry-After": retry}
    if isinstance(exc, ShuttingDown):
        metrics.reject("shutting_down")
        return 503, error_to_wire("shutting_down", str(exc), status=503, request_id=rid), {"Retry-After": retry}
    if isinstance(exc, Cancelled):
        metrics.error("cancelled")
        return 503, error_to_wire("cancelled", "the frame was cancelled", status=503, request_id=rid), {}
    metrics.error("internal")
    log.error("request %s failed", rid, exc_info=exc)  # the details go to the log, never to the client
    return 500, error_to_wire("internal", "internal error", status=500, request_id=rid), {}
