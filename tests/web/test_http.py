"""HTTP endpoints: upload, health, readiness, metrics, OpenAPI."""

from __future__ import annotations

import base64
import json
import struct

import cv2
import pytest
from fastapi.testclient import TestClient

from service.fap.fba import decode

from .conftest import clip_path


def _lines(resp) -> list[dict]:
    return [json.loads(x) for x in resp.text.splitlines() if x]


def test_health_ready_metrics_openapi(app_factory, jpegs):
    with TestClient(app_factory()) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        r = c.get("/readyz")
        assert r.status_code == 200 and r.json()["ready"]
        with c.websocket_connect("/v1/track") as ws:
            ws.send_text(json.dumps({"type": "hello", "frame": {"encoding": "jpeg"}}))
            ws.receive_json()
            ws.receive_bytes()
            from service.web.protocol import pack_frame

            ws.send_bytes(pack_frame(0, 0, jpegs[0]))
            ws.receive_json()
            text = c.get("/metrics").text
            assert "facetrack_sessions_active 1.0" in text
        text = c.get("/metrics").text
        for name in ("facetrack_frames_total", "facetrack_frames_dropped_total",
                     "facetrack_reinitialisations_total", "facetrack_frame_latency_seconds_bucket",
                     "facetrack_track_seconds_bucket", "facetrack_sessions_total"):  # fmt: skip
            assert name in text
        assert "/v1/track/file" in c.get("/openapi.json").json()["paths"]


def test_upload_video_gives_track_and_fba(app_factory):
    path = clip_path()
    if not path.exists():
        pytest.skip("clip missing")
    with TestClient(app_factory()) as c, path.open("rb") as f:
        r = c.post("/v1/track/file", files={"files": ("clip.mp4", f, "video/mp4")},
                   data={"options": json.dumps({"max_frames": 12})})  # fmt: skip
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/x-ndjson")
    lines = _lines(r)
    assert lines[0] == {"type": "progress", "n_done": 0, "n_total": 12}
    frames = [x for x in lines if x["type"] == "frame"]
    assert [x["seq"] for x in frames] == list(range(12))
    done = lines[-1]
    assert done["type"] == "done" and done["n_frames"] == 12 and done["fps"] == 25.0
    assert len(decode(base64.b64decode(done["fba_base64"]))) == 12


def test_upload_runs_in_a_compute_process_like_in_a_thread(app_factory, clip_frames):
    """With the default host the upload's decoding and tracking run in a compute process (not
    beside the event loop); results are those of the thread host, bad images included."""
    files = [("files", (f"{i}.jpg", cv2.imencode(".jpg", im)[1].tobytes(), "image/jpeg"))
             for i, im in enumerate(clip_frames[:4])]  # fmt: skip
    files.insert(2, ("files", ("bad.png", b"\x89PNG\r\n\x1a\n-broken", "image/png")))
    opts = {"fps": 10, "points": True}

    def run(**kw):
        app = app_factory(**kw)
        with TestClient(app) as c:
            r = c.post("/v1/track/file", files=files, data={"options": json.dumps(opts)})
            if kw.get("compute") == "process":  # the upload was counted and released there
                host = app.state.host
                assert sum(ch.n_sessions for ch in [*host.children, host.detector]) == 0
        out = [x for x in _lines(r) if x["type"] != "progress"]
        for x in out:
            x.pop("track_ms", None)
            x.pop("ms", None)
        return out

    got = run(compute="process", compute_processes=1)
    assert [x["type"] for x in got] == ["frame", "frame", "error", "frame", "frame", "done"]
    assert len(got[0]["points"]) == 113
    assert got == run(compute="thread")


def test_upload_images_with_one_bad_image(app_factory, clip_frames):
    files = [("files", (f"{i}.jpg", cv2.imencode(".jpg", im)[1].tobytes(), "image/jpeg"))
             for i, im in enumerate(clip_frames[:3])]  # fmt: skip
    files.insert(1, ("files", ("bad.jpg", b"\xff\xd8garbage", "image/jpeg")))
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files=files, data={"options": json.dumps({"fps": 10})})
    lines = _lines(r)
    assert [x["type"] for x in lines if x["type"] in ("frame", "error")] == [
        "frame", "error", "frame", "frame"]  # fmt: skip
    assert lines[-1]["n_frames"] == 3 or lines[-1]["n_frames"] == 4


def test_upload_limits_and_keys(app_factory):
    with TestClient(app_factory(max_upload_bytes=1000)) as c:
        r = c.post("/v1/track/file", files={"files": ("a.jpg", b"\x00" * 5000, "image/jpeg")})
        assert r.status_code == 413
    with TestClient(app_factory(api_keys=frozenset({"s3cret"}))) as c:
        r = c.post("/v1/track/file", files={"files": ("a.jpg", b"\xff\xd8", "image/jpeg")})
        assert r.status_code == 401
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", data={"options": "{}"})
        assert r.status_code == 422
        r = c.post("/v1/track/file", files={"files": ("a.bin", b"not a video", "x/y")})
        assert _lines(r)[-1]["code"] == "bad_upload"


def test_upload_landmarks_option_adds_the_68_ibug_points(app_factory, clip_frames):
    files = [("files", (f"{i}.jpg", cv2.imencode(".jpg", im)[1].tobytes(), "image/jpeg"))
             for i, im in enumerate(clip_frames[:3])]  # fmt: skip
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files=files,
                   data={"options": json.dumps({"fps": 10, "landmarks": True})})  # fmt: skip
        plain = c.post("/v1/track/file", files=files, data={"options": json.dumps({"fps": 10})})
    frames = [x for x in _lines(r) if x["type"] == "frame"]
    assert len(frames) == 3
    tracked = [x for x in frames if x["status"] == "tracking"]
    assert tracked
    for x in tracked:
        assert len(x["landmarks"]) == 68 and all(len(p) == 2 for p in x["landmarks"])
        assert "points" not in x and "landmarks68" not in x
    assert all("landmarks" not in x for x in _lines(plain) if x["type"] == "frame")


def test_upload_still_headers_are_checked_before_decoding(app_factory, clip_frames):
    """A BMP/PNM/TIFF claiming more than max_pixels is refused from its header (the same code
    as the WebSocket's), a readable one is tracked, an unreadable one is undecodable."""
    good = cv2.imencode(".bmp", clip_frames[0])[1].tobytes()
    huge_bmp = b"BM" + bytes(16) + struct.pack("<ii", 30000, 30000) + bytes(64)
    huge_tif = b"II*\x00" + struct.pack("<IH", 8, 2) + struct.pack("<HHII", 256, 4, 1, 30000) \
        + struct.pack("<HHII", 257, 4, 1, 30000) + bytes(4)
    files = [("files", ("a.bmp", good, "image/bmp")), ("files", ("b.bmp", huge_bmp, "image/bmp")),
             ("files", ("c.tif", huge_tif, "image/tiff")),
             ("files", ("d.pgm", b"P5 garbage", "image/x-portable-graymap"))]  # fmt: skip
    with TestClient(app_factory()) as c:
        r = c.post("/v1/track/file", files=files, data={"options": json.dumps({"fps": 10})})
    got = [(x["type"], x.get("code")) for x in _lines(r) if x["type"] in ("frame", "error")]
    assert got == [("frame", None), ("error", "too_many_pixels"), ("error", "too_many_pixels"),
                   ("error", "undecodable")]  # fmt: skip
