"""A bounded schemathesis run over the OpenAPI document (service/openapi.py) against a real server on loopback:
request bodies generated from the documented schemas, in JSON and in msgpack, and the negative cases schemathesis
derives from them. Every answer must be documented (status, content type, body schema) and none may be a 5xx.

Needs schemathesis (the `test` extra); skipped, saying so, without it. `make fuzz` runs this file alone;
BLUEVLA_FUZZ_EXAMPLES sets the examples per operation of the fuzzing phase (default 25). The cases are the same
on every run (Hypothesis derandomized), so `make test` is reproducible; BLUEVLA_FUZZ_RANDOM=1 (`make fuzz`) draws
new ones each run. A random draw once hit schemathesis 4.32's own "Unsupported type: 'Binary'" while mutating a
msgpack body into a negative case, a failure of the generator, not of the server."""

from __future__ import annotations

import base64
import collections
import os
import time
from typing import Any

import msgpack
import pytest

schemathesis = pytest.importorskip(
    "schemathesis", reason="schemathesis is not installed: pip install -e '.[test]' (or `pip install schemathesis`)")
from hypothesis import HealthCheck, settings  # noqa: E402  (schemathesis brings hypothesis)
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import (  # noqa: E402
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)

from bluevla.clients.protocol import MSGPACK_CONTENT_TYPES, encode_png, image_to_base64  # noqa: E402
from bluevla.service.app import create_app  # noqa: E402
from bluevla.service.settings import Settings  # noqa: E402

from serve_support import TARGET_POINTS, Prewarmed, camera_frame, free_port, live_server  # noqa: E402

EXAMPLES = int(os.environ.get("BLUEVLA_FUZZ_EXAMPLES", "25"))
RANDOM = os.environ.get("BLUEVLA_FUZZ_RANDOM") == "1"
SEEN: collections.Counter = collections.Counter()  # (operation, media type, status[, 5xx kind]) → cases


MISSABLE_MS = 1000.0  # one frame at a time, on an idle server: only a deadline below this may be missed


def not_a_server_error_but_a_missed_deadline(ctx: Any, response: Any, case: Any) -> bool | None:
    """schemathesis' not_a_server_error, less 503 deadline_exceeded for a deadline under MISSABLE_MS: one such as
    X-Deadline-Ms: 5e-324 no server meets, and refusing it at once is the documented admission (docs/service.md,
    "Start-up and the worker"), not a server failure. Every other 5xx fails."""
    if response.status_code == 503 and _error_kind(response) == "deadline_exceeded" and min(
            _deadlines_ms(case), default=float("inf")) < MISSABLE_MS:
        return None
    return not_a_server_error(ctx, response, case)


def _deadlines_ms(case: Any) -> list[float]:
    """The start deadlines a case asked for: the X-Deadline-Ms header and the body's deadline_ms."""
    given = [(case.headers or {}).get("X-Deadline-Ms")]
    if isinstance(case.body, dict):
        given.append(case.body.get("deadline_ms"))
    out = []
    for value in given:
        try:
            out.append(float(value))
        except (TypeError, ValueError):
            pass
    return out


def _error_kind(response: Any) -> str | None:
    try:
        return response.json()["error"]["kind"]
    except Exception:  # not a JSON error body: not_a_server_error judges it
        return None


CHECKS = [not_a_server_error_but_a_missed_deadline, status_code_conformance, content_type_conformance,
          response_schema_conformance]


def _wire(value: Any) -> Any:
    """schemathesis' generated value → what msgpack packs: its Binary strings are bytes; an integer msgpack cannot
    hold (outside int64/uint64) goes as the float nearest to it, as no msgpack client could send it otherwise."""
    if isinstance(value, schemathesis.transport.serialization.Binary):
        return value.data
    if isinstance(value, int) and not isinstance(value, bool) and not -2**63 <= value < 2**64:
        return float(value)
    if isinstance(value, dict):
        return {k: _wire(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_wire(v) for v in value]
    return value


def _jsonable(value: Any) -> Any:
    """A decoded msgpack reply as the JSON Schema validator can read it: bin keys as text, bin values base64."""
    if isinstance(value, dict):
        return {(k.decode() if isinstance(k, bytes) else k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, bytes):
        return base64.b64encode(value).decode()
    return value


@schemathesis.serializer(*MSGPACK_CONTENT_TYPES)
def _to_msgpack(ctx: Any, value: Any) -> bytes:
    return msgpack.packb(_wire(value), use_bin_type=True)


@schemathesis.deserializer(*MSGPACK_CONTENT_TYPES)
def _from_msgpack(ctx: Any, response: Any) -> Any:
    return _jsonable(msgpack.unpackb(response.content, raw=False, strict_map_key=False))


@pytest.fixture(scope="module")
def server(tiny_policy):
    s = Settings(port=free_port(), log_level="warning")  # the defaults: queue, limits and timeouts as shipped
    with live_server(create_app(s, Prewarmed(tiny_policy)), s) as base:
        started = time.monotonic()
        yield base
    print(f"\nschemathesis: {sum(SEEN.values())} cases in {time.monotonic() - started:.1f} s, by (operation, "
          f"media type, status[, 5xx kind]): {dict(sorted(SEEN.items()))}")


# The document the server serves, taken from an app that is never started (building it loads no model).
# Loaded here, not from the server through schemathesis.pytest.from_fixture: that loader breaks on pytest 9.2.
schema = schemathesis.openapi.from_dict(create_app().openapi())


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), database=None,
          derandomize=not RANDOM)
def test_every_answer_is_documented_and_none_is_a_5xx(case, server):
    response = case.call_and_validate(base_url=server, checks=CHECKS, timeout=60)
    kind = _error_kind(response) if response.status_code >= 500 else None
    SEEN[(case.operation.label, case.media_type or "-", response.status_code, *([kind] if kind else []))] += 1


@pytest.mark.parametrize("media_type", ["application/msgpack", "application/json"])
@pytest.mark.parametrize("stream", [None, "true"])
def test_a_real_frame_in_each_format_is_answered_as_documented(server, media_type, stream):
    """The generated bodies rarely carry an image that decodes: one real frame per format, so the msgpack reply
    (through the deserializer above) and the event stream are checked against their schemas too."""
    png = encode_png(camera_frame(5))
    body = {"image": png if "msgpack" in media_type else image_to_base64(png), "speed": 4.0,
            "target_points": TARGET_POINTS, "mode": "direct", "frame": 1}
    case = schema["/v1/act"]["POST"].Case(body=body, media_type=media_type, query={"stream": stream} if stream else {})
    response = case.call_and_validate(base_url=server, checks=CHECKS, timeout=60)
    assert response.status_code == 200, response.text
    SEEN[("POST /v1/act (a real frame)", media_type, response.status_code)] += 1
