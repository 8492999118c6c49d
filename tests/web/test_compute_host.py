"""The compute host: moving sessions between processes, replies rendered where frames are
tracked, the detection process (fair compute)."""

from __future__ import annotations

import json
import os
import signal
import time
from dataclasses import replace

import numpy as np
import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from service.core.types import Pose
from service.session import SessionOptions, TrackingSession
from service.web.compute import (
    Frame,
    HostedSession,
    ReplyOptions,
    Served,
    frame_reply_json,
    serve_frame,
    track_frame,
)
from service.web.frames import FrameSpec
from service.web.protocol import CloseCode, FrameEncoding, FrameReply, ResumeState

from .helpers import frame, open_session, recv_reply

URL = "/v1/track"
SPEC = FrameSpec(FrameEncoding.JPEG, None, None, 1 << 24)


@pytest.mark.parametrize("move_at", [0, 3, 9])
def test_session_state_moves_exactly(model, jpegs, move_at):
    """A session rebuilt from its exported state (over the same shared model) continues
    with the same FAPs and FBA bytes as the one that stayed; the model is not copied."""
    stay = TrackingSession(model, SessionOptions(fps=25, intra_period=7))
    stay.header()
    moved = None
    for i, jpeg in enumerate(jpegs[:16]):
        if i == move_at:
            state = stay.export_state()
            assert len(state) < 1_000_000  # the model (2.7 MB of arrays) is a reference
            moved = TrackingSession.from_state(model, state)
            assert moved._tracker.model is model
        a = track_frame(stay, SPEC, Frame(i, 0, i * 40, jpeg, 0.0))
        if moved is not None:
            b = track_frame(moved, SPEC, Frame(i, 0, i * 40, jpeg, 0.0))
            assert (a.frame.chunk, a.frame.faps, a.frame.tail) == (
                b.frame.chunk, b.frame.faps, b.frame.tail)
            assert a.frame.result.status == b.frame.result.status
    assert moved is not None and moved.end() == stay.end()


def _pydantic_reply(fr: Frame, sf, track_ms: float, o: ReplyOptions) -> dict:
    """The reply as the event loop built it before (FrameReply), as the oracle."""
    r = sf.result
    mesh = o.points or o.landmarks
    d = r.to_json(with_points=mesh) if (o.json_params or mesh) else {}
    reply = FrameReply(
        seq=fr.seq,
        timestamp_ms=fr.timestamp_ms,
        status=str(r.status),
        pose=d.get("pose") if o.json_params else None,
        action_units=d.get("action_units") if o.json_params else None,
        faps={str(k): v for k, v in sf.faps.items()} if (o.json_params or o.fap) else None,
        error=d.get("error") if o.json_params else None,
        n_iters=r.n_iters if o.json_params else None,
        converged=r.converged if o.json_params else None,
        points=d.get("points") if o.points else None,
        landmarks=d.get("landmarks68") if o.landmarks else None,
        track_ms=round(track_ms, 3),
        latency_ms=1.25,
        n_dropped=3,
        fba_bytes=len(sf.chunk) if o.fba else 0,
        fba_tail=sf.tail.hex() if o.fba else "",
        intra=sf.intra,
        resume=ResumeState(session_id='s"1', n_frames=7, n_dropped=3, last_seq=fr.seq,
                           last_timestamp_ms=fr.timestamp_ms, fba_t0_ms=sf.clock[0],
                           fba_next_pts_ms=sf.clock[1]),
    )
    return json.loads(reply.model_dump_json(exclude_none=True))


@pytest.mark.parametrize(
    "outputs",
    [ReplyOptions(), ReplyOptions(points=True), ReplyOptions(json_params=False, fap=True),
     ReplyOptions(json_params=False, fba=False), ReplyOptions(landmarks=True)],
)
def test_rendered_reply_equals_the_protocol_model(model, jpegs, outputs):
    """The compute side's JSON plus the event loop's fields (``_Connection._reply``) equals
    FrameReply's, for a frame without a face (NaN error) and tracked frames."""
    import cv2

    from service.web.app import _Connection

    black = cv2.imencode(".jpg", np.zeros((300, 400, 3), np.uint8))[1].tobytes()
    h = HostedSession(TrackingSession(model, SessionOptions(fps=25)), SPEC, outputs, None)
    h.session.header()
    conn = _Connection.__new__(_Connection)  # only the reply's fields
    conn.session_id, conn.n_frames, conn.n_dropped = 's"1', 7, 3
    for i, payload in enumerate([black, *jpegs[:4]]):
        fr = Frame(i, 0, i * 40, payload, 0.0)
        t = track_frame(h.session, SPEC, fr)
        conn.last_seq, conn.last_ts_done = i, i * 40
        served = Served(str(t.frame.result.status), t.frame.intra, t.frame.chunk, t.frame.tail,
                        t.track_ms, t.reinit, None,
                        frame_reply_json(fr, t.frame, t.track_ms, outputs), False, t.frame.clock)
        assert json.loads(conn._reply(served, 1.25)) == _pydantic_reply(
            fr, t.frame, t.track_ms, outputs)
    # a non-finite pose or unit value is null in both
    r = t.frame.result
    odd = replace(t.frame, result=replace(r, pose=Pose(rx=float("nan"), ty=float("inf"))))
    served = served._replace(reply_json=frame_reply_json(fr, odd, t.track_ms, outputs))
    assert json.loads(conn._reply(served, 1.25)) == _pydantic_reply(fr, odd, t.track_ms, outputs)


def test_serve_frame_reports_a_calibration_once(model, jpegs):
    h = HostedSession(TrackingSession(model, SessionOptions(fps=25)), SPEC, ReplyOptions(), None)
    h.session.header()
    cals = [serve_frame(h, Frame(i, 0, i * 40, j, 0.0)).calibration for i, j in
            enumerate(jpegs)]
    assert sum(c is not None for c in cals) == 1  # the first fit calibrates, then it holds
    assert cals[0] is None


def _nice(pid: int) -> int:
    return os.getpriority(os.PRIO_PROCESS, pid)


def test_detection_frames_run_in_the_niced_detection_process(app_factory, jpegs):
    """A session moves to the detection process for the frames its tracker detects on (the
    first), and home after; the detection process runs at a lower CPU priority."""
    app = app_factory(compute="process", compute_processes=1, detect_processes=1)
    with TestClient(app) as c, c.websocket_connect(URL) as ws:
        host = app.state.host
        assert _nice(host.detector.proc.pid) - _nice(host.children[0].proc.pid) == 10
        open_session(ws)
        ws.send_bytes(frame(0, 0, jpegs[0]))
        msg, _ = recv_reply(ws)
        assert msg["status"] == "tracking"
        assert host.n_moves == 2  # to the detection process and back
        for i in range(1, 6):
            ws.send_bytes(frame(i, i * 40, jpegs[i]))
            assert recv_reply(ws)[0]["status"] == "tracking"
        assert host.n_moves == 2  # followed at home
        assert host.children[0].n_sessions == 1


def test_large_frames_stay_in_the_detection_process(app_factory, jpegs):
    app = app_factory(compute="process", compute_processes=1, detect_processes=1,
                      heavy_pixels=400 * 300 - 1)  # the clip is 400x300
    with TestClient(app) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        for i in range(4):
            ws.send_bytes(frame(i, i * 40, jpegs[i]))
            assert recv_reply(ws)[0]["type"] == "frame"
        assert app.state.host.n_moves == 1  # moved there once, never back


def test_lost_detection_process_closes_its_sessions_1011_and_is_replaced(app_factory, jpegs):
    import cv2

    black = cv2.imencode(".jpg", np.zeros((480, 640, 3), np.uint8))[1].tobytes()
    app = app_factory(compute="process", compute_processes=1, detect_processes=1)
    with TestClient(app) as c, c.websocket_connect(URL) as a, c.websocket_connect(URL) as b:
        host = app.state.host
        open_session(a)
        open_session(b)
        a.send_bytes(frame(0, 0, black))  # no face: a stays in the detection process
        assert recv_reply(a)[0]["status"] == "detecting"
        b.send_bytes(frame(0, 0, jpegs[0]))  # found: b is home again
        assert recv_reply(b)[0]["status"] == "tracking"
        victim = host.detector
        os.kill(victim.proc.pid, signal.SIGKILL)
        victim.proc.join(10)
        time.sleep(0.2)
        a.send_bytes(frame(1, 40, black))
        with pytest.raises(WebSocketDisconnect) as exc:
            recv_reply(a)
        assert exc.value.code == CloseCode.INTERNAL_ERROR
        b.send_bytes(frame(1, 40, jpegs[1]))
        assert recv_reply(b)[0]["status"] == "tracking"
        with c.websocket_connect(URL) as d:
            open_session(d)
            d.send_bytes(frame(0, 0, jpegs[2]))
            assert recv_reply(d)[0]["status"] == "tracking"
            assert host.detector is not victim and host.detector.alive


# ------------------------------------------------------------------ inline compute (one worker)


def _stream_chunks(app, jpegs, n=8):
    """Statuses and FBA chunks of ``n`` frames of one session through ``app``."""
    out = []
    with TestClient(app) as c, c.websocket_connect(URL) as ws:
        open_session(ws)
        for i in range(n):
            ws.send_bytes(frame(i, i * 40, jpegs[i]))
            msg, chunk = recv_reply(ws)
            out.append((msg["status"], msg["faps"], chunk))
        return out, app.state.host


def test_inline_host_tracks_in_the_worker_and_detects_in_the_niced_process(app_factory, jpegs):
    """``compute=inline``: ordinary frames are tracked in the worker itself (no compute
    process), the detection frames in the niced detection process, and the replies are the
    same bytes as the thread host's."""
    from service.web.compute import _LocalChild

    inline, host = _stream_chunks(app_factory(compute="inline", detect_processes=1), jpegs)
    assert isinstance(host.children[0], _LocalChild) and host.detector is not None
    assert host.n_moves == 2  # to the detection process for the first frame, then home
    assert all(status == "tracking" for status, _, _ in inline)
    reference, _ = _stream_chunks(app_factory(compute="thread"), jpegs)
    assert inline == reference


def test_inline_calls_take_one_event_loop_turn_each(model):
    """The inline child runs one call per turn of the loop, so the loop polls its sockets
    between any two frames (a round of sessions never runs back to back)."""
    import asyncio

    from service.web.compute import _LocalChild

    async def run():
        child = _LocalChild(model)
        await child.start()
        events: list[str] = []
        loop = asyncio.get_running_loop()
        stop = False

        def tick():
            events.append("turn")
            if not stop:
                loop.call_soon(tick)

        loop.call_soon(tick)
        results = await asyncio.gather(*(child.call(events.append, f"call{i}") for i in range(5)))
        stop = True
        child.close()
        return events, results

    events, results = asyncio.run(run())
    calls = [i for i, e in enumerate(events) if e.startswith("call")]
    assert [events[i] for i in calls] == [f"call{i}" for i in range(5)]  # in order
    assert all(b - a >= 2 for a, b in zip(calls, calls[1:], strict=False))  # a turn between
    assert results == [None] * 5


def test_no_session_is_placed_on_a_process_that_died_before_its_eof_was_read(model):
    """A compute process killed a moment ago: its channel's EOF has not reached the event
    loop yet (the loop has not run since), so it still looks alive. A session opened then
    must go to a fresh process, not fail 1011 on the dead one (the kernel is asked)."""
    import asyncio

    from service import settings
    from service.web.compute import ProcessHost

    async def run():
        host = ProcessHost(settings.default_model_path(), 1)
        await host.start()
        try:
            victim = host.children[0]
            os.kill(victim.proc.pid, signal.SIGKILL)
            # wait, without running the loop and without reaping it, until it is a zombie
            deadline = time.monotonic() + 10
            while os.waitid(os.P_PID, victim.proc.pid,
                            os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            assert victim.alive  # the EOF is still unread
            h = await host.open("s1", SessionOptions(), SPEC, ReplyOptions())
            assert host.children[0] is not victim and h.child is host.children[0]
            await host.close(h)
        finally:
            host.shutdown()

    asyncio.run(run())


def test_a_session_placed_on_a_process_still_exiting_is_placed_again(model):
    """A process killed a moment ago may still be exiting when it is chosen (the kernel has
    not made it a zombie yet, so it looks alive): the new session, of which nothing exists
    yet, goes to a fresh process instead of failing 1011."""
    import asyncio

    from service import settings
    from service.web.compute import ProcessHost

    async def run():
        host = ProcessHost(settings.default_model_path(), 1)
        await host.start()
        try:
            victim = host.children[0]
            victim.proc.is_alive = lambda: True  # still exiting, as far as anyone can tell
            os.kill(victim.proc.pid, signal.SIGKILL)
            h = await host.open("s1", SessionOptions(), SPEC, ReplyOptions())
            assert not victim.alive and host.children[0] is not victim
            assert h.child is host.children[0] and h.child.n_sessions == 1
            await host.close(h)
        finally:
            host.shutdown()

    asyncio.run(run())
