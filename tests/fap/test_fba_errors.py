"""Truncated, corrupt and random streams: a clear FbaError, the good frames, no hang."""

import time

import numpy as np
import pytest

from service.fap.faps import Fap
from service.fap.fba import (
    EncoderOptions,
    FbaEncoder,
    FbaError,
    Viseme,
    _lookahead_safe,
    decode,
    decode_partial,
)

MAX_FUZZ_S = 8.0


def _stream(n_frames=16, seed=0):
    rng = np.random.default_rng(seed)
    mask = frozenset({Fap.VISEME, Fap.OPEN_JAW, Fap.LOWER_T_MIDLIP, Fap.CLOSE_T_L_EYELID,
                      Fap.RAISE_L_I_EYEBROW, Fap.HEAD_YAW, Fap.RAISE_B_MIDLIP_O})
    enc = FbaEncoder(EncoderOptions(intra_period=5, fap_quant=2, mask=mask))
    out = [enc.header()]
    jaw = 0
    for _ in range(n_frames):
        jaw += int(rng.integers(-40, 41))
        faps = {f: int(rng.integers(-50, 51)) for f in range(4, 69)} | {3: jaw}
        out.append(enc.encode_frame(faps, viseme=Viseme(int(rng.integers(15)), 1, 20)))
    out.append(enc.end())
    return b"".join(out)


STREAM = _stream()
FRAMES = decode(STREAM)


def test_truncated_stream_returns_good_prefix():
    for cut in range(0, len(STREAM) - 1, 3):
        frames, err = decode_partial(STREAM[:cut])
        assert isinstance(err, FbaError)
        assert frames == FRAMES[: len(frames)]
        assert err.frames == frames
    with pytest.raises(FbaError) as info:
        decode(STREAM[: len(STREAM) // 2])
    assert info.value.frames == FRAMES[: len(info.value.frames)]
    assert len(decode_partial(STREAM[:-5])[0]) >= len(FRAMES) - 1


def test_error_messages_are_clear():
    with pytest.raises(FbaError, match="not an FBA stream"):
        decode(b"\x00\x00\x01\xb0" + bytes(10))
    with pytest.raises(FbaError, match="shorter than"):
        decode(b"\x00\x00")
    with pytest.raises(FbaError, match="end code|end of data"):
        decode(STREAM[:-4])
    # a P frame first: is_intra 0, mask 01, no skip
    with pytest.raises(FbaError, match="not intra"):
        decode(b"\x00\x00\x01\xba" + bytes([0b00100000]) + bytes(8))


def test_mutated_streams_never_crash_or_hang():
    rng = np.random.default_rng(1234)
    t0 = time.monotonic()
    n_ok = 0
    for _ in range(300):
        data = bytearray(STREAM)
        kind = rng.integers(3)
        if kind == 0:  # flip bits
            for _ in range(int(rng.integers(1, 4))):
                pos = int(rng.integers(32, len(data) * 8))
                data[pos // 8] ^= 0x80 >> (pos % 8)
        elif kind == 1:  # overwrite a byte run
            pos = int(rng.integers(4, len(data)))
            data[pos : pos + 3] = rng.integers(0, 256, 3, dtype=np.uint8).tobytes()
        else:  # drop or insert bytes
            pos = int(rng.integers(4, len(data)))
            if rng.random() < 0.5:
                del data[pos : pos + int(rng.integers(1, 5))]
            else:
                data[pos:pos] = rng.integers(0, 256, 2, dtype=np.uint8).tobytes()
        frames, err = decode_partial(bytes(data))
        assert err is None or isinstance(err, FbaError)
        n_ok += err is None
        assert all(f.index == k for k, f in enumerate(frames))
    assert time.monotonic() - t0 < MAX_FUZZ_S


def test_random_bytes_never_crash_or_hang():
    rng = np.random.default_rng(99)
    t0 = time.monotonic()
    for n in list(range(0, 40)) + [200] * 100:
        body = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        for data in (body, b"\x00\x00\x01\xba" + body):
            frames, err = decode_partial(data)
            assert err is None or isinstance(err, FbaError)
    assert time.monotonic() - t0 < MAX_FUZZ_S


def test_lookahead_check_detects_stuffing_in_lookahead():
    # a segment ending in 20 zeros followed by a P frame header (0 0 1 ...) would make
    # the reference decoder drop a bit inside its 14-bit look-ahead
    bits = [1] + [0] * 20
    assert not _lookahead_safe(bits, [(len(bits), 20)])
    assert _lookahead_safe(bits, [(len(bits), 19)])
    # within a frame the real following bits count: a 1 right after the segment is safe
    assert _lookahead_safe(bits + [1], [(len(bits), 20)])
