"""The bad-input matrix: every kind of malformed request the service must refuse with a 4xx error naming the
field (never a 500, never an accept), over HTTP and over the WebSocket, and the images that build some of them.

Each HTTP case is sent as it is by tests/service/test_errors.py (in process) and, where `wire` holds, by
tests/e2e/test_serve_process.py (a real server: cases that forge headers an HTTP client library would not
send stay in process)."""

from __future__ import annotations

import io
import json
import struct
import zlib
from typing import Any, NamedTuple

import msgpack
import numpy as np
from PIL import Image

from bluevla.clients import protocol as P

from serve_support import JSON, MSGPACK, TARGET_POINTS

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


class HttpCase(NamedTuple):
    name: str
    body: bytes | list[bytes]  # a list is sent chunked, without Content-Length
    headers: dict[str, Any]
    status: int
    kind: str  # the error kind the body names
    field: str | None  # the field it names (None: the whole body)
    method: str = "POST"
    path: str = "/v1/act"
    wire: bool = True  # also sent to a real server (False: forged headers only an in-process client sends)


# ---------------------------------------------------------------- images


def _chunk(tag: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + tag + payload + struct.pack(">I", zlib.crc32(tag + payload))


def png_declaring(width: int, height: int, idat: bytes | None = None, *extra: bytes) -> bytes:
    """A PNG whose header says width × height (8-bit RGB); its pixel data is one zero row unless given."""
    header = _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    data = zlib.compress(b"\x00" * (1 + 3 * min(width, 64))) if idat is None else idat
    return _PNG_MAGIC + header + b"".join(extra) + _chunk(b"IDAT", data) + _chunk(b"IEND", b"")


def png_of_zeros(width: int, height: int) -> bytes:
    """A real, fully decodable black PNG, compressed row block by row block (8192² is ~200 KiB on disk, 200 MB
    decoded), without ever holding the decoded image."""
    packer = zlib.compressobj(9)
    rows = b"\x00" * ((1 + 3 * width) * 256)  # 256 rows: filter byte 0, then black RGB
    parts = [packer.compress(rows) for _ in range(height // 256)]
    parts += [packer.compress(b"\x00" * ((1 + 3 * width) * (height % 256))), packer.flush()]
    return png_declaring(width, height, b"".join(parts))


def jpeg_declaring(width: int, height: int) -> bytes:
    """A 16×16 JPEG whose frame header (SOF0) is rewritten to say width × height: Pillow decodes it to that size
    (200 MB for 8192², from 700 bytes) unless the size is refused first."""
    out = io.BytesIO()
    Image.fromarray(np.zeros((16, 16, 3), np.uint8)).save(out, "JPEG")
    data = bytearray(out.getvalue())
    sof = data.find(b"\xff\xc0")
    data[sof + 5:sof + 9] = struct.pack(">HH", height, width)
    return bytes(data)


def text_chunk_bomb() -> bytes:
    """A PNG with a zTXt chunk that inflates to 20 MB: Pillow refuses it while reading the header."""
    ztxt = _chunk(b"zTXt", b"k\x00\x00" + zlib.compress(b"a" * (20 * 1024 * 1024), 9))
    return png_declaring(32, 32, None, ztxt)


def small_png(image: np.ndarray) -> bytes:
    return P.encode_png(np.ascontiguousarray(image[:32, :32]))


# ---------------------------------------------------------------- HTTP


def http_cases(image: np.ndarray, limit_bytes: int) -> list[HttpCase]:
    """Every malformed HTTP request of the matrix (see the module docstring), for a server whose body limit is
    `limit_bytes`."""
    small = P.observation_to_wire(image[:64, :64], 4.0, TARGET_POINTS, mode="direct")
    as_json = P.observation_to_wire(image[:8, :8], 4.0, TARGET_POINTS, mode="direct", binary=False)

    def mp(**over: Any) -> bytes:
        return P.packb({k: v for k, v in (small | over).items() if v is not ...})

    def js(**over: Any) -> bytes:
        return json.dumps({k: v for k, v in (as_json | over).items() if v is not ...}).encode()

    def nd(data: Any, dtype: Any, shape: Any) -> dict:  # an ndarray map as openpi writes it, forged
        return {"__ndarray__": True, "data": data, "dtype": dtype, "shape": shape}

    def scalar(data: Any, dtype: Any) -> dict:
        return {"__npgeneric__": True, "data": data, "dtype": dtype}

    def case(name, body, status, kind, field, headers=MSGPACK, **kw) -> HttpCase:
        return HttpCase(name, body, headers, status, kind, field, **kw)

    def json_case(name, body, status, kind, field, **kw) -> HttpCase:
        return HttpCase(name, body, JSON, status, kind, field, **kw)

    bad_key = msgpack.packb({b"\xff\xfe": 1}, use_bin_type=True)[1:]  # one bin-typed key/value pair
    bad_str = b"\xa2\xff\xfe"  # a str-typed msgpack value that is not UTF-8
    tp_float = np.asarray(TARGET_POINTS, np.float32)
    gif = b"GIF89a" + b"\x00" * 32
    good_png = small_png(image)
    return [
        # ---- transport: content type, query, headers, size, method, path
        case("unsupported content type", mp(), 415, "unsupported_media_type", "content-type",
             {"content-type": "text/plain"}),
        case("no content type", mp(), 415, "unsupported_media_type", "content-type", {"content-type": ""}),
        case("form content type", mp(), 415, "unsupported_media_type", "content-type",
             {"content-type": "application/x-www-form-urlencoded"}),
        case("multipart content type", mp(), 415, "unsupported_media_type", "content-type",
             {"content-type": "multipart/form-data; boundary=x"}),
        case("image content type", good_png, 415, "unsupported_media_type", "content-type",
             {"content-type": "image/png"}),
        case("content type of parameters only", mp(), 415, "unsupported_media_type", "content-type",
             {"content-type": "; charset=utf-8"}),
        case("stream is not a boolean", mp(), 422, "invalid_field", "stream", path="/v1/act?stream=maybe"),
        case("stream is 10 kB long", mp(), 422, "invalid_field", "stream", path="/v1/act?stream=" + "x" * 10_000),
        case("x-deadline-ms not a number", mp(), 422, "invalid_field", "x-deadline-ms",
             MSGPACK | {"x-deadline-ms": "soon"}),
        case("x-deadline-ms zero", mp(), 422, "invalid_field", "x-deadline-ms", MSGPACK | {"x-deadline-ms": "0"}),
        case("x-deadline-ms negative", mp(), 422, "invalid_field", "x-deadline-ms",
             MSGPACK | {"x-deadline-ms": "-5"}),
        case("x-deadline-ms nan", mp(), 422, "invalid_field", "x-deadline-ms", MSGPACK | {"x-deadline-ms": "nan"}),
        case("x-deadline-ms inf", mp(), 422, "invalid_field", "x-deadline-ms", MSGPACK | {"x-deadline-ms": "inf"}),
        case("x-deadline-ms over an hour", mp(), 422, "invalid_field", "x-deadline-ms",
             MSGPACK | {"x-deadline-ms": "3600001"}),
        case("content-length beyond the limit", mp(), 413, "body_too_large", None,
             MSGPACK | {"content-length": str(10**12)}, wire=False),
        case("body over the limit", b"\x00" * (limit_bytes + 1), 413, "body_too_large", None),
        case("chunked body over the limit", [b"\x00" * limit_bytes, b"\x00" * 16], 413, "body_too_large", None),
        case("GET on /v1/act", b"", 405, "method_not_allowed", "method", method="GET"),
        case("PUT on /v1/act", mp(), 405, "method_not_allowed", "method", method="PUT"),
        case("DELETE on /v1/act", b"", 405, "method_not_allowed", "method", method="DELETE"),
        case("POST on /v1/info", mp(), 405, "method_not_allowed", "method", path="/v1/info"),
        case("POST on /healthz", mp(), 405, "method_not_allowed", "method", path="/healthz"),
        case("unknown path", mp(), 404, "not_found", "path", path="/v1/acts"),
        case("plain GET on the WebSocket path", b"", 404, "not_found", "path", method="GET", path="/v1/ws"),
        # ---- JSON bodies
        json_case("malformed json", b'{"image": ', 400, "malformed_json", None),
        json_case("empty json body", b"", 400, "malformed_json", None),
        json_case("json body not utf-8", b'{"image": "\xff\xfe"}', 400, "malformed_json", None),
        json_case("deeply nested json", b'{"image": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", 400,
                  "malformed_json", None),
        json_case("json integer of 5000 digits", b'{"speed": ' + b"9" * 5000 + b"}", 400, "malformed_json", None),
        case("msgpack body labelled json", mp(), 400, "malformed_json", None, JSON),
        json_case("json null", b"null", 422, "invalid_field", None),
        json_case("json array", b"[1, 2, 3]", 422, "invalid_field", None),
        json_case("json string", b'"observation"', 422, "invalid_field", None),
        json_case("json image is not an image", js(image="bm90IGFuIGltYWdl"), 422, "invalid_image", "image"),
        json_case("json image not base64", js(image="!!!not base64!!!"), 422, "invalid_image", "image"),
        json_case("json image as pixel lists", js(image=[[[0, 0, 0]]]), 422, "invalid_image", "image"),
        json_case("json image as a number", js(image=7), 422, "invalid_image", "image"),
        json_case("json image empty", js(image=""), 422, "invalid_image", "image"),
        json_case("json image data url of garbage", js(image="data:image/png;base64,@@"), 422, "invalid_image",
                  "image"),
        json_case("json image null", js(image=None), 422, "missing_field", "image"),
        json_case("json missing target_points", js(target_points=...), 422, "missing_field", "target_points"),
        json_case("speed as a string", js(speed="5"), 422, "invalid_field", "speed"),
        json_case("speed as a bool", js(speed=True), 422, "invalid_field", "speed"),
        json_case("speed nan literal", js(speed=float("nan")), 422, "invalid_field", "speed"),
        json_case("speed overflows to inf", js().replace(b'"speed": 4.0', b'"speed": 1e999'), 422, "invalid_field",
                  "speed"),
        json_case("speed out of range", js(speed=2000.0), 422, "invalid_field", "speed"),
        json_case("speed as a list", js(speed=[4.0]), 422, "invalid_field", "speed"),
        json_case("speed as an object", js(speed={"v": 4.0}), 422, "invalid_field", "speed"),
        json_case("target points strings", js(target_points=[["6", "0"], ["14", "1"]]), 422, "invalid_field",
                  "target_points"),
        json_case("target points ragged", js(target_points=[[6, 0], [14]]), 422, "invalid_field", "target_points"),
        json_case("target points three points", js(target_points=[[6, 0], [14, 1], [20, 2]]), 422, "invalid_field",
                  "target_points"),
        json_case("target points flat", js(target_points=[6, 0, 14, 1]), 422, "invalid_field", "target_points"),
        json_case("target points with null", js(target_points=[[6, None], [14, 1]]), 422, "invalid_field",
                  "target_points"),
        json_case("target points with bools", js(target_points=[[True, False], [14, 1]]), 422, "invalid_field",
                  "target_points"),
        json_case("target points nested deeper", js(target_points=[[[6], [0]], [[14], [1]]]), 422, "invalid_field",
                  "target_points"),
        json_case("target points as a string", js(target_points="[[6, 0], [14, 1]]"), 422, "invalid_field",
                  "target_points"),
        json_case("target points nan literal", js(target_points=[[6, float("nan")], [14, 1]]), 422,
                  "invalid_field", "target_points"),
        # finite as float64, inf as the float32 the model takes: this was a 500 (the Frame refused it)
        json_case("target points beyond float32", js(target_points=[[1e300, 0], [14, 1]]), 422, "invalid_field",
                  "target_points"),
        # numpy cannot make a float of it (OverflowError): this was a 500
        json_case("target points integer of 400 digits", js(target_points=[[10**400, 0], [14, 1]]), 422,
                  "invalid_field", "target_points"),
        json_case("mode unknown", js(mode="always-talk"), 422, "unknown_mode", "mode"),
        json_case("mode as a number", js(mode=1), 422, "unknown_mode", "mode"),
        json_case("mode as a list", js(mode=["gate"]), 422, "unknown_mode", "mode"),
        json_case("mode upper case", js(mode="GATE"), 422, "unknown_mode", "mode"),
        json_case("mode lone surrogate", js(mode="\ud800"), 422, "unknown_mode", "mode"),
        # echoed in the reply, which no UTF-8 encoder can write
        json_case("route_id lone surrogate", js(route_id="r\ud800"), 422, "invalid_field", "route_id"),
        json_case("route_id as a list", js(route_id=["r"]), 422, "invalid_field", "route_id"),
        json_case("route_id too long", js(route_id="r" * 257), 422, "invalid_field", "route_id"),
        json_case("route_id as a bool", js(route_id=True), 422, "invalid_field", "route_id"),
        json_case("frame negative", js(frame=-1), 422, "invalid_field", "frame"),
        json_case("frame as a string", js(frame="3"), 422, "invalid_field", "frame"),
        json_case("frame as a bool", js(frame=True), 422, "invalid_field", "frame"),
        json_case("frame beyond int64", js(frame=2**63), 422, "invalid_field", "frame"),
        json_case("seed as a float", js(seed=1.5), 422, "invalid_field", "seed"),
        json_case("record as a string", js(record="yes"), 422, "invalid_field", "record"),
        json_case("record as an integer", js(record=1), 422, "invalid_field", "record"),
        json_case("record without --record", js(record=True), 422, "invalid_field", "record"),
        json_case("deadline_ms zero", js(deadline_ms=0), 422, "invalid_field", "deadline_ms"),
        json_case("deadline_ms as a string", js(deadline_ms="50"), 422, "invalid_field", "deadline_ms"),
        json_case("deadline_ms over an hour", js(deadline_ms=3_600_001), 422, "invalid_field", "deadline_ms"),
        json_case("deadline_ms as a bool", js(deadline_ms=True), 422, "invalid_field", "deadline_ms"),
        json_case("ego as a list", js(ego=[1, 2]), 422, "invalid_field", "ego"),
        json_case("ego steer out of range", js(ego={"steer": 2.0}), 422, "invalid_field", "ego.steer"),
        json_case("ego yaw nan", js(ego={"yaw": float("nan")}), 422, "invalid_field", "ego.yaw"),
        json_case("ego x as a bool", js(ego={"x": False}), 422, "invalid_field", "ego.x"),
        json_case("ego acceleration_xyz of two numbers", js(ego={"acceleration_xyz": [1.0, 2.0]}), 422,
                  "missing_field", "ego.acceleration_xyz.2"),
        json_case("ego acceleration_xyz with a string", js(ego={"acceleration_xyz": [1.0, "2", 0.0]}), 422,
                  "invalid_field", "ego.acceleration_xyz.1"),
        json_case("stream with a bad speed", js(speed="fast"), 422, "invalid_field", "speed",
                  path="/v1/act?stream=true"),
        # ---- msgpack framing
        case("malformed msgpack", b"\xc1\x00\xff", 400, "malformed_msgpack", None),
        case("empty msgpack body", b"", 400, "malformed_msgpack", None),
        case("truncated msgpack", mp()[:40], 400, "malformed_msgpack", None),
        case("bytes after the msgpack map", mp() + b"\x00", 400, "malformed_msgpack", None),
        case("json body labelled msgpack", js(), 400, "malformed_msgpack", None),
        case("deeply nested msgpack", b"\x91" * 100_000 + b"\xc0", 400, "malformed_msgpack", None),
        case("msgpack key not utf-8", bytes([0x80 | (len(small) + 1)]) + mp()[1:] + bad_key, 400,
             "malformed_msgpack", None),
        case("msgpack string not utf-8", bytes([0x80 | (len(small) + 1)]) + mp()[1:] + b"\xa4note" + bad_str, 400,
             "malformed_msgpack", None),
        case("ego key not utf-8", mp(ego={b"\xff": 1.0}), 400, "malformed_msgpack", "ego"),
        case("msgpack array", P.packb([1, 2, 3]), 422, "invalid_field", None),
        case("msgpack nil", P.packb(None), 422, "invalid_field", None),
        # ---- msgpack image
        case("image ext type", mp(image=msgpack.ExtType(5, b"\x00" * 8)), 422, "invalid_image", "image"),
        case("image float dtype", mp(image=image[:64, :64].astype(np.float32)), 422, "invalid_image", "image"),
        case("image 2-d", mp(image=image[:64, :64, 0]), 422, "invalid_image", "image"),
        case("image rgba", mp(image=np.zeros((8, 8, 4), np.uint8)), 422, "invalid_image", "image"),
        case("image of zero rows", mp(image=np.zeros((0, 8, 3), np.uint8)), 422, "invalid_image", "image"),
        case("image 9000 px wide", mp(image=np.zeros((1, 9000, 3), np.uint8)), 422, "invalid_image", "image"),
        case("image bool dtype", mp(image=np.zeros((8, 8, 3), bool)), 422, "invalid_image", "image"),
        case("image object dtype", mp(image=nd(b"\x80\x04N.", "|O", [1])), 422, "invalid_field", "image"),
        case("image data too short", mp(image=nd(b"\x00" * 10, "|u1", [8, 8, 3])), 422, "invalid_field", "image"),
        case("image negative shape", mp(image=nd(b"", "|u1", [-1, 8, 3])), 422, "invalid_field", "image"),
        case("image dtype not a dtype", mp(image=nd(b"", "not-a-dtype", [0])), 422, "invalid_field", "image"),
        case("image dtype as a number", mp(image=nd(b"", 5, [0])), 422, "invalid_field", "image"),
        case("image shape as a string", mp(image=nd(b"\x00" * 6, "|u1", "123")), 422, "invalid_field", "image"),
        case("image shape with a float", mp(image=nd(b"\x00" * 12, "|u1", [2.5, 2, 3])), 422, "invalid_field",
             "image"),
        case("image dtype of zero size", mp(image=nd(b"", "|S0", [8, 8, 3])), 422, "invalid_field", "image"),
        case("image sub-array dtype", mp(image=nd(b"\x00" * 3, "(3,)u1", [1, 1])), 422, "invalid_field", "image"),
        case("image bytes are a gif", mp(image=gif), 422, "invalid_image", "image"),
        case("image png magic only", mp(image=_PNG_MAGIC), 422, "invalid_image", "image"),
        case("image jpeg magic and garbage", mp(image=b"\xff\xd8\xffnot really a jpeg"), 422, "invalid_image",
             "image"),
        case("image png truncated", mp(image=good_png[:60]), 422, "invalid_image", "image"),
        case("image png of corrupt pixels", mp(image=png_declaring(32, 32, b"\x78\x9c garbage")), 422,
             "invalid_image", "image"),
        # Pillow raises a ValueError of its own for this one: it reached the client without a field
        case("image png text-chunk bomb", mp(image=text_chunk_bomb()), 422, "invalid_image", "image"),
        case("image png of zero size", mp(image=png_declaring(0, 0)), 422, "invalid_image", "image"),
        case("image png 9000 px wide", mp(image=png_declaring(9000, 1)), 422, "invalid_image", "image"),
        case("image png over the pixel cap", mp(image=png_declaring(5000, 5000)), 413, "image_too_large", "image"),
        case("image jpeg over the pixel cap", mp(image=jpeg_declaring(8192, 8192)), 413, "image_too_large",
             "image"),
        case("image png declaring 10^10 pixels", mp(image=png_declaring(100_000, 100_000)), 413, "image_too_large",
             "image"),
        case("stream with an image that does not decode", mp(image=good_png[:60]), 422, "invalid_image", "image",
             path="/v1/act?stream=true"),
        # ---- msgpack scalars and arrays in the other fields
        case("speed nan", mp(speed=float("nan")), 422, "invalid_field", "speed"),
        case("speed -inf", mp(speed=float("-inf")), 422, "invalid_field", "speed"),
        case("speed as bytes", mp(speed=b"4.0"), 422, "invalid_field", "speed"),
        case("speed numpy bool", mp(speed=np.bool_(True)), 422, "invalid_field", "speed"),
        case("speed one-element array", mp(speed=np.array([4.0])), 422, "invalid_field", "speed"),
        case("speed scalar of object dtype", mp(speed=scalar(1, "|O")), 422, "invalid_field", "speed"),
        case("speed int8 scalar of 1000", mp(speed=scalar(1000, "|i1")), 422, "invalid_field", "speed"),
        case("speed timestamp ext", mp(speed=msgpack.Timestamp(0)), 422, "invalid_field", "speed"),
        case("target points unicode array", mp(target_points=np.array([["1", "2"], ["3", "4"]])), 422,
             "invalid_field", "target_points"),
        case("target points nan array", mp(target_points=np.array([[1.0, np.nan], [2.0, 0.0]], np.float32)), 422,
             "invalid_field", "target_points"),
        case("target points shape (3, 2)", mp(target_points=np.zeros((3, 2), np.float32)), 422, "invalid_field",
             "target_points"),
        case("target points bool array", mp(target_points=np.zeros((2, 2), bool)), 422, "invalid_field",
             "target_points"),
        case("target points complex", mp(target_points=nd(tp_float.astype(np.complex64).tobytes(), "<c8", [2, 2])),
             422, "invalid_field", "target_points"),
        case("target points datetime array", mp(target_points=np.zeros((2, 2), "datetime64[s]")), 422,
             "invalid_field", "target_points"),
        case("target points as bytes", mp(target_points=tp_float.tobytes()), 422, "invalid_field", "target_points"),
        case("target points 0-d array", mp(target_points=np.float32(3.0)), 422, "invalid_field", "target_points"),
        # `mode in MODES` compares an array elementwise and its truth value raises: this was a 500
        case("mode as an array", mp(mode=np.array([1.0, 2.0])), 422, "unknown_mode", "mode"),
        case("mode as a map", mp(mode={"gate": True}), 422, "unknown_mode", "mode"),
        case("mode malformed ndarray", mp(mode=nd(b"", "|O", [0])), 422, "invalid_field", "mode"),
        case("ego with a malformed ndarray", mp(ego={"speed": nd(b"", "|u1", [3])}), 422, "invalid_field",
             "ego.speed"),
        case("ego speed as a string", mp(ego={"speed": "5"}), 422, "invalid_field", "ego.speed"),
        case("route_id as bytes", mp(route_id=b"r"), 422, "invalid_field", "route_id"),
        case("route_id as an array", mp(route_id=np.zeros(3)), 422, "invalid_field", "route_id"),
        case("frame as a float", mp(frame=2.5), 422, "invalid_field", "frame"),
        case("frame as an array", mp(frame=np.arange(3)), 422, "invalid_field", "frame"),
        case("seed as a bool", mp(seed=False), 422, "invalid_field", "seed"),
        case("deadline_ms nan", mp(deadline_ms=float("nan")), 422, "invalid_field", "deadline_ms"),
        case("malformed ndarray under an unknown key", mp(extra=nd(b"", "|O", [0])), 422, "invalid_field", None),
    ]


# ---------------------------------------------------------------- WebSocket


def ws_cases(image: np.ndarray) -> list[tuple[str, bytes | str, str, str | None]]:
    """(name, message, error kind, field) for the in-band errors of /v1/ws; each one's status is a 4xx."""
    small = P.observation_to_wire(image[:64, :64], 4.0, TARGET_POINTS, mode="direct")

    def mp(**over: Any) -> bytes:
        return P.packb({k: v for k, v in (small | over).items() if v is not ...})

    bad_key = msgpack.packb({b"\xff\xfe": 1}, use_bin_type=True)[1:]
    return [
        ("malformed msgpack", b"\xc1\x00\xff", "malformed_msgpack", None),
        ("empty binary message", b"", "malformed_msgpack", None),
        ("text frame", json.dumps({"speed": 1.0}), "malformed_msgpack", None),
        ("text frame not json", "hello", "malformed_msgpack", None),
        ("deeply nested msgpack", b"\x91" * 100_000 + b"\xc0", "malformed_msgpack", None),
        ("key not utf-8", bytes([0x80 | (len(small) + 1)]) + mp()[1:] + bad_key, "malformed_msgpack", None),
        ("not a map", P.packb([1, 2, 3]), "invalid_field", None),
        ("image bytes do not decode", mp(image=b"\xff\xd8\xffnot really a jpeg"), "invalid_image", "image"),
        ("image png of corrupt pixels", mp(image=png_declaring(32, 32, b"\x78\x9c garbage")), "invalid_image",
         "image"),
        ("image over the pixel cap", mp(image=jpeg_declaring(8192, 8192)), "image_too_large", "image"),
        ("image float dtype", mp(image=image[:64, :64].astype(np.float64)), "invalid_image", "image"),
        ("image wrong shape", mp(image=image[:64, :64, :1]), "invalid_image", "image"),
        ("object dtype", mp(image={"__ndarray__": True, "data": b"\x80\x04N.", "dtype": "|O", "shape": [1]}),
         "invalid_field", "image"),
        ("speed nan", mp(speed=float("nan")), "invalid_field", "speed"),
        ("speed inf", mp(speed=float("-inf")), "invalid_field", "speed"),
        ("speed int8 scalar of 1000", mp(speed={"__npgeneric__": True, "data": 1000, "dtype": "|i1"}),
         "invalid_field", "speed"),
        ("target points inf", mp(target_points=[[1.0, 0.0], [float("inf"), 0.0]]), "invalid_field",
         "target_points"),
        ("target points shape", mp(target_points=[1.0, 2.0]), "invalid_field", "target_points"),
        ("target points beyond float32", mp(target_points=np.array([[1e300, 0.0], [14.0, 1.0]])), "invalid_field",
         "target_points"),
        ("missing target points", mp(target_points=...), "missing_field", "target_points"),
        ("unknown mode", mp(mode="loud"), "unknown_mode", "mode"),
        ("mode as an array", mp(mode=np.array([1.0, 2.0])), "unknown_mode", "mode"),
        ("record without --record", mp(record=True), "invalid_field", "record"),
        ("deadline_ms zero", mp(deadline_ms=0.0), "invalid_field", "deadline_ms"),
    ]
