"""The HTTP contract as OpenAPI, for /docs and for schema-based fuzzers (`make fuzz`): the request body of
POST /v1/act in both media types, each reply, and the error body under every status a route can answer.

The routes read raw bodies (a msgpack body cannot go through FastAPI's body parsing, and every field error must
name its field in the service's own shape), so FastAPI infers none of this: the schemas are written here. The
observation's scalar fields come from the wire's own model (`bluevla.clients.protocol.Observation`), so their
bounds cannot drift; the replies and the error body are models with `extra="forbid"`, checked against real
replies in tests/service/test_openapi.py.
"""

from __future__ import annotations

import copy
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel, ConfigDict, Field
from pydantic.json_schema import models_json_schema

from bluevla.clients.protocol import MSGPACK_CONTENT_TYPES, Observation, image_to_base64

REF = "#/components/schemas/{model}"
JSON, MSGPACK, SSE = "application/json", "application/msgpack", "text/event-stream"
ErrorKind = Literal[
    "malformed_json", "malformed_msgpack", "missing_field", "invalid_field", "invalid_image", "unknown_mode",
    "unauthorized", "forbidden_origin", "not_found", "method_not_allowed", "http_error",
    "header_timeout", "body_timeout", "body_too_large", "image_too_large", "unsupported_media_type",
    "queue_full", "not_ready", "shutting_down", "deadline_exceeded", "cancelled", "too_many_connections",
    "internal",
]
Point = Annotated[list[float], Field(min_length=2, max_length=2)]  # [x, y], ego frame, metres


class ErrorDetail(BaseModel):
    model_config = ConfigDict(extra="forbid")
    kind: ErrorKind
    message: str = Field(description="starts with the field it names, e.g. 'speed: …'")
    field: str | None = Field(description="the offending key (dotted for nested ones), or null for the whole body")
    status: int
    request_id: str | None


class Error(BaseModel):
    """Every error the service answers, whatever the status."""

    model_config = ConfigDict(extra="forbid")
    error: ErrorDetail


class Reply(BaseModel):
    """One decision. In msgpack, `route` and `speed_wps` are float32 ndarrays (NdArray) instead of lists."""

    model_config = ConfigDict(extra="forbid")
    route: list[Point] = Field(min_length=20, max_length=20, description="20 path points about 1 m apart")
    speed_wps: list[Point] = Field(min_length=10, max_length=10, description="positions at 0.25 s steps")
    text: str = Field(description="the commentary; empty on the direct branch")
    gate_prob: float = Field(ge=0.0, le=1.0)
    language: bool
    branch: Literal["language", "direct"]
    mode: Literal["gate", "language", "direct"]
    generated_tokens: int = Field(ge=0)
    server_timing: dict[str, float] = Field(description="<stage>_ms, total_ms, queue_ms, request_ms")
    request_id: str
    protocol_version: str
    route_id: str | None = Field(None, description="echoed when the observation had it")
    frame: int | None = Field(None, description="echoed when the observation had it")


class Readiness(BaseModel):
    model_config = ConfigDict(extra="forbid")
    status: Literal["ready", "loading", "failed", "draining"]
    reason: str | None = Field(None, description="why loading failed")


NDARRAY = {
    "type": "object", "title": "NdArray", "required": ["__ndarray__", "data", "dtype", "shape"],
    "description": "openpi's msgpack-numpy array: raw C-order bytes, a numpy dtype string, the shape. "
                   "Object, void and complex dtypes are refused.",
    "properties": {"__ndarray__": {"const": True}, "data": {"type": "string", "format": "binary"},
                   "dtype": {"type": "string", "examples": ["|u1", "<f4"]},
                   "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}, "maxItems": 32}},
}
SSE_EVENT = {
    "type": "object", "title": "SseEvent", "required": ["event", "data"],
    "description": "One Server-Sent Event of ?stream=true: `gate` first, `text` per decoded piece, then `action` "
                   "(or `error`, when the frame fails after the gate)",
    "properties": {"event": {"enum": ["gate", "text", "action", "error"]},
                   "data": {"type": "string", "contentMediaType": JSON,
                            "description": "gate: {gate_prob, language, branch, mode, threshold, request_id}; "
                                           "text: {piece}; action: a Reply; error: an Error"}},
}
_POINTS = {"type": "array", "minItems": 2, "maxItems": 2, "description": "two route targets [x, y], ego frame, m",
           "items": {"type": "array", "minItems": 2, "maxItems": 2, "items": {"type": "number"}}}


def _observation_schemas() -> dict[str, Any]:
    """Observation (JSON) and ObservationMsgpack: the wire model's schema with the two fields it leaves open."""
    base = Observation.model_json_schema(ref_template=REF)
    defs = base.pop("$defs")
    as_json = copy.deepcopy(base)
    as_json["properties"]["image"] = {
        "type": "string", "format": "byte", "contentEncoding": "base64",
        "description": "a JPEG or PNG camera frame, base64 (a data: URL is accepted); at most 8192 px a side and "
                       "--max-image-pixels in all"}
    as_json["properties"]["target_points"] = _POINTS
    as_msgpack = copy.deepcopy(base)
    as_msgpack["title"] = "ObservationMsgpack"
    as_msgpack["description"] = "The same observation as a msgpack map; arrays as openpi's msgpack-numpy."
    as_msgpack["properties"]["image"] = {"oneOf": [
        {"type": "string", "format": "binary", "description": "JPEG or PNG bytes"},
        {"$ref": REF.format(model="NdArray"), "description": "uint8 (H, W, 3) RGB"}]}
    as_msgpack["properties"]["target_points"] = {"oneOf": [_POINTS, {"$ref": REF.format(model="NdArray")}]}
    return {"Observation": as_json, "ObservationMsgpack": as_msgpack, "NdArray": NDARRAY, "SseEvent": SSE_EVENT,
            **defs}


def components() -> dict[str, Any]:
    """Every schema the routes refer to, by name."""
    _, models = models_json_schema([(m, "serialization") for m in (Error, Reply, Readiness)], ref_template=REF)
    schemas = {**models["$defs"], **_observation_schemas()}
    msgpack_reply = copy.deepcopy(schemas["Reply"])
    msgpack_reply["title"] = "ReplyMsgpack"
    for name in ("route", "speed_wps"):
        msgpack_reply["properties"][name] = {"$ref": REF.format(model="NdArray"), "description": "float32"}
    schemas["ReplyMsgpack"] = msgpack_reply
    return schemas


def _ref(name: str) -> dict[str, str]:
    return {"$ref": REF.format(model=name)}


def errors(*statuses: int, said: dict[int, str] | None = None) -> dict[int | str, dict[str, Any]]:
    """`responses=` entries for these error statuses: the error body, with the kinds each can carry (`said`:
    the route's own description of a status, where it answers fewer kinds)."""
    said = said or {}
    return {status: {"description": said.get(status, ERROR_STATUSES[status]),
                     "content": {JSON: {"schema": _ref("Error")}}} for status in statuses}


ERROR_STATUSES = {
    400: "malformed_json, malformed_msgpack: the body does not decode",
    401: "unauthorized: the API key is missing or wrong (only with --api-key; WWW-Authenticate says how)",
    408: "header_timeout (the headers took longer than --header-timeout-s), body_timeout (field body: the body "
         "took longer than --body-timeout-s); the connection is closed",
    413: "body_too_large (--max-body-bytes), image_too_large (field image: --max-image-pixels, from the header)",
    415: "unsupported_media_type: send application/json or application/msgpack",
    422: "missing_field, invalid_field, invalid_image, unknown_mode: the message names the field",
    429: "queue_full: the queue is full; Retry-After says when the backlog is done",
    500: "internal: a bug; the details are in the server's log",
    503: "not_ready, shutting_down, deadline_exceeded (the frame could not start by its deadline), cancelled, "
         "too_many_connections (--max-connections); all with Retry-After but cancelled",
}

# a 16×8 grey frame: small enough for an example, decoded and resized like any camera frame
_EXAMPLE_PNG = image_to_base64(np.full((8, 16, 3), 128, np.uint8))

ACT_REQUEST = {
    "requestBody": {"required": True, "content": {
        JSON: {"schema": _ref("Observation"), "example": {
            "image": _EXAMPLE_PNG, "speed": 4.0, "target_points": [[6.0, 0.0], [14.0, 1.0]], "mode": "direct"}},
        **{media: {"schema": _ref("ObservationMsgpack")} for media in MSGPACK_CONTENT_TYPES},
    }},
    "parameters": [
        {"name": "stream", "in": "query", "required": False,
         "schema": {"type": "string", "enum": ["true", "false", "1", "0", "yes", "no", "on", "off"]},
         "description": "true: answer with Server-Sent Events (gate, text…, action; error after the gate)"},
        {"name": "X-Deadline-Ms", "in": "header", "required": False,
         "schema": {"type": "number", "exclusiveMinimum": 0, "maximum": 3_600_000},
         "description": "ms after receipt by which the frame must start, else 503 deadline_exceeded"},
        {"name": "X-Request-ID", "in": "header", "required": False,
         "schema": {"type": "string", "pattern": "^[A-Za-z0-9._:-]{1,64}$"},
         "description": "echoed as the reply's request_id (another value is replaced by a fresh id)"},
    ],
}
ACT_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"description": "the decision, in the request's format; with ?stream=true an event stream",
          "content": {JSON: {"schema": _ref("Reply")}, MSGPACK: {"schema": _ref("ReplyMsgpack")},
                      SSE: {"schema": _ref("SseEvent")}}},
    **errors(400, 401, 408, 413, 415, 422, 429, 500, 503),
}


def install(app: FastAPI) -> None:
    """Serve `app`'s OpenAPI document with the wire schemas in its components."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, summary=app.summary,
                                 description=app.description, routes=app.routes)
            schema.setdefault("components", {}).setdefault("schemas", {}).update(components())
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # FastAPI's documented way to extend its schema
