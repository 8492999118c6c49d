"""WebSocket protocol at unit level (Starlette TestClient, in-process)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from service.fap.fba import decode
from service.web.protocol import CloseCode, FrameFlag

from .helpers import frame, hello, jpeg_header, open_session, png_header, recv_reply

URL = "/v1/track"


def test_lossless_session_round_trip(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        ws.send_text(hello(outputs={"json": True, "fba": True, "points": True}))
        ready = ws.receive_json()
        assert ready["type"] == "ready" and ready["mode"] == "lossless" and not ready["resumed"]
        stream = ws.receive_bytes()
        for i, jpg in enumerate(jpegs[:10]):
            ws.send_bytes(frame(i, i * 40, jpg))
        replies = []
        for _ in range(10):
            msg, chunk = recv_reply(ws)
            assert msg["type"] == "frame", msg
            assert len(chunk) == msg["fba_bytes"]
            stream += chunk
            replies.append(msg)
        ws.send_text(json.dumps({"type": "end"}))
        end = ws.receive_json()
        while end["type"] == "calibration":
            end = ws.receive_json()
        assert end == {
            "type": "end",
            "n_frames": 10,
            "n_dropped": 0,
            "n_errors": 0,
            "fba_bytes": end["fba_bytes"],
        }
        stream += ws.receive_bytes()
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_text()
        assert exc.value.code == CloseCode.NORMAL
    assert [r["seq"] for r in replies] == list(range(10))
    assert [r["timestamp_ms"] for r in replies] == [i * 40 for i in range(10)]
    r = replies[-1]
    assert set(r["pose"]) == {"rx", "ry", "rz", "tx", "ty", "scale"}
    assert len(r["points"]) == 113
    assert r["resume"]["n_frames"] == 10 and r["resume"]["last_seq"] == 9
    assert replies[0]["intra"]
    frames = decode(stream)
    assert len(frames) == 10


def test_outputs_can_be_trimmed(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        ready = open_session(ws, outputs={"json": False, "fba": False})
        assert ready["fba_header_bytes"] == 0
        ws.send_bytes(frame(0, 0, jpegs[0]))
        msg, chunk = recv_reply(ws)
        assert chunk == b"" and msg["fba_bytes"] == 0
        assert "pose" not in msg and "points" not in msg and "status" in msg


def test_raw_grey_and_bgr_frames(app_factory, clip_frames):
    img = clip_frames[0]
    h, w = img.shape[:2]
    with TestClient(app_factory()) as c:
        for enc, payload in (("bgr", img.tobytes()), ("grey", img[:, :, 1].copy().tobytes())):
            with c.websocket_connect(URL) as ws:
                open_session(ws, frame={"encoding": enc, "width": w, "height": h})
                ws.send_bytes(frame(0, 0, payload))
                msg, _ = recv_reply(ws)
                assert msg["type"] == "frame", msg


def test_png_frames(app_factory, clip_frames):
    import cv2

    png = cv2.imencode(".png", clip_frames[0])[1].tobytes()
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws, frame={"encoding": "png"})
        ws.send_bytes(frame(0, 0, png))
        assert recv_reply(ws)[0]["type"] == "frame"


def test_reset_control_and_flag(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(0, 0, jpegs[0]))
        assert recv_reply(ws)[0]["type"] == "frame"
        ws.send_text(json.dumps({"type": "reset"}))
        ws.send_bytes(frame(1, 40, jpegs[1], FrameFlag.INTRA))
        msg, _ = recv_reply(ws)
        assert msg["type"] == "frame" and msg["intra"]


# ---------------------------------------------------------------- bad input matrix


def _expect_error_then_recover(ws, jpegs, code: str) -> None:
    msg, _ = recv_reply(ws)
    assert msg["type"] == "error" and msg["code"] == code, msg
    ws.send_bytes(frame(100, 10_000, jpegs[0]))
    ok, _ = recv_reply(ws)
    assert ok["type"] == "frame" and ok["seq"] == 100, ok


@pytest.mark.parametrize(
    ("payload", "code"),
    [
        (b"", "empty_message"),  # an empty message
        (b"\x00" * 7, "empty_message"),  # shorter than the frame header
    ],
)
def test_empty_or_short_message(app_factory, jpegs, payload, code):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(payload)
        _expect_error_then_recover(ws, jpegs, code)


def test_header_without_image(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(1, 0, b""))
        _expect_error_then_recover(ws, jpegs, "empty_message")


def test_truncated_jpeg(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(1, 0, jpegs[0][: len(jpegs[0]) // 2]))
        _expect_error_then_recover(ws, jpegs, "undecodable")


def test_garbage_bytes(app_factory, jpegs):
    rng = np.random.default_rng(5)
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(1, 0, rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()))
        _expect_error_then_recover(ws, jpegs, "bad_header")


def test_corrupt_jpeg_body(app_factory, jpegs):
    data = bytearray(jpegs[0])
    data[200:-2] = b"\x00" * (len(data) - 202)  # header intact, scan data destroyed
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(1, 0, bytes(data)))
        msg, _ = recv_reply(ws)
        # libjpeg may decode zeros as a flat image or refuse it: either way a reply, no crash
        assert msg["type"] in ("frame", "error")
        ws.send_bytes(frame(2, 10_000, jpegs[0]))
        assert recv_reply(ws)[0]["type"] == "frame"


def test_text_instead_of_binary(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_text("this is not a frame")
        _expect_error_then_recover(ws, jpegs, "expected_binary")


@pytest.mark.parametrize("make", [jpeg_header, png_header], ids=["jpeg", "png"])
def test_huge_image_header_refused_before_decoding(app_factory, jpegs, make):
    enc = "jpeg" if make is jpeg_header else "png"
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws, frame={"encoding": enc})
        ws.send_bytes(frame(1, 0, make(30000, 30000)))
        msg, _ = recv_reply(ws)
        assert msg["code"] == "too_many_pixels" and "30000x30000" in msg["message"]


def test_message_over_limit_closes_1009(app_factory):
    with TestClient(app_factory(max_message_bytes=100_000)) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(1, 0, b"\xff\xd8" + b"\x00" * 200_000))
        with pytest.raises(WebSocketDisconnect) as exc:
            while True:
                ws.receive_text()
        assert exc.value.code == CloseCode.MESSAGE_TOO_BIG


def test_wrong_raw_size(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws, frame={"encoding": "grey", "width": 40, "height": 30})
        ws.send_bytes(frame(1, 0, b"\x80" * (40 * 30 - 1)))
        msg, _ = recv_reply(ws)
        assert msg["code"] == "wrong_size"
        ws.send_bytes(frame(2, 40, b"\x80" * (40 * 30)))
        assert recv_reply(ws)[0]["type"] == "frame"


def test_jpeg_of_other_size_than_hello(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws, frame={"encoding": "jpeg", "width": 640, "height": 480})
        ws.send_bytes(frame(1, 0, jpegs[0]))  # 400x300
        assert recv_reply(ws)[0]["code"] == "wrong_size"


def test_timestamp_backwards(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        ws.send_bytes(frame(0, 1000, jpegs[0]))
        assert recv_reply(ws)[0]["type"] == "frame"
        ws.send_bytes(frame(1, 999, jpegs[1]))
        msg, _ = recv_reply(ws)
        assert msg["code"] == "timestamp_backwards" and msg["seq"] == 1
        ws.send_bytes(frame(2, 1000, jpegs[2]))  # equal is not increasing either
        assert recv_reply(ws)[0]["code"] == "timestamp_backwards"
        ws.send_bytes(frame(3, 1040, jpegs[2]))
        assert recv_reply(ws)[0]["seq"] == 3


def _closed_with(ws, text_or_bytes) -> WebSocketDisconnect:
    if isinstance(text_or_bytes, bytes):
        ws.send_bytes(text_or_bytes)
    else:
        ws.send_text(text_or_bytes)
    with pytest.raises(WebSocketDisconnect) as exc:
        while True:
            ws.receive_text()
    return exc.value


@pytest.mark.parametrize(
    "bad",
    [
        "not json at all",
        json.dumps({"type": "hello", "frame": {"encoding": "jpeg"}, "colour": "red"}),  # unknown
        json.dumps({"type": "hello", "frame": {"encoding": "webp"}}),  # invalid value
        json.dumps({"type": "hello"}),  # missing frame
        json.dumps({"type": "hello", "frame": {"encoding": "grey"}}),  # raw without dims
        json.dumps({"type": "hello", "frame": {"encoding": "jpeg"}, "fps": -3}),
        json.dumps({"type": "hello", "frame": {"encoding": "jpeg"}, "mode": "turbo"}),
        json.dumps({"type": "hello", "frame": {"encoding": "jpeg"}, "fba": {"fap_quant": 99}}),
        json.dumps(
            {"type": "hello", "frame": {"encoding": "bgr", "width": 30000, "height": 30000}}
        ),
        json.dumps({"type": "bye", "frame": {"encoding": "jpeg"}}),
    ],
    ids=[
        "not-json",
        "unknown-field",
        "bad-encoding",
        "no-frame",
        "raw-no-dims",
        "neg-fps",
        "bad-mode",
        "bad-quant",
        "huge-dims",
        "wrong-type",
    ],
)
def test_bad_hello_closes_4000(app_factory, bad):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        ws.send_text(bad)
        first = ws.receive_json()
        assert first["type"] == "close" and first["code"] == CloseCode.BAD_HELLO
        assert first["reason"].startswith("bad hello")
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_text()
        assert exc.value.code == CloseCode.BAD_HELLO


def test_unsupported_protocol_version(app_factory):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        assert _closed_with(ws, hello(protocol=2)).code == CloseCode.UNSUPPORTED_VERSION


def test_frame_before_hello(app_factory, jpegs):
    with TestClient(app_factory()) as c, c.websocket_connect(URL) as ws:
        assert _closed_with(ws, frame(0, 0, jpegs[0])).code == CloseCode.FRAME_BEFORE_HELLO


def test_api_key(app_factory, jpegs):
    app = app_factory(api_keys=frozenset({"k1"}))
    with TestClient(app) as c:
        with c.websocket_connect(URL) as ws:
            assert _closed_with(ws, hello()).code == CloseCode.UNAUTHORIZED
        with c.websocket_connect(URL) as ws:
            assert _closed_with(ws, hello(api_key="nope")).code == CloseCode.UNAUTHORIZED
        with c.websocket_connect(URL) as ws:
            open_session(ws, api_key="k1")


def test_max_sessions(app_factory):
    with TestClient(app_factory(max_sessions=1)) as c, c.websocket_connect(URL) as ws1:
        open_session(ws1)
        with c.websocket_connect(URL) as ws2:
            assert _closed_with(ws2, hello()).code == CloseCode.TRY_AGAIN_LATER
        assert c.get("/readyz").status_code == 503


def test_idle_timeout(app_factory):
    with TestClient(app_factory(idle_timeout_s=0.3)) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        end = ws.receive_json()
        assert end["type"] == "end"
        ws.receive_bytes()
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.receive_text()
        assert exc.value.code == CloseCode.IDLE_TIMEOUT


def test_resume_splices_a_valid_stream(app_factory, jpegs):
    """A dropped session resumed with the last ResumeState continues the client's .fba."""
    with TestClient(app_factory()) as c:
        with c.websocket_connect(URL) as ws:
            ready = ws.send_text(hello()) or ws.receive_json()
            stream = ws.receive_bytes()
            for i in range(6):
                ws.send_bytes(frame(i, i * 40, jpegs[i]))
                msg, chunk = recv_reply(ws)
                stream += chunk
            resume, tail = msg["resume"], bytes.fromhex(msg["fba_tail"])
            # the connection "drops" here: no end chunk
        stream += tail
        with c.websocket_connect(URL) as ws:
            ws.send_text(hello(resume=resume))
            ready2 = ws.receive_json()
            assert ready2["resumed"] and ready2["fba_header_bytes"] == 0
            assert ready2["session_id"] == ready["session_id"]
            for i in range(6, 10):
                ws.send_bytes(frame(i, i * 40, jpegs[i]))
                msg, chunk = recv_reply(ws)
                if i == 6:
                    assert msg["intra"]
                stream += chunk
            assert msg["resume"]["n_frames"] == 10
            ws.send_text(json.dumps({"type": "end"}))
            end = ws.receive_json()
            while end["type"] != "end":
                end = ws.receive_json()
            stream += ws.receive_bytes()
    frames = decode(stream)
    assert len(frames) == 10
    assert [f.is_intra for f in frames][6]


def test_process_host_gives_the_same_replies_as_the_thread_host(app_factory, jpegs):
    """FACETRACK_COMPUTE=process: the sessions live in a compute child process."""

    def run(**kw):
        with TestClient(app_factory(**kw)) as c, c.websocket_connect(URL) as ws:
            open_session(ws)
            for i in range(8):
                ws.send_bytes(frame(i, i * 40, jpegs[i]))
            out = []
            for _ in range(8):
                msg, chunk = recv_reply(ws)
                out.append((msg["pose"], msg["faps"], msg["status"], chunk))
            # refused in the compute host: the FrameError crosses the process boundary
            ws.send_bytes(frame(99, 10_000, jpegs[0][: len(jpegs[0]) // 2]))
            err, _ = recv_reply(ws)
            assert err["code"] == "undecodable"
            return out

    assert run(compute="process") == run(compute="thread")


def test_process_host_balances_sessions_and_survives_a_dead_compute_process(app_factory, jpegs):
    """Two compute processes: sessions go to the least loaded; one killed mid-session closes
    its session with 1011 (the client resumes), the other session goes on, and the next
    session gets a fresh process."""
    import os
    import signal

    app = app_factory(compute="process", compute_processes=2)
    with TestClient(app) as c, c.websocket_connect(URL) as a, c.websocket_connect(URL) as b:
        open_session(a)
        open_session(b)
        host = app.state.host
        assert sorted(ch.n_sessions for ch in host.children) == [1, 1]
        a.send_bytes(frame(0, 0, jpegs[0]))
        assert recv_reply(a)[0]["type"] == "frame"
        victim = host.children[0]
        os.kill(victim.proc.pid, signal.SIGKILL)
        victim.proc.join(10)
        # whichever session lived there is closed with 1011; the other one is served
        results = {}
        for name, ws in (("a", a), ("b", b)):
            ws.send_bytes(frame(1, 40, jpegs[1]))
            try:
                results[name] = recv_reply(ws)[0]["type"]
            except WebSocketDisconnect as exc:
                results[name] = exc.code
        assert sorted(results.values(), key=str) == [CloseCode.INTERNAL_ERROR, "frame"]
        with c.websocket_connect(URL) as d:
            open_session(d)
            d.send_bytes(frame(0, 0, jpegs[2]))
            assert recv_reply(d)[0]["type"] == "frame"
            assert all(ch.alive for ch in host.children)
            assert host.children[0] is not victim


def test_reduced_decode_setting_tracks_the_same_face(app_factory, clip_frames):
    """FACETRACK_REDUCED_DECODE (default on) against off, on frames with a large face: the
    same states and the same pose to a pixel; and frames were really decoded at half size."""
    import cv2

    from service.web import compute

    big = [cv2.imencode(".jpg", cv2.resize(f, (800, 600)))[1].tobytes() for f in clip_frames[:25]]
    scales = []
    real = compute.decode_frame

    def spy(spec, data, *, colour=True, scale=1, checked=None):
        scales.append(scale)
        return real(spec, data, colour=colour, scale=scale, checked=checked)

    def run(**kw):
        with TestClient(app_factory(**kw)) as c, c.websocket_connect(URL) as ws:
            ws.send_text(hello())
            ws.receive_json()
            ws.receive_bytes()
            for i, jpg in enumerate(big):
                ws.send_bytes(frame(i, i * 40, jpg))
            return [recv_reply(ws)[0] for _ in big]

    compute.decode_frame = spy
    try:
        on = run(reduced_decode=True)
        n_half = scales.count(2)
        off = run(reduced_decode=False)
    finally:
        compute.decode_frame = real
    assert n_half >= 20 and scales[len(big):].count(2) == 0
    assert [r["status"] for r in on] == [r["status"] for r in off]
    for a, b in zip(on, off, strict=True):
        pa, pb = a["pose"], b["pose"]
        assert abs(pa["tx"] - pb["tx"]) < 1.5 and abs(pa["ty"] - pb["ty"]) < 1.5, (pa, pb)
        assert abs(pa["scale"] / pb["scale"] - 1) < 0.02


def test_fine_landmarks_setting(app_factory, clip_frames):
    """FACETRACK_FINE_LANDMARKS (default on) against off: the same fit (pose but its pitch,
    which the rigid fit reads off the landmarks), other landmarks (the fine refinement's), a
    correction's size apart."""
    import cv2

    big = [cv2.imencode(".jpg", cv2.resize(f, (640, 480)))[1].tobytes() for f in clip_frames[:8]]

    def run(**kw):
        with TestClient(app_factory(**kw)) as c, c.websocket_connect(URL) as ws:
            ws.send_text(hello(outputs={"json": True, "landmarks": True}))
            ws.receive_json()
            ws.receive_bytes()
            for i, jpg in enumerate(big):
                ws.send_bytes(frame(i, i * 40, jpg))
            return [recv_reply(ws)[0] for _ in big]

    on, off = run(), run(fine_landmarks=False)
    moved = []
    for a, b in zip(on, off, strict=True):
        assert a["status"] == b["status"] == "tracking"
        assert {k: v for k, v in a["pose"].items() if k != "rx"} == \
            {k: v for k, v in b["pose"].items() if k != "rx"}
        assert abs(a["pose"]["rx"] - b["pose"]["rx"]) < 0.05  # under 3 degrees
        la, lb = np.array(a["landmarks"]), np.array(b["landmarks"])
        iod = np.linalg.norm(la[36] - la[45])
        moved.append(np.linalg.norm(la - lb, axis=1).mean() / iod)
    assert 0 < np.mean(moved) < 0.05, moved
