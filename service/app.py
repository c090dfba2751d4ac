"""The app factory. The lifespan starts the inference worker, which loads the policy and runs a warm-up frame
on its own thread, so the server answers /healthz (200) and /readyz (503) while the model loads."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Callable
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from bluevla.clients.protocol import ServerMetadata, error_to_wire
from bluevla.models.types import Policy
from bluevla.service import openapi
from bluevla.service.metrics import ServiceMetrics
from bluevla.service.security import AccessGuard
from bluevla.service.settings import Settings
from bluevla.service.worker import InferenceWorker

log = logging.getLogger("bluevla.app")
_ROUTING_ERRORS = {  # status → (kind, field, message)
    404: ("not_found", "path", "no such endpoint (see docs/service.md#endpoints)"),
    405: ("method_not_allowed", "method", "this endpoint does not take that method"),
}


class ServiceState:
    """What the routes share: settings, metrics, the worker (set by the lifespan)."""

    def __init__(self, settings: Settings, metrics: ServiceMetrics):
        self.settings = settings
        self.metrics = metrics
        self.worker: InferenceWorker | None = None
        self.draining = asyncio.Event()  # set when a drain begins: WebSocket sessions close after their last reply
        self.ws_sessions = 0  # open WebSocket sessions; a drain waits for them to close

    @property
    def ready(self) -> bool:
        """Ready to take frames: loaded, warmed up, and not draining (so a balancer stops sending)."""
        return self.worker is not None and self.worker.ready.is_set() and not self.draining.is_set()

    def retry_after(self) -> str:
        """Retry-After for an overloaded server: the measured time the accepted backlog needs."""
        from bluevla.service.backlog import retry_after_s

        w = self.worker
        if w is None:
            return str(self.settings.retry_after_s)
        return str(retry_after_s(w.backlog_s(), w.times.measured, self.settings.retry_after_s))

    def begin_drain(self) -> None:
        if self.worker is not None:
            self.worker.stop_admitting()
        self.draining.set()

    def metadata(self) -> ServerMetadata:
        """openpi's on-connect metadata dict; also the core of /v1/info. Only valid once ready."""
        info = self.worker.info
        return ServerMetadata(
            version=info.version, backbone=info.backbone, image_size=list(info.image_size),
            camera_view=info.camera_view,
            hidden_size=info.hidden_size, num_image_tokens=info.num_image_tokens, gate_kind=info.gate.kind,
            gate_sha256=info.gate.sha256, gate_untrained=info.gate.untrained, threshold=info.threshold,
            max_body_bytes=self.settings.max_body_bytes, max_image_pixels=self.settings.max_image_pixels,
        )


def _policy_loader(settings: Settings, metrics: ServiceMetrics) -> Callable[[], Policy]:
    def load() -> Policy:
        from bluevla.models import load_policy  # heavy (torch): only in the worker thread

        policy: Policy = load_policy(backbone=settings.backbone, gate=settings.gate, threshold=settings.threshold,
                                     gate_kind=settings.gate_kind, seed=settings.seed, device=settings.device,
                                     dtype=settings.dtype)
        return with_recording(policy, settings, metrics)

    return load


def with_recording(policy: Policy, settings: Settings, metrics: ServiceMetrics) -> Policy:
    """`policy`, wrapped to record gate features when the server was started with --record DIR."""
    if settings.record is None:
        return policy
    from bluevla.models.features import FeatureRecorder
    from bluevla.models.recording import RecordingPolicy

    return RecordingPolicy(policy, FeatureRecorder(settings.record), record_all=settings.record_mode == "all",
                           on_error=lambda: metrics.error("record"))


def create_app(
    settings: Settings | None = None,
    policy: Policy | None = None,
    *,
    on_failure: Callable[[BaseException], None] | None = None,
) -> FastAPI:
    """A FastAPI app serving `policy` (or the one `settings` describes, loaded in the lifespan).
    `on_failure` is called from the worker thread when loading or warm-up fails (the CLI stops the server)."""
    settings = settings or Settings()
    metrics = ServiceMetrics(fps_window_s=settings.fps_window_s, ratio_window_frames=settings.ratio_window_frames)
    state = ServiceState(settings, metrics)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        worker = InferenceWorker(metrics, settings.queue_size, max_batch=settings.max_batch)
        state.worker = worker
        given = policy
        load = (lambda: with_recording(given, settings, metrics)) if given is not None else _policy_loader(
            settings, metrics)
        worker.start(load, on_failure)
        try:
            yield
        finally:
            worker.stop()

    app = FastAPI(title="bluevla", summary="Gated VLA driving decisions", lifespan=lifespan,
                  description="HTTP endpoints of bluevla serve (docs/service.md). `/v1/ws` speaks openpi's "
                              "WebSocket policy protocol and is not described here.")
    openapi.install(app)
    app.state.service = state
    key = settings.api_key.get_secret_value() if settings.api_key is not None else None
    app.add_middleware(AccessGuard, api_key=key, protect_metrics=settings.protect_metrics,
                       allowed_origins=settings.allowed_origins)

    @app.exception_handler(StarletteHTTPException)
    async def routing_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        """404 and 405 in the service's own error shape (FastAPI's default is {"detail": ...})."""
        kind, field, message = _ROUTING_ERRORS.get(exc.status_code, ("http_error", None, "refused"))
        body = error_to_wire(kind, f"{field}: {message}" if field else message, field=field,
                             status=exc.status_code)
        return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s", request.url.path)
        metrics.error("internal")
        return JSONResponse(error_to_wire("internal", "internal error", status=500), status_code=500)

    from bluevla.service import routes_act, routes_ops, routes_ws

    app.include_router(routes_ops.router)
    app.include_router(routes_act.router)
    app.include_router(routes_ws.router)
    return app
