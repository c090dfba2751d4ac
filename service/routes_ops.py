"""Operations endpoints: liveness, readiness (503 until the policy is loaded and warmed up), Prometheus metrics,
and what is being served."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse, PlainTextResponse, Response

from bluevla.clients.protocol import error_to_wire
from bluevla.service.openapi import JSON, errors

_READINESS = {"content": {JSON: {"schema": {"$ref": "#/components/schemas/Readiness"}}}}

router = APIRouter()


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """The process is up and its event loop answers."""
    return {"status": "ok"}


@router.get("/readyz", responses={200: {"description": "ready", **_READINESS},
                                   503: {"description": "loading, failed (with the reason) or draining; with "
                                                        "Retry-After", **_READINESS}})
async def readyz(request: Request) -> JSONResponse:
    """200 once the policy is loaded and a warm-up frame has run through every branch."""
    state = request.app.state.service
    if state.ready:
        return JSONResponse({"status": "ready"})
    if state.draining.is_set():
        return JSONResponse({"status": "draining"}, status_code=503,
                            headers={"Retry-After": str(state.settings.retry_after_s)})
    worker = state.worker
    failure = worker.failure if worker is not None else None
    body = {"status": "failed", "reason": f"{type(failure).__name__}: {failure}"} if failure else {
        "status": "loading"}
    return JSONResponse(body, status_code=503, headers={"Retry-After": str(state.settings.retry_after_s)})


@router.get("/metrics", response_class=PlainTextResponse, responses={
    200: {"description": "Prometheus text exposition", "content": {"text/plain": {"schema": {"type": "string"}}}},
    **errors(401)})
async def metrics(request: Request) -> Response:
    """Prometheus text exposition of this app's registry."""
    payload, content_type = request.app.state.service.metrics.render()
    return Response(payload, media_type=content_type)


@router.get("/v1/info", responses={200: {"content": {JSON: {"schema": {"type": "object"}}}},
                                   **errors(401, 503, said={503: "not_ready: still loading or warming up"})})
async def info(request: Request) -> JSONResponse:
    """Backbone preset and sizes, gate kind, file sha256 and threshold, protocol version, service limits."""
    state = request.app.state.service
    if not state.ready:
        return JSONResponse(error_to_wire("not_ready", "the policy is still loading or warming up", status=503),
                            status_code=503, headers={"Retry-After": str(state.settings.retry_after_s)})
    s = state.settings
    recorded = getattr(state.worker.policy, "frames_recorded", None)  # a RecordingPolicy counts its rows
    body = {
        **state.metadata().model_dump(),
        "policy": state.worker.info.to_dict(),
        "service": {"queue_size": s.queue_size, "max_batch": s.max_batch, "max_body_bytes": s.max_body_bytes,
                    "max_image_pixels": s.max_image_pixels,
                    "fps_window_s": s.fps_window_s, "ratio_window_frames": s.ratio_window_frames,
                    # whether, never where: a local path tells a client about the host
                    "recording": s.record is not None, "record_mode": s.record_mode,
                    "frames_recorded": recorded or 0},
    }
    return JSONResponse(body)
