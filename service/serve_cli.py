"""`bluevla serve`: run the service with uvicorn. Every flag is also a BLUEVLA_* environment variable
(flags win); unset flags fall through to the environment and then to bluevla.service.settings.Settings' defaults."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

GATE_KINDS = ("mlp", "random", "speed", "acceleration", "steering", "always", "never")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help="serve gated VLA decisions over HTTP and WebSocket",
        description="Serve POST /v1/act (JSON, msgpack, SSE), /v1/ws (openpi protocol), /healthz, /readyz, "
                    "/metrics, /v1/info. Each flag is also an environment variable BLUEVLA_<FLAG>.")
    # default=None everywhere: an unset flag must not hide the environment variable
    p.add_argument("--backbone", help="preset (tiny | simlingo-1b) or a saved backbone directory [tiny]")
    p.add_argument("--gate", help="gate .onnx file (gate kind mlp) [the backbone's default gate]")
    p.add_argument("--threshold", type=float, help="language iff gate p >= threshold [the gate's own]")
    p.add_argument("--gate-kind", dest="gate_kind", choices=GATE_KINDS, help="gate kind [mlp]")
    p.add_argument("--seed", type=int, help="seed for presets built from a config and random gates [0]")
    p.add_argument("--device", help="torch device for the backbone: auto | cpu | cuda | cuda:N [auto]")
    p.add_argument("--dtype", choices=("auto", "float32", "bfloat16", "float16"),
                   help="the backbone's dtype: auto is bfloat16 on CUDA, float32 on CPU [auto]")
    p.add_argument("--host", help="bind address [127.0.0.1]")
    p.add_argument("--port", type=int, help="port, 0 picks a free one [8000]")
    p.add_argument("--queue-size", dest="queue_size", type=int, help="frames that may wait; more get 429 [8]")
    p.add_argument("--max-batch", dest="max_batch", type=int,
                   help="frames in flight, language frames decoded together; 1: one frame at a time [8]")
    p.add_argument("--max-body-bytes", dest="max_body_bytes", type=int,
                   help="request body limit (413) and WebSocket message limit (close 1009) [8388608]")
    p.add_argument("--max-image-pixels", dest="max_image_pixels", type=int,
                   help="image width x height limit, read from the header before decoding; more gets 413 [16000000]")
    p.add_argument("--retry-after-s", dest="retry_after_s", type=int, help="Retry-After sent with 429/503 [1]")
    p.add_argument("--max-queue-delay-ms", dest="max_queue_delay_ms", type=float,
                   help="refuse a frame that cannot start within this many ms (503 deadline_exceeded) [off]")
    p.add_argument("--drain-timeout-s", dest="drain_timeout_s", type=float,
                   help="on SIGTERM, seconds for queued and running frames to finish before the rest get 503 [30]")
    p.add_argument("--max-connections", dest="max_connections", type=int,
                   help="open HTTP and WebSocket connections; one more is answered 503 and closed [100]")
    p.add_argument("--header-timeout-s", dest="header_timeout_s", type=float,
                   help="seconds for a request's line and headers to arrive, else 408 and the connection closed [10]")
    p.add_argument("--body-timeout-s", dest="body_timeout_s", type=float,
                   help="seconds for a request's whole body to arrive after its headers, else 408 naming body [30]")
    p.add_argument("--keep-alive-timeout-s", dest="keep_alive_timeout_s", type=float,
                   help="seconds an idle keep-alive connection stays open [5]")
    p.add_argument("--record", type=Path, metavar="DIR", help="record gate features of served frames to DIR")
    p.add_argument("--record-mode", dest="record_mode", choices=("all", "opt-in"),
                   help="record every frame, or only observations with record: true [all]")
    p.add_argument("--api-key", dest="api_key", metavar="KEY",
                   help="require this key on /v1/* (prefer BLUEVLA_API_KEY: a flag shows in the process list)")
    p.add_argument("--protect-metrics", dest="protect_metrics", action="store_const", const=True,
                   help="require the API key on /metrics too")
    p.add_argument("--allow-origin", dest="allowed_origins", action="append", metavar="ORIGIN",
                   help="an Origin allowed to open /v1/ws (repeatable; env: a JSON list) [none]")
    p.add_argument("--log-level", dest="log_level", choices=("critical", "error", "warning", "info", "debug"),
                   help="log level [info]")
    p.set_defaults(func=serve)


def uvicorn_config(app: Any, settings: Any, *, http_base: type | None = None) -> Any:
    """uvicorn's config for `app`: the bounds on slow and surplus clients, the WebSocket limits that bound memory
    per connection, the drain's grace. `http_base`: uvicorn's HTTP protocol class to guard (default: its own
    choice, httptools when installed, else h11)."""
    import uvicorn

    from bluevla.service.connections import protocol_for

    return uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level,
        # the connection cap and the header timeout (uvicorn has neither); keep-alive is uvicorn's own timer
        http=protocol_for(settings, app, http_base), timeout_keep_alive=settings.keep_alive_timeout_s,
        # a message above the body limit closes the connection (1009) before it is buffered whole; the session
        # reads one message ahead at most, and uvicorn stops reading the socket while it holds one more
        # (max_queue matters for its legacy websockets implementation), so a client pushing faster than frames
        # are served is throttled by TCP instead of filling the server's memory
        ws_max_size=settings.max_body_bytes, ws_max_queue=1,
        # the drain has answered every accepted frame before uvicorn's own shutdown starts: what is left is
        # writing the last responses out
        timeout_graceful_shutdown=5,
    )


def serve(args: argparse.Namespace) -> int:
    import logging
    import os
    import sys

    from pydantic import ValidationError

    from bluevla.service.app import create_app
    from bluevla.service.drain import DrainingServer
    from bluevla.service.settings import settings_from_args

    try:
        settings = settings_from_args(args)
    except ValidationError as exc:
        first = exc.errors()[0]
        message = first["msg"].removeprefix("Value error, ")
        if first["loc"]:
            name = str(first["loc"][0])
        else:  # a check across fields names its field first: "threshold: …"
            name, _, message = message.partition(": ")
        raise ValueError(f"--{name.replace('_', '-')} / BLUEVLA_{name.upper()}: {message}") from None
    if settings.gate is not None and not Path(settings.gate).is_file():
        raise FileNotFoundError(f"--gate: no such file: {settings.gate}")
    if settings.gate is not None and settings.gate_kind != "mlp":
        raise ValueError(f"--gate: a gate file needs --gate-kind mlp, not {settings.gate_kind}")
    backbone = Path(settings.backbone)
    if ("/" in settings.backbone or backbone.exists()) and not backbone.is_dir():
        raise FileNotFoundError(f"--backbone: no such directory: {settings.backbone}")
    logging.basicConfig(level=settings.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    server: DrainingServer | None = None
    failed: list[BaseException] = []

    def stop_on_failure(exc: BaseException) -> None:  # worker thread: loading or warm-up failed
        failed.append(exc)
        if server is not None:
            server.should_exit = True

    app = create_app(settings, on_failure=stop_on_failure)
    server = DrainingServer(uvicorn_config(app, settings), app.state.service, settings.drain_timeout_s)
    os.environ.setdefault("HF_HUB_OFFLINE", "1")  # the product never reaches a model hub
    server.run()
    if failed:
        print(f"bluevla serve: error: the policy failed to load: {type(failed[0]).__name__}: {failed[0]}",
              file=sys.stderr)
        return 1
    return 0
