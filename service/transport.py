"""What HTTP, SSE and WebSocket share: body → Observation → the model's Frame, decision → reply with
server_timing, exception → counted error (status, body, headers). The routes only frame these."""

from __future__ import annotations

import asyncio
import io
import logging
import re
import time
import uuid
from collections.abc import Awaitable
from typing import Any

import numpy as np
from PIL import Image

from bluevla.clients.protocol import (
    MAX_DEADLINE_MS,
    MAX_IMAGE_SIDE,
    MSGPACK_CONTENT_TYPES,
    Observation,
    ProtocolError,
    clean_message,
    error_to_wire,
    loads_json,
    parse_observation,
    result_to_wire,
    unpackb,
)
from bluevla.models.types import Cancelled, Decision, EgoState, Frame, FrameTags
from bluevla.service.worker import DeadlineExceeded, Job, NotReady, QueueFull, ShuttingDown, input_error

log = logging.getLogger("bluevla.transport")
_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:-]{1,64}$")
REJECTED_KINDS = ("body_too_large", "body_timeout", "image_too_large", "unsupported_media_type")  # not errors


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


def parse_body(body: bytes, settings: Any, *, binary: bool) -> Observation:
    """A request body → Observation, every field checked, the image's size included (from its header)."""
    obs = parse_observation(unpackb(body, strict=False) if binary else loads_json(body), from_json=not binary)
    if obs.record and settings.record is None:
        raise ProtocolError("invalid_field", "this server was started without --record DIR; nothing would be "
                                             "recorded", field="record")
    check_image_size(obs.image, settings.max_image_pixels)
    return obs


def image_size(image: np.ndarray | bytes) -> tuple[int, int]:
    """(width, height) of an array, or of JPEG/PNG bytes from their header alone: Pillow's open is lazy and
    decodes no pixel until load(), so this costs the header's bytes, not the image's."""
    if isinstance(image, np.ndarray):
        return image.shape[1], image.shape[0]
    try:
        with Image.open(io.BytesIO(image)) as img:
            return img.size
    except Image.DecompressionBombError:  # twice Pillow's own limit (~179 MP): no server decodes that
        raise ProtocolError("image_too_large", "the header declares more pixels than the decoder accepts",
                            field="image", status=413) from None
    except Exception as exc:  # Pillow raises several types (and ValueError for oversized text chunks)
        raise ProtocolError("invalid_image", f"the JPEG/PNG header does not parse ({clean_message(str(exc))})",
                            field="image") from None


def check_image_size(image: np.ndarray | bytes, max_pixels: int) -> None:
    """The pixel cap (413) and the side limit (422), before the image is decoded or reaches the worker."""
    width, height = image_size(image)
    if width * height > max_pixels:
        raise ProtocolError("image_too_large", f"{width}×{height} is {width * height} pixels, more than the limit "
                                               f"of {max_pixels} (--max-image-pixels)", field="image", status=413)
    if not (1 <= width <= MAX_IMAGE_SIDE and 1 <= height <= MAX_IMAGE_SIDE):
        raise ProtocolError("invalid_image", f"size {width}×{height} outside 1..{MAX_IMAGE_SIDE} px per side",
                            field="image")


def parse_deadline_header(header: str | None) -> float | None:
    """X-Deadline-Ms: milliseconds after the server receives the request by which the frame must start.
    Relative, so the client's and the server's clocks need not agree."""
    if header is None:
        return None
    try:
        ms = float(header)
    except ValueError:
        ms = float("nan")
    if not (0 < ms <= MAX_DEADLINE_MS):
        raise ProtocolError("invalid_field", f"must be a number of milliseconds in (0, {MAX_DEADLINE_MS:g}]",
                            field="x-deadline-ms")
    return ms


def start_deadline(received: float, settings: Any, *budgets_ms: float | None) -> float | None:
    """The monotonic time by which a frame must start: the tightest of the client's budgets and
    --max-queue-delay-ms; None when there is none."""
    given = [ms for ms in (*budgets_ms, settings.max_queue_delay_ms) if ms is not None]
    return received + min(given) / 1000.0 if given else None


def to_frame(obs: Observation, request_id: str) -> Frame:
    """The validated observation as the model's typed input. The wire already checked every field; should the
    model's own checks ever be stricter, the frame is still the client's mistake (422 naming the field), not a 500."""
    e = obs.ego
    ego = None if e is None else EgoState(x=e.x, y=e.y, yaw=e.yaw, speed=e.speed, acceleration=e.acceleration,
                                          steer=e.steer, acceleration_xyz=e.acceleration_xyz)
    tags = FrameTags(request_id=request_id, route_id=obs.route_id, seed=obs.seed, frame=obs.frame, record=obs.record)
    try:
        return Frame(obs.image, obs.speed, obs.target_points, mode=obs.mode, ego=ego, tags=tags)
    except ValueError as exc:
        raise input_error(exc) from None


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
        backlog = state.retry_after()
        return 429, error_to_wire("queue_full", f"server busy: {exc}; retry after {backlog} s", status=429,
                                  request_id=rid), {"Retry-After": backlog}
    if isinstance(exc, DeadlineExceeded):  # 503, not 429: the server is behind, the client did nothing wrong
        metrics.reject("deadline")
        return 503, error_to_wire("deadline_exceeded", str(exc), status=503, request_id=rid), {
            "Retry-After": state.retry_after()}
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
