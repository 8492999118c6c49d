"""Where a worker's sessions live and their frames are computed, off the event loop.

Two hosts with the same async interface (:class:`SessionHandle`, :class:`UploadHandle`):

``process`` (default)
    Each worker starts ``compute_processes`` compute child processes (spawned, each with its
    own copy of the read-only model); a session or upload lives in the least-loaded one,
    keyed by its id, from its start to its close. The event loop never waits for the GIL held
    by tracking code; frames and results cross a socket pair as small pickled tuples of
    bytes and numbers (the reply JSON is rendered where the frame was tracked), written and
    read by the event loop itself. With ``detect_processes`` (default 1) one more compute
    process, at a lower CPU priority, runs the expensive frames: a session moves there
    (:meth:`TrackingSession.export_state`) while its tracker is looking for a face, or while
    its frames are larger than ``heavy_pixels``, and back to its own process once it follows
    a face again, so a detection never holds up the ordinary frames of other sessions.
``thread``
    The :class:`~service.session.TrackingSession` objects live in the worker process; frames
    run in a small thread pool. Cheapest hand-over, but the tracker's Python code and the
    event loop share the worker's GIL.

Only numpy, OpenCV and the standard library are used in the compute functions; the child does
not import FastAPI.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import pickle
import socket
import struct
import time
from collections.abc import Iterator
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import cv2
import numpy as np

from service.core.types import AU_NAMES
from service.session import SessionFrame, SessionOptions, TrackingSession

from .frames import FrameError, FrameSpec, decode_frame, decode_payload, still_size
from .protocol import ErrorCode, FrameEncoding, FrameFlag

__all__ = [
    "IMAGE_SUFFIXES",
    "ComputeLost",
    "Frame",
    "HostedSession",
    "ProcessHost",
    "ReplyOptions",
    "Served",
    "SessionHandle",
    "ThreadHost",
    "Tracked",
    "UploadHandle",
    "UploadJob",
    "frame_reply_json",
    "frames_of",
    "serve_frame",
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
    # (width, height) when the receiver already ran check_payload on this payload with the
    # session's spec: the decode skips the header walk (None: it checks)
    checked: tuple[int, int] | None = None
    snapshot: bool = False  # return the projected mesh points too (a room's snapshot)

    @property
    def n_pixels(self) -> int:
        """Width x height from the image header (0: not known)."""
        return self.checked[0] * self.checked[1] if self.checked is not None else 0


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
    colour = session.wants_colour
    half_ok = spec.reduced_decode and not colour and spec.encoding is FrameEncoding.JPEG
    scale = session.decode_scale() if half_ok else 1
    image, full_shape = decode_frame(spec, frame.payload, colour=colour, scale=scale,
                                     checked=frame.checked)
    if frame.flags & FrameFlag.INTRA:
        session.force_intra()
    n_reinits = session.n_reinits
    try:
        out = session.track(image, frame.timestamp_ms, image_scale=scale, full_shape=full_shape)
    except ValueError as exc:
        code = ErrorCode.TIMESTAMP_BACKWARDS if "timestamp" in str(exc) else ErrorCode.BAD_FRAME
        raise FrameError(code, f"tracker refused the frame: {exc}") from None
    if not with_points:
        out = _slim(out)
    ms = (time.perf_counter() - t0) * 1000.0
    return Tracked(out, ms, session.n_reinits > n_reinits, session.calibration())


@dataclass(frozen=True)
class ReplyOptions:
    """What a session's frame replies carry (the hello's ``outputs``)."""

    json_params: bool = True
    points: bool = False
    fap: bool = False
    fba: bool = True
    landmarks: bool = False  # the 68 iBUG points (outputs.landmarks)


class Served(NamedTuple):
    """One served frame as the event loop needs it (plain values: cheap to pickle).

    ``reply_json`` is the frame reply's JSON object without the fields only the event loop
    knows (``latency_ms``, ``n_dropped``, ``resume``) and without its closing brace; the event
    loop appends them (:meth:`service.web.app._Connection` does). ``calibration`` is the
    person calibration when it changed with this frame, else None. ``wants_detection``: the
    tracker may run its face detector on the next frame (it has no face, or is about to
    re-detect). ``clock`` is the FBA stream clock after the chunk (``SessionFrame.clock``);
    ``points`` the projected mesh (pixels, 2 decimals) when the frame asked for a snapshot and
    has a face.
    """

    status: str
    intra: bool
    chunk: bytes
    tail: bytes
    track_ms: float
    reinit: bool
    calibration: dict[str, Any] | None
    reply_json: str
    wants_detection: bool
    clock: tuple[int, float] = (0, 0.0)
    points: list[list[float]] | None = None


class HostedSession:
    """A session where it is computed: the TrackingSession and what its replies need."""

    def __init__(
        self, session: TrackingSession, spec: FrameSpec, reply: ReplyOptions,
        calibration: dict[str, Any] | None,
    ) -> None:  # fmt: skip
        self.session = session
        self.spec = spec
        self.reply = reply
        self.calibration = calibration  # the last one the client was told of (or gave)


_ENCODE = json.JSONEncoder(separators=(",", ":")).encode


def _nulls(obj: Any) -> Any:
    """``obj`` with every non-finite float replaced by None (as pydantic writes them)."""
    if isinstance(obj, dict):
        return {k: _nulls(v) for k, v in obj.items()}
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def frame_reply_json(frame: Frame, sf: SessionFrame, track_ms: float, o: ReplyOptions) -> str:
    """The :class:`~service.web.protocol.FrameReply` of a frame, open at its end.

    Equal, once the event loop's fields are appended, to the pydantic model's
    ``model_dump_json(exclude_none=True)`` (a test holds it to that), at a fraction of the
    cost: plain dicts and one C ``json`` encoder call.
    """
    r = sf.result
    d: dict[str, Any] = {
        "type": "frame", "seq": frame.seq, "timestamp_ms": frame.timestamp_ms,
        "status": str(r.status),
    }  # fmt: skip
    if o.json_params:
        p = r.pose
        d["pose"] = {"rx": p.rx, "ry": p.ry, "rz": p.rz, "tx": p.tx, "ty": p.ty,
                     "scale": p.scale}  # fmt: skip
        d["action_units"] = dict(zip(AU_NAMES, r.action_units.tolist(), strict=True))
    if o.json_params or o.fap:
        d["faps"] = sf.faps  # int keys become JSON strings, values are ints
    if o.json_params:
        err = float(r.error)
        if math.isfinite(err):
            d["error"] = err
        d["n_iters"] = int(r.n_iters)
        d["converged"] = bool(r.converged)
    if o.points:
        d["points"] = np.round(r.points, 2).tolist()
    if o.landmarks and r.landmarks.shape[0]:
        d["landmarks"] = np.round(r.landmarks, 2).tolist()
    d["track_ms"] = round(track_ms, 3)
    d["fba_bytes"] = len(sf.chunk) if o.fba else 0
    d["fba_tail"] = sf.tail.hex() if o.fba else ""
    d["intra"] = bool(sf.intra)
    text = _ENCODE(d)
    if "NaN" in text or "Infinity" in text:  # rare: a non-finite pose or unit value
        text = _ENCODE(_nulls(d))
    return text[:-1]


def serve_frame(h: HostedSession, frame: Frame) -> Served:
    """Run :func:`track_frame` for a hosted session and render its reply (where it runs).

    Raises
    ------
    FrameError
        As :func:`track_frame`.
    """
    t = track_frame(h.session, h.spec, frame)
    sf = t.frame
    changed = None
    if t.calibration is not None and t.calibration != h.calibration:
        h.calibration = changed = t.calibration
    r = sf.result
    points = np.round(r.points, 2).tolist() if frame.snapshot and r.points.shape[0] else None
    return Served(
        str(r.status), bool(sf.intra), sf.chunk, sf.tail, t.track_ms, t.reinit, changed,
        frame_reply_json(frame, sf, t.track_ms, h.reply), h.session.wants_colour, sf.clock,
        points,
    )  # fmt: skip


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
            raise FrameError(  # the WebSocket's code for the same frames
                ErrorCode.TOO_MANY_PIXELS, f"video is {w}x{h}; max_pixels is {max_pixels}"
            )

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
                    # bmp, pgm/ppm, tiff: the header's size is checked before decoding
                    size = still_size(data)
                    if size is None:
                        raise FrameError(ErrorCode.UNDECODABLE, "not a readable image header")
                    w, h = size
                    if w * h > max_pixels:
                        why = f"image is {w}x{h}; max_pixels is {max_pixels}"
                        raise FrameError(ErrorCode.TOO_MANY_PIXELS, why)
                    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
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
    """One session in a host: the async face of a TrackingSession.

    In a :class:`ProcessHost` the session counts against its ``child`` (its home compute
    process) from the hello to the close, but lives in the host's detection process while
    its frames are expensive (see :meth:`ProcessHost.track`).
    """

    def __init__(
        self,
        host: ThreadHost | ProcessHost,
        sid: str,
        local: HostedSession | None,
        child: _Child | None = None,
    ):
        self._host = host
        self.sid = sid
        self._local = local
        self.child = child  # ProcessHost: the home compute process (its session count)
        self.where = child  # ProcessHost: the compute process holding the session now
        self.wants_detection = True  # a new tracker looks for a face first
        self._closed = False

    async def _call(self, method: str, *args: Any) -> Any:
        if self._local is not None:
            return getattr(self._local.session, method)(*args)
        assert self.where is not None
        return await self.where.call(_child_call, self.sid, method, *args)

    async def header(self) -> bytes:
        """Start the FBA stream; returns the header chunk."""
        return await self._call("header")

    async def resume(self, t0_ms: int | None = None, next_pts_ms: float | None = None) -> None:
        """Continue a stream the client already holds (see ``TrackingSession.resume``)."""
        await self._call("resume", t0_ms, next_pts_ms)

    async def fapu(self) -> dict[str, float]:
        """FAPU of the session's neutral face now (see ``TrackingSession.fapu``)."""
        return await self._call("fapu")

    async def force_intra(self) -> None:
        """Code the next frame's FBA chunk as an intra frame (a new listener, a seek)."""
        await self._call("force_intra")

    async def end(self) -> bytes:
        """Return the FBA end chunk."""
        return await self._call("end")

    async def calibration(self) -> dict[str, Any] | None:
        """Return the person calibration, or None."""
        return await self._call("calibration")

    async def track(self, frame: Frame) -> Served:
        """Run :func:`serve_frame` for this session off the event loop.

        A process host sends a frame over its ``heavy_pixels`` (``frame.n_pixels``) or one
        its tracker may detect on to its detection process.
        """
        if self._local is not None:
            assert isinstance(self._host, ThreadHost)
            return await self._host.run(serve_frame, self._local, frame)
        assert isinstance(self._host, ProcessHost)
        return await self._host.track(self, frame)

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

    async def open(
        self, sid: str, options: SessionOptions, spec: FrameSpec, reply: ReplyOptions
    ) -> SessionHandle:
        """Create a session."""
        session = await self.run(TrackingSession, self.model, options)
        cal = dict(options.calibration) if options.calibration else None
        return SessionHandle(self, sid, HostedSession(session, spec, reply, cal))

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


_LEN = struct.Struct("!i")


class _Channel(asyncio.Protocol):
    """The event loop's end of a child's socket pair: length-prefixed pickles both ways.

    Results are parsed in ``data_received`` and handed to their futures at once (no reader
    task, no awaits per result); requests go straight to the transport.
    """

    def __init__(self, child: _Child) -> None:
        self.child = child
        self.transport: Any = None  # an asyncio.Transport (uvloop's does not subclass it)
        self._buf = bytearray()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        pos, end = 0, len(buf)
        pending = self.child._pending
        while end - pos >= 4:
            (n,) = _LEN.unpack_from(buf, pos)
            if end - pos - 4 < n:
                break
            cid, ok, value = pickle.loads(bytes(buf[pos + 4 : pos + 4 + n]))
            pos += 4 + n
            fut = pending.get(cid)
            if fut is not None and not fut.done():
                if ok:
                    fut.set_result(value)
                else:
                    fut.set_exception(value)
        if pos:
            del buf[:pos]

    def connection_lost(self, exc: Exception | None) -> None:
        self.child._lost()


class _Child:
    """One spawned compute process and the length-prefixed pickle channel to it.

    Requests are written by the event loop (buffered, never blocking it) and results are
    parsed as they arrive (:class:`_Channel`); no helper threads, so nothing in this process
    competes with the event loop for the GIL. The framing (4-byte big-endian length, then a
    pickle) is the one ``multiprocessing.connection.Connection`` uses, so the child uses a
    plain Connection. ``nice`` lowers the child's CPU priority (the detection process).
    """

    def __init__(self, ctx: Any, model_path: Path | None, nice: int = 0) -> None:
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        conn = Connection(theirs.detach())
        self.proc = ctx.Process(
            target=_child_main, args=(conn, model_path, nice), name="facetrack-compute",
            daemon=True,
        )  # fmt: skip
        self.proc.start()
        conn.close()  # only the child holds its end now: its exit is our EOF
        self._sock = ours
        self._ids = itertools.count()
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._channel: _Channel | None = None
        self.n_sessions = 0
        self.alive = True

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        _, self._channel = await loop.create_unix_connection(lambda: _Channel(self),
                                                             sock=self._sock)
        await self.call(_child_ping)

    def exited(self) -> bool:
        """Whether the process is gone; one that exited before its EOF was read is lost now.

        The channel's EOF reaches the event loop a turn or more after the process died: a
        session placed on it in between would fail at once (1011). ``is_alive`` asks the
        kernel (``waitpid``, no blocking).
        """
        if self.alive and not self.proc.is_alive():
            self._lost()
        return not self.alive

    def _lost(self) -> None:
        self.alive = False
        code = self.proc.exitcode
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(ComputeLost(f"the compute process exited ({code})"))
        self._pending.clear()

    async def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` in the child; raises what it raised, or ComputeLost."""
        ch = self._channel
        if not self.alive or ch is None or ch.transport is None or ch.transport.is_closing():
            raise ComputeLost("the compute process is gone")
        cid = next(self._ids)
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending[cid] = fut
        data = pickle.dumps((cid, fn, args), protocol=pickle.HIGHEST_PROTOCOL)
        ch.transport.writelines((_LEN.pack(len(data)), data))
        try:
            return await fut
        finally:
            self._pending.pop(cid, None)

    def post(self, fn: Any, *args: Any) -> None:
        """Run ``fn(*args)`` in the child without waiting for it (its result is dropped).

        For releasing state: a closing session never waits for a busy (or niced) process.
        """
        ch = self._channel
        if not self.alive or ch is None or ch.transport is None or ch.transport.is_closing():
            return
        data = pickle.dumps((next(self._ids), fn, args), protocol=pickle.HIGHEST_PROTOCOL)
        ch.transport.writelines((_LEN.pack(len(data)), data))

    def close(self, timeout: float = 5.0) -> None:
        self.alive = False
        with contextlib.suppress(OSError):
            # now, not at the loop's next turn (the join below blocks it): the child reads
            # EOF and exits
            self._sock.shutdown(socket.SHUT_RDWR)
        ch = self._channel
        if ch is not None and ch.transport is not None:
            ch.transport.close()
        else:
            self._sock.close()
        self.proc.join(timeout)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(1.0)


class _LocalChild:
    """The event loop's own process as a compute "child": calls run on its thread, in turn.

    The inline host (``compute=inline``): one uvicorn worker per core, each tracking its own
    sessions' ordinary frames itself, so a frame never crosses a process boundary; the
    expensive frames still go to the niced detection process. Calls wait in one FIFO and
    run one per turn of the event loop (about a millisecond each): between two frames the
    loop reads every socket that has data, so replies, drops of stale live frames and the
    other sessions' messages never wait behind a whole round of sessions' frames. (uvicorn
    reads a WebSocket's next message only after the app took the last one: running every
    session's frame in one turn let a worker fall behind its sockets for good.)
    """

    proc = None

    def __init__(self, model: Any) -> None:
        global _MODEL
        _MODEL = model
        self.n_sessions = 0
        self.alive = True
        self._calls: collections.deque[tuple[Any, tuple[Any, ...], asyncio.Future[Any] | None]]
        self._calls = collections.deque()
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None

    def exited(self) -> bool:
        """Whether this worker's own "child" has shut down."""
        return not self.alive

    async def start(self) -> None:
        """Warm the tracker's compiled kernels up (the first frame's cost); start the turns."""
        try:
            TrackingSession.warm_up(_MODEL)
        except Exception:  # only a first-frame cost is at stake
            log.exception("warm-up failed (serving without it)")
        self._task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self) -> None:
        calls = self._calls
        while True:
            if not calls:
                self._wake.clear()
                await self._wake.wait()
                continue
            fn, args, fut = calls.popleft()
            if fut is not None and fut.done():  # its caller is gone (a closed session)
                continue
            try:
                value = fn(*args)
            except Exception as exc:
                if fut is not None:
                    fut.set_exception(exc)
            else:
                if fut is not None:
                    fut.set_result(value)
            await asyncio.sleep(0)  # one call per turn: the loop polls the sockets now

    async def call(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` here at its turn; raises what it raised."""
        if not self.alive:
            raise ComputeLost("the worker is shutting down")
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._calls.append((fn, args, fut))
        self._wake.set()
        return await fut

    def post(self, fn: Any, *args: Any) -> None:
        """Run ``fn(*args)`` here at its turn; its result is dropped."""
        self._calls.append((fn, args, None))
        self._wake.set()

    def close(self, timeout: float = 0.0) -> None:
        """Stop the turns and drop every session held here."""
        self.alive = False
        if self._task is not None:
            self._task.cancel()
        self._calls.clear()
        _SESSIONS.clear()
        _UPLOADS.clear()


class ProcessHost:
    """Sessions spread over ``n_processes`` spawned compute processes.

    Each child loads its own copy of the read-only model and runs one call at a time. A
    session belongs to one child (its home) for its whole life; a new session goes to the
    child holding the fewest, so the cores share the work evenly however the connections
    arrive (several uvicorn workers on one socket do not balance: the kernel hands each
    connection to whichever worker wakes first). A child that dies takes its sessions with
    it (they end with ``ComputeLost``; clients resume) and is replaced for the next sessions.

    With ``n_detect`` (0 or 1) one more child, at CPU priority ``detect_nice``, takes the
    expensive frames: a session whose tracker looks for a face (the first frames, a lost
    face, a re-detection) or whose frame is over ``heavy_pixels`` is moved there
    (:meth:`TrackingSession.export_state`, ~0.5 ms) and back home once its frames are
    ordinary again. The ordinary frames of every other session never wait behind a
    detection (tens of ms at 640x480), and the kernel runs them before the detection
    process whenever both want a core. Uploads (batch work) are tracked there too.
    """

    def __init__(
        self,
        model_path: Path | None,
        n_processes: int = 1,
        n_detect: int = 0,
        detect_nice: int = 10,
        heavy_pixels: int = 1 << 62,
        inline_model: Any = None,
    ) -> None:
        if n_processes < 1:
            raise ValueError("n_processes must be at least 1")
        if n_detect not in (0, 1):
            raise ValueError("n_detect must be 0 or 1")
        self._ctx = multiprocessing.get_context("spawn")
        self._model_path = model_path
        self.children: list[Any] = (
            [_LocalChild(inline_model)] if inline_model is not None
            else [_Child(self._ctx, model_path) for _ in range(n_processes)]
        )
        self._detect_nice = detect_nice
        self.detector = _Child(self._ctx, model_path, detect_nice) if n_detect else None
        self.heavy_pixels = heavy_pixels
        self.n_moves = 0
        self._replacing = asyncio.Lock()

    async def start(self) -> None:
        """Wait until every child has loaded the model."""
        everyone = [*self.children, *([self.detector] if self.detector else [])]
        await asyncio.gather(*(c.start() for c in everyone))

    async def _least_loaded(self) -> _Child:
        """The live child holding the fewest sessions and uploads (dead ones replaced first)."""
        if any([c.exited() for c in self.children]):  # a list: every child is asked
            async with self._replacing:  # one replacement, however many sessions notice
                for i, c in enumerate(self.children):
                    if not c.alive:
                        log.warning("compute process %d exited (%s); starting a new one", i,
                                    c.proc.exitcode)
                        c.close(0.1)
                        fresh = _Child(self._ctx, self._model_path)
                        await fresh.start()
                        self.children[i] = fresh
        return min(self.children, key=lambda c: c.n_sessions)

    async def _detector(self) -> _Child:
        assert self.detector is not None
        if self.detector.exited():
            async with self._replacing:
                if not self.detector.alive:
                    log.warning("detection process exited (%s); starting a new one",
                                self.detector.proc.exitcode)
                    self.detector.close(0.1)
                    fresh = _Child(self._ctx, self._model_path, self._detect_nice)
                    await fresh.start()
                    self.detector = fresh
        return self.detector

    async def _place(self, fn: Any, *args: Any) -> tuple[_Child, Any]:
        """Create a session or upload with ``fn(*args)`` in the least-loaded child.

        A process that dies while the session is being created (still exiting when it was
        chosen, so it looked alive) leaves nothing of it behind: the session is placed again,
        on a live or a fresh process. Each failure loses one process, so after as many tries
        as there are processes every one left is fresh.
        """
        for attempt in range(len(self.children) + 1):
            child = await self._least_loaded()
            child.n_sessions += 1
            try:
                return child, await child.call(fn, *args)
            except ComputeLost:
                child.n_sessions -= 1
                if attempt == len(self.children):
                    raise
            except BaseException:
                child.n_sessions -= 1
                raise
        raise AssertionError("unreachable")

    @staticmethod
    async def _release(child: _Child | None, fn: Any, *args: Any) -> None:
        """Uncount a session or upload and have ``fn(*args)`` drop its state.

        Not waited for: the channel keeps the order, and a busy process must not hold up a
        close.
        """
        assert child is not None
        child.n_sessions -= 1
        child.post(fn, *args)

    async def open(
        self, sid: str, options: SessionOptions, spec: FrameSpec, reply: ReplyOptions
    ) -> SessionHandle:
        """Create a session in the least-loaded live child."""
        child, _ = await self._place(_child_open, sid, options, spec, reply)
        return SessionHandle(self, sid, None, child)

    async def _move(self, h: SessionHandle, dst: _Child) -> None:
        """Move a session's state from where it is to ``dst`` (raises ComputeLost)."""
        assert h.where is not None
        state = await h.where.call(_child_export, h.sid)
        h.where = dst  # from now on a close drops it there (the channel keeps the order)
        await dst.call(_child_import, h.sid, state)
        self.n_moves += 1

    async def track(self, h: SessionHandle, frame: Frame) -> Served:
        """Serve one frame where it belongs: the detection process for expensive frames.

        A session moves to the detection process before a frame its tracker may detect on
        (or a frame over ``heavy_pixels``) and home right after the frame that ends that,
        so it is in the detection process only while its frames are expensive.
        """
        big = frame.n_pixels > self.heavy_pixels
        if self.detector is not None:
            if h.wants_detection or big:
                det = await self._detector()
                if h.where is not det:
                    await self._move(h, det)
            elif h.where is self.detector:  # after large frames, an ordinary one
                await self._go_home(h)
        assert h.where is not None
        out: Served = await h.where.call(_child_serve, h.sid, frame)
        h.wants_detection = out.wants_detection
        if h.where is self.detector and not (out.wants_detection or big):
            await self._go_home(h)
        return out

    async def _go_home(self, h: SessionHandle) -> None:
        home = h.child
        assert home is not None
        if home.exited():  # its home died meanwhile: a new home, the least loaded
            home.n_sessions -= 1
            home = await self._least_loaded()
            home.n_sessions += 1
            h.child = home
        await self._move(h, home)

    async def open_upload(
        self, jid: str, paths: list[Path], max_pixels: int
    ) -> tuple[UploadHandle, int | None, float]:
        """Open an upload where it is tracked (it reads the saved files itself).

        With a detection process, uploads run there: they are batch work at the lower CPU
        priority, so a long upload never slows the live sessions down; without one, in the
        least-loaded child.
        """
        if self.detector is not None:
            child = await self._detector()
            child.n_sessions += 1
            try:
                n_total, fps = await child.call(_child_upload_open, jid, paths, max_pixels)
            except BaseException:
                child.n_sessions -= 1
                raise
        else:
            child, (n_total, fps) = await self._place(_child_upload_open, jid, paths, max_pixels)
        return UploadHandle(self, jid, None, child), n_total, fps

    async def close_upload(self, handle: UploadHandle) -> None:
        """Release an upload's frame source and drop its state in its child."""
        await self._release(handle.child, _child_upload_close, handle.jid)

    async def close(self, handle: SessionHandle) -> None:
        """Drop a session's state where it is and uncount it at home."""
        assert handle.child is not None
        handle.child.n_sessions -= 1
        if handle.where is not None:
            handle.where.post(_child_close, handle.sid)  # not waited for (see _release)

    def shutdown(self) -> None:
        """Stop the children (each exits when its channel closes)."""
        for c in [*self.children, *([self.detector] if self.detector else [])]:
            c.close()


# -- child process side (module state exists only in the compute child) ----------------------

_MODEL: Any = None
_SESSIONS: dict[str, HostedSession] = {}
_UPLOADS: dict[str, UploadJob] = {}


def _child_main(conn: Any, model_path: Path | None, nice: int = 0) -> None:
    """Serve calls from the parent until it closes the channel."""
    global _MODEL
    import signal

    from service.core.model import default_model_path, load_model

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl+C reaches the whole group: the
    # parent shuts down and closes the channel, which ends this loop
    if nice:
        os.nice(nice)
    cv2.setNumThreads(1)
    # never build: the parent does that (a child that cannot load dies, and the parent's
    # start() sees ComputeLost)
    _MODEL = load_model(model_path if model_path is not None else default_model_path())
    try:
        TrackingSession.warm_up(_MODEL)
    except Exception:  # only a first-frame cost is at stake: never fail to start for it
        log.exception("compute process warm-up failed (serving without it)")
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


def _child_open(sid: str, options: SessionOptions, spec: FrameSpec, reply: ReplyOptions) -> None:
    cal = dict(options.calibration) if options.calibration else None
    _SESSIONS[sid] = HostedSession(TrackingSession(_MODEL, options), spec, reply, cal)


def _child_call(sid: str, method: str, *args: Any) -> Any:
    return getattr(_SESSIONS[sid].session, method)(*args)


def _child_serve(sid: str, frame: Frame) -> Served:
    return serve_frame(_SESSIONS[sid], frame)


def _child_export(sid: str) -> tuple[bytes, FrameSpec, ReplyOptions, dict[str, Any] | None]:
    h = _SESSIONS.pop(sid)
    return h.session.export_state(), h.spec, h.reply, h.calibration


def _child_import(
    sid: str, state: tuple[bytes, FrameSpec, ReplyOptions, dict[str, Any] | None]
) -> None:
    data, spec, reply, cal = state
    _SESSIONS[sid] = HostedSession(TrackingSession.from_state(_MODEL, data), spec, reply, cal)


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
