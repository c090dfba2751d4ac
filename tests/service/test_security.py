"""The optional API key (Bearer and openpi's Api-Key scheme, HTTP and WebSocket), the WebSocket Origin
allow-list, and /v1/info without local paths."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse

from bluevla.clients import protocol as P
from bluevla.service.app import create_app
from bluevla.service.settings import Settings

from serve_support import MSGPACK, msgpack_body, wait_ready

KEY = "k3y-for-tests"


@pytest.fixture(scope="module")
def guarded(tiny_policy, tmp_path_factory):
    settings = Settings(api_key=KEY, protect_metrics=True, allowed_origins=["https://ok.example"],
                        record=tmp_path_factory.mktemp("features"))
    with TestClient(create_app(settings, tiny_policy)) as c:
        wait_ready(c)
        yield c


@pytest.mark.parametrize("header", [None, "Bearer wrong", f"Basic {KEY}", "Bearer", f"bearer {KEY}x"])
def test_v1_routes_and_protected_metrics_need_the_key(guarded, frame, header):
    headers = {} if header is None else {"authorization": header}
    for method, path in (("GET", "/v1/info"), ("POST", "/v1/act"), ("GET", "/metrics")):
        r = guarded.request(method, path, headers=MSGPACK | headers, content=msgpack_body(frame))
        assert r.status_code == 401, (path, header)
        assert "Bearer" in r.headers["www-authenticate"] and r.json()["error"]["kind"] == "unauthorized"
    with pytest.raises(WebSocketDenialResponse) as denied, guarded.websocket_connect("/v1/ws", headers=headers):
        pass
    assert denied.value.status_code == 401


def test_the_key_is_accepted_as_bearer_and_as_openpis_api_key(guarded, frame):
    assert guarded.get("/healthz").status_code == 200 and guarded.get("/readyz").status_code == 200  # open
    for header in (f"Bearer {KEY}", f"Api-Key {KEY}"):
        r = guarded.post("/v1/act", content=msgpack_body(frame), headers=MSGPACK | {"authorization": header})
        assert r.status_code == 200, header
        assert guarded.get("/metrics", headers={"authorization": header}).status_code == 200
    with guarded.websocket_connect("/v1/ws", headers={"authorization": f"Api-Key {KEY}"}) as ws:
        assert P.unpackb(ws.receive_bytes())["backbone"] == "tiny"


def test_websocket_origin_allow_list(guarded):
    auth = {"authorization": f"Bearer {KEY}"}
    with pytest.raises(WebSocketDenialResponse) as denied, guarded.websocket_connect(
            "/v1/ws", headers=auth | {"origin": "http://evil.example"}):
        pass
    assert denied.value.status_code == 403
    with guarded.websocket_connect("/v1/ws", headers=auth | {"origin": "https://ok.example"}) as ws:
        assert P.unpackb(ws.receive_bytes())["backbone"] == "tiny"


def test_default_refuses_any_browser_origin_and_leaves_metrics_open(client):
    with pytest.raises(WebSocketDenialResponse) as denied, client.websocket_connect(
            "/v1/ws", headers={"origin": "http://localhost:3000"}):
        pass
    assert denied.value.status_code == 403
    assert client.get("/metrics").status_code == 200 and client.get("/v1/info").status_code == 200  # no key set


def test_info_says_whether_it_records_but_not_where(guarded, tmp_path_factory):
    info = guarded.get("/v1/info", headers={"authorization": f"Bearer {KEY}"}).json()
    assert info["service"]["recording"] is True and "record_dir" not in info["service"]
    assert "/" not in str(info["service"])  # no local path anywhere under service


def test_every_client_sends_the_key_given_or_from_the_environment(tiny_policy, frame, monkeypatch):
    """The bluevla clients (HTTP, WebSocket, blocking and asyncio) against a real server with --api-key."""
    import asyncio

    from bluevla.clients.http_client import AsyncHttpPolicy, HttpPolicy
    from bluevla.clients.policy_client import API_KEY_ENV, ServerError
    from bluevla.clients.ws_client import AsyncWebsocketPolicy, WebsocketPolicy

    from serve_support import Prewarmed, free_port, live_server

    settings = Settings(port=free_port(), api_key=KEY, log_level="warning")
    obs = {"image": frame, "speed": 3.0, "target_points": [[5.0, 0.0], [10.0, 0.0]], "mode": "direct"}
    monkeypatch.delenv(API_KEY_ENV, raising=False)
    with live_server(create_app(settings, Prewarmed(tiny_policy)), settings) as base:
        for no_key in (lambda: HttpPolicy(base), lambda: WebsocketPolicy(base)):
            with pytest.raises(ServerError, match=API_KEY_ENV) as refused:  # a clear error naming the remedy
                no_key()
            assert refused.value.kind == "unauthorized" and refused.value.status == 401
        for client in (HttpPolicy(base, api_key=KEY), WebsocketPolicy(base, api_key=KEY)):
            assert client.metadata["backbone"] and client.infer(obs)["branch"] == "direct"
            client.close()

        async def both():
            for opener in (AsyncHttpPolicy.open(base), AsyncWebsocketPolicy.open(base)):
                client = await opener
                try:
                    assert (await client.infer(obs))["branch"] == "direct"
                finally:
                    await client.close()

        monkeypatch.setenv(API_KEY_ENV, KEY)  # the environment variable, as the CLIs use it
        asyncio.run(both())
