"""The decoder's look-ahead after a frame's last segment may run into a following start code.

A frame that ends one bit short of a byte boundary is followed, before an intra plane's
``00 00 01 BB`` (or the end code), by a one-bit stuffing ``0``: with the segment's trailing
zeros that can make 22 zeros inside the decoder's 14-bit look-ahead, which the reference
decoder reads as a stuffing error (a live soak session hit it). The encoder must check that
continuation too; these streams, with intra frames and ends at random points, all decode.
"""

import numpy as np
import pytest

from service.fap.fba import EncoderOptions, FbaEncoder, _continuations, _lookahead_safe, decode


def test_start_code_continuation_after_a_frame_one_bit_short_of_a_byte():
    p_header, start_code = _continuations(7)
    assert p_header[:3] == (0, 0, 1)
    assert start_code == (0,) * 14  # stuffing '0', then the start code's zeros
    assert _continuations(0)[1][:8] == (0, 1, 1, 1, 1, 1, 1, 1)


def test_check_sees_a_start_code_after_a_frame_one_bit_short_of_a_byte():
    # a frame of 15 bits whose segment ends with 8 zeros: stuffing '0' + 13 start-code zeros
    bits = [1] * 7 + [0] * 8
    assert not _lookahead_safe(bits, [(15, 8)], start_bit=0)
    # one bit more and the stuffing has a '1' before the start code: safe
    assert _lookahead_safe([1] * 8 + [0] * 8, [(16, 8)], start_bit=0)
    # fewer trailing zeros: the 14-bit window cannot reach 22
    assert _lookahead_safe([1] * 12 + [0] * 3, [(15, 3)], start_bit=0)


@pytest.mark.parametrize("seed", range(6))
def test_random_intra_frames_and_ends_decode(seed):
    rng = np.random.default_rng(seed)
    for _ in range(20):
        enc = FbaEncoder(EncoderOptions(fap_quant=int(rng.choice([1, 3, 10])),
                                        intra_period=int(rng.integers(2, 40))))  # fmt: skip
        chunks = [enc.header()]
        values = np.zeros(69, dtype=np.int64)
        t = 0
        for _ in range(int(rng.integers(5, 80))):
            values[3:] += rng.integers(-30, 31, 66)
            if rng.random() < 0.05:
                values[3:] = rng.integers(-3000, 3001, 66)
            t += int(rng.choice([40, 40, 80, 120, 1000]))
            faps = {f: int(values[f]) for f in range(3, 69)}
            intra = bool(rng.random() < 0.2)
            chunks.append(enc.encode_frame(faps, force_intra=intra, pts_ms=t))
        chunks.append(enc.end())
        decode(b"".join(chunks))
