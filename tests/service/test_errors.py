"""Bad input never hurts the service: every malformed request gets a counted 4xx JSON error naming the problem,
over HTTP and over the WebSocket, and the next good request is served."""

from __future__ import annotations

import json

import pytest

from bluevla.clients import protocol as P

from serve_support import (
    LIMIT_BYTES,
    MSGPACK,
    bad_requests,
    camera_frame,
    msgpack_body,
    scrape,
    value,
    ws_bad_messages,
)

FRAME = camera_frame(0)
REJECTED = ("unsupported_media_type", "body_too_large")


def _counted(samples: dict, kind: str) -> float:
    if kind in REJECTED:
        return value(samples, "bluevla_requests_rejected_total", reason=kind)
    return value(samples, "bluevla_errors_total", kind=kind)


@pytest.mark.parametrize(("name", "body", "headers", "status", "kind", "field"), bad_requests(FRAME),
                         ids=[case[0] for case in bad_requests(FRAME)])
def test_http_bad_request_is_named_counted_and_harmless(client, name, body, headers, status, kind, field):
    before = scrape(client.get("/metrics").text)
    r = client.post("/v1/act", content=body, headers=headers)
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert (error["kind"], error["field"]) == (kind, field)
    if field:
        assert error["message"].startswith(f"{field}:")
    after = scrape(client.get("/metrics").text)
    assert _counted(after, kind) == _counted(before, kind) + 1
    good = client.post("/v1/act", content=msgpack_body(FRAME), headers=MSGPACK)
    assert good.status_code == 200 and P.unpackb(good.content)["route"].shape == (20, 2)


def test_http_body_over_the_limit_is_413_before_reading(client):
    before = scrape(client.get("/metrics").text)
    r = client.post("/v1/act", content=b"\x00" * (LIMIT_BYTES + 1), headers=MSGPACK)
    assert r.status_code == 413 and r.json()["error"]["kind"] == "body_too_large"
    chunked = client.post("/v1/act", content=iter([b"\x00" * LIMIT_BYTES, b"\x00" * 16]), headers=MSGPACK)
    assert chunked.status_code == 413  # no Content-Length: counted while reading
    after = scrape(client.get("/metrics").text)
    assert _counted(after, "body_too_large") == _counted(before, "body_too_large") + 2
    assert client.post("/v1/act", content=msgpack_body(FRAME), headers=MSGPACK).status_code == 200


def test_record_flag_without_a_record_directory_is_refused(client):
    r = client.post("/v1/act", content=msgpack_body(FRAME, record=True), headers=MSGPACK)
    assert r.status_code == 422 and r.json()["error"]["field"] == "record"


@pytest.mark.parametrize("error_format", ["text", "msgpack"])
def test_websocket_bad_messages_get_in_band_errors_and_the_session_goes_on(client, error_format):
    cases = ws_bad_messages(FRAME) + [("over the limit", b"\x00" * (LIMIT_BYTES + 1), "body_too_large", None)]
    before = scrape(client.get("/metrics").text)
    with client.websocket_connect(f"/v1/ws?errors={error_format}") as ws:
        P.unpackb(ws.receive_bytes())  # metadata
        for name, message, kind, field in cases:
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
            assert (error["kind"], error["field"]) == (kind, field), (name, error)
        ws.send_bytes(msgpack_body(FRAME, frame=5))
        result = P.unpackb(ws.receive_bytes())
        assert result["frame"] == 5 and result["route"].shape == (20, 2)
    after = scrape(client.get("/metrics").text)
    for kind in {case[2] for case in cases}:
        expected = sum(case[2] == kind for case in cases)
        assert _counted(after, kind) - _counted(before, kind) == expected, kind
