"""Image header parsing and payload checks (no server)."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.web.frames import (
    FrameError,
    FrameSpec,
    check_payload,
    decode_payload,
    image_size,
    still_size,
)
from service.web.protocol import ErrorCode, FrameEncoding, pack_frame, unpack_frame

from .helpers import jpeg_header, png_header

IMG = (np.arange(48 * 64 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)


@pytest.mark.parametrize("ext", [".jpg", ".png"])
def test_image_size_from_real_encoders(ext):
    data = cv2.imencode(ext, IMG)[1].tobytes()
    enc = FrameEncoding.JPEG if ext == ".jpg" else FrameEncoding.PNG
    assert image_size(enc, data) == (64, 48)
    assert decode_payload(FrameSpec(enc, None, None, 10_000), data).shape == (48, 64, 3)


def test_progressive_jpeg_size():
    data = cv2.imencode(".jpg", IMG, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes()
    assert image_size(FrameEncoding.JPEG, data) == (64, 48)


@pytest.mark.parametrize("make", [jpeg_header, png_header])
def test_huge_header_refused_without_allocation(make):
    enc = FrameEncoding.JPEG if make is jpeg_header else FrameEncoding.PNG
    with pytest.raises(FrameError) as exc:
        check_payload(FrameSpec(enc, None, None, 1_000_000), make(30000, 30000))
    assert exc.value.code is ErrorCode.TOO_MANY_PIXELS


def test_truncated_jpeg_is_undecodable():
    data = cv2.imencode(".jpg", IMG)[1].tobytes()
    with pytest.raises(FrameError) as exc:
        decode_payload(FrameSpec(FrameEncoding.JPEG, None, None, 10_000), data[:-50])
    assert exc.value.code is ErrorCode.UNDECODABLE


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data):
    for enc in (FrameEncoding.JPEG, FrameEncoding.PNG):
        try:
            decode_payload(FrameSpec(enc, None, None, 10_000), data)
        except FrameError:
            pass


@given(st.integers(0, 2**32 - 1), st.integers(-(2**63), 2**63 - 1), st.binary(max_size=50),
       st.integers(0, 2**32 - 1))  # fmt: skip
def test_frame_header_round_trip(seq, ts, payload, flags):
    got = unpack_frame(pack_frame(seq, ts, payload, flags))
    assert got[:3] == (seq, flags, ts) and bytes(got[3]) == payload


def test_protocol_doc_schemas_are_current():
    from pathlib import Path

    from service.web.protocol import schemas_markdown

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    assert schemas_markdown() in doc, "run: python -m service.web.protocol --write"


def test_decode_to_grey_while_tracking():
    jpg = cv2.imencode(".jpg", IMG)[1].tobytes()
    spec = FrameSpec(FrameEncoding.JPEG, None, None, 1 << 20)
    bgr = decode_payload(spec, jpg)
    grey = decode_payload(spec, jpg, colour=False)
    assert bgr.shape == (48, 64, 3) and grey.shape == (48, 64)
    # libjpeg's luma is about the grey of its own colour decode (which goes through
    # subsampled chroma and rounding: a few levels at sharp colour edges)
    d = np.abs(grey.astype(int) - cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
    assert d.mean() < 1.0 and d.max() <= 10
    raw = FrameSpec(FrameEncoding.GREY, 64, 48, 1 << 20)
    g = IMG[:, :, 0].copy()
    assert decode_payload(raw, g.tobytes(), colour=False).shape == (48, 64)
    assert decode_payload(raw, g.tobytes()).shape == (48, 64, 3)
    raw_bgr = FrameSpec(FrameEncoding.BGR, 64, 48, 1 << 20)
    assert decode_payload(raw_bgr, IMG.tobytes(), colour=False).shape == (48, 64, 3)


@pytest.mark.parametrize("ext", [".bmp", ".pgm", ".ppm", ".tif"])
def test_still_size_from_real_encoders(ext):
    img = IMG[..., 0] if ext == ".pgm" else IMG
    assert still_size(cv2.imencode(ext, img)[1].tobytes()) == (64, 48)


def _bmp_header(w: int, h: int) -> bytes:
    info = struct.pack("<IiiHHIIiiII", 40, w, h, 1, 24, 0, 0, 2835, 2835, 0, 0)
    return b"BM" + struct.pack("<IHHI", 14 + 40, 0, 0, 54) + info


def _tiff_header(w: int, h: int, order: str = "<") -> bytes:
    entries = [(256, 4, 1, w), (257, 4, 1, h), (258, 3, 1, 8), (259, 3, 1, 1)]
    ifd = struct.pack(order + "H", len(entries))
    ifd += b"".join(struct.pack(order + "HHII", *e) for e in entries) + b"\0" * 4
    magic = b"II*\x00" if order == "<" else b"MM\x00*"
    return magic + struct.pack(order + "I", 8) + ifd


@pytest.mark.parametrize("header", [_bmp_header(30000, -30000), b"P6\n# c\n30000 30000\n255\n",
                                    _tiff_header(30000, 30000), _tiff_header(30000, 30000, ">")])
def test_still_headers_claiming_huge_sizes_are_read_without_decoding(header):
    assert still_size(header + b"\0" * 64) == (30000, 30000)


def test_still_size_of_other_bytes_is_none():
    for data in (b"", b"BM", b"P7 1 2", b"II*\x00\xff\xff\xff\xff", b"hello world"):
        assert still_size(data) is None


def test_decode_with_a_checked_header_skips_only_the_header_walk():
    """``checked`` (the receiver's check_payload result) skips the header walk; the decode's
    own checks stay: a truncated JPEG is still refused, the image is the same."""
    import cv2

    from service.web.frames import FrameError, FrameSpec, check_payload, decode_frame
    from service.web.protocol import FrameEncoding

    img = (np.arange(64 * 48 * 3) % 251).astype(np.uint8).reshape(48, 64, 3)
    jpg = cv2.imencode(".jpg", img)[1].tobytes()
    spec = FrameSpec(FrameEncoding.JPEG, None, None, 1 << 24)
    size = check_payload(spec, jpg)
    a, sa = decode_frame(spec, jpg, colour=False)
    b, sb = decode_frame(spec, jpg, colour=False, checked=size)
    assert sa == sb == (48, 64) and np.array_equal(a, b)
    with pytest.raises(FrameError):
        decode_frame(spec, jpg[:-40], colour=False, checked=size)


def test_corked_transport_joins_a_turns_writes_and_flushes_before_closing():
    """The WebSocket transport wrapper (``edges._CorkedTransport``): the writes of one turn
    of the loop go out as one write, in order; close and write_eof flush first; abort drops
    what is pending; the buffer size counts it."""
    import asyncio

    from service.web.edges import _CorkedTransport

    class Fake:
        def __init__(self):
            self.writes, self.events, self.closing = [], [], False

        def write(self, data):
            self.writes.append(data)

        def close(self):
            self.events.append(("close", len(self.writes)))
            self.closing = True

        def abort(self):
            self.events.append(("abort", len(self.writes)))

        def is_closing(self):
            return self.closing

        def get_write_buffer_size(self):
            return 0

        def get_extra_info(self, name):
            return name

    async def run():
        f = Fake()
        t = _CorkedTransport(f)
        t.write(b"text")
        t.write(b"chunk")
        assert f.writes == [] and t.get_write_buffer_size() == 9
        await asyncio.sleep(0)
        assert f.writes == [b"textchunk"]
        t.write(b"close frame")
        t.close()  # flushed before the close
        assert f.writes[-1] == b"close frame" and f.events == [("close", 2)]
        g = Fake()
        u = _CorkedTransport(g)
        u.write(b"never")
        u.abort()
        await asyncio.sleep(0)
        assert g.writes == [] and u.get_extra_info("socket") == "socket"

    asyncio.run(run())
