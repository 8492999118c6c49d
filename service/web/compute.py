"""Where a worker's sessions live and their frames are computed, off the event loop.

Two hosts with the same async interface (:class:`SessionHandle`, :class:`UploadHandle`):

``process`` (default)
    Each worker starts ``compute_processes`` compute child processes (spawned, each with its
    own copy of the read-only model); a session or upload lives in the least-loaded one,
    keyed by its id, from its start to its close. The event loop never waits for the GIL held
    by tracking code; frames and results cross a socket pair (pickled, ~0.1 ms for a 640x480
    JPEG), written and read by the event loop itself.
``thread``
    The :class:`~service.session.TrackingSession` objects live in the worker process; frames
    run in a small thread pool. Cheapest hand-over, but the tracker's Python code and the
    event loop share the worker's GIL.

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
from collections.abc import Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from service.session import SessionFrame, SessionOptions, TrackingSession

from .frames import FrameError, FrameSpec, decode_payload
from .protocol import ErrorCode, FrameEncoding, FrameFlag

__all__ = [
    "IMAGE_SUFFIXES",
    "ComputeLost",
    "Frame",
    "ProcessHost",
    "SessionHandle",
    "ThreadHost",
    "Tracked",
    "UploadHandle",
    "UploadJob",
    "frames_of",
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
        out = _slim(out)
    ms = (time.perf_counter() - t0) * 1000.0
    return Tracked(out, ms, session.n_reinits > n_reinits, session.calibration())


_NO_POINTS = np.zeros((0, 2))
_NO_VERTICES = np.zeros((0, 3))


def _slim(out: SessionFrame) -> SessionFrame:
    """The frame without its mesh arrays (points, vertices, landmarks)."""
    r = replace(out.result, points=_NO_POINTS, vertices=_NO_VERTICES, landmarks=_NO_POINTS)
    return replace(out, result=r)


#: File suffixes an upload may use for still images.
IMAGE_SUFFIXES = frozenset({".jpg", ".jpeg", ".png", ".bmp", ".pgm", ".ppm", ".tif", ".tiff"})


def frames_of(
    paths: list[Path], max_pixels: int
) -> tuple[Iterator[np.ndarray | FrameError], int | None, float]:
    """Frames of an upload: ``(iterator of BGR images, count or None, fps or 0)``.

    One video file, or image files only; a bad image yields a FrameError in its place.
    """
    images = [p for p in paths if p.suffix in IMAGE_SUFFIXES]
    if len(paths) == 1 and not images:
        cap = cv2.VideoCapture(str(paths[0]))
        if not cap.isOpened():
            raise ValueError("the uploaded file is not a video OpenCV can read")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if w * h > max_pixels:
            cap.release()
            raise ValueError(f"video is {w}x{h}; max_pixels is {max_pixels}")

        def video() -> Iterator[np.ndarray | FrameError]:
            try:
                while True:
                    ok, img = cap.read()
                    if not ok:
                        return
                    yield img
            finally:
                cap.release()

        return video(), n, fps
    if len(images) != len(paths):
        raise ValueError("upload one video, or only image files (.jpg, .png, ...)")

    def stills() -> Iterator[np.ndarray | FrameError]:
        for p in images:
            data = p.read_bytes()
            enc = FrameEncoding.PNG if data[:4] == b"\x89PNG" else FrameEncoding.JPEG
            try:
                if enc is FrameEncoding.JPEG and data[:2] != b"\xff\xd8":
                    img = cv2.imread(str(p), cv2.IMREAD_COLOR)  # bmp, pgm, tiff
                    if img is None or img.shape[0] * img.shape[1] > max_pixels:
                        raise FrameError(ErrorCode.UNDECODABLE, "not readable within max_pixels")
                    yield img
                else:
                    yield decode_payload(FrameSpec(enc, None, None, max_pixels), data)
            except FrameError as exc:  # one bad image does not end the upload
                yield FrameError(exc.code, f"{p.name}: {exc}")

    return stills(), len(images), 0.0


class UploadJob:
    """One HTTP upload's frames and session, living where it is tracked.

    Created from the saved files (:func:`frames_of`), then ``start`` (the session and the FBA
    header), ``step`` per frame, ``end``, and ``close`` (which releases a VideoCapture).
    """

    def __init__(self, model: Any, paths: list[Path], max_pixels: int) -> None:
        self.model = model
        self.frames, self.n_total, self.video_fps = frames_of(paths, max_pixels)
        self.session: TrackingSession | None = None

    def start(self, options: SessionOptions) -> bytes:
        """Create the session; returns the FBA header chunk."""
        self.session = TrackingSession(self.model, options)
        return self.session.header()

    def step(self, i: int, fps: float, with_points: bool) -> SessionFrame | None:
        """Track frame ``i`` (None after the last); raises FrameError for a bad image."""
        assert self.session is not None
        img = next(self.frames, None)
        if img is None:
            return None
        if isinstance(img, FrameError):
            raise img
        out = self.session.track(img, int(round(i * 1000.0 / fps)))
        return out if with_points else _slim(out)

    def end(self) -> tuple[bytes, dict[str, Any] | None]:
        """The FBA end chunk and the person calibration."""
        assert self.session is not None
        return self.session.end(), self.session.calibration()

    def close(self) -> None:
        """Release the frame source."""
        close = getattr(self.frames, "close", None)
        if close is not None:
            close()


class UploadHandle:
    """The async face of an :class:`UploadJob` in a host."""

    def __init__(self, host: ThreadHost | ProcessHost, jid: str, local: UploadJob | None,
                 child: _Child | None = None) -> None:  # fmt: skip
        self._host = host
        self.jid = jid
        self._local = local
        self.child = child
        self._closed = False

    async def _call(self, method: str, *args: Any) -> Any:
        if self._local is not None:
            assert isinstance(self._host, ThreadHost)
            return await self._host.run(getattr(self._local, method), *args)
        assert self.child is not None
        return await self.child.call(_child_upload, self.jid, method, *args)

    async def start(self, options: SessionOptions) -> bytes:
        """See :meth:`UploadJob.start`."""
        return await self._call("start", options)

    async def step(self, i: int, fps: float, with_points: bool) -> SessionFrame | None:
        """See :meth:`UploadJob.step`."""
        return await self._call("step", i, fps, with_points)

    async def end(self) -> tuple[bytes, dict[str, Any] | None]:
        """See :meth:`UploadJob.end`."""
        return await self._call("end")

    async def close(self) -> None:
        """Release the job (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._local is not None:
            await self._call("close")
            self._local = None
        elif isinstance(self._host, ProcessHost):
            await self._host.close_upload(self)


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

    async def resume(self, t0_ms: int | None = None, next_pts_ms: float | None = None) -> None:
        """Continue a stream the client already holds (see ``TrackingSession.resume``)."""
        await self._call("resume", t0_ms, next_pts_ms)

    async def fapu(self) -> dict[str, float]:
        """FAPU of the session's neutral face now (see ``TrackingSession.fapu``)."""
        return await self._call("fapu")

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

    async def open_upload(
        self, jid: str, paths: list[Path], max_pixels: int
    ) -> tuple[UploadHandle, int | None, float]:
        """Open an upload's frames; returns the handle, frame count (or None) and fps (or 0)."""
        job = await self.run(UploadJob, self.model, paths, max_pixels)
        return UploadHandle(self, jid, job), job.n_total, job.video_fps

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

    async def _least_loaded(self) -> _Child:
        """The live child holding the fewest sessions and uploads (dead ones replaced first)."""
        for i, c in enumerate(self.children):
            if not c.alive:
                log.warning("compute process %d exited (%s); starting a new one", i,
                            c.proc.exitcode)
                c.close(0.1)
                fresh = _Child(self._ctx, self._model_path)
                self.children[i] = fresh
                await fresh.start()
        return min(self.children, key=lambda c: c.n_sessions)

    async def _place(self, fn: Any, *args: Any) -> tuple[_Child, Any]:
        """Create a session or upload with ``fn(*args)`` in the least-loaded child."""
        child = await self._least_loaded()
        child.n_sessions += 1
        try:
            return child, await child.call(fn, *args)
        except BaseException:
            child.n_sessions -= 1
            raise

    @staticmethod
    async def _release(child: _Child | None, fn: Any, *args: Any) -> None:
        """Uncount a session or upload and run ``fn(*args)`` to drop its state (if alive)."""
        assert child is not None
        child.n_sessions -= 1
        if child.alive:
            await child.call(fn, *args)

    async def open(self, sid: str, options: SessionOptions) -> SessionHandle:
        """Create a session in the least-loaded live child."""
        child, _ = await self._place(_child_open, sid, options)
        return SessionHandle(self, sid, None, child)

    async def open_upload(
        self, jid: str, paths: list[Path], max_pixels: int
    ) -> tuple[UploadHandle, int | None, float]:
        """Open an upload in the least-loaded child (it reads the saved files itself)."""
        child, (n_total, fps) = await self._place(_child_upload_open, jid, paths, max_pixels)
        return UploadHandle(self, jid, None, child), n_total, fps

    async def close_upload(self, handle: UploadHandle) -> None:
        """Release an upload's frame source and drop its state in its child."""
        await self._release(handle.child, _child_upload_close, handle.jid)

    async def close(self, handle: SessionHandle) -> None:
        """Drop a session's state in its child."""
        await self._release(handle.child, _child_close, handle.sid)

    def shutdown(self) -> None:
        """Stop the children (each exits when its channel closes)."""
        for c in self.children:
            c.close()


# -- child process side (module state exists only in the compute child) ----------------------

_MODEL: Any = None
_SESSIONS: dict[str, TrackingSession] = {}
_UPLOADS: dict[str, UploadJob] = {}


def _child_main(conn: Any, model_path: Path | None) -> None:
    """Serve calls from the parent until it closes the channel."""
    global _MODEL
    import signal

    from service.core.model import default_model_path, load_model

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C reaches the whole group: the
    # parent shuts down and closes the channel, which ends this loop
    cv2.setNumThreads(1)
    # never build: the parent does that (a child that cannot load dies, and the parent's
    # start() sees ComputeLost)
    _MODEL = load_model(model_path if model_path is not None else default_model_path())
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


def _child_upload_open(jid: str, paths: list[Path], max_pixels: int) -> tuple[int | None, float]:
    job = UploadJob(_MODEL, paths, max_pixels)
    _UPLOADS[jid] = job
    return job.n_total, job.video_fps


def _child_upload(jid: str, method: str, *args: Any) -> Any:
    return getattr(_UPLOADS[jid], method)(*args)


def _child_upload_close(jid: str) -> None:
    job = _UPLOADS.pop(jid, None)
    if job is not None:
        job.close()
