"""The wire protocol: openpi-compatible msgpack-numpy both ways, JSON images, errors that name the field."""

from __future__ import annotations

import io
import json

import msgpack
import numpy as np
import pytest

from bluevla.clients import protocol as P

RNG = np.random.default_rng(0)
IMAGE = RNG.integers(0, 256, (64, 128, 3), dtype=np.uint8)
POINTS = np.array([[5.0, 0.0], [10.0, 1.5]], np.float32)


def _good(**over):
    body = {"image": IMAGE, "speed": 3.0, "target_points": POINTS}
    body.update(over)
    return body


def test_msgpack_round_trip_with_openpi_codec():
    openpi = pytest.importorskip("openpi_client.msgpack_numpy")
    # openpi encodes (numpy scalar speed too) → we decode
    obs = P.parse_observation(P.unpackb(openpi.packb(_good(speed=np.float32(2.5))), strict=False))
    assert np.array_equal(obs.image, IMAGE) and obs.speed == 2.5 and obs.target_points.dtype == np.float32
    # we encode → openpi decodes
    back = openpi.unpackb(P.packb({"route": np.arange(40, dtype=np.float32).reshape(20, 2), "p": np.float64(0.25)}))
    assert back["route"].shape == (20, 2) and back["route"][19, 1] == 39.0 and back["p"] == 0.25


def test_json_png_image_round_trips_pixel_exact():
    from PIL import Image

    body = json.dumps(P.observation_to_wire(IMAGE, 1.0, POINTS, binary=False, route_id="r7", frame=2))
    obs = P.parse_observation(P.loads_json(body), from_json=True)
    assert obs.route_id == "r7" and obs.frame == 2
    assert np.array_equal(np.asarray(Image.open(io.BytesIO(obs.image))), IMAGE)


@pytest.mark.parametrize(
    ("body", "kind", "field"),
    [
        ({"speed": 1.0, "target_points": POINTS}, "missing_field", "image"),
        (_good(speed=None), "missing_field", "speed"),
        (_good(speed=float("nan")), "invalid_field", "speed"),
        (_good(speed=float("inf")), "invalid_field", "speed"),
        (_good(target_points=[[1.0, float("nan")], [2.0, 0.0]]), "invalid_field", "target_points"),
        (_good(target_points=[[1.0, 2.0]]), "invalid_field", "target_points"),
        (_good(image=IMAGE.astype(np.float32)), "invalid_image", "image"),
        (_good(image=IMAGE[:, :, :2]), "invalid_image", "image"),
        (_good(image=b"not an image"), "invalid_image", "image"),
        (_good(mode="sometimes"), "unknown_mode", "mode"),
        (_good(ego={"x": float("inf")}), "invalid_field", "ego.x"),
    ],
)
def test_bad_observation_names_the_field(body, kind, field):
    with pytest.raises(P.ProtocolError) as info:
        P.parse_observation(P.unpackb(P.packb(body), strict=False))
    assert (info.value.kind, info.value.field) == (kind, field)
    assert str(info.value).startswith(f"{field}:")


def test_malformed_arrays_and_bodies_are_refused_without_pickle():
    short = msgpack.packb({"image": {"__ndarray__": True, "data": b"12", "dtype": "|u1", "shape": [2, 2, 3]},
                           "speed": 1.0, "target_points": POINTS.tolist()})
    with pytest.raises(P.ProtocolError, match="image: ndarray data is 2 bytes"):
        P.parse_observation(P.unpackb(short, strict=False))
    objects = msgpack.packb({"__ndarray__": True, "data": b"\x80\x04N.", "dtype": "|O", "shape": [1]})
    with pytest.raises(P.ProtocolError, match="not allowed"):
        P.unpackb(objects)
    with pytest.raises(ValueError):
        P.packb(np.array([object()], dtype=object))
    with pytest.raises(P.ProtocolError) as info:
        P.unpackb(b"\xc1\x00")
    assert info.value.kind == "malformed_msgpack" and info.value.status == 400
    with pytest.raises(P.ProtocolError, match="not valid JSON"):
        P.loads_json(b"{not json")
    with pytest.raises(P.ProtocolError, match="image: not valid base64"):
        P.parse_observation({"image": "@@@", "speed": 1.0, "target_points": POINTS.tolist()}, from_json=True)


def test_result_round_trips_through_both_encodings():
    from types import SimpleNamespace

    d = SimpleNamespace(route=np.ones((20, 2), np.float32), speed_wps=np.zeros((10, 2), np.float32), text=None,
                        gate_prob=0.7, language=True, mode="gate", generated_tokens=4)
    for binary in (True, False):
        wire = P.result_to_wire(d, "req-1", binary=binary, server_timing={"prefill_ms": 3.0, "total_ms": 9.0})
        raw = P.unpackb(P.packb(wire)) if binary else json.loads(json.dumps(wire))
        result = P.parse_result(raw)
        assert result.route.shape == (20, 2) and result.language and result.branch == "language"
        assert result.server_timing == {"prefill_ms": 3.0, "total_ms": 9.0} and result.text == ""
    with pytest.raises(P.ProtocolError, match="speed: bad"):
        P.parse_result(P.error_to_wire("invalid_field", "speed: bad", field="speed", status=422))
