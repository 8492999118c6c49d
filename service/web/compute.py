"""Where a worker's sessions live and their frames are computed, off the event loop.

Two hosts with the same async interface (:class:`SessionHandle`):

``thread`` (default)
    The :class:`~service.session.TrackingSession` objects live in the worker process; frames
    run in a small thread pool. Cheapest hand-over, but the tracker's Python code and the
    event loop share the worker's GIL.
``process``
    Each worker starts ``compute_processes`` compute child processes (spawned, each with its
    own copy of the read-only model); a session lives in one of them, keyed by session id,
    from its hello to its close. The event loop never waits for the GIL held by tracking
    code; frames and results cross a socket pair (pickled, ~0.1 ms for a 640x480 JPEG),
    written and read by the event loop itself.

Only numpy, OpenCV and the standard library are used in the compute functions; the child does
not import FastAPI.
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import logging
import multiprocessing
import pickle
import socket
import struct
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from service.session import SessionFrame, SessionOptions, TrackingSession

from .frames import FrameError, FrameSpec, decode_payload
from .protocol import ErrorCode, FrameFlag

__all__ = [
    "ComputeLost",
    "Frame",
    "ProcessHost",
    "SessionHandle",
    "ThreadHost",
    "Tracked",
    "track_frame",
]

log = logging.getLogger("facetrack.compute")


@dataclass
class Frame:
    """A received frame waiting for the tracker."""

    seq: int
    flags: int
    timestamp_ms: int
    payload: bytes
    t_recv: float


@dataclass(frozen=True)
class Tracked:
    """What the pool returns for one frame."""

    frame: SessionFrame
    track_ms: float
    reinit: bool
    calibration: dict[str, Any] | None


def track_frame(
    session: TrackingSession, spec: FrameSpec, frame: Frame, with_points: bool = True
) -> Tracked:
    """Decode, track, map and encode one frame (one call per session at a time).

    Without ``with_points`` the result's mesh arrays (points, vertices, landmarks) are left
    out of what is returned: a client that did not ask for points never needs them, and
    the reply crosses the process boundary five times smaller.

    Raises
    ------
    FrameError
        The payload is refused or the tracker refuses the image.
    """
    t0 = time.perf_counter()
    if frame.flags & FrameFlag.RESET:
        session.reset()
    image = decode_payload(spec, frame.payload, colour=session.wants_colour)
    if frame.flags & FrameFlag.INTRA:
        session.force_intra()
    n_reinits = session.n_reinits
    try:
        out = session.track(image, frame.timestamp_ms)
    except ValueError as exc:
        code = ErrorCode.TIMESTAMP_BACKWARDS if "timestamp" in str(exc) else ErrorCode.BAD_FRAME
        raise FrameError(code, f"tracker refused the frame: {exc}") from None
    if not with_points:
        r = out.result
        out = replace(out, result=replace(r, points=_NO_POINTS, vertices=_NO_VERTICES,
                                          landmarks=_NO_POINTS))
    ms = (time.perf_counter() - t0) * 1000.0
    return Tracked(out, ms, session.n_reinits > n_reinits, session.calibration())


_NO_POINTS = np.zeros((0, 2))
_NO_VERTICES = np.zeros((0, 3))


class SessionHandle:
    """One session in a host: the async face of a TrackingSession."""

    def __init__(
        self,
        host: ThreadHost | ProcessHost,
        sid: str,
        local: TrackingSession | None,
        child: _Child | None = None,
    ):
        self._host = host
        self.sid = sid
        self._local = local
        self.child = child  # ProcessHost: the compute process that holds the session
        self._closed = False

    async def _call(self, method: str, *args: Any) -> Any:
        if self._local is not None:
            return getattr(self._local, method)(*args)
        assert self.child is not None
        return await self.child.call(_child_call, self.sid, method, *args)

    async def header(self) -> bytes:
        """Start the FBA stream; returns the header chunk."""
        return await self._call("header")

    async def resume(self) -> None:
        """Continue a stream the client already holds (see ``TrackingSession.resume``)."""
        await self._call("resume")

    async def end(self) -> bytes:
        """Return the FBA end chunk."""
        return await self._call("end")

    async def calibration(self) -> dict[str, Any] | None:
        """Return the person calibration, or None."""
        return await self._call("calibration")

    async def track(self, spec: FrameSpec, frame: Frame, with_points: bool = True) -> Tracked:
        """Run :func:`track_frame` for this session off the event loop."""
        if self._local is not None:
            assert isinstance(self._host, ThreadHost)
            return await self._host.run(track_frame, self._local, spec, frame, with_points)
        assert self.child is not None
        return await self.child.call(_child_track, self.sid, spec, frame, with_points)

    async def close(self) -> None:
        """Free the session's state."""
        self._local = None
        if isinstance(self._host, ProcessHost) and not self._closed:
            self._closed = True
            await self._host.close(self)


class ThreadHost:
    """Sessions in this process, frames in a thread pool."""

    def __init__(self, model: Any, pool: ThreadPoolExecutor) -> None:
        self.model = model
        self.pool: Executor = pool

    async def run(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` in the pool."""
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    async def open(self, sid: str, options: SessionOptions) -> SessionHandle:
        """Create a session."""
        session = await self.run(TrackingSession, self.model, options)
        return SessionHandle(self, sid, session)

    def shutdown(self) -> None:
        """Nothing to stop: the pool belongs to the app."""


class ComputeLost(RuntimeError):
    """The compute process holding a session died; the session cannot go on there."""


class _Child:
    """One spawned compute process and the length-prefixed pickle channel to it.

    Requests are written by the event loop (buffered, never blocking it) and results are
    read by one reader task; no helper threads, so nothing in this process competes with the
    event loop for the GIL. The framing (4-byte big-endian length, then a pickle) is the one
    ``multiprocessing.connection.Connection`` uses, so the child uses a plain Connection.
    """

    def __init__(self, ctx: Any, model_path: Path | None) -> None:
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        conn = Connection(theirs.detach())
        self.proc = ctx.Process(
            target=_child_main, args=(conn, model_path), name="facetrack-compute", daemon=True
        )
        self.proc.start()
        conn.close()  # only the child holds its end now: its exit is our EOF
        self._sock = ours
        self._ids = itertools.count()
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._writer: asyncio.StreamWriter | None = None
        self._reader_task: asyncio.Task[None] | None = None
        self.n_sessions = 0
        self.alive = True

    async def start(self) -> None:
        reader, self._writer = await asyncio.open_unix_connection(sock=self._sock)
        self._reader_task = asyncio.create_task(self._read(reader))
        await self.call(_child_ping)

    async def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` in the child; raises what it raised, or ComputeLost."""
        if not self.alive or self._writer is None:
            raise ComputeLost("the compute process is gone")
        cid = next(self._ids)
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending[cid] = fut
        data = pickle.dumps((cid, fn, args), protocol=pickle.HIGHEST_PROTOCOL)
        self._writer.writelines((struct.pack("!i", len(data)), data))
        try:
            await self._writer.drain()
            return await fut
        finally:
            self._pending.pop(cid, None)

    async def _read(self, reader: asyncio.StreamReader) -> None:
        try:
            while True:
                (n,) = struct.unpack("!i", await reader.readexactly(4))
                cid, ok, value = pickle.loads(await reader.readexactly(n))
                fut = self._pending.get(cid)
                if fut is not None and not fut.done():
                    if ok:
                        fut.set_result(value)
                    else:
                        fut.set_exception(value)
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            pass
        finally:
            self.alive = False
            code = self.proc.exitcode
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(ComputeLost(f"the compute process exited ({code})"))
            self._pending.clear()

    def close(self, timeout: float = 5.0) -> None:
        self.alive = False
        with contextlib.suppress(OSError):
            # now, not at the loop's next turn (the join below blocks it): the child reads
            # EOF and exits
            self._sock.shutdown(socket.SHUT_RDWR)
        if self._writer is not None:
            self._writer.close()
        else:
            self._sock.close()
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(1.0)
        if self._reader_task is not None:
            self._reader_task.cancel()


class ProcessHost:
    """Sessions spread over ``n_processes`` spawned compute processes.

    Each child loads its own copy of the read-only model and runs one call at a time. A
    session lives in one child for its whole life (its tracker state is there); a new session
    goes to the child holding the fewest, so the cores share the work evenly however the
    connections arrive (several uvicorn workers on one socket do not balance: the kernel
    hands each connection to whichever worker wakes first). A child that dies takes its
    sessions with it (they end with ``ComputeLost``; clients resume) and is replaced for the
    next sessions.
    """

    def __init__(self, model_path: Path | None, n_processes: int = 1) -> None:
        if n_processes < 1:
            raise ValueError("n_processes must be at least 1")
        self._ctx = multiprocessing.get_context("spawn")
        self._model_path = model_path
        self.children = [_Child(self._ctx, model_path) for _ in range(n_processes)]

    async def start(self) -> None:
        """Wait until every child has loaded the model."""
        await asyncio.gather(*(c.start() for c in self.children))

    async def open(self, sid: str, options: SessionOptions) -> SessionHandle:
        """Create a session in the least-loaded live child (replacing dead ones first)."""
        for i, c in enumerate(self.children):
            if not c.alive:
                log.warning("compute process %d exited (%s); starting a new one", i,
                            c.proc.exitcode)
                c.close(0.1)
                fresh = _Child(self._ctx, self._model_path)
                self.children[i] = fresh
                await fresh.start()
        child = min(self.children, key=lambda c: c.n_sessions)
        child.n_sessions += 1
        try:
            await child.call(_child_open, sid, options)
        except BaseException:
            child.n_sessions -= 1
            raise
        return SessionHandle(self, sid, None, child)

    async def close(self, handle: SessionHandle) -> None:
        """Drop a session's state in its child."""
        child = handle.child
        assert child is not None
        child.n_sessions -= 1
        if child.alive:
            await child.call(_child_close, handle.sid)

    def shutdown(self) -> None:
        """Stop the children (each exits when its channel closes)."""
        for c in self.children:
            c.close()


# -- child process side (module state exists only in the compute child) ----------------------

_MODEL: Any = None
_SESSIONS: dict[str, TrackingSession] = {}


def _child_main(conn: Any, model_path: Path | None) -> None:
    """Serve calls from the parent until it closes the channel."""
    global _MODEL
    import signal

    import cv2

    from service.core.model import ensure_model, load_model

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C reaches the whole group: the
    # parent shuts down and closes the channel, which ends this loop
    cv2.setNumThreads(1)
    _MODEL = load_model(model_path) if model_path is not None else ensure_model()
    while True:
        try:
            cid, fn, args = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return
        try:
            reply = (cid, True, fn(*args))
        except Exception as exc:  # sent back and raised in the parent
            reply = (cid, False, exc)
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # an unpicklable result or exception
            data = pickle.dumps((cid, False, RuntimeError(f"compute result not picklable: {exc}")))
        try:
            conn.send_bytes(data)
        except OSError:
            return


def _child_ping() -> bool:
    return _MODEL is not None


def _child_open(sid: str, options: SessionOptions) -> None:
    _SESSIONS[sid] = TrackingSession(_MODEL, options)


def _child_call(sid: str, method: str, *args: Any) -> Any:
    return getattr(_SESSIONS[sid], method)(*args)


def _child_track(sid: str, spec: FrameSpec, frame: Frame, with_points: bool) -> Tracked:
    return track_frame(_SESSIONS[sid], spec, frame, with_points)


def _child_close(sid: str) -> int:
    _SESSIONS.pop(sid, None)
    return len(_SESSIONS)
