"""Key protection of /metrics and the docs, and the upload's documented refusals (in-process)."""

from __future__ import annotations

import base64
import json

import cv2
import pytest
from fastapi.testclient import TestClient

from .crafted import png_bomb
from .helpers import png_header

KEY = "k3y"


def _lines(resp) -> list[dict]:
    return [json.loads(x) for x in resp.text.splitlines() if x.strip()]


@pytest.mark.parametrize("path", ["/metrics", "/docs", "/openapi.json", "/redoc"])
def test_docs_and_metrics_need_the_key_when_protected(app_factory, path):
    app = app_factory(api_keys=frozenset({KEY}), protect_docs_metrics=True)
    basic = base64.b64encode(f"anyone:{KEY}".encode()).decode()
    with TestClient(app) as c:
        r = c.get(path)
        assert r.status_code == 401
        assert r.headers["www-authenticate"].startswith("Basic")
        assert c.get(path, headers={"X-API-Key": "wrong"}).status_code == 401
        for headers in ({"X-API-Key": KEY}, {"Authorization": f"Bearer {KEY}"},
                        {"Authorization": f"Basic {basic}"}):  # fmt: skip
            assert c.get(path, headers=headers).status_code == 200, headers
        for open_path in ("/healthz", "/readyz"):
            assert c.get(open_path).status_code == 200


def test_docs_and_metrics_open_without_the_setting(app_factory):
    with TestClient(app_factory(api_keys=frozenset({KEY}))) as c:
        assert c.get("/metrics").status_code == 200
        assert c.get("/openapi.json").status_code == 200


def test_text_upload_is_bad_upload(app_factory):
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files={"files": ("notes.txt", b"hello\n" * 200, "text/plain")})
    assert r.status_code == 200
    (line,) = _lines(r)
    assert line["type"] == "error" and line["code"] == "bad_upload"


def test_upload_with_an_unusable_calibration_is_422_before_streaming(app_factory, clip_frames):
    jpg = cv2.imencode(".jpg", clip_frames[0])[1].tobytes()
    options = json.dumps({"calibration": {"shape_units": [1, 2]}})
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files={"files": ("a.jpg", jpg, "image/jpeg")},
                   data={"options": options})  # fmt: skip
    assert r.status_code == 422
    assert "calibration" in r.json()["detail"]


def test_upload_frames_get_the_websocket_codes(app_factory, clip_frames):
    jpg = cv2.imencode(".jpg", clip_frames[0])[1].tobytes()
    files = [("files", ("0.jpg", jpg, "image/jpeg")),
             ("files", ("1.png", png_header(30000, 30000), "image/png")),
             ("files", ("2.png", png_bomb(640, 480, 64 << 20), "image/png")),
             ("files", ("3.jpg", jpg[:-30], "image/jpeg"))]  # fmt: skip
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files=files)
    codes = [x.get("code") for x in _lines(r) if x["type"] in ("frame", "error")]
    assert codes == [None, "too_many_pixels", "too_complex", "undecodable"]


def test_ws_hello_with_an_unusable_calibration_closes_4000_naming_it(app_factory):
    from .helpers import hello

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/track") as ws:
        ws.send_text(hello(calibration={"shape_units": "no"}))
        msg = ws.receive_json()
    assert msg["type"] == "close" and msg["code"] == 4000
    assert "calibration" in msg["reason"]
