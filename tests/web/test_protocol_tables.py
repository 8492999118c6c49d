"""docs/protocol.md's ErrorReply and close-code tables, row by row, against a real server.

The rows are read from the document itself: a row without a scenario here, or a scenario
without a row, fails, so the tables and the behaviour cannot drift apart.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import signal
import socket
import struct
import subprocess
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from service.web.protocol import pack_frame

from .conftest import LIVE_ENV, LIVE_KEY
from .crafted import png_bomb, repeated_scan_jpeg
from .helpers import jpeg_header
from .live import face_jpeg, hello, metric, server_connections

pytestmark = pytest.mark.slow

DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"
IMG = cv2.imencode(".jpg", np.full((120, 160, 3), 90, np.uint8))[1].tobytes()


def _table_after(heading: str) -> list[str]:
    """First cells of the markdown table that follows ``heading``."""
    text = DOC.read_text()
    start = text.index(heading)
    rows = []
    for line in text[start:].splitlines()[1:]:
        if line.startswith("|"):
            cell = line.split("|")[1].strip()
            if cell and not set(cell) <= {"-"} and cell not in ("`code`", "Code"):
                rows.append(cell.strip("`"))
        elif rows:
            break
    return rows


ERROR_ROWS = _table_after("`ErrorReply` codes")
CLOSE_ROWS = [int(c) for c in _table_after("### Close codes")]


def _ws(server, **kw):
    return connect(server.ws_url, max_size=None, open_timeout=20, **kw).__enter__()


def _open(server, **kw):
    ws = _ws(server)
    ws.send(hello(**kw))
    ready = json.loads(ws.recv(timeout=20))
    assert ready["type"] == "ready", ready
    if ready["fba_header_bytes"]:
        ws.recv(timeout=5)
    return ws


def _next(ws, timeout=20.0) -> dict:
    while True:
        msg = ws.recv(timeout=timeout)
        if isinstance(msg, str):
            d = json.loads(msg)
            if d["type"] != "calibration":
                return d


def _close_code(ws, timeout=20.0) -> tuple[int | None, list[dict]]:
    """Read until the server closes; returns its close code and the text messages seen."""
    seen = []
    deadline = time.monotonic() + timeout
    with contextlib.suppress(ConnectionClosed, TimeoutError, OSError):
        while time.monotonic() < deadline:
            msg = ws.recv(timeout=max(0.1, deadline - time.monotonic()))
            if isinstance(msg, str):
                seen.append(json.loads(msg))
    rcvd = ws.protocol.close_rcvd
    return (rcvd.code if rcvd is not None else None), seen


# -- ErrorReply codes ------------------------------------------------------------------------


def _error_of(server, payload=None, text=None, encoding="jpeg", ts=1, before=(), **kw):
    ws = _open(server, frame={"encoding": encoding, **kw.pop("frame", {})}, **kw)
    for p in before:  # frames that must be processed first
        ws.send(p)
        assert _next(ws)["type"] == "frame"
    ws.send(text if text is not None else payload)
    reply = _next(ws)
    ws.close()
    assert reply["type"] == "error", reply
    return reply["code"]


def _tiny_jpeg(w: int, h: int) -> bytes:
    return cv2.imencode(".jpg", np.full((h, w, 3), 90, np.uint8))[1].tobytes()


def _zero_size_jpeg() -> bytes:
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, 0, 0, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\x00" * 16 + b"\xff\xd9"


ERROR_CASES = {
    "empty_message": lambda s: _error_of(s, b"\x00" * 10),
    "expected_binary": lambda s: _error_of(s, text='{"type": "dance"}'),
    "bad_header": lambda s: (_error_of(s, pack_frame(0, 1, b"garbage!" * 10)),
                             _error_of(s, pack_frame(0, 1, _zero_size_jpeg()))),
    "too_many_pixels": lambda s: _error_of(s, pack_frame(0, 1, jpeg_header(30000, 30000))),
    "too_complex": lambda s: (_error_of(s, pack_frame(0, 1, repeated_scan_jpeg(640, 480, 20_000))),
                              _error_of(s, pack_frame(0, 1, png_bomb(640, 480, 16 << 20)),
                                        encoding="png")),
    "wrong_size": lambda s: _error_of(s, pack_frame(0, 1, IMG),
                                      frame={"width": 640, "height": 480}),
    "undecodable": lambda s: _error_of(s, pack_frame(0, 1, IMG[:-40])),
    "timestamp_backwards": lambda s: _error_of(s, pack_frame(1, 5, IMG),
                                               before=[pack_frame(0, 10, IMG)]),
    "bad_frame": lambda s: _error_of(s, pack_frame(0, 1, _tiny_jpeg(8, 8))),
}  # fmt: skip


def test_every_error_row_has_a_case():
    assert sorted(ERROR_ROWS) == sorted(ERROR_CASES)


@pytest.mark.parametrize("code", ERROR_ROWS)
def test_error_row(live_server, code):
    got = ERROR_CASES[code](live_server)
    got = got if isinstance(got, tuple) else (got,)
    assert set(got) == {code}, got


# -- close codes -----------------------------------------------------------------------------


def close_1000(server):
    ws = _open(server, mode="lossless", outputs={"fba": True})
    ws.send(pack_frame(0, 1, IMG))
    ws.send(json.dumps({"type": "end"}))
    code, seen = _close_code(ws)
    assert [m["type"] for m in seen][-1] == "end"
    return code


def close_1009(server):
    ws = _open(server)
    limit = int(LIVE_ENV["FACETRACK_MAX_MESSAGE_BYTES"])
    with contextlib.suppress(ConnectionClosed, OSError):
        ws.send(pack_frame(0, 1, b"\xff\xd8" + b"\x00" * limit))
    return _close_code(ws)[0]


def _compute_pids(server) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(server.proc.pid)], capture_output=True, text=True)
    pids = [int(p) for p in out.stdout.split()]
    return [p for p in pids if "facetrack-compute" in _cmdline(p) or "spawn" in _cmdline(p)]


def _cmdline(pid: int) -> str:
    with contextlib.suppress(OSError):
        return Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
    return ""


def close_1011(server):
    ws = _open(server)
    ws.send(pack_frame(0, 1, IMG))
    _next(ws)
    pids = _compute_pids(server)
    assert pids, "no compute processes found"
    for pid in pids:  # the one holding this session is among them
        os.kill(pid, signal.SIGKILL)
    with contextlib.suppress(ConnectionClosed, OSError):
        ws.send(pack_frame(1, 2, IMG))
    code, _ = _close_code(ws)
    # a fresh session works again (the compute processes are replaced)
    ws2 = _open(server)
    ws2.send(pack_frame(0, 1, IMG))
    assert _next(ws2)["type"] == "frame"
    ws2.close()
    return code


def close_1012(server, tmp_path):
    from tests.client.conftest import start_server, stop_server

    own = start_server(tmp_path, **{**LIVE_ENV, "FACETRACK_COMPUTE_PROCESSES": "1"})
    try:
        ws = _open(own)
        own.proc.send_signal(signal.SIGTERM)
        return _close_code(ws)[0]
    finally:
        stop_server(own)


def close_1013(server):
    limit = int(LIVE_ENV["FACETRACK_MAX_SESSIONS"])
    n_open = int(metric(server, "facetrack_sessions_active"))
    sessions = [_open(server) for _ in range(limit - n_open)]
    ws = _ws(server)
    ws.send(hello())
    code, _ = _close_code(ws)
    for s in sessions:
        s.close()
    return code


def close_4000(server):
    codes = []
    for bad in ({"frame": {"encoding": "webp"}}, {"calibration": {"shape_units": [1, 2]}},
                {"colour": "red"}):  # fmt: skip
        ws = _ws(server)
        ws.send(hello(**bad))
        code, seen = _close_code(ws)
        name = next(iter(bad)) if "colour" not in bad else "colour"
        assert name in seen[0]["reason"], seen  # the reason names the field
        codes.append(code)
    ws = _ws(server)
    ws.send("not json")
    codes.append(_close_code(ws)[0])
    assert len(set(codes)) == 1, codes
    return codes[0]


def close_4001(server):
    ws = _ws(server)
    ws.send(hello(api_key="wrong"))
    return _close_code(ws)[0]


def close_4002(server):
    ws = _ws(server)
    ws.send(hello(protocol=2))
    return _close_code(ws)[0]


def close_4003(server):
    ws = _ws(server)
    ws.send(pack_frame(0, 1, IMG))
    return _close_code(ws)[0]


def close_4008(server):
    idle = float(LIVE_ENV["FACETRACK_IDLE_TIMEOUT_S"])
    ws = _ws(server)  # no hello: just the close
    code_a, seen_a = _close_code(ws, idle + 5)
    assert seen_a == []
    ws = _open(server, outputs={"fba": True})  # after the hello: EndReply and end chunk first
    code_b, seen_b = _close_code(ws, idle + 5)
    assert [m["type"] for m in seen_b] == ["end"]
    assert code_a == code_b
    return code_b


def close_4009(server):
    face = face_jpeg()  # replies with the 113 mesh points fill the socket quickly
    before = metric(server, "facetrack_sessions_closed_total")
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", server.port))
    port = sock.getsockname()[1]
    ws = connect(server.ws_url, sock=sock, max_size=None, max_queue=1).__enter__()
    ws.send(hello(outputs={"points": True, "fba": True}))
    deadline = time.monotonic() + 40
    k = 0
    while time.monotonic() < deadline and port in server_connections(server.port):
        with contextlib.suppress(Exception):
            ws.send(pack_frame(k, 1 + k * 10, face))
        k += 1
        time.sleep(0.01)
    assert port not in server_connections(server.port), "connection never closed"
    with contextlib.suppress(Exception):
        ws.close()
    assert metric(server, "facetrack_sessions_closed_total") > before
    text = _metrics_text(server)
    n = re.search(r'facetrack_sessions_closed_total\{code="4009"\} (\S+)', text)
    assert n is not None and float(n.group(1)) >= 1
    return 4009


def _metrics_text(server) -> str:
    import httpx

    return httpx.get(server.http_url + "/metrics", headers={"X-API-Key": LIVE_KEY}).text


def close_4010(server):
    first = _open(server, room="harden-busy")
    ws = _ws(server)
    ws.send(hello(room="harden-busy"))
    code, _ = _close_code(ws)
    first.close()
    return code


CLOSE_CASES = {
    1000: close_1000, 1009: close_1009, 1011: close_1011, 1012: close_1012, 1013: close_1013,
    4000: close_4000, 4001: close_4001, 4002: close_4002, 4003: close_4003, 4008: close_4008,
    4009: close_4009, 4010: close_4010,
}  # fmt: skip


def test_every_close_row_has_a_case():
    assert sorted(CLOSE_ROWS) == sorted(CLOSE_CASES)


@pytest.mark.parametrize("code", CLOSE_ROWS)
def test_close_row(live_server, tmp_path, code):
    case = CLOSE_CASES[code]
    got = case(live_server, tmp_path) if code == 1012 else case(live_server)
    assert got == code


def _masked(opcode: int, payload: bytes, length: int | None = None) -> bytes:
    """A client frame's bytes (masked); ``length`` may claim more than ``payload`` holds."""
    n = len(payload) if length is None else length
    mask = os.urandom(4)
    size = bytes([0x80 | 127]) + struct.pack(">Q", n)
    body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
    return bytes([0x80 | opcode]) + size + mask + body


def test_1009_client_still_sending_is_not_reset(live_server):
    """After a 1009 the server reads and drops what the client still sends: it neither resets
    the connection (a reset can discard the close frame before the client reads it) nor stops
    reading while the session's app ends, and the client then reads the close frame."""
    limit = int(LIVE_ENV["FACETRACK_MAX_MESSAGE_BYTES"])
    with socket.create_connection(("127.0.0.1", live_server.port), timeout=10) as s:
        s.sendall(b"GET /v1/track HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
                  b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                  b"Sec-WebSocket-Version: 13\r\n\r\n")  # fmt: skip
        got = b""
        while b"\r\n\r\n" not in got:
            got += s.recv(4096)
        assert got.startswith(b"HTTP/1.1 101"), got[:100]
        got = got.split(b"\r\n\r\n", 1)[1]
        s.sendall(_masked(0x1, hello().encode()))
        s.sendall(_masked(0x2, b"\0" * 65536, length=limit + 1))
        time.sleep(1.0)  # the server has refused the message and its app has returned
        s.sendall(b"\0" * (1 << 20))  # the rest of the message, still coming: no reset
        s.shutdown(socket.SHUT_WR)
        while chunk := s.recv(65536):
            got += chunk
    close_at = got.rfind(b"\x88")
    assert close_at >= 0, got[-200:]
    assert struct.unpack(">H", got[close_at + 2:close_at + 4])[0] == 1009
