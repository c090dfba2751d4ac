"""A real `bluevla serve` process on a free loopback port, driven by httpx, a raw websocket client and openpi's
own WebsocketClientPolicy; /metrics parsed as Prometheus text and compared with the traffic sent."""

from __future__ import annotations

import json
import signal
import subprocess
import time

import httpx
import numpy as np
import pytest
import websockets.sync.client

from bluevla.clients import protocol as P

from bad_inputs import http_cases, ws_cases
from serve_support import (
    BLUEVLA,
    JSON,
    MSGPACK,
    TARGET_POINTS,
    camera_frame,
    json_body,
    metric_types,
    msgpack_body,
    scrape,
    serve_process,
    value,
)

FRAME = camera_frame(1)
LIMIT = 4 * 1024 * 1024


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    """(base URL, readiness statuses seen while starting, process). Settings come from flags and BLUEVLA_*."""
    log = tmp_path_factory.mktemp("serve") / "serve.log"
    env = {"BLUEVLA_QUEUE_SIZE": "3", "BLUEVLA_MAX_BODY_BYTES": str(LIMIT)}
    # tiny, not the default: these tests need its slow 100-token language frames (the default is tested in
    # tests/service/test_settings.py and test_base_install.py)
    args = ["serve", "--backbone", "tiny", "--log-level", "warning"]
    with serve_process(args, log, env=env, ready_timeout_s=240) as (base, proc, seen):
        yield base, seen, proc


@pytest.fixture()
def http(server):
    with httpx.Client(base_url=server[0], timeout=60) as c:
        yield c


def _ws_url(server) -> str:
    return server[0].replace("http://", "ws://") + "/v1/ws"


def test_readyz_is_503_until_warm_and_settings_come_from_env_and_flags(server, http):
    _, seen, _ = server
    assert 503 in seen and seen[-1] == 200 and seen.index(503) < len(seen) - 1
    assert http.get("/healthz").json() == {"status": "ok"}
    info = http.get("/v1/info").json()
    assert info["backbone"] == "tiny" and info["service"]["queue_size"] == 3
    assert info["service"]["max_body_bytes"] == LIMIT and len(info["gate_sha256"]) == 64


def test_json_msgpack_and_sse_over_http(http):
    reply = http.post("/v1/act", content=json_body(FRAME, "gate", route_id="e2e", frame=4), headers=JSON).json()
    assert np.asarray(reply["route"]).shape == (20, 2) and reply["frame"] == 4
    binary = http.post("/v1/act", content=msgpack_body(FRAME, "direct"), headers=MSGPACK)
    assert binary.headers["content-type"] == "application/msgpack"
    assert P.unpackb(binary.content)["speed_wps"].dtype == np.float32
    events, arrival, pieces = [], [], []
    with http.stream("POST", "/v1/act", params={"stream": "true"}, content=msgpack_body(FRAME, "language"),
                     headers=MSGPACK) as r:
        assert r.headers["content-type"].startswith("text/event-stream")
        for line in r.iter_lines():
            if line.startswith("event: "):
                events.append(line[7:])
                arrival.append(time.monotonic())
            elif line.startswith("data: ") and events[-1] == "text":
                pieces.append(json.loads(line[6:])["piece"])
            elif line.startswith("data: ") and events[-1] == "action":
                action = json.loads(line[6:])
    assert events[0] == "gate" and events[-1] == "action" and set(events[1:-1]) == {"text"}
    assert "".join(pieces) == action["text"] and 0 < len(pieces) <= action["generated_tokens"]
    assert arrival[-1] - arrival[0] > 0  # the gate came before generation finished, not with the action


def test_every_bad_http_request_is_refused_and_the_next_is_served(http):
    """Against a real process. Each refusal is followed by a liveness check, and every 8th (and the last) by a
    good frame through the model (tests/service/test_errors.py serves a frame after every single kind in process)."""
    cases = [c for c in http_cases(FRAME, LIMIT) if c.wire]
    for i, case in enumerate(cases):
        body = iter(case.body) if isinstance(case.body, list) else case.body
        r = http.request(case.method, case.path, content=body, headers=case.headers)
        assert r.status_code == case.status, (case.name, r.text)
        assert (r.json()["error"]["kind"], r.json()["error"]["field"]) == (case.kind, case.field), case.name
        assert http.get("/readyz").status_code == 200, case.name
        if i % 8 == 7 or i == len(cases) - 1:
            assert http.post("/v1/act", content=msgpack_body(FRAME), headers=MSGPACK).status_code == 200, case.name
    assert value(scrape(http.get("/metrics").text), "bluevla_errors_total", kind="internal") == 0


def test_openpi_websocket_client_works_unchanged(server):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    policy = WebsocketClientPolicy(host=_ws_url(server))
    meta = policy.get_server_metadata()
    assert meta["backbone"] == "tiny" and meta["image_size"] == [512, 1024] and "gate_sha256" in meta
    obs = {"image": FRAME, "speed": 3.0, "target_points": np.asarray(TARGET_POINTS, np.float32), "mode": "direct"}
    first = policy.infer(obs)
    assert first["route"].shape == (20, 2) and first["language"] is False
    with pytest.raises(RuntimeError, match="target_points"):  # in-band error: openpi raises on a text frame
        policy.infer(obs | {"target_points": np.full((2, 2), np.nan, np.float32)})
    again = policy.infer(obs | {"mode": "language"})  # same session goes on
    assert again["language"] is True and again["generated_tokens"] > 0


def test_raw_websocket_in_band_errors_and_order(server):
    with websockets.sync.client.connect(_ws_url(server), max_size=None) as ws:
        assert P.unpackb(ws.recv())["protocol_version"] == P.PROTOCOL_VERSION
        for name, message, kind, field in ws_cases(FRAME):
            ws.send(message)
            error = json.loads(ws.recv())["error"]
            assert (error["kind"], error["field"]) == (kind, field), name
        for i in range(3):
            ws.send(msgpack_body(FRAME, "direct", frame=i))
        assert [P.unpackb(ws.recv())["frame"] for _ in range(3)] == [0, 1, 2]


def test_a_foreign_origin_cannot_open_the_websocket(server):
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as refused:
        websockets.sync.client.connect(_ws_url(server), origin="http://evil.example")
    assert refused.value.response.status_code == 403


def _wait_metric(http, name: str, at_least: float, timeout_s: float = 15.0, **labels) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        samples = scrape(http.get("/metrics").text)
        if value(samples, name, **labels) >= at_least or time.monotonic() > deadline:
            return samples
        time.sleep(0.05)


def test_client_disconnects_cancel_work_and_are_counted(server, http):
    before = value(scrape(http.get("/metrics").text), "bluevla_client_disconnects_total")
    with pytest.raises(httpx.ReadTimeout):  # plain request: the client gives up while language is generated
        httpx.post(server[0] + "/v1/act", content=msgpack_body(FRAME, "language"), headers=MSGPACK, timeout=0.3)
    with httpx.stream("POST", server[0] + "/v1/act?stream=true", content=msgpack_body(FRAME, "language"),
                      headers=MSGPACK, timeout=30) as r:
        for line in r.iter_lines():  # leave after the gate's decision
            if line.startswith("event: gate"):
                break
    with websockets.sync.client.connect(_ws_url(server), max_size=None) as ws:
        ws.recv()
        ws.send(msgpack_body(FRAME, "language"))
    samples = _wait_metric(http, "bluevla_client_disconnects_total", before + 3)
    assert value(samples, "bluevla_client_disconnects_total") == before + 3
    assert http.post("/v1/act", content=msgpack_body(FRAME), headers=MSGPACK).status_code == 200
    samples = _wait_metric(http, "bluevla_requests_running", 0)
    assert value(samples, "bluevla_requests_running") == 0 and value(samples, "bluevla_requests_waiting") == 0


def test_metrics_after_traffic_match_the_replies(server, http):
    before = scrape(http.get("/metrics").text)
    replies = [P.unpackb(http.post("/v1/act", content=msgpack_body(FRAME, m), headers=MSGPACK).content)
               for m in ("language", "gate", "direct")]
    with websockets.sync.client.connect(_ws_url(server), max_size=None) as ws:
        ws.recv()
        for mode in ("language", "direct"):
            ws.send(msgpack_body(FRAME, mode))
            replies.append(P.unpackb(ws.recv()))
        ws.send(b"\x93garbage")
        ws.recv()
    http.post("/v1/act", content=b"[1, 2", headers=JSON)
    http.post("/v1/act", content=b"{}", headers={"content-type": "image/png"})
    text = http.get("/metrics").text
    after = scrape(text)

    def delta(name, **labels):
        return value(after, name, **labels) - value(before, name, **labels)

    spoke = sum(r["language"] for r in replies)
    assert delta("bluevla_frames_total", branch="language") == spoke
    assert delta("bluevla_frames_total", branch="direct") == len(replies) - spoke
    assert delta("bluevla_generated_tokens_total") == sum(r["generated_tokens"] for r in replies)
    assert delta("bluevla_request_duration_seconds_count", branch="language") == spoke
    assert delta("bluevla_errors_total", kind="malformed_json") == 1
    assert delta("bluevla_errors_total", kind="malformed_msgpack") == 1
    assert delta("bluevla_requests_rejected_total", reason="unsupported_media_type") == 1
    types = metric_types(text)
    assert types["bluevla_request_duration_seconds"] == "histogram" and types["bluevla_fps"] == "gauge"
    assert types["bluevla_frames"] == "counter" and value(after, "bluevla_fps") > 0
    info = http.get("/v1/info").json()
    assert value(after, "bluevla_model_info", preset="tiny", gate_sha256=info["gate_sha256"],
                 threshold=repr(info["threshold"])) == 1


def test_sigterm_stops_the_server_cleanly(server):
    _, _, proc = server
    proc.send_signal(signal.SIGTERM)
    # an idle server drains at once, then uvicorn shuts down (lifespan exit: worker joined, recorder closed)
    assert proc.wait(30) == 0


def test_serve_refuses_a_missing_gate_file_with_one_line(tmp_path):
    r = subprocess.run([str(BLUEVLA), "serve", "--gate", str(tmp_path / "nope.onnx")], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 2 and "--gate" in r.stderr and "nope.onnx" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
