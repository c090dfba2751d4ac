"""/v1/ws in process: openpi's metadata-then-msgpack protocol, replies in order."""

from __future__ import annotations

from bluevla.clients import protocol as P

from serve_support import msgpack_body


def test_metadata_on_connect_matches_info(client):
    info = client.get("/v1/info").json()
    with client.websocket_connect("/v1/ws") as ws:
        meta = P.unpackb(ws.receive_bytes())
    meta = P.ServerMetadata(**meta)  # every documented key is there, typed
    assert meta.backbone == info["backbone"] == "tiny" and meta.image_size == [512, 1024]
    assert meta.camera_view == info["camera_view"] == "world"  # tiny's config: highway-env's own render
    assert meta.gate_sha256 == info["gate_sha256"] and len(meta.gate_sha256) == 64
    assert meta.threshold == info["threshold"] and meta.protocol_version == P.PROTOCOL_VERSION


def test_pipelined_observations_are_answered_in_order(client, frame):
    modes = ["direct", "language", "direct", "gate"]
    with client.websocket_connect("/v1/ws") as ws:
        ws.receive_bytes()
        for i, mode in enumerate(modes):  # all sent before any reply is read
            ws.send_bytes(msgpack_body(frame, mode, frame=i, route_id="r"))
        replies = [P.parse_result(P.unpackb(ws.receive_bytes())) for _ in modes]
    assert [r.frame for r in replies] == [0, 1, 2, 3]
    assert [r.mode for r in replies] == modes and replies[1].language and not replies[0].language
    assert len({r.request_id for r in replies}) == 4
