"""POST /v1/act in process: JSON and msgpack in, the reply in the request's format, SSE streaming."""

from __future__ import annotations

import io
import json

import numpy as np
from PIL import Image

from bluevla.clients import protocol as P
from bluevla.models.types import STAGES

from serve_support import JSON, MSGPACK, json_body, msgpack_body

RESULT_KEYS = {"route", "speed_wps", "text", "gate_prob", "language", "mode", "server_timing", "request_id"}


def test_json_in_json_out_with_server_timing(client, frame):
    r = client.post("/v1/act", content=json_body(frame, "direct"), headers=JSON | {"X-Request-ID": "frame-0001"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    body = r.json()
    assert RESULT_KEYS <= body.keys() and body["request_id"] == r.headers["x-request-id"] == "frame-0001"
    assert np.asarray(body["route"]).shape == (20, 2) and np.asarray(body["speed_wps"]).shape == (10, 2)
    assert body["language"] is False and body["text"] == "" and body["mode"] == "direct"
    timing = body["server_timing"]
    assert {f"{s}_ms" for s in STAGES} | {"total_ms", "queue_ms", "request_ms"} <= timing.keys()
    assert timing["request_ms"] >= timing["total_ms"] >= timing["prefill_ms"] > 0


def test_msgpack_in_msgpack_out_matches_the_json_png_path(client, frame):
    r = client.post("/v1/act", content=msgpack_body(frame, "direct", route_id="town01-r3", frame=17), headers=MSGPACK)
    assert r.status_code == 200 and r.headers["content-type"] == "application/msgpack"
    raw = P.unpackb(r.content)
    assert raw["route"].dtype == np.float32 and raw["route"].shape == (20, 2)
    assert (raw["route_id"], raw["frame"]) == ("town01-r3", 17)
    # the same pixels as PNG over JSON decode exactly, so the deterministic model answers the same
    via_json = client.post("/v1/act", content=json_body(frame, "direct"), headers=JSON).json()
    np.testing.assert_allclose(np.asarray(via_json["route"]), raw["route"], atol=1e-5)
    assert abs(via_json["gate_prob"] - raw["gate_prob"]) < 1e-5


def test_openpi_encoded_observation_and_jpeg_image(client, frame):
    from openpi_client import msgpack_numpy

    body = msgpack_numpy.packb({"image": frame, "speed": np.float64(3.0), "target_points": np.eye(2) * 5,
                                "mode": "direct"})
    reply = msgpack_numpy.unpackb(client.post("/v1/act", content=body, headers=MSGPACK).content)
    assert reply["speed_wps"].shape == (10, 2)
    jpeg = io.BytesIO()
    Image.fromarray(frame).save(jpeg, format="JPEG", quality=90)
    obs = P.observation_to_wire(jpeg.getvalue(), 3.0, np.eye(2) * 5, mode="direct", binary=False)
    assert client.post("/v1/act", json=obs).status_code == 200


def test_gate_mode_follows_the_threshold_and_language_generates(client, frame):
    threshold = client.get("/v1/info").json()["threshold"]
    gated = client.post("/v1/act", content=msgpack_body(frame, "gate"), headers=MSGPACK)
    g = P.unpackb(gated.content)
    assert g["language"] == (g["gate_prob"] >= threshold) and g["mode"] == "gate"
    spoken = P.unpackb(client.post("/v1/act", content=msgpack_body(frame, "language"), headers=MSGPACK).content)
    assert spoken["language"] and spoken["branch"] == "language" and spoken["generated_tokens"] > 0
    assert spoken["server_timing"]["decode_language_ms"] > 0
    assert abs(spoken["gate_prob"] - g["gate_prob"]) < 1e-5  # the gate runs on every frame, whatever the mode


def _events(text: str) -> list[tuple[str, dict]]:
    out = []
    for block in text.strip().split("\n\n"):
        lines = dict(line.split(": ", 1) for line in block.splitlines())
        out.append((lines["event"], json.loads(lines["data"])))
    return out


def test_sse_stream_gate_then_text_then_action(client, frame):
    with client.stream("POST", "/v1/act?stream=true", content=msgpack_body(frame, "language"), headers=MSGPACK) as r:
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
        events = _events(r.read().decode())
    names = [name for name, _ in events]
    assert names[0] == "gate" and names[-1] == "action" and set(names[1:-1]) == {"text"}
    gate, action = events[0][1], events[-1][1]
    assert gate["language"] is True and action["language"] is True and gate["request_id"] == action["request_id"]
    assert "".join(data["piece"] for name, data in events if name == "text") == action["text"]
    assert 0 < len(names) - 2 <= action["generated_tokens"]  # a piece per token that decodes to text
    direct = _events(client.post("/v1/act?stream=true", content=json_body(frame, "direct"), headers=JSON).text)
    assert [name for name, _ in direct] == ["gate", "action"] and direct[1][1]["language"] is False


def test_sse_error_before_the_gate_is_a_plain_json_error(client, frame):
    broken = P.packb(P.observation_to_wire(P.encode_png(frame[:32, :32])[:50], 4.0, np.eye(2), mode="language"))
    r = client.post("/v1/act?stream=true", content=broken, headers=MSGPACK)
    assert r.status_code == 422 and r.json()["error"]["field"] == "image"


def test_stream_flag_must_be_a_boolean(client, frame):
    r = client.post("/v1/act?stream=maybe", content=msgpack_body(frame), headers=MSGPACK)
    assert r.status_code == 422 and r.json()["error"]["field"] == "stream"
