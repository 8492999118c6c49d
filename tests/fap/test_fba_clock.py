"""The FBA stream clock: frame times follow ``pts_ms`` within half a frame period.

Decoded with our decoder, which follows the reference convention (docs/mpeg4_fba.md §3:
the skip count sent in frame k delays frame k+1; PTS is the truncated float sum).
"""

import numpy as np
import pytest

from service.fap.fba import EncoderOptions, FbaEncoder, decode

FPS = 25.0
PERIOD = 1000.0 / FPS


def _encode(timestamps, *, intra_period=250, rng_seed=0, plane_start_codes="intra"):
    rng = np.random.default_rng(rng_seed)
    enc = FbaEncoder(EncoderOptions(frame_rate=FPS, intra_period=intra_period,
                                    plane_start_codes=plane_start_codes))
    chunks = [enc.header()]
    planes_per_frame, recon, chunk_intra = [], [], []
    value = 0
    n_before = 0
    for t in timestamps:
        value += int(rng.integers(-40, 41))
        chunks.append(enc.encode_frame({3: value, 5: -value // 2}, pts_ms=t - timestamps[0]))
        planes_per_frame.append(enc.n_frames - n_before)
        n_before = enc.n_frames
        recon.append(enc.reconstruction)
        chunk_intra.append(enc.chunk_intra)
    chunks.append(enc.end())
    return chunks, planes_per_frame, recon, chunk_intra


def _check_times(timestamps, **kw):
    chunks, planes, recon, _ = _encode(timestamps, **kw)
    frames = decode(b"".join(chunks))
    assert len(frames) == sum(planes)
    ends = np.cumsum(planes) - 1  # each input frame is the last plane of its chunk
    for k, i in enumerate(ends):
        f = frames[i]
        assert f.faps == recon[k].faps
        assert f.pts_ms == recon[k].pts_ms
        assert abs(f.pts_ms - (timestamps[k] - timestamps[0])) <= PERIOD / 2 + 1, (k, f.pts_ms)
        if planes[k] == 2:  # the repeat plane holds the previous frame's values
            assert frames[i - 1].faps == frames[i - 2].faps
    return frames, planes


def test_regular_frames_need_no_repeat():
    ts = [1000 + 40 * k for k in range(100)]
    frames, planes = _check_times(ts)
    assert planes == [1] * 100
    assert [f.n_skip for f in frames] == [0] * 100


def test_live_drops_keep_real_time():
    rng = np.random.default_rng(1)
    # a 10 s session at 25 fps of which about a third of the frames were dropped
    ts = [40 * k for k in range(250) if k == 0 or rng.random() > 0.35]
    frames, planes = _check_times(ts)
    assert max(planes) == 2
    last = frames[-1]
    assert abs(last.pts_ms - ts[-1]) <= PERIOD / 2 + 1
    assert last.pts_ms + PERIOD >= 9960  # the stream lasts its 10 s, not 6.5 s


def test_slow_sender_10fps_with_25fps_hello():
    ts = [5 + 100 * k for k in range(50)]
    frames, _ = _check_times(ts)
    assert abs(frames[-1].pts_ms - 4900) <= PERIOD / 2


def test_paused_camera():
    ts = [40 * k for k in range(20)] + [40 * 19 + 7000 + 40 * k for k in range(20)]
    frames, planes = _check_times(ts)
    # one repeat plane carries the whole pause: 7 s = 175 periods, skip 173
    assert sum(p - 1 for p in planes) == 1
    assert max(f.n_skip for f in frames) == 173


def test_repeat_before_an_intra_frame_is_intra():
    ts = [40 * k for k in range(10)] + [40 * 9 + 200]
    chunks, planes, recon, chunk_intra = _encode(ts, intra_period=10)
    assert planes[-1] == 2 and recon[-1].is_intra and chunk_intra[-1]
    assert chunks[-2][1:5] == b"\x00\x00\x01\xbb"  # the chunk starts with stuffing + PSC
    frames = decode(b"".join(chunks))
    assert frames[-2].is_intra and frames[-1].is_intra


@pytest.mark.parametrize("psc", ["none", "intra", "all"])
def test_random_gaps_all_start_code_modes(psc):
    rng = np.random.default_rng(7)
    ts = np.cumsum(rng.choice([40, 41, 39, 80, 120, 400, 3000], size=200)).tolist()
    _check_times(ts, intra_period=17, plane_start_codes=psc)


def test_set_clock_continues_a_stream():
    ts = [40 * k for k in range(30)] + [40 * 29 + 1000 + 40 * k for k in range(10)]
    enc = FbaEncoder(EncoderOptions(frame_rate=FPS))
    chunks = [enc.header()]
    for t in ts[:30]:
        chunks.append(enc.encode_frame({3: t}, pts_ms=t))
    next_pts, tail = enc.next_pts_ms, enc.tail()
    # a new encoder (another replica) continues the clock; the first frame is intra
    enc2 = FbaEncoder(EncoderOptions(frame_rate=FPS))
    enc2.header()
    enc2.set_clock(next_pts)
    resumed = [enc2.encode_frame({3: t}, pts_ms=t) for t in ts[30:]]
    assert resumed[0][1:5] == b"\x00\x00\x01\xbb"
    stream = b"".join(chunks) + tail + resumed[0][1:] + b"".join(resumed[1:]) + enc2.end()
    frames = decode(stream)
    real = [f for f in frames if f.faps[3] in ts]
    assert [f.pts_ms for f in real[-10:]] == [round(t) for t in ts[30:]]
