"""The FBA stream clock against a real server: frame times follow ``timestamp_ms``.

Live drops, a client that sends 10 fps with a 25 fps hello, a paused camera, and a resume
after the connection dropped mid-pause; the real client writes the ``.fba`` and our decoder
(reference-decoder timing rules) reads it back.
"""

from __future__ import annotations

import asyncio
import io

import pytest

from client.api import TrackClient
from client.sources import open_source
from client.stream import stream_source
from service.fap.fba import decode
from service.web.protocol import Mode

from .conftest import clip_path, start_server, stop_server

PERIOD = 40.0  # ms at 25 fps
END = b"\x00\x00\x01\xb1"


def _frame_times(stream: bytes, replies: list[dict]) -> list[tuple[int, int]]:
    """(timestamp_ms - t0, decoded PTS) of each reply's own plane (the last of its chunk)."""
    pos = 4  # the header
    out = []
    t0 = replies[0]["timestamp_ms"]
    for r in replies:
        pos += r["fba_bytes"]
        frames = decode(stream[:pos] + bytes.fromhex(r["fba_tail"]) + END)
        out.append((r["timestamp_ms"] - t0, frames[-1].pts_ms))
    return out


@pytest.fixture(scope="module")
def slow_server(tmp_path_factory):
    # at most 10 processed frames per second: a 25 fps live client loses 60 % of its frames
    s = start_server(tmp_path_factory.mktemp("slow"), FACETRACK_MAX_FPS="10")
    yield s
    stop_server(s)


def test_live_session_with_drops_decodes_in_real_time(slow_server, tmp_path):
    fba = tmp_path / "live.fba"
    src = open_source(str(clip_path()), max_frames=100)  # 4 s at 25 fps, paced
    summary = asyncio.run(
        stream_source(slow_server.ws_url, src, mode="live", paced=True, fba_path=fba)
    )
    replies = summary.replies
    assert summary.end is not None and summary.end.n_dropped >= 30, summary.end
    stream = fba.read_bytes()
    times = _frame_times(stream, replies)
    assert all(abs(t - pts) <= PERIOD / 2 + 1 for t, pts in times), times
    frames = decode(stream)
    assert len(frames) > len(replies)  # repeat planes carry the drops
    # one frame per reply would have made the 4 s play in len(replies) * 40 ms
    assert frames[-1].pts_ms >= replies[-1]["timestamp_ms"] - replies[0]["timestamp_ms"] - 20
    assert len(replies) * PERIOD < 0.6 * (frames[-1].pts_ms + PERIOD)


async def _send(url, jpegs, timestamps, fba, **kw):
    async with TrackClient(url, frame={"encoding": "jpeg"}, mode=Mode.LOSSLESS, fps=25.0,
                           fba_file=fba, **kw) as c:  # fmt: skip
        for j, t in zip(jpegs, timestamps, strict=False):
            await c.send(j, t)
        await c.end()
        replies = []
        async for ev in c.events():
            if hasattr(ev, "reply"):
                replies.append(ev.reply.model_dump())
        return replies


def _replies(url, jpegs, timestamps):
    fba = io.BytesIO()
    replies = asyncio.run(_send(url, jpegs, timestamps, fba))
    return fba.getvalue(), replies


def test_slow_sender_10fps_with_25fps_hello(server, jpegs):
    ts = [1000 + 100 * k for k in range(30)]
    stream, replies = _replies(server.ws_url, jpegs, ts)
    assert len(replies) == 30
    times = _frame_times(stream, replies)
    assert all(abs(t - pts) <= PERIOD / 2 for t, pts in times), times
    assert abs(decode(stream)[-1].pts_ms - 2900) <= PERIOD / 2  # 2.5 periods apart: ±20 ms


def test_paused_camera(server, jpegs):
    ts = [40 * k for k in range(20)] + [760 + 5000 + 40 * k for k in range(20)]
    stream, replies = _replies(server.ws_url, jpegs[:40], ts)
    times = _frame_times(stream, replies)
    assert all(abs(t - pts) <= PERIOD / 2 for t, pts in times), times
    frames = decode(stream)
    assert len(frames) == 41  # one repeat plane holds the 5 s pause
    assert max(f.n_skip for f in frames) == 5000 // 40 - 1 - 1
