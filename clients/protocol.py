"""The wire protocol: observation and result schemas, the msgpack-numpy codec, JSON images, errors that name fields.

`service/` imports this module and the clients build on it, so it stays light (numpy, pydantic, msgpack; no
image library: JPEG/PNG bytes pass through to the policy, and `encode_png` is written with zlib).

msgpack arrays are encoded exactly as openpi's `msgpack_numpy`: `{b"__ndarray__": True, b"data": bytes,
b"dtype": str, b"shape": tuple}` (numpy scalars as `{b"__npgeneric__": True, ...}`), so openpi's client and
server codecs read what this one writes and the reverse. Keys may also be str. Object, void and complex dtypes are
refused in both directions: nothing here ever unpickles.
"""

from __future__ import annotations

import base64
import binascii
import json
import math
import re
import struct
import zlib
from collections.abc import Mapping
from typing import Annotated, Any, Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

PROTOCOL_VERSION = "1"
Mode = Literal["gate", "language", "direct"]  # what the client asks for; "gate" lets the gate decide
Branch = Literal["language", "direct"]  # what the server ran
MODES: tuple[Mode, ...] = ("gate", "language", "direct")
DEFAULT_THRESHOLD = 0.66  # BLUE's released gate threshold θ: language when p >= θ
CONTENT_TYPE_JSON = "application/json"
CONTENT_TYPE_MSGPACK = "application/msgpack"
MSGPACK_CONTENT_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
MAX_IMAGE_SIDE = 8192  # pixels; anything larger is refused before it reaches the model
# simulator views a backbone can be trained on (BackboneConfig.camera_view; clients/sim/camera.py renders them)
CAMERA_VIEWS = ("world", "world_trails", "world_route", "ego_forward")
MAX_DEADLINE_MS = 3_600_000.0  # an hour: anything longer is not a deadline for a driving decision
MAX_ABS_SPEED = 1000.0  # m/s; keeps the prompt's number formatting bounded
_INT64_MAX = 2**63 - 1
_JPEG_MAGIC = b"\xff\xd8\xff"
_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
_REFUSED_DTYPE_KINDS = ("O", "V", "c")  # object (pickle), void/structured, complex
_NUMERIC_DTYPE_KINDS = ("i", "u", "f")  # what a number field accepts as an array: no bool, no strings
_OBJECT_REPR = re.compile(r"<[^<>]*? at 0x[0-9a-fA-F]+>")  # e.g. <_io.BytesIO object at 0x7f…>
_MAX_MESSAGE_CHARS = 300


def check_camera_view(view: str) -> str:
    """`view` when it is one of CAMERA_VIEWS; a ValueError naming the field otherwise."""
    if view not in CAMERA_VIEWS:
        raise ValueError(f"camera_view: unknown view {view!r}; choose one of {', '.join(CAMERA_VIEWS)}")
    return view


class ProtocolError(ValueError):
    """A request the protocol refuses. `field` names the offending key (None for the whole body)."""

    def __init__(self, kind: str, message: str, field: str | None = None, status: int = 422):
        super().__init__(f"{field}: {message}" if field else message)
        # malformed_json | malformed_msgpack | missing_field | invalid_field | unknown_mode | invalid_image | …
        self.kind = kind
        self.field = field
        self.message = message
        self.status = status  # HTTP status the service answers with

    def to_wire(self, request_id: str | None = None) -> dict[str, Any]:
        return error_to_wire(self.kind, str(self), field=self.field, status=self.status, request_id=request_id)


def error_to_wire(
    kind: str, message: str, *, field: str | None = None, status: int = 400, request_id: str | None = None
) -> dict[str, Any]:
    """The error body every endpoint uses (HTTP JSON body, WebSocket text frame, SSE `error` event)."""
    return {"error": {"kind": kind, "message": message, "field": field, "status": status, "request_id": request_id}}


def clean_message(text: str) -> str:
    """An error text fit for a client: object reprs (they show heap addresses) replaced, length bounded."""
    text = _OBJECT_REPR.sub("the input", text)
    return text if len(text) <= _MAX_MESSAGE_CHARS else text[:_MAX_MESSAGE_CHARS - 1] + "…"


def _type_name(value: Any) -> str:
    """What a wrong value was, without echoing it (a repr can be long, or show an address)."""
    if isinstance(value, np.ndarray):
        return f"a {value.dtype} array"
    if isinstance(value, _MalformedArray):
        return "a malformed ndarray"
    return type(value).__name__


def branch_name(language: bool) -> Branch:
    """The branch a frame ran, as metrics labels, recordings and replies spell it."""
    return "language" if language else "direct"


# ---------------------------------------------------------------- msgpack-numpy (openpi's encoding)


class _MalformedArray:
    """Stands in for an ndarray dict that does not describe a valid array, so the field can be named later."""

    def __init__(self, reason: str):
        self.reason = reason


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_DTYPE_KINDS:
        raise ValueError(f"unsupported dtype for the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        obj = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot encode {type(obj).__name__} as msgpack")


def _get(obj: Mapping, key: str) -> Any:
    return obj[key] if key in obj else obj.get(key.encode())


def _decode_ndarray(obj: Mapping) -> np.ndarray | _MalformedArray:
    raw_dtype, raw_shape, data = _get(obj, "dtype"), _get(obj, "shape"), _get(obj, "data")
    if not isinstance(raw_dtype, str):  # np.dtype() would also take a number or a list of fields
        return _MalformedArray("bad ndarray header (dtype must be a string such as '<f4')")
    if not isinstance(raw_shape, (list, tuple)) or len(raw_shape) > 32 or not all(
            isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**63 for s in raw_shape):
        return _MalformedArray("bad ndarray header (shape must be a list of non-negative integers)")
    try:
        dtype = np.dtype(raw_dtype)
    except Exception:  # TypeError, ValueError, SyntaxError (numpy parses some strings as expressions)
        return _MalformedArray("bad ndarray header (not a numpy dtype)")
    if dtype.kind in _REFUSED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
        return _MalformedArray(f"dtype {dtype.str} is not allowed on the wire")
    if not isinstance(data, (bytes, bytearray)):
        return _MalformedArray("ndarray data must be bytes")
    shape = tuple(raw_shape)
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected or dtype.itemsize == 0:
        return _MalformedArray(f"ndarray data is {len(data)} bytes, shape {shape} of {dtype.str} needs {expected}")
    return np.frombuffer(data, dtype=dtype).reshape(shape).copy()  # copy: writable, owns its memory


def _decode_scalar(obj: Mapping) -> np.generic | _MalformedArray:
    raw_dtype, data = _get(obj, "dtype"), _get(obj, "data")
    if not isinstance(raw_dtype, str):
        return _MalformedArray("bad numpy scalar (dtype must be a string such as '<f8')")
    try:
        dtype = np.dtype(raw_dtype)
        if dtype.kind in _REFUSED_DTYPE_KINDS or dtype.fields is not None or dtype.subdtype is not None:
            return _MalformedArray(f"dtype {dtype.str} is not allowed on the wire")
        return dtype.type(data)
    except Exception:  # TypeError, ValueError, OverflowError (an int8 of 1000), …
        return _MalformedArray("bad numpy scalar (its data does not fit its dtype)")


def _object_hook(obj: dict) -> Any:
    if "__ndarray__" in obj or b"__ndarray__" in obj:
        return _decode_ndarray(obj)
    if "__npgeneric__" in obj or b"__npgeneric__" in obj:
        return _decode_scalar(obj)
    return obj


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays and scalars encoded as openpi's codec does."""
    return msgpack.packb(obj, default=_pack_default, use_bin_type=True)


def unpackb(data: bytes, *, strict: bool = True) -> Any:
    """Inverse of `packb`. With strict=False a malformed array stays a placeholder that `parse_observation`
    reports under its field name; with strict=True it raises ProtocolError at once."""
    try:
        obj = msgpack.unpackb(data, object_hook=_object_hook, raw=False, strict_map_key=False)
    except ProtocolError:
        raise
    except msgpack.StackError:
        raise ProtocolError("malformed_msgpack", "body is nested deeper than the decoder allows",
                            status=400) from None
    except UnicodeDecodeError:  # a str-typed map key or value that is not UTF-8
        raise ProtocolError("malformed_msgpack", "body holds a string that is not valid UTF-8", status=400) from None
    except Exception as exc:  # msgpack raises several unrelated types for garbage input
        reason = clean_message(str(exc)) or "truncated or not msgpack"
        raise ProtocolError("malformed_msgpack", f"body is not valid msgpack ({reason})", status=400) from None
    if strict:
        _raise_on_malformed(obj, None)
    return obj


def _raise_on_malformed(obj: Any, where: str | None) -> None:
    if isinstance(obj, _MalformedArray):
        raise ProtocolError("malformed_msgpack", obj.reason, field=where, status=400)
    if isinstance(obj, dict):
        for key, value in obj.items():
            _raise_on_malformed(value, f"{where}.{key}" if where else str(key))
    elif isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            _raise_on_malformed(value, f"{where}[{i}]" if where else f"[{i}]")


def loads_json(body: bytes | str) -> Any:
    """JSON body → object; NaN/Infinity literals are read so that validation can name the field they sit in."""
    try:
        return json.loads(body)
    except RecursionError:  # deep nesting: the stdlib parser recurses per level
        raise ProtocolError("malformed_json", "body is nested deeper than the parser allows", status=400) from None
    except UnicodeDecodeError:
        raise ProtocolError("malformed_json", "body is not valid UTF-8", status=400) from None
    except ValueError as exc:
        raise ProtocolError("malformed_json", f"body is not valid JSON ({clean_message(str(exc))})",
                            status=400) from None


# ---------------------------------------------------------------- images


def encode_png(rgb: np.ndarray, level: int = 1) -> bytes:
    """uint8 (H, W, 3) RGB → PNG bytes (zlib only, no image library)."""
    rgb = np.ascontiguousarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"image: expected uint8 (H, W, 3), got {rgb.dtype} {rgb.shape}")
    h, w, _ = rgb.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)  # filter byte 0 per row

    def chunk(tag: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))

    header = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit RGB, no interlace
    return _PNG_MAGIC + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(rows.tobytes(), level)) + chunk(
        b"IEND", b"")


def image_to_base64(image: np.ndarray | bytes) -> str:
    """For JSON requests: PNG-encode an RGB array (or pass JPEG/PNG bytes) and base64 it."""
    data = image if isinstance(image, (bytes, bytearray)) else encode_png(image)
    return base64.b64encode(bytes(data)).decode("ascii")


def _validate_image(value: Any, *, from_json: bool) -> np.ndarray | bytes:
    if isinstance(value, _MalformedArray):
        raise ProtocolError("invalid_field", value.reason, field="image")
    if isinstance(value, str):
        if not from_json:
            raise ProtocolError("invalid_image", "expected a uint8 (H, W, 3) array or JPEG/PNG bytes, got a string",
                                field="image")
        text = value.split(",", 1)[1] if value.startswith("data:") else value  # tolerate a data URL
        try:
            value = base64.b64decode(text, validate=True)
        except (binascii.Error, ValueError):
            raise ProtocolError("invalid_image", "not valid base64", field="image") from None
    if isinstance(value, (bytes, bytearray)):
        data = bytes(value)
        if not (data.startswith(_JPEG_MAGIC) or data.startswith(_PNG_MAGIC)):
            raise ProtocolError("invalid_image", f"bytes are neither JPEG nor PNG ({len(data)} bytes)", field="image")
        return data
    if isinstance(value, np.ndarray):
        if value.dtype != np.uint8:
            raise ProtocolError("invalid_image", f"dtype must be uint8, got {value.dtype}", field="image")
        if value.ndim != 3 or value.shape[2] != 3:
            raise ProtocolError("invalid_image", f"shape must be (H, W, 3) RGB, got {value.shape}", field="image")
        if not (1 <= value.shape[0] <= MAX_IMAGE_SIDE and 1 <= value.shape[1] <= MAX_IMAGE_SIDE):
            raise ProtocolError("invalid_image", f"size {value.shape[:2]} outside 1..{MAX_IMAGE_SIDE} px",
                                field="image")
        return value
    kind = "base64 JPEG/PNG string" if from_json else "uint8 (H, W, 3) array or JPEG/PNG bytes"
    raise ProtocolError("invalid_image", f"expected a {kind}, got {type(value).__name__}", field="image")


def _is_number(value: Any) -> bool:
    """A real number as the wire sends one: int or float (numpy's too), never a bool or a numeric string."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))


def _validate_target_points(value: Any) -> np.ndarray:
    if isinstance(value, _MalformedArray):
        raise ProtocolError("invalid_field", value.reason, field="target_points")
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in _NUMERIC_DTYPE_KINDS:  # np.asarray would turn "1.5" strings into numbers
            raise ProtocolError("invalid_field", f"must be an int or float array, got {value.dtype}",
                                field="target_points")
        points = value.astype(np.float64)
    elif isinstance(value, (list, tuple)):
        # checked level by level, so a deeply nested or ragged list never reaches numpy
        if len(value) != 2 or not all(isinstance(row, (list, tuple)) and len(row) == 2 for row in value):
            raise ProtocolError("invalid_field", "must be two [x, y] pairs, shape (2, 2)", field="target_points")
        if not all(_is_number(v) for row in value for v in row):
            raise ProtocolError("invalid_field", "must hold numbers (not strings or bools)", field="target_points")
        try:
            points = np.array(value, dtype=np.float64)
        except OverflowError:  # a JSON integer of hundreds of digits
            raise ProtocolError("invalid_field", "must hold numbers that fit a float", field="target_points") from None
    else:
        raise ProtocolError("invalid_field", f"must be a (2, 2) array or list of numbers, got {_type_name(value)}",
                            field="target_points")
    if points.shape != (2, 2):
        raise ProtocolError("invalid_field", f"shape must be (2, 2), got {points.shape}", field="target_points")
    if not np.isfinite(points).all():
        raise ProtocolError("invalid_field", "must be finite (got NaN or inf)", field="target_points")
    with np.errstate(over="ignore"):
        points = points.astype(np.float32)
    if not np.isfinite(points).all():  # 1e300 is finite, but not as the float32 the model takes
        raise ProtocolError("invalid_field", "must fit a float32 (|x| < 3.4e38 m)", field="target_points")
    return points


# ---------------------------------------------------------------- observation


_Finite = Annotated[float, Field(allow_inf_nan=False, strict=True)]


class Ego(BaseModel):
    """The ego state as the client reports it: world metres, radians, m/s, m/s² (recorded, fed to kinematic gates)."""

    model_config = ConfigDict(frozen=True, extra="ignore")
    # strict: a number on the wire, never a string that looks like one (ints are numbers too)
    x: float = Field(0.0, allow_inf_nan=False, strict=True)
    y: float = Field(0.0, allow_inf_nan=False, strict=True)
    yaw: float = Field(0.0, allow_inf_nan=False, strict=True)
    speed: float = Field(0.0, allow_inf_nan=False, strict=True)
    acceleration: float = Field(0.0, allow_inf_nan=False, strict=True)  # signed, along the heading
    # the 3-D acceleration (ego frame: x forward, y left, z up; gravity excluded), when the client has it: the
    # acceleration gate thresholds its L2 norm, as BLUE's baseline does; without it, |acceleration|
    acceleration_xyz: tuple[_Finite, _Finite, _Finite] | None = None
    steer: float = Field(0.0, allow_inf_nan=False, ge=-1.0, le=1.0, strict=True)


class Observation(BaseModel):
    """One frame a client asks about. `image` is a uint8 (H, W, 3) RGB array or JPEG/PNG bytes."""

    model_config = ConfigDict(frozen=True, extra="ignore", arbitrary_types_allowed=True)
    image: Any  # np.ndarray (H, W, 3) uint8 | bytes; checked by parse_observation
    speed: float = Field(allow_inf_nan=False, ge=-MAX_ABS_SPEED, le=MAX_ABS_SPEED, strict=True)  # m/s
    target_points: Any  # np.ndarray (2, 2) float32, ego frame metres, x forward, y left
    mode: Literal["gate", "language", "direct"] = "gate"
    route_id: str | None = Field(None, max_length=256, strict=True)
    frame: int | None = Field(None, ge=0, le=_INT64_MAX, strict=True)  # int64, as recordings store it
    seed: int | None = Field(None, ge=-_INT64_MAX - 1, le=_INT64_MAX, strict=True)
    ego: Ego | None = None
    record: bool = Field(False, strict=True)  # per-frame opt-in to feature recording
    # ms after the server receives the frame by which it must start, else 503 deadline_exceeded at once
    deadline_ms: float | None = Field(None, gt=0, le=MAX_DEADLINE_MS, allow_inf_nan=False, strict=True)


def _plain(value: Any) -> Any:
    """numpy scalars (openpi packs them as __npgeneric__) → Python scalars, so pydantic sees plain numbers."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.ndim == 0:
        return value.item()
    return value


def _text_keys(obj: Mapping, where: str | None) -> dict[str, Any]:
    """A map's keys as text; msgpack bin keys must be UTF-8 (an undecodable key is the client's mistake)."""
    out = {}
    for k, v in obj.items():
        if isinstance(k, bytes):
            try:
                k = k.decode()
            except UnicodeDecodeError:
                place = "a key of this map" if where else "a top-level key"
                raise ProtocolError("malformed_msgpack", f"{place} is not valid UTF-8", field=where,
                                    status=400) from None
        out[str(k)] = v
    return out


def _is_utf8(text: str) -> bool:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        return False
    return True


def parse_observation(obj: Any, *, from_json: bool = False) -> Observation:
    """A decoded request body → Observation, or ProtocolError naming the first bad field."""
    if not isinstance(obj, Mapping):
        raise ProtocolError("invalid_field", f"body must be a map of observation keys, got {type(obj).__name__}")
    raw = _text_keys(obj, None)
    for key in ("image", "speed", "target_points"):
        if key not in raw or raw[key] is None:
            raise ProtocolError("missing_field", "required", field=key)
    for key, value in raw.items():
        if isinstance(value, _MalformedArray):
            # only the observation's own keys are echoed: an unknown key may be long or not printable
            known = key in Observation.model_fields
            raise ProtocolError("invalid_field", value.reason if known else f"a key outside the observation "
                                f"holds a malformed ndarray ({value.reason})", field=key if known else None)
    mode = _plain(raw.get("mode", "gate"))
    if isinstance(mode, bytes):
        mode = mode.decode(errors="replace")
    if mode is None:
        mode = "gate"
    if not isinstance(mode, str) or mode not in MODES:  # an array's == would be elementwise
        got = ascii(mode[:40]) if isinstance(mode, str) else _type_name(mode)
        raise ProtocolError("unknown_mode", f"must be one of {'|'.join(MODES)}, got {got}", field="mode")
    fields = {k: _plain(v) for k, v in raw.items() if k not in ("image", "target_points")}
    fields["mode"] = mode
    if isinstance(fields.get("ego"), Mapping):
        fields["ego"] = {k: _plain(v) for k, v in _text_keys(fields["ego"], "ego").items()}
    if isinstance(fields.get("route_id"), int) and not isinstance(fields["route_id"], bool):
        fields["route_id"] = str(fields["route_id"])
    if isinstance(fields.get("route_id"), str) and not _is_utf8(fields["route_id"]):
        # JSON can spell a lone surrogate (\ud800); the reply echoes route_id, and no UTF-8 encoder takes it
        raise ProtocolError("invalid_field", "must be valid Unicode text (no lone surrogates)", field="route_id")
    if isinstance(fields.get("speed"), bool):
        raise ProtocolError("invalid_field", "must be a number (m/s), got a bool", field="speed")
    image = _validate_image(raw["image"], from_json=from_json)
    target_points = _validate_target_points(raw["target_points"])
    try:
        return Observation(image=image, target_points=target_points, **fields)
    except ValidationError as exc:
        first = exc.errors()[0]
        field = ".".join(str(p) for p in first["loc"]) or None
        kind = "missing_field" if first["type"] == "missing" else "invalid_field"
        got = f" (got {_type_name(first['input'])})" if kind == "invalid_field" and "input" in first else ""
        raise ProtocolError(kind, f"{first['msg']}{got}", field=field) from None


def observation_to_wire(
    image: np.ndarray | bytes,
    speed: float,
    target_points: np.ndarray,
    *,
    mode: str = "gate",
    binary: bool = True,
    **optional: Any,
) -> dict[str, Any]:
    """Build a request body: binary=True for msgpack (`packb` it), False for JSON (image PNG/base64 encoded).
    `optional` takes route_id, frame, seed, ego (dict), record; None values are left out."""
    points = np.asarray(target_points, dtype=np.float32)
    body: dict[str, Any] = {
        "image": image if binary else image_to_base64(image),
        "speed": float(speed),
        "target_points": points if binary else points.tolist(),
        "mode": mode,
    }
    body.update({k: v for k, v in optional.items() if v is not None})
    return body


# ---------------------------------------------------------------- result


def result_to_wire(
    decision: Any,
    request_id: str,
    *,
    server_timing: Mapping[str, float],
    binary: bool = True,
    route_id: str | None = None,
    frame: int | None = None,
) -> dict[str, Any]:
    """A decision (`bluevla.models.types.Decision`: route, speed_wps, text, gate_prob, branch, mode,
    generated_tokens) → reply dict. Arrays stay float32 ndarrays for msgpack, lists for JSON.
    `server_timing` is ms per stage (`<stage>_ms`), `total_ms`, `queue_ms` and `request_ms`."""
    route = np.asarray(decision.route, dtype=np.float32)
    speed_wps = np.asarray(decision.speed_wps, dtype=np.float32)
    timing = dict(server_timing)
    reply: dict[str, Any] = {
        "route": route if binary else route.tolist(),
        "speed_wps": speed_wps if binary else speed_wps.tolist(),
        "text": decision.text or "",
        "gate_prob": float(decision.gate_prob),
        "language": bool(decision.language),
        "branch": branch_name(decision.language),
        "mode": str(decision.mode),
        "generated_tokens": int(decision.generated_tokens),
        "server_timing": timing,
        "request_id": request_id,
        "protocol_version": PROTOCOL_VERSION,
    }
    if route_id is not None:
        reply["route_id"] = route_id
    if frame is not None:
        reply["frame"] = frame
    return reply


class Result(BaseModel):
    """A reply as a client reads it back (JSON lists or msgpack arrays become float32 ndarrays)."""

    model_config = ConfigDict(frozen=True, extra="ignore", arbitrary_types_allowed=True)
    route: Any  # np.ndarray (20, 2) float32, ego frame metres
    speed_wps: Any  # np.ndarray (10, 2) float32, positions at 0.25 s steps
    text: str = ""
    gate_prob: float
    language: bool
    branch: str = ""
    mode: str
    generated_tokens: int = 0
    server_timing: dict[str, float] = Field(default_factory=dict)
    request_id: str = ""
    route_id: str | None = None
    frame: int | None = None


def parse_result(obj: Mapping[str, Any]) -> Result:
    """A reply dict (JSON or msgpack) → Result. An error body raises ProtocolError with the server's message."""
    if "error" in obj:
        err = obj["error"]
        raise ProtocolError(err.get("kind", "error"), err.get("message", str(err)), field=err.get("field"),
                            status=int(err.get("status", 500)))
    fields = {k: _plain(v) for k, v in obj.items() if k not in ("route", "speed_wps")}
    route = np.asarray(obj["route"], dtype=np.float32)
    speed_wps = np.asarray(obj["speed_wps"], dtype=np.float32)
    return Result(route=route, speed_wps=speed_wps, **fields)


class ServerMetadata(BaseModel):
    """What `/v1/ws` sends on connect (openpi's metadata dict) and `/v1/info` includes."""

    model_config = ConfigDict(frozen=True, extra="allow")
    server: str = "bluevla"
    protocol_version: str = PROTOCOL_VERSION
    backbone: str
    image_size: list[int]  # [H, W] the camera frame the backbone expects
    camera_view: str = "world"  # the simulator view it was trained on: one of CAMERA_VIEWS (clients/sim/camera.py)
    gate_kind: str
    gate_sha256: str | None
    gate_untrained: bool = False
    threshold: float
    hidden_size: int
    num_image_tokens: int | None = None  # image tokens in the prompt for a frame of image_size
    max_body_bytes: int | None = None  # request body / WebSocket message limit
    max_image_pixels: int | None = None  # width × height limit of an image (413 above it)
    modes: list[str] = Field(default_factory=lambda: list(MODES))
    version: str = ""
