"""Rooms: a session publishes its FBA stream, watchers on /v1/rooms/{room} receive it."""

from __future__ import annotations

import asyncio
import json

import pytest
from starlette.websockets import WebSocketDisconnect

from service.fap.fba import EncoderOptions, FbaEncoder, decode
from service.web.protocol import CloseCode
from service.web.rooms import FBA_HEADER, SNAPSHOT_WINDOW, PublisherInfo, RoomHub

from .helpers import frame, hello


def _watch(ws, room_state="waiting", **kw):
    ws.send_text(json.dumps({"type": "watch", "protocol": 1, **kw}))
    msg = ws.receive_json()
    assert msg["type"] == "room" and msg["state"] == room_state, msg
    return msg


def _watch_all(ws):
    """Messages (types) and the concatenated binary stream until the end message."""
    types, data, frames = [], b"", []
    while True:
        m = ws.receive_json()
        types.append(m["type"])
        n = m.get("fba_bytes") or m.get("fba_header_bytes") or 0
        if n:
            chunk = ws.receive_bytes()
            assert len(chunk) == n
            data += chunk
        if m["type"] == "frame":
            frames.append(m)
        if m["type"] == "end":
            return types, data, frames, m


def _publish(p, jpegs, room="r1", start=0, end=True, **kw):
    """Send frames; returns the publisher's stream bytes and replies."""
    stream, replies = b"", []
    for i, j in enumerate(jpegs, start):
        p.send_bytes(frame(i, i * 40, j))
    if end:
        p.send_text(json.dumps({"type": "end"}))
    n = len(jpegs)
    while True:
        m = p.receive_json()
        if m["type"] == "calibration":
            continue
        if m.get("fba_bytes"):
            stream += p.receive_bytes()
        if m["type"] == "frame":
            replies.append(m)
            if not end and len(replies) == n:
                return stream, replies
        if m["type"] == "end":
            return stream, replies


def _open_publisher(p, room="r1", **kw):
    p.send_text(hello(room=room, **kw))
    ready = p.receive_json()
    assert ready["type"] == "ready", ready
    return p.receive_bytes() if ready["fba_header_bytes"] else b""


def test_early_watcher_gets_the_whole_stream(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/rooms/r1") as w:
        _watch(w)
        with c.websocket_connect("/v1/track") as p:
            header = _open_publisher(p)
            stream, replies = _publish(p, jpegs[:40])
        types, data, frames, end = _watch_all(w)
        with pytest.raises(WebSocketDisconnect) as closed:
            w.receive_json()
        assert closed.value.code == 1000
    assert types[0] == "publisher"
    assert "snapshot" in types  # the publisher was tracking
    assert [f["seq"] for f in frames] == list(range(40))
    assert frames[0]["intra"]
    # byte for byte the publisher's own stream: header, every chunk, the end chunk
    assert data == header + stream
    assert len(decode(data)) == 40


def test_snapshot_carries_the_mesh_on_a_jpeg(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/rooms/snap") as w:
        _watch(w)
        with c.websocket_connect("/v1/track") as p:
            _open_publisher(p, room="snap")
            _, replies = _publish(p, jpegs[:40])
        n_frames = 0
        while (m := w.receive_json())["type"] != "snapshot":
            n_frames += m["type"] == "frame"
            if m.get("fba_bytes") or m.get("fba_header_bytes"):
                w.receive_bytes()
    # chosen among the first SNAPSHOT_WINDOW tracked frames: sent after them
    tracked = [r for r in replies if r["status"] == "tracking"]
    assert n_frames >= SNAPSHOT_WINDOW
    assert tracked[SNAPSHOT_WINDOW - 1]["seq"] < n_frames
    assert m["width"] == 400 and m["height"] == 300
    assert len(m["points"]) == 113
    import base64

    assert base64.b64decode(m["jpeg_base64"])[:2] == b"\xff\xd8"


def test_late_watcher_starts_at_an_intra_frame(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/track") as p:
        header = _open_publisher(p, room="late", fba={"intra_period": 1000})
        own, replies = _publish(p, jpegs[:10], end=False)
        with c.websocket_connect("/v1/rooms/late") as w:
            _watch(w, room_state="live")
            m = w.receive_json()
            assert m["type"] == "publisher" and set(m["fapu"]) == {
                "IRISD", "ES", "ENS", "MNS", "MW", "AU"}  # fmt: skip
            assert w.receive_bytes() == FBA_HEADER
            more, replies2 = _publish(p, jpegs[10:30], start=10)
            types, data, frames, end = _watch_all(w)
    # the watcher's first frame is the intra frame the server coded because it joined
    assert frames[0]["intra"] and frames[0]["seq"] >= 10
    first = frames[0]["seq"]
    by_seq = {r["seq"]: r for r in replies + replies2}
    assert by_seq[first]["intra"]  # periodic intra is 1000 frames: it was requested
    assert not any(by_seq[s]["intra"] for s in range(1, 10))
    watched = decode(FBA_HEADER + data)
    full = decode(header + own + more)
    # the watcher's frames are the publisher's frames from that intra frame on
    assert [f.faps for f in watched] == [f.faps for f in full[-len(watched):]]
    # its own stream starts at time 0; the spacing is the publisher's
    t0 = full[-len(watched)].pts_ms
    assert [f.pts_ms for f in watched] == [f.pts_ms - t0 for f in full[-len(watched):]]
    assert [f["seq"] for f in frames] == list(range(first, 30))


def test_publisher_that_drops_ends_the_room(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/rooms/gone") as w:
        _watch(w)
        with c.websocket_connect("/v1/track") as p:
            _open_publisher(p, room="gone")
            _publish(p, jpegs[:8], end=False)
        # the publisher's socket closed without an end message
        types, data, frames, end = _watch_all(w)
        with pytest.raises(WebSocketDisconnect) as closed:
            w.receive_json()
    assert closed.value.code == 1000
    assert end["fba_bytes"] == 5 and data.endswith(b"\x00\x00\x01\xb1")  # tail + end code
    assert len(decode(data)) == 8


def test_many_watchers_get_the_same_stream(app_factory, jpegs):
    from contextlib import ExitStack

    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, ExitStack() as stack:
        watchers = [stack.enter_context(c.websocket_connect("/v1/rooms/many")) for _ in range(12)]
        for w in watchers:
            _watch(w)
        with c.websocket_connect("/v1/track") as p:
            header = _open_publisher(p, room="many")
            stream, _ = _publish(p, jpegs[:20])
        datas = [_watch_all(w)[1] for w in watchers]
    assert all(d == header + stream for d in datas)


def test_second_publisher_is_refused_4010(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/track") as p:
        _open_publisher(p, room="busy")
        with c.websocket_connect("/v1/track") as p2:
            p2.send_text(hello(room="busy"))
            msg = p2.receive_json()
            assert msg == {"type": "close", "code": 4010, "reason": msg["reason"]}
            with pytest.raises(WebSocketDisconnect) as closed:
                p2.receive_json()
            assert closed.value.code == CloseCode.ROOM_BUSY == 4010


def test_room_is_free_again_after_the_publisher_left(app_factory, jpegs):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c:
        for _ in range(2):
            with c.websocket_connect("/v1/track") as p:
                _open_publisher(p, room="again")
                _publish(p, jpegs[:2])


@pytest.mark.parametrize(
    ("path", "message", "code"),
    [
        ("/v1/rooms/ok", "not json", 4000),
        ("/v1/rooms/ok", json.dumps({"type": "watch", "extra": 1}), 4000),
        ("/v1/rooms/ok", json.dumps({"type": "watch", "protocol": 2}), 4002),
        ("/v1/rooms/" + "x" * 65, json.dumps({"type": "watch"}), 4000),
        ("/v1/rooms/bad.name", json.dumps({"type": "watch"}), 4000),
    ],
)
def test_bad_watch_messages(app_factory, path, message, code):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect(path) as w:
        w.send_text(message)
        assert w.receive_json()["code"] == code
        with pytest.raises(WebSocketDisconnect) as closed:
            w.receive_json()
        assert closed.value.code == code


def test_bad_room_in_hello_is_refused(app_factory):
    from fastapi.testclient import TestClient

    with TestClient(app_factory()) as c, c.websocket_connect("/v1/track") as p:
        p.send_text(hello(room="no spaces"))
        msg = p.receive_json()
        assert msg["code"] == 4000 and "room" in msg["reason"]


def test_watcher_api_key_and_limits(app_factory, jpegs):
    from fastapi.testclient import TestClient

    app = app_factory(api_keys=frozenset({"k1"}), max_watchers=1, idle_timeout_s=0.5)
    with TestClient(app) as c:
        with c.websocket_connect("/v1/rooms/k") as w:
            w.send_text(json.dumps({"type": "watch"}))
            assert w.receive_json()["code"] == 4001
        with c.websocket_connect("/v1/rooms/k") as w:
            _watch(w, api_key="k1")
            with c.websocket_connect("/v1/rooms/k") as w2:
                w2.send_text(json.dumps({"type": "watch", "api_key": "k1"}))
                assert w2.receive_json()["code"] == 1013
            # nobody publishes within the idle timeout: 4008
            with pytest.raises(WebSocketDisconnect) as closed:
                w.receive_json()
            assert closed.value.code == 4008


# -- a slow watcher (the fan-out itself, over real FBA chunks) ---------------------------------


class _StuckSocket:
    """A watcher socket whose reader stopped: every send waits until ``release``."""

    def __init__(self) -> None:
        self.open = asyncio.Event()
        self.sent: list[str | bytes] = []

    async def send_text(self, text: str) -> None:
        await self.open.wait()
        self.sent.append(text)

    async def send_bytes(self, data: bytes) -> None:
        await self.open.wait()
        self.sent.append(data)


def _chunks(n, intra_period):
    enc = FbaEncoder(EncoderOptions(intra_period=intra_period))
    enc.header()
    out = []
    for k in range(n):
        chunk = enc.encode_frame({3: 10 * k, 5: -k}, pts_ms=40 * k)
        out.append((chunk, enc.chunk_intra, enc.tail(), enc.reconstruction))
    return out


def test_slow_watcher_is_resynchronised_and_never_blocks_the_publisher():
    async def main():
        hub = RoomHub(max_watcher_queue=5)
        pub = hub.publish(PublisherInfo("s", "sid", 25.0, {"ES": 1.0}))
        fast, slow = await hub.attach("s"), await hub.attach("s")
        fast_ws, slow_ws = _StuckSocket(), _StuckSocket()
        fast_ws.open.set()
        t_fast = asyncio.create_task(fast.run(fast_ws, 30.0, 30.0))
        t_slow = asyncio.create_task(slow.run(slow_ws, 30.0, 30.0))
        chunks = _chunks(70, intra_period=20)
        requests = []
        for k, (chunk, intra, tail, _) in enumerate(chunks):
            # synchronous: the publisher never waits for a watcher
            pub.frame({"seq": k, "timestamp_ms": 40 * k, "status": "tracking"}, chunk, intra, tail)
            requests.append(pub.take_intra_request())
            if k == 55:  # the slow reader reads again
                assert slow.n_dropped > 0 and fast.n_dropped == 0
                slow_ws.open.set()
            await asyncio.sleep(0)
        pub.leave()
        assert any(requests[25:40])  # the slow watcher asked for an intra frame
        assert await t_fast == CloseCode.NORMAL
        assert await t_slow == CloseCode.NORMAL
        return fast_ws.sent, slow_ws.sent, chunks, slow.n_dropped

    fast, slow, chunks, n_dropped = asyncio.run(main())
    fast_stream = b"".join(m for m in fast if isinstance(m, bytes))
    slow_stream = b"".join(m for m in slow if isinstance(m, bytes))
    all_frames = decode(fast_stream)
    assert [f.faps for f in all_frames] == [c[3].faps for c in chunks]
    got = decode(slow_stream)  # still one valid stream, with a gap
    assert 0 < len(got) <= 70 - n_dropped
    texts = [json.loads(m) for m in slow if isinstance(m, str)]
    frames = [t for t in texts if t["type"] == "frame"]
    # it restarted at an intra frame after the drop, and got every frame from there
    assert frames[0]["intra"] and frames[0]["seq"] > 0
    assert [f["seq"] for f in frames] == list(range(frames[0]["seq"], 70))
    assert [f.faps for f in got] == [c[3].faps for c in chunks[frames[0]["seq"]:]]
    assert texts[-1]["type"] == "end" and texts[-1]["n_dropped"] == n_dropped


def test_stuck_watcher_is_closed_4009():
    async def main():
        hub = RoomHub(max_watcher_queue=5)
        hub.publish(PublisherInfo("t", "sid", 25.0, {}))
        w = await hub.attach("t")
        return await w.run(_StuckSocket(), 0.2, 30.0)

    assert asyncio.run(main()) == CloseCode.NOT_READING
