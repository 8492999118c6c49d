"""Rooms, Origins and TLS against a real uvicorn process, with the real client."""

from __future__ import annotations

import asyncio
import os
import ssl
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from client.api import watch_room
from client.sources import open_source
from client.stream import stream_source
from service.fap.fba import decode

from .conftest import REPO, clip_path, free_port, start_server, stop_server


def _ctx(certfile):
    return ssl.create_default_context(cafile=str(certfile))


def _room_url(server, room):
    return f"ws://127.0.0.1:{server.port}/v1/rooms/{room}"


async def _publish_and_watch(server, room, tmp_path, n_watchers=3, max_frames=40):
    """Watchers first, then a real client publishes a clip; returns both sides."""
    files = [(tmp_path / f"w{i}.fba").open("wb") for i in range(n_watchers)]
    watchers = [asyncio.create_task(watch_room(_room_url(server, room), fba_file=f))
                for f in files]  # fmt: skip
    await asyncio.sleep(0.5)  # all of them wait in the room
    src = open_source(str(clip_path()), max_frames=max_frames)
    summary = await stream_source(server.ws_url, src, mode="lossless", paced=False,
                                  fba_path=tmp_path / "pub.fba", room=room)  # fmt: skip
    results = await asyncio.gather(*watchers)
    for f in files:
        f.close()
    return summary, results


def test_early_watchers_get_the_publishers_whole_stream(server, tmp_path):
    summary, results = asyncio.run(_publish_and_watch(server, "live-room", tmp_path))
    published = (tmp_path / "pub.fba").read_bytes()
    assert summary.end is not None and summary.end.n_frames == 40
    for i, res in enumerate(results):
        assert res.close_code == 1000
        types = [m["type"] for m in res.messages]
        assert types[:2] == ["room", "publisher"] and types[-1] == "end"
        assert [f["seq"] for f in res.frames] == list(range(40))
        # byte for byte what the publisher's own client wrote
        assert (tmp_path / f"w{i}.fba").read_bytes() == published
    out = subprocess.run([sys.executable, "-m", "service.cli", "fba", "decode",
                          str(tmp_path / "w0.fba")], cwd=REPO, capture_output=True, text=True,
                         timeout=120, check=True)  # fmt: skip
    assert out.stdout.strip()


def test_late_watcher_over_a_real_socket_starts_intra(server, tmp_path):
    async def main():
        src = open_source(str(clip_path()), max_frames=60)
        pub = asyncio.create_task(stream_source(
            server.ws_url, src, mode="live", paced=True, room="late-live",
            fba={"intra_period": 10000}))  # fmt: skip
        await asyncio.sleep(1.0)  # about 25 frames in
        fh = (tmp_path / "late.fba").open("wb")
        res = await watch_room(_room_url(server, "late-live"), fba_file=fh)
        fh.close()
        return await pub, res

    summary, res = asyncio.run(main())
    assert res.frames and res.frames[0]["intra"] and res.frames[0]["seq"] > 5
    watched = decode((tmp_path / "late.fba").read_bytes())
    assert watched[0].is_intra
    by_seq = {r["seq"]: r for r in summary.replies}
    assert by_seq[res.frames[0]["seq"]]["intra"]  # coded intra because the watcher came


# -- TLS and Origins ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def cert(tmp_path_factory):
    d = tmp_path_factory.mktemp("tls")
    subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "2",
         "-subj", "/CN=127.0.0.1", "-addext", "subjectAltName=IP:127.0.0.1,DNS:localhost",
         "-keyout", str(d / "key.pem"), "-out", str(d / "cert.pem")],
        check=True, capture_output=True, timeout=60,
    )  # fmt: skip
    return d / "cert.pem", d / "key.pem"


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory, cert):
    """``facetrack serve --ssl-certfile --ssl-keyfile`` with allowed Origins."""
    certfile, keyfile = cert
    port = free_port()
    env = dict(os.environ, PYTHONPATH=str(REPO),
               FACETRACK_ALLOWED_ORIGINS="https://app.example.com")  # fmt: skip
    log = (tmp_path_factory.mktemp("tls-log") / "server.log").open("w")
    proc = subprocess.Popen(
        [sys.executable, "-m", "tests.web.server_main", "--port", str(port), "--log-level",
         "warning", "--ssl-certfile", str(certfile), "--ssl-keyfile", str(keyfile)],
        cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert proc.poll() is None, "server exited"
        try:
            if httpx.get(f"https://127.0.0.1:{port}/readyz", verify=_ctx(certfile),
                         timeout=1).status_code == 200:  # fmt: skip
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    yield port, certfile
    proc.terminate()
    proc.wait(10)
    log.close()


def test_tls_serve_wss_with_the_real_client(tls_server, tmp_path):
    port, certfile = tls_server
    ctx = ssl.create_default_context(cafile=str(certfile))
    src = open_source(str(clip_path()), max_frames=10)
    summary = asyncio.run(stream_source(f"wss://127.0.0.1:{port}/v1/track", src,
                                        mode="lossless", paced=False, ssl=ctx,
                                        fba_path=tmp_path / "tls.fba"))  # fmt: skip
    assert summary.end is not None and summary.end.n_frames == 10
    assert len(decode((tmp_path / "tls.fba").read_bytes())) == 10
    # plain http on the TLS port is not served
    with pytest.raises(httpx.HTTPError):
        httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2)
    # the CLI takes --cafile
    out = subprocess.run(
        [sys.executable, "-m", "client", "stream", str(clip_path()), "--url",
         f"wss://127.0.0.1:{port}/v1/track", "--mode", "lossless", "--fast", "--max-frames",
         "5", "--cafile", str(certfile), "--quiet"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    assert '"frames": 5' in out.stdout


def test_origins_on_a_real_socket(tls_server):
    port, certfile = tls_server
    ctx = ssl.create_default_context(cafile=str(certfile))
    url = f"wss://127.0.0.1:{port}/v1/track"

    async def handshake(origin):
        kw = {"origin": origin} if origin else {}
        async with connect(url, ssl=ctx, **kw) as ws:
            await ws.send('{"type": "hello", "frame": {"encoding": "jpeg"}}')
            return await ws.recv()

    with pytest.raises(InvalidStatus) as refused:
        asyncio.run(handshake("https://evil.example.net"))
    assert refused.value.response.status_code == 403
    assert '"ready"' in asyncio.run(handshake("https://app.example.com"))
    assert '"ready"' in asyncio.run(handshake(None))  # the Python client sends no Origin
    assert '"ready"' in asyncio.run(handshake(f"https://127.0.0.1:{port}"))  # its own page
    base = f"https://127.0.0.1:{port}"
    pre = httpx.options(base + "/v1/track/file", verify=_ctx(certfile), headers={
        "Origin": "https://app.example.com", "Access-Control-Request-Method": "POST",
        "Access-Control-Request-Headers": "X-API-Key"})  # fmt: skip
    assert pre.status_code == 204
    assert "x-api-key" in pre.headers["access-control-allow-headers"].lower()
    bad = httpx.get(base + "/healthz", verify=_ctx(certfile),
                    headers={"Origin": "https://evil.example.net"})  # fmt: skip
    assert bad.status_code == 403


def test_watch_cli(server, tmp_path):
    async def main():
        watcher = asyncio.create_subprocess_exec(
            sys.executable, "-m", "client", "watch", "cli-room", "--url",
            f"ws://127.0.0.1:{server.port}", "--fba", str(tmp_path / "cli.fba"),
            cwd=REPO, stdout=asyncio.subprocess.PIPE)  # fmt: skip
        proc = await watcher
        await asyncio.sleep(1.5)  # the CLI starts and waits in the room
        src = open_source(str(clip_path()), max_frames=10)
        await stream_source(server.ws_url, src, mode="lossless", paced=False, room="cli-room")
        out, _ = await asyncio.wait_for(proc.communicate(), 60)
        return proc.returncode, out.decode()

    rc, out = asyncio.run(main())
    assert rc == 0 and '"frames": 10' in out
    assert len(decode(Path(tmp_path / "cli.fba").read_bytes())) == 10


def test_server_stop_leaves_the_watchers_stream_valid(tmp_path):
    """SIGTERM on the server: the watcher is closed (1012, or 1000 after the room's end) and
    the stream it wrote stays valid (the client closes it at its last chunk)."""
    s = start_server(tmp_path)
    try:
        async def main():
            src = open_source(str(clip_path()), max_frames=400)
            pub = asyncio.create_task(stream_source(s.ws_url, src, mode="live", paced=True,
                                                    room="stop", max_reconnects=0))  # fmt: skip
            await asyncio.sleep(1.0)
            fh = (tmp_path / "stop.fba").open("wb")
            watch = asyncio.create_task(watch_room(_room_url(s, "stop"), fba_file=fh))
            await asyncio.sleep(1.0)
            s.proc.terminate()
            res = await asyncio.wait_for(watch, 30)
            fh.close()
            with pytest.raises(Exception):  # noqa: B017  (the publisher loses its server)
                await pub
            return res

        res = asyncio.run(main())
        assert res.close_code in (1000, 1012) and len(res.frames) > 5
        assert len(decode((tmp_path / "stop.fba").read_bytes())) >= len(res.frames) - 1
    finally:
        stop_server(s)
