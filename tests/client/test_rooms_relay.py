"""Rooms across two replicas relayed through a real Redis (``FACETRACK_ROOMS_REDIS_URL``).

Two real uvicorn processes share one ``redis-server`` on loopback; the publisher streams to
replica A with the real client, watchers watch on replica B.
"""

from __future__ import annotations

import asyncio
import shutil
import subprocess
import time

import pytest
from websockets.asyncio.client import connect

from client.api import watch_room
from client.sources import open_source
from client.stream import stream_source
from service.fap.fba import decode

from .conftest import clip_path, free_port, start_server, stop_server

pytestmark = pytest.mark.skipif(
    shutil.which("redis-server") is None,
    reason="redis-server is not installed (.ci/run installs Debian's redis-server)",
)


@pytest.fixture(scope="module")
def redis_url(tmp_path_factory):
    port = free_port()
    d = tmp_path_factory.mktemp("redis")
    proc = subprocess.Popen(
        ["redis-server", "--port", str(port), "--bind", "127.0.0.1", "--save", "",
         "--appendonly", "no", "--dir", str(d)],
        stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
    )  # fmt: skip
    deadline = time.monotonic() + 10
    while subprocess.run(["redis-cli", "-p", str(port), "ping"], capture_output=True,
                         text=True).stdout.strip() != "PONG":  # fmt: skip
        assert time.monotonic() < deadline and proc.poll() is None, "redis-server did not start"
        time.sleep(0.1)
    yield f"redis://127.0.0.1:{port}/0"
    proc.terminate()
    proc.wait(10)


@pytest.fixture(scope="module")
def replicas(tmp_path_factory, redis_url):
    tmp = tmp_path_factory.mktemp("replicas")
    a = start_server(tmp, FACETRACK_ROOMS_REDIS_URL=redis_url)
    b = start_server(tmp, FACETRACK_ROOMS_REDIS_URL=redis_url)
    yield a, b
    stop_server(a)
    stop_server(b)


def _url(server, room):
    return f"ws://127.0.0.1:{server.port}/v1/rooms/{room}"


def test_watcher_on_another_replica_gets_the_whole_stream(replicas, tmp_path):
    a, b = replicas

    async def main():
        fh = (tmp_path / "b.fba").open("wb")
        fa = (tmp_path / "a.fba").open("wb")
        local = asyncio.create_task(watch_room(_url(a, "x1"), fba_file=fa))
        remote = asyncio.create_task(watch_room(_url(b, "x1"), fba_file=fh))
        await asyncio.sleep(0.5)
        src = open_source(str(clip_path()), max_frames=50)
        summary = await stream_source(a.ws_url, src, mode="live", paced=True, room="x1",
                                      fba_path=tmp_path / "pub.fba")  # fmt: skip
        res_a, res_b = await asyncio.gather(local, remote)
        fh.close()
        fa.close()
        return summary, res_a, res_b

    summary, res_a, res_b = asyncio.run(main())
    assert res_b.close_code == 1000
    assert [f["seq"] for f in res_b.frames] == [r["seq"] for r in summary.replies]
    published = (tmp_path / "pub.fba").read_bytes()
    assert (tmp_path / "b.fba").read_bytes() == published
    # relay latency: the same frame's arrival at the remote watcher vs the local one
    by_seq_a = dict(zip([f["seq"] for f in res_a.frames], res_a.arrivals, strict=True))
    delays = [t - by_seq_a[f["seq"]] for f, t in zip(res_b.frames, res_b.arrivals, strict=True)]
    assert sorted(delays)[len(delays) // 2] < 0.05, delays  # median under 50 ms on loopback
    assert b.metric("facetrack_room_relay_seconds_count") >= len(res_b.frames)


def test_late_watcher_on_another_replica_starts_intra(replicas, tmp_path):
    a, b = replicas

    async def main():
        src = open_source(str(clip_path()), max_frames=60)
        pub = asyncio.create_task(stream_source(
            a.ws_url, src, mode="live", paced=True, room="x2", fba={"intra_period": 10000}))
        await asyncio.sleep(1.0)
        fh = (tmp_path / "late.fba").open("wb")
        res = await watch_room(_url(b, "x2"), fba_file=fh)
        fh.close()
        return await pub, res

    summary, res = asyncio.run(main())
    assert [m["type"] for m in res.messages][:2] == ["room", "publisher"]
    assert res.messages[0]["state"] == "live"
    assert res.frames[0]["intra"] and res.frames[0]["seq"] > 5
    by_seq = {r["seq"]: r for r in summary.replies}
    assert by_seq[res.frames[0]["seq"]]["intra"]  # asked for across the relay
    assert any(m["type"] == "snapshot" for m in res.messages)  # from the info key
    frames = decode((tmp_path / "late.fba").read_bytes())
    assert frames[0].is_intra and len(frames) >= len(res.frames)


def test_room_busy_across_replicas(replicas, jpegs):
    a, b = replicas

    async def main():
        hello = '{"type": "hello", "frame": {"encoding": "jpeg"}, "room": "x3"}'
        async with connect(a.ws_url) as first:
            await first.send(hello)
            assert '"ready"' in await first.recv()
            await first.recv()  # the header
            async with connect(b.ws_url) as second:
                await second.send(hello)
                refused = await second.recv()
                await asyncio.sleep(0.1)
                return refused, second.close_code

    refused, code = asyncio.run(main())
    assert '"code": 4010' in refused and code == 4010


def test_publishers_replica_dies_remote_watchers_get_the_end(redis_url, tmp_path):
    a = start_server(tmp_path, FACETRACK_ROOMS_REDIS_URL=redis_url)
    b = start_server(tmp_path, FACETRACK_ROOMS_REDIS_URL=redis_url)
    try:
        async def main():
            src = open_source(str(clip_path()), max_frames=500)
            pub = asyncio.create_task(stream_source(a.ws_url, src, mode="live", paced=True,
                                                    room="x4", max_reconnects=0))  # fmt: skip
            await asyncio.sleep(1.0)
            fh = (tmp_path / "died.fba").open("wb")
            watch = asyncio.create_task(watch_room(_url(b, "x4"), fba_file=fh))
            await asyncio.sleep(1.5)
            a.proc.kill()  # SIGKILL: no end event; the owner key expires
            t0 = time.monotonic()
            res = await asyncio.wait_for(watch, 30)
            fh.close()
            pub.cancel()
            return res, time.monotonic() - t0

        res, waited = asyncio.run(main())
        assert res.close_code == 1000 and res.messages[-1]["type"] == "end"
        assert waited < 12
        assert len(decode((tmp_path / "died.fba").read_bytes())) >= len(res.frames)
    finally:
        for s in (a, b):
            stop_server(s)
