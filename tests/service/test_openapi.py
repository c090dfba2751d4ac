"""The OpenAPI document (service/openapi.py) states the real contract of the HTTP endpoints: /v1/act's request body
in JSON and msgpack, its replies, the error body under every status it can answer, /metrics as text; and real
replies and errors fit the documented models (which forbid extra keys). The fuzzing run over it is test_fuzz.py."""

from __future__ import annotations

from typing import Any

import numpy as np

from bluevla.clients import protocol as P
from bluevla.service.app import create_app
from bluevla.service.openapi import Error, Readiness, Reply

from serve_support import JSON, MSGPACK, json_body, msgpack_body

DOC = create_app().openapi()  # an app never started: building the document loads no model
SCHEMAS = DOC["components"]["schemas"]


def _refs(node: Any) -> list[str]:
    if isinstance(node, dict):
        return ([node["$ref"]] if "$ref" in node else []) + [r for v in node.values() for r in _refs(v)]
    if isinstance(node, list):
        return [r for v in node for r in _refs(v)]
    return []


def test_act_documents_both_media_types_the_reply_and_every_error_status():
    act = DOC["paths"]["/v1/act"]["post"]
    assert set(act["requestBody"]["content"]) == {"application/json", *P.MSGPACK_CONTENT_TYPES}
    assert act["requestBody"]["content"]["application/msgpack"]["schema"]["$ref"].endswith("/ObservationMsgpack")
    assert set(act["responses"]) == {"200", "400", "401", "408", "413", "415", "422", "429", "500", "503"}
    assert set(act["responses"]["200"]["content"]) == {"application/json", "application/msgpack", "text/event-stream"}
    for status, response in act["responses"].items():
        if status != "200":
            assert response["content"]["application/json"]["schema"]["$ref"].endswith("/Error"), status
    assert {p["name"] for p in act["parameters"]} == {"stream", "X-Deadline-Ms", "X-Request-ID"}
    assert set(DOC["paths"]["/metrics"]["get"]["responses"]["200"]["content"]) == {"text/plain"}
    assert {r.rsplit("/", 1)[1] for r in _refs(DOC)} <= set(SCHEMAS)  # every reference resolves


def test_the_observation_schema_takes_its_bounds_from_the_wire_model():
    obs = SCHEMAS["Observation"]
    assert obs["required"] == ["image", "speed", "target_points"]
    assert obs["properties"]["speed"]["maximum"] == P.MAX_ABS_SPEED
    assert obs["properties"]["deadline_ms"]["anyOf"][0]["maximum"] == P.MAX_DEADLINE_MS
    assert obs["properties"]["mode"]["enum"] == list(P.MODES)
    assert obs["properties"]["image"]["contentEncoding"] == "base64"
    image = SCHEMAS["ObservationMsgpack"]["properties"]["image"]["oneOf"]
    assert image[0]["format"] == "binary" and image[1]["$ref"].endswith("/NdArray")


def test_real_replies_and_errors_fit_the_documented_models(client, frame):
    reply = client.post("/v1/act", content=json_body(frame, route_id="r", frame=3), headers=JSON)
    Reply.model_validate(reply.json())  # extra="forbid": a key the document lacks fails here
    packed = P.unpackb(client.post("/v1/act", content=msgpack_body(frame, frame=3), headers=MSGPACK).content)
    assert set(packed) | {"route_id"} == set(reply.json())
    assert all(isinstance(packed[k], np.ndarray) and packed[k].dtype == np.float32 for k in ("route", "speed_wps"))
    Readiness.model_validate(client.get("/readyz").json())
    refused = client.post("/v1/act", content=b"x", headers={"content-type": "text/csv"})
    assert refused.status_code == 415 and Error.model_validate(refused.json()).error.field == "content-type"
    assert client.get("/metrics").headers["content-type"].startswith("text/plain")
