"""Property-based fuzzing (Hypothesis) of the FBA decoder: random and mutated streams give
the good frames and a clear FbaError, never another exception, never a hang."""

from __future__ import annotations

from datetime import timedelta

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from service.fap.fba import FbaError, decode_partial

from .test_fba_errors import FRAMES, STREAM

FUZZ = settings(max_examples=200, deadline=timedelta(seconds=5),
                suppress_health_check=[HealthCheck.too_slow])  # fmt: skip


def _check(data: bytes) -> None:
    frames, err = decode_partial(data)
    assert err is None or isinstance(err, FbaError)
    assert all(f.index == k for k, f in enumerate(frames))


@FUZZ
@given(st.binary(max_size=300))
def test_random_bytes(body):
    _check(body)
    _check(b"\x00\x00\x01\xba" + body)


@st.composite
def mutated_stream(draw) -> bytes:
    data = bytearray(STREAM)
    for _ in range(draw(st.integers(1, 5))):
        kind = draw(st.sampled_from(["flip", "cut", "insert", "dup"]))
        pos = draw(st.integers(4, len(data) - 1)) if len(data) > 5 else 4
        if kind == "flip" and len(data) > 5:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif kind == "cut":
            del data[pos : pos + draw(st.integers(1, 8))]
        elif kind == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=8))
        else:
            data[pos:pos] = data[pos : pos + draw(st.integers(2, 40))] * draw(st.integers(1, 8))
    return bytes(data)


@FUZZ
@given(mutated_stream())
def test_mutated_streams(data):
    _check(data)


@FUZZ
@given(st.integers(0, len(STREAM)))
def test_any_prefix_decodes_its_good_frames(cut):
    frames, err = decode_partial(STREAM[:cut])
    assert frames == FRAMES[: len(frames)]
    assert (err is None) == (cut == len(STREAM))
