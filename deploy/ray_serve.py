"""bluevla on Ray Serve: the service's own FastAPI app (same routes, same WebSocket, its metrics registry per
replica) as a Serve deployment, one policy per replica.

    serve run deploy/ray/serve.yaml                     # from the repository root; see the README for clusters

Ray routes each HTTP request or WebSocket session to a replica (a WebSocket session stays on its replica);
`max_ongoing_requests` caps what one replica takes at once, `max_queued_requests` what waits for a replica before
Ray answers 503. Every reply names its replica in the `x-bluevla-replica` header (HTTP responses and the
WebSocket handshake). A replica is ready for Ray only once its policy is loaded and warmed up.
"""

from __future__ import annotations

import asyncio
import logging
from typing import Any

from ray import serve

REPLICA_HEADER = "x-bluevla-replica"
_READY_POLL_S = 0.05
log = logging.getLogger("bluevla.ray")


class ReplicaApp:
    """ASGI wrapper around the service app: adds the replica header, and holds the lifespan's startup-complete
    until the policy is warmed up, so Ray sends no traffic to a replica that would answer 503."""

    def __init__(self, app: Any, replica: str):
        self.app = app
        self._header = (REPLICA_HEADER.encode(), replica.encode())

    async def _startup_outcome(self) -> str | None:
        """None once the policy is ready, or the reason it failed to load."""
        state = self.app.state.service
        while not state.ready:
            failure = state.worker.failure if state.worker is not None else None
            if failure is not None:
                return f"the policy failed to load: {type(failure).__name__}: {failure}"
            await asyncio.sleep(_READY_POLL_S)
        return None

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] == "lifespan":
            async def send_when_ready(message: dict) -> None:
                if message["type"] == "lifespan.startup.complete":
                    reason = await self._startup_outcome()
                    if reason is not None:
                        message = {"type": "lifespan.startup.failed", "message": reason}
                await send(message)

            return await self.app(scope, receive, send_when_ready)

        async def send_with_replica(message: dict) -> None:
            if message["type"] in ("http.response.start", "websocket.accept"):
                message = {**message, "headers": [*message.get("headers", []), self._header]}
            await send(message)

        await self.app(scope, receive, send_with_replica)


def _replica_identity() -> tuple[str, int]:
    """(replica id, rank of this replica on its node)."""
    ctx = serve.get_replica_context()
    rank = getattr(ctx, "rank", None)
    local_rank = getattr(rank, "local_rank", rank if isinstance(rank, int) else 0)
    return ctx.replica_tag, int(local_rank or 0)


@serve.deployment(
    name="bluevla",
    num_replicas=1,  # serve.yaml sets the count or an autoscaling_config
    max_ongoing_requests=8,  # per replica; a WebSocket session counts as one for its whole life
    max_queued_requests=16,  # waiting for a replica; beyond this Ray answers 503 at once
    ray_actor_options={"num_cpus": 1},
    health_check_period_s=10,
)
@serve.ingress()
class BluevlaDeployment:
    """One replica: one policy behind the service's app.

    settings: bluevla.service.settings.Settings fields (backbone, gate, threshold, gate_kind, seed, queue_size, ...);
      host and port are Ray's (the HTTP proxy), not the replica's.
    metrics_port: when set, each replica also serves its own /metrics on metrics_port + its rank on the node, so
      Prometheus can scrape every replica (through the proxy, /metrics answers from whichever replica Ray picks).
    metrics_host: the address those bind, 127.0.0.1 unless set (0.0.0.0 for a Prometheus on another machine: then
      firewall it, as the replica metrics have no API key).
    """

    def __init__(self, settings: dict[str, Any], metrics_port: int | None = None, metrics_host: str = "127.0.0.1"):
        from bluevla.service.settings import Settings

        self._settings = Settings(**settings)
        self.replica_id, local_rank = _replica_identity()
        self._metrics_port = None if metrics_port is None else int(metrics_port) + local_rank
        self._metrics_host = metrics_host
        self._app: Any = None

    def __serve_build_asgi_app__(self) -> ReplicaApp:
        from bluevla.service.app import create_app

        self._app = create_app(self._settings)
        if self._metrics_port is not None:
            from prometheus_client import start_http_server

            start_http_server(self._metrics_port, addr=self._metrics_host,
                              registry=self._app.state.service.metrics.registry)
            log.info("replica %s serves /metrics on %s:%d", self.replica_id, self._metrics_host, self._metrics_port)
        return ReplicaApp(self._app, self.replica_id)

    def check_health(self) -> None:
        """Ray restarts a replica whose policy died."""
        worker = self._app.state.service.worker if self._app is not None else None
        if worker is not None and worker.failure is not None:
            raise RuntimeError(f"policy failed: {type(worker.failure).__name__}: {worker.failure}")


def build_app(settings: dict[str, Any], metrics_port: int | None = None, metrics_host: str = "127.0.0.1",
              **deployment_options: Any) -> serve.Application:
    """The Serve application for `settings` (Settings fields); `deployment_options` override the decorator's
    (num_replicas, autoscaling_config, max_ongoing_requests, max_queued_requests, ray_actor_options, ...).
    Bad settings fail here, in the driver, naming the field, before any replica starts."""
    from pydantic import ValidationError

    from bluevla.service.settings import Settings

    try:
        Settings(**settings)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"bluevla on Ray: args.{'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    deployment = BluevlaDeployment.options(**deployment_options) if deployment_options else BluevlaDeployment
    return deployment.bind(dict(settings), metrics_port, metrics_host)


def app_builder(args: dict[str, Any]) -> serve.Application:
    """`serve run` entry (import_path deploy.ray_serve:app_builder): the application's `args` from serve.yaml are
    Settings fields plus optional metrics_port and metrics_host; the yaml's `deployments` section sets the Serve
    options."""
    settings = dict(args)
    metrics_port = settings.pop("metrics_port", None)
    metrics_host = settings.pop("metrics_host", "127.0.0.1")
    return build_app(settings, metrics_port, metrics_host)
