from __future__ import annotations

import json
import struct

from service.web.protocol import pack_frame


def hello(**kw) -> str:
    d = {"type": "hello", "frame": {"encoding": "jpeg"}, "mode": "lossless", "fps": 25}
    d.update(kw)
    return json.dumps(d)


def open_session(ws, **kw) -> dict:
    ws.send_text(hello(**kw))
    ready = ws.receive_json()
    assert ready["type"] == "ready", ready
    if ready["fba_header_bytes"]:
        header = ws.receive_bytes()
        assert len(header) == ready["fba_header_bytes"]
    return ready


def recv_reply(ws) -> tuple[dict, bytes]:
    """Next frame or error reply (skipping calibration messages) and its FBA chunk."""
    while True:
        msg = ws.receive_json()
        if msg["type"] == "calibration":
            continue
        chunk = ws.receive_bytes() if msg.get("fba_bytes") else b""
        return msg, chunk


def frame(seq: int, ts: int, payload: bytes, flags: int = 0) -> bytes:
    return pack_frame(seq, ts, payload, flags)


def jpeg_header(width: int, height: int) -> bytes:
    """A JPEG that is only SOI + SOF0 claiming ``width`` x ``height`` (+ junk)."""
    sof = b"\xff\xc0" + struct.pack(">HBHHB", 11, 8, height, width, 1) + b"\x01\x11\x00"
    return b"\xff\xd8" + sof + b"\x00" * 64 + b"\xff\xd9"


def png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">II", width, height) + b"\x08\x02\x00\x00\x00"
    return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + b"\x00" * 4
