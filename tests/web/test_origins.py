"""FACETRACK_ALLOWED_ORIGINS: WebSocket handshakes and CORS requests from other Origins."""

from __future__ import annotations

import json

import pytest
from starlette.websockets import WebSocketDisconnect

from service.web.settings import settings_from_env

from .helpers import hello

ALLOWED = "https://app.example.com"
OTHER = "https://evil.example.net"


@pytest.fixture()
def client(app_factory):
    from fastapi.testclient import TestClient

    app = app_factory(allowed_origins=frozenset({ALLOWED, "http://localhost:3000"}))
    with TestClient(app) as c:
        yield c


@pytest.mark.parametrize("path", ["/v1/track", "/v1/rooms/r1"])
def test_websocket_from_another_origin_is_refused(client, path):
    with pytest.raises(WebSocketDisconnect) as refused:  # the handshake fails (HTTP 403)
        with client.websocket_connect(path, headers={"Origin": OTHER}):
            pass
    assert refused.value.code == 1008


@pytest.mark.parametrize(
    "headers",
    [
        {},  # the Python client sends no Origin
        {"Origin": ALLOWED},
        {"Origin": "http://localhost:3000/"},  # a trailing slash is the same origin
        {"Origin": "http://testserver"},  # the service's own page (TestClient's host)
    ],
)
def test_websocket_allowed(client, headers):
    with client.websocket_connect("/v1/track", headers=headers) as ws:
        ws.send_text(hello())
        assert ws.receive_json()["type"] == "ready"
    with client.websocket_connect("/v1/rooms/r1", headers=headers) as ws:
        ws.send_text(json.dumps({"type": "watch"}))
        assert ws.receive_json() == {"type": "room", "room": "r1", "state": "waiting"}


def test_same_host_other_port_is_another_origin(client):
    with pytest.raises(WebSocketDisconnect):
        with client.websocket_connect("/v1/track", headers={"Origin": "http://testserver:9"}):
            pass


def test_cors_simple_request(client):
    r = client.get("/healthz", headers={"Origin": ALLOWED})
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == ALLOWED
    assert "Origin" in r.headers["vary"]
    r = client.get("/healthz", headers={"Origin": OTHER})
    assert r.status_code == 403 and "not allowed" in r.json()["detail"]
    assert "access-control-allow-origin" not in r.headers
    r = client.get("/healthz")  # no Origin: untouched
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers
    r = client.get("/healthz", headers={"Origin": "http://testserver"})  # same origin
    assert r.status_code == 200 and "access-control-allow-origin" not in r.headers


def test_upload_preflight_with_api_key(client):
    pre = {
        "Origin": ALLOWED,
        "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "x-api-key, content-type",
    }
    r = client.options("/v1/track/file", headers=pre)
    assert r.status_code == 204
    assert r.headers["access-control-allow-origin"] == ALLOWED
    assert "POST" in r.headers["access-control-allow-methods"]
    allowed = {h.strip().lower() for h in r.headers["access-control-allow-headers"].split(",")}
    assert {"x-api-key", "content-type"} <= allowed
    r = client.options("/v1/track/file", headers={**pre, "Origin": OTHER})
    assert r.status_code == 403


def test_upload_from_an_allowed_page_can_read_the_result(app_factory, jpegs):
    from fastapi.testclient import TestClient

    app = app_factory(api_keys=frozenset({"k"}), allowed_origins=frozenset({ALLOWED}))
    with TestClient(app) as c:
        files = [("files", (f"{i}.jpg", j, "image/jpeg")) for i, j in enumerate(jpegs[:3])]
        r = c.post("/v1/track/file", files=files, headers={"Origin": ALLOWED, "X-API-Key": "k"})
        assert r.status_code == 200
        assert r.headers["access-control-allow-origin"] == ALLOWED
        assert json.loads(r.text.splitlines()[-1])["type"] == "done"


def test_no_setting_allows_any_origin_with_cors(app_factory):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c:
        r = c.get("/readyz", headers={"Origin": OTHER})
        assert r.headers["access-control-allow-origin"] == OTHER
        with c.websocket_connect("/v1/track", headers={"Origin": OTHER}) as ws:
            ws.send_text(hello())
            assert ws.receive_json()["type"] == "ready"


def test_setting_parses_and_rejects_paths():
    s = settings_from_env({"FACETRACK_ALLOWED_ORIGINS": " https://A.example.com/ ,http://x:1"})
    assert s.allowed_origins == {"https://a.example.com", "http://x:1"}
    with pytest.raises(ValueError, match="ALLOWED_ORIGINS"):
        settings_from_env({"FACETRACK_ALLOWED_ORIGINS": "https://a.example.com/page"})
