"""Property-based fuzzing (Hypothesis) of what a client controls: the binary frame header,
the image-header checks and bounded decode, and the hello parser (the model and the running
app). Only documented errors come out, and nothing hangs (each example has a deadline).
Bounded for CI: a few hundred examples in all, about a minute.
"""

from __future__ import annotations

import json
import struct
import zlib
from datetime import timedelta

import cv2
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service.web.frames import (
    FrameError,
    FrameSpec,
    check_payload,
    decode_payload,
    jpeg_scans,
    png_inflated_bytes,
)
from service.web.protocol import (
    FRAME_HEADER_BYTES,
    CloseCode,
    ErrorCode,
    FrameEncoding,
    Hello,
    pack_frame,
    unpack_frame,
)

from .crafted import png_chunk, progressive_jpeg

SLOW_OK = [HealthCheck.too_slow, HealthCheck.data_too_large]
FUZZ = settings(max_examples=150, deadline=timedelta(seconds=5), suppress_health_check=SLOW_OK)
DOCUMENTED = set(ErrorCode)
IMG = (np.add.outer(np.arange(40), np.arange(56)) % 255).astype(np.uint8)
SEEDS = {
    FrameEncoding.JPEG: [
        cv2.imencode(".jpg", IMG)[1].tobytes(),
        progressive_jpeg(cv2.cvtColor(IMG, cv2.COLOR_GRAY2BGR)),
        cv2.imencode(".jpg", cv2.cvtColor(IMG, cv2.COLOR_GRAY2BGR))[1].tobytes(),
    ],
    FrameEncoding.PNG: [
        cv2.imencode(".png", IMG)[1].tobytes(),
        cv2.imencode(".png", cv2.cvtColor(IMG, cv2.COLOR_GRAY2BGR))[1].tobytes(),
    ],
}
SPEC = {e: FrameSpec(e, None, None, 1 << 20, 16) for e in SEEDS}


@st.composite
def mutated(draw, encoding: FrameEncoding) -> bytes:
    """A real JPEG/PNG with a few byte flips, overwrites, cuts, insertions or duplications."""
    data = bytearray(draw(st.sampled_from(SEEDS[encoding])))
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["flip", "set", "cut", "insert", "dup"]))
        pos = draw(st.integers(0, len(data) - 1)) if data else 0
        if kind == "flip" and data:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif kind == "set" and data:
            data[pos] = draw(st.sampled_from([0x00, 0xFF, 0xD8, 0xD9, 0xDA, 0xC2, 0x7F]))
        elif kind == "cut":
            del data[pos : pos + draw(st.integers(1, 64))]
        elif kind == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=32))
        else:  # repeat a run (e.g. a scan, a chunk)
            n = draw(st.integers(2, 400))
            data[pos:pos] = data[pos : pos + n] * draw(st.integers(1, 20))
    return bytes(data)


def _only_documented(spec: FrameSpec, data: bytes) -> None:
    for fn in (check_payload, decode_payload):
        try:
            out = fn(spec, data)
        except FrameError as exc:
            assert exc.code in DOCUMENTED
        else:
            if fn is decode_payload:
                assert out.dtype == np.uint8 and out.shape[0] * out.shape[1] <= spec.max_pixels


# -- the frame header ------------------------------------------------------------------------


@FUZZ
@given(st.binary(max_size=64))
def test_frame_header_random(data):
    try:
        seq, flags, ts, payload = unpack_frame(data)
    except ValueError:
        assert len(data) < FRAME_HEADER_BYTES
    else:  # a header with no image unpacks; the payload check calls it empty_message
        assert len(data) >= FRAME_HEADER_BYTES
        assert pack_frame(seq, ts, bytes(payload), flags) == data


@FUZZ
@given(st.integers(0, 2**32 - 1), st.integers(-(2**63), 2**63 - 1), st.integers(0, 2**32 - 1),
       st.binary(min_size=1, max_size=64))  # fmt: skip
def test_frame_header_round_trip(seq, ts, flags, payload):
    assert unpack_frame(pack_frame(seq, ts, payload, flags))[:3] == (seq, flags, ts)


# -- image headers and bounded decode --------------------------------------------------------


@FUZZ
@given(st.sampled_from(list(SEEDS)), st.binary(max_size=400))
def test_random_payloads_only_documented_errors(encoding, data):
    _only_documented(SPEC[encoding], data)
    _only_documented(SPEC[encoding], (b"\xff\xd8" if encoding is FrameEncoding.JPEG
                                      else b"\x89PNG\r\n\x1a\n") + data)  # fmt: skip


@FUZZ
@given(mutated(FrameEncoding.JPEG))
def test_mutated_jpeg_only_documented_errors(data):
    _only_documented(SPEC[FrameEncoding.JPEG], data)
    assert jpeg_scans(data) >= 0


@FUZZ
@given(mutated(FrameEncoding.PNG))
def test_mutated_png_only_documented_errors(data):
    _only_documented(SPEC[FrameEncoding.PNG], data)


@FUZZ
@given(st.integers(1, 300), st.integers(1, 300), st.sampled_from([(0, 8), (2, 8), (0, 1), (6, 16)]),
       st.integers(0, 1), st.integers(0, 3000), st.integers(1, 5))  # fmt: skip
def test_png_inflate_bound(width, height, kind, interlace, extra, n_idat):
    """Generated PNGs whose data inflates to the declared size +/- ``extra`` bytes: more
    than declared is too_complex, less is undecodable, exactly is decoded."""
    colour, depth = kind
    bpp = {0: 1, 2: 3, 6: 4}[colour] * depth
    need = png_inflated_bytes(width, height, bpp, bool(interlace))
    size = need + extra if extra % 2 else max(0, need - extra)
    raw = bytes(size)  # all filter bytes 0 (None), all pixels 0
    comp = zlib.compress(raw)
    step = max(1, len(comp) // n_idat)
    idats = b"".join(png_chunk(b"IDAT", comp[i : i + step]) for i in range(0, len(comp), step))
    ihdr = struct.pack(">IIBBBBB", width, height, depth, colour, 0, 0, interlace)
    data = b"\x89PNG\r\n\x1a\n" + png_chunk(b"IHDR", ihdr) + idats + png_chunk(b"IEND", b"")
    spec = FrameSpec(FrameEncoding.PNG, None, None, 1 << 20)
    if size > need:
        with pytest.raises(FrameError) as exc:
            decode_payload(spec, data)
        assert exc.value.code is ErrorCode.TOO_COMPLEX
    elif size < need:
        with pytest.raises(FrameError) as exc:
            decode_payload(spec, data)
        assert exc.value.code is ErrorCode.UNDECODABLE
    else:
        assert decode_payload(spec, data, colour=False).shape == (height, width)


# -- the hello -------------------------------------------------------------------------------

_json = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats(allow_nan=False)
    | st.text(max_size=12),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner,
                                                                 max_size=4),
    max_leaves=12,
)  # fmt: skip
_FIELDS = ["type", "protocol", "api_key", "frame", "fps", "mode", "outputs", "fba",
           "calibration", "resume", "room", "colour"]  # fmt: skip
_VALID = {"type": "hello", "frame": {"encoding": "jpeg"}}


@st.composite
def hellos(draw) -> str:
    """Valid hellos with random fields replaced, added or removed; or random text."""
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.text(max_size=60))
    d = dict(_VALID)
    for _ in range(draw(st.integers(1, 4))):
        d[draw(st.sampled_from(_FIELDS))] = draw(_json)
    if kind == 2:
        d["frame"] = {"encoding": draw(st.sampled_from(["jpeg", "png", "grey", "bgr", "gif"])),
                      "width": draw(st.none() | st.integers(-5, 70000)),
                      "height": draw(st.none() | st.integers(-5, 70000))}  # fmt: skip
    return json.dumps(d)


@FUZZ
@given(hellos())
def test_hello_model_only_validation_errors(text):
    try:
        Hello.model_validate_json(text)
    except ValidationError:
        pass


@settings(max_examples=40, deadline=timedelta(seconds=10),
          suppress_health_check=[*SLOW_OK, HealthCheck.function_scoped_fixture])  # fmt: skip
@given(text=hellos())
def test_hello_to_the_app_ready_or_a_documented_close(app_factory, text):
    """The running app (in-process, real protocol code): Ready or a documented close code."""
    from starlette.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    documented = {int(c) for c in CloseCode}
    with TestClient(app_factory()) as c, c.websocket_connect("/v1/track") as ws:
        ws.send_text(text)
        try:
            msg = ws.receive_json()
        except WebSocketDisconnect as exc:
            assert exc.code in documented
            return
        if msg["type"] == "close":
            assert msg["code"] in documented
            assert msg["code"] in (4000, 4001, 4002, 4010, 1013), msg
        else:
            assert msg["type"] == "ready", msg
