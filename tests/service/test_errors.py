"""Bad input never hurts the service: every kind of the bad-input matrix (tests/support/bad_inputs.py) gets a 4xx
JSON error naming the field, counted, with no object repr in its text, over HTTP and over the WebSocket, and the
next good request is served."""

from __future__ import annotations

import json
import re

import pytest

from bluevla.clients import protocol as P
from bluevla.service.openapi import ACT_RESPONSES, Error

from bad_inputs import http_cases, ws_cases
from serve_support import LIMIT_BYTES, MSGPACK, camera_frame, msgpack_body, scrape, value

FRAME = camera_frame(0)
HTTP_CASES = http_cases(FRAME, LIMIT_BYTES)
REJECTED = ("unsupported_media_type", "body_too_large", "body_timeout", "image_too_large")
ROUTING = ("not_found", "method_not_allowed")  # refused before any route: not counted, like 401 and 403
_ADDRESS = re.compile(r"0x[0-9a-fA-F]{6,}|object at|Traceback")


def _counted(samples: dict, kind: str) -> float:
    if kind in REJECTED:
        return value(samples, "bluevla_requests_rejected_total", reason=kind)
    return value(samples, "bluevla_errors_total", kind=kind)


def _check_error(error: dict, status: int, kind: str, field: str | None, name: str) -> None:
    Error.model_validate({"error": error})  # the documented error body (service/openapi.py), its kinds too
    assert 400 <= error["status"] < 500 and error["status"] == status, (name, error)
    assert (error["kind"], error["field"]) == (kind, field), (name, error)
    message = error["message"]
    if field:
        assert message.startswith(f"{field}:"), (name, message)
    assert len(message) <= 300 and not _ADDRESS.search(message), (name, message)


def test_the_matrix_is_wide():
    assert len({case.name for case in HTTP_CASES}) == len(HTTP_CASES) >= 80
    assert len({case[0] for case in ws_cases(FRAME)}) >= 15


@pytest.mark.parametrize("case", HTTP_CASES, ids=[case.name for case in HTTP_CASES])
def test_http_bad_request_is_named_counted_and_harmless(client, case):
    before = scrape(client.get("/metrics").text)
    body = iter(case.body) if isinstance(case.body, list) else case.body
    r = client.request(case.method, case.path, content=body, headers=case.headers)
    assert r.status_code == case.status, (case.name, r.text)
    if (case.method, case.path) == ("POST", "/v1/act"):
        assert case.status in ACT_RESPONSES, case.name  # every status it answers is in the OpenAPI document
    _check_error(r.json()["error"], case.status, case.kind, case.field, case.name)
    after = scrape(client.get("/metrics").text)
    assert _counted(after, case.kind) == _counted(before, case.kind) + (case.kind not in ROUTING)
    assert value(after, "bluevla_errors_total", kind="internal") == value(before, "bluevla_errors_total",
                                                                           kind="internal")
    good = client.post("/v1/act", content=msgpack_body(FRAME), headers=MSGPACK)
    assert good.status_code == 200 and P.unpackb(good.content)["route"].shape == (20, 2)


@pytest.mark.parametrize("error_format", ["text", "msgpack"])
def test_websocket_bad_messages_get_in_band_errors_and_the_session_goes_on(client, error_format):
    cases = ws_cases(FRAME) + [("over the limit", b"\x00" * (LIMIT_BYTES + 1), "body_too_large", None)]
    before = scrape(client.get("/metrics").text)
    with client.websocket_connect(f"/v1/ws?errors={error_format}") as ws:
        P.unpackb(ws.receive_bytes())  # metadata
        for i, (name, message, kind, field) in enumerate(cases):
            if isinstance(message, str):
                ws.send_text(message)
            else:
                ws.send_bytes(message)
            reply = ws.receive()
            if error_format == "text":
                assert reply.get("text") is not None, name
                error = json.loads(reply["text"])["error"]
            else:
                error = P.unpackb(reply["bytes"])["error"]
            status = 413 if kind in ("body_too_large", "image_too_large") else error["status"]
            _check_error(error, status, kind, field, name)
            if error_format == "text":  # the next good frame is served, every time
                ws.send_bytes(msgpack_body(FRAME, frame=i))
                assert P.unpackb(ws.receive_bytes())["frame"] == i, name
        ws.send_bytes(msgpack_body(FRAME, frame=99))
        result = P.unpackb(ws.receive_bytes())
        assert result["frame"] == 99 and result["route"].shape == (20, 2)
    after = scrape(client.get("/metrics").text)
    for kind in {case[2] for case in cases}:
        expected = sum(case[2] == kind for case in cases)
        assert _counted(after, kind) - _counted(before, kind) == expected, kind
    assert value(after, "bluevla_errors_total", kind="internal") == value(before, "bluevla_errors_total",
                                                                           kind="internal")
