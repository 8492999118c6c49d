"""Issue 12: no client can stall the others. Each abuse case runs against a real
``facetrack serve`` while a canary session streams real frames at 25 fps; the case's own
documented outcome is asserted, and so is the canary's largest reply gap (< 0.5 s, less the
canary's own lateness when the shared machine starves the test process; both are printed).
"""

from __future__ import annotations

import contextlib
import functools
import json
import socket
import threading
import time

import cv2
import httpx
import pytest
from websockets.sync.client import connect

from service.web.edges import LINGER_S
from service.web.protocol import pack_frame

from .conftest import LIVE_ENV, LIVE_KEY
from .crafted import noise_image, png_bomb, repeated_scan_jpeg
from .live import Canary, face_jpeg, hello, metric, raw_http, read_until_closed, server_connections

pytestmark = pytest.mark.slow

MAX_GAP_S = 0.5
HEADER_TIMEOUT_S = float(LIVE_ENV["FACETRACK_HEADER_TIMEOUT_S"])
BODY_TIMEOUT_S = float(LIVE_ENV["FACETRACK_BODY_TIMEOUT_S"])
SEND_TIMEOUT_S = float(LIVE_ENV["FACETRACK_SEND_TIMEOUT_S"])
GAPS: dict[str, tuple[float, float, float]] = {}


@pytest.fixture(scope="module")
def canary(live_server, jpegs):
    c = Canary(live_server.ws_url, jpegs)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:  # until it follows the face
        if c.replies and c.replies[-1][1]["status"] == "tracking":
            break
        time.sleep(0.1)
    yield c
    c.close()
    assert not c.errors, c.errors
    print("\ncanary gaps (max, client lag, server share) s:")
    for name, g in GAPS.items():
        print(f"  {name:24s} {g[0]:.3f} {g[1]:.3f} {g[2]:.3f}")


def _session(server, encoding="jpeg", **kw):
    ws = connect(server.ws_url, max_size=None, open_timeout=20).__enter__()
    ws.send(hello(frame={"encoding": encoding}, **kw))
    ready = json.loads(ws.recv(timeout=20))
    assert ready["type"] == "ready", ready
    return ws


def _replies(ws, n, timeout=30.0):
    out = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str):
            d = json.loads(msg)
            if d["type"] in ("frame", "error"):
                out.append(d)
    return out


# -- the abuse cases (each asserts its documented outcome) ------------------------------------


@functools.cache
def _payload(name: str) -> bytes:
    """Crafted payloads, made once (before the canary's window opens)."""
    if name == "repeated_scans":
        return repeated_scan_jpeg(3840, 2160, 100_000)
    if name == "png_bomb":
        return png_bomb(3840, 2160, 1 << 30)
    if name == "4k_no_face":
        img = noise_image(3840, 2160)
        return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()
    if name == "face":
        return face_jpeg()
    raise KeyError(name)


def abuse_repeated_scans(server):
    """100 kB progressive JPEGs of repeated scans in 3840x2160: refused, too_complex."""
    ws = _session(server)
    bomb = _payload("repeated_scans")
    for k in range(3):
        ws.send(pack_frame(k, 1 + k, bomb))
    assert [r["code"] for r in _replies(ws, 3)] == ["too_complex"] * 3
    ws.close()


def abuse_png_bomb(server):
    """1 MB PNGs inflating to 1 GiB: refused, too_complex."""
    ws = _session(server, "png")
    bomb = _payload("png_bomb")
    for k in range(2):
        ws.send(pack_frame(k, 1 + k, bomb))
    assert [r["code"] for r in _replies(ws, 2)] == ["too_complex"] * 2
    ws.close()


def abuse_4k_no_face(server):
    """3840x2160 frames without a face (the detector's worst case): accepted, detecting."""
    ws = _session(server, mode="lossless")
    big = _payload("4k_no_face")
    for k in range(4):
        ws.send(pack_frame(k, 1 + k * 40, big))
    replies = _replies(ws, 4)
    assert [r["type"] for r in replies] == ["frame"] * 4, replies
    assert {r["status"] for r in replies} <= {"detecting", "lost"}
    ws.close()


def abuse_50mb_header(server):
    """A 50 MB request header: 431 after 64 KiB, the rest dropped unparsed."""
    head = b"GET /healthz HTTP/1.1\r\nHost: x\r\nX-Big: "
    answer, _ = raw_http(server.port, head + b"a" * (50 << 20) + b"\r\n\r\n", timeout=20)
    assert answer.startswith(b"HTTP/1.1 431"), answer[:200]


def abuse_slowloris(server):
    """Connections that trickle their headers or send nothing: 408 and closed."""
    results: list[tuple[bytes, float, float]] = []

    def trickle(send_any: bool) -> None:
        t0 = time.monotonic()
        answered, first = 0.0, b""
        with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
            s.setblocking(False)
            with contextlib.suppress(OSError):
                if send_any:
                    s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")
                for _ in range(50):
                    time.sleep(0.1)
                    if send_any:
                        s.sendall(b"X-a: b\r\n")
                    with contextlib.suppress(BlockingIOError):
                        first = s.recv(1 << 16)
                        answered = time.monotonic() - t0
                        break
            s.setblocking(True)
            rest = read_until_closed(s)
            results.append((first + rest, answered, time.monotonic() - t0))

    threads = [threading.Thread(target=trickle, args=(i % 2 == 0,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(15)
    assert len(results) == 16
    for answer, answered, closed in results:
        assert answer.startswith(b"HTTP/1.1 408"), answer[:100]
        assert HEADER_TIMEOUT_S - 0.2 < answered < HEADER_TIMEOUT_S + 1.0
        assert closed < HEADER_TIMEOUT_S + LINGER_S + 1.0  # gone even if the client goes on


def abuse_slow_body(server):
    """An upload whose body stalls: 408 after body_timeout_s."""
    head = (b"POST /v1/track/file HTTP/1.1\r\nHost: x\r\nX-API-Key: " + LIVE_KEY.encode()
            + b"\r\nContent-Type: multipart/form-data; boundary=B\r\n"
            + b"Content-Length: 100000\r\n\r\n--B\r\nContent-Disposition: form-data; "
            + b'name="files"; filename="a.mp4"\r\n\r\n' + b"\x00" * 200)  # fmt: skip
    with socket.create_connection(("127.0.0.1", server.port), timeout=10) as s:
        s.sendall(head)
        t0 = time.monotonic()
        answer = read_until_closed(s)
        elapsed = time.monotonic() - t0
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert BODY_TIMEOUT_S - 0.2 < elapsed < BODY_TIMEOUT_S + 2.0


def abuse_not_reading(server):
    """A session whose client stops reading: 4009, and its connection is gone within 1 s."""
    base = metric(server, "facetrack_sessions_active")
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.port))
    local_port = sock.getsockname()[1]
    ws = connect(server.ws_url, sock=sock, max_size=None, max_queue=1, open_timeout=20).__enter__()
    ws.send(hello(outputs={"points": True, "fba": True}))
    frame = _payload("face")  # replies with the mesh points fill the socket quickly
    freed = None
    t_end = time.monotonic() + 40
    k = 0
    while time.monotonic() < t_end:
        with contextlib.suppress(Exception):
            ws.send(pack_frame(k, 1 + k * 10, frame))
        k += 1
        time.sleep(0.01)
        if k % 20 == 0 and metric(server, "facetrack_sessions_active") <= base:
            freed = time.monotonic()
            break
    assert freed is not None, "the session was never freed"
    while local_port in server_connections(server.port) and time.monotonic() < freed + 3:
        time.sleep(0.02)
    gone_after = time.monotonic() - freed
    with contextlib.suppress(Exception):
        ws.close()
    assert gone_after < 1.0, f"connection still there {gone_after:.2f} s after the session ended"


CASES = {
    "repeated_scans": abuse_repeated_scans,
    "png_bomb": abuse_png_bomb,
    "4k_no_face": abuse_4k_no_face,
    "50mb_header": abuse_50mb_header,
    "slowloris": abuse_slowloris,
    "slow_body": abuse_slow_body,
    "not_reading": abuse_not_reading,
}


@pytest.mark.parametrize("case", list(CASES))
def test_abuse_case_does_not_stall_the_canary(live_server, canary, case):
    with contextlib.suppress(KeyError):
        _payload(case)
    with canary.window() as w:
        CASES[case](live_server)
    GAPS[case] = (w.max_gap_s, w.client_lag_s, w.server_gap_s)
    assert w.reply_times, "the canary got no reply during the case"
    assert w.server_gap_s < MAX_GAP_S, (
        f"{case}: canary gap {w.max_gap_s:.3f} s (its own lag {w.client_lag_s:.3f} s)"
    )
    # the health endpoint answers right after each case
    assert httpx.get(live_server.http_url + "/healthz", timeout=2).status_code == 200
