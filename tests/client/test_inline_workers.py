"""``facetrack serve --compute inline``: workers that track their own sessions, each new
connection handed to the worker holding the fewest (a real server, the real client)."""

from __future__ import annotations

import asyncio
import os
import signal
import time
from pathlib import Path

import httpx
import pytest

from client.sources import open_source
from client.stream import stream_source

from .conftest import clip_path, start_server, stop_server


def _workers(root: int) -> list[int]:
    """The server's worker processes: the acceptor's children that run the app."""
    kids = []
    for task in Path(f"/proc/{root}/task").iterdir():
        kids += [int(c) for c in (task / "children").read_text().split()]
    return [k for k in kids if "resource_tracker" not in Path(f"/proc/{k}/cmdline").read_text()]


def _established(pid: int, port: int) -> int:
    """TCP connections to ``port`` that process ``pid`` holds open."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    n = 0
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            local_port, state, inode = int(f[1].rsplit(":", 1)[1], 16), f[3], f[9]
            n += local_port == port and state == "01" and inode in inodes
    return n


@pytest.fixture()
def inline_server(tmp_path):
    s = start_server(tmp_path, workers=2, FACETRACK_COMPUTE="inline")
    yield s
    stop_server(s)


def test_sessions_are_spread_evenly_and_a_lost_worker_is_replaced(inline_server):
    s = inline_server
    workers = _workers(s.proc.pid)
    assert len(workers) == 2
    counts: list[int] = []

    async def sessions(n: int, count: bool = True):
        async def one():
            src = open_source(str(clip_path()), max_frames=40)
            return await stream_source(s.ws_url, src, mode="lossless", paced=True)

        async def watch():
            await asyncio.sleep(1.0)  # all connected, all streaming
            if count:
                counts.extend(_established(w, s.port) for w in workers)

        *results, _ = await asyncio.gather(*(one() for _ in range(n)), watch())
        return results

    results = asyncio.run(sessions(6))
    assert sorted(counts) == [3, 3], counts  # balanced, not whichever worker woke first
    for r in results:
        assert r.end is not None and r.end.n_frames == 40 and not r.errors
    assert [(x["pose"], x["faps"]) for x in results[0].replies] == [
        (x["pose"], x["faps"]) for x in results[1].replies]  # fmt: skip

    os.kill(workers[0], signal.SIGKILL)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        now = _workers(s.proc.pid)
        if len(now) == 2 and workers[0] not in now:
            break
        time.sleep(0.2)
    assert workers[0] not in _workers(s.proc.pid)
    results = asyncio.run(sessions(4, count=False))  # served by the survivor and the new one
    for r in results:
        assert r.end is not None and r.end.n_frames == 40 and not r.errors
    assert httpx.get(s.http_url + "/readyz", timeout=5).status_code == 200


def test_sigterm_stops_every_worker(tmp_path):
    s = start_server(tmp_path, workers=2, FACETRACK_COMPUTE="inline")
    workers = _workers(s.proc.pid)
    assert len(workers) == 2
    s.proc.send_signal(signal.SIGTERM)
    assert s.proc.wait(20) == 0
    for w in workers:
        assert not Path(f"/proc/{w}").exists() or "Z" in Path(f"/proc/{w}/stat").read_text()
    s.log.close()
