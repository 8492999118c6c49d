"""Where a worker's sessions live and their frames are computed, off the event loop.

Two hosts with the same async interface (:class:`SessionHandle`):

``thread`` (default)
    The :class:`~service.session.TrackingSession` objects live in the worker process; frames
    run in a small thread pool. Cheapest hand-over, but the tracker's Python code and the
    event loop share the worker's GIL.
``process``
    Each worker starts one compute child process (spawned, with its own copy of the read-only
    model); that worker's sessions live there, keyed by session id, and are dropped when the
    connection closes. The event loop never waits for the GIL held by tracking code; frames
    and results cross a pipe (pickled, ~0.1 ms for a 640x480 JPEG).

Only numpy, OpenCV and the standard library are used in the compute functions; the child does
not import FastAPI.
"""

from __future__ import annotations

import asyncio
import multiprocessing
import time
from concurrent.futures import Executor, ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from service.session import SessionFrame, SessionOptions, TrackingSession

from .frames import FrameError, FrameSpec, decode_payload
from .protocol import ErrorCode, FrameFlag

__all__ = ["Frame", "Tracked", "track_frame", "ThreadHost", "ProcessHost", "SessionHandle"]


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


def track_frame(session: TrackingSession, spec: FrameSpec, frame: Frame) -> Tracked:
    """Decode, track, map and encode one frame (one call per session at a time).

    Raises
    ------
    FrameError
        The payload is refused or the tracker refuses the image.
    """
    t0 = time.perf_counter()
    image = decode_payload(spec, frame.payload)
    if frame.flags & FrameFlag.RESET:
        session.reset()
    if frame.flags & FrameFlag.INTRA:
        session.force_intra()
    n_reinits = session.n_reinits
    try:
        out = session.track(image, frame.timestamp_ms)
    except ValueError as exc:
        code = ErrorCode.TIMESTAMP_BACKWARDS if "timestamp" in str(exc) else ErrorCode.BAD_FRAME
        raise FrameError(code, f"tracker refused the frame: {exc}") from None
    ms = (time.perf_counter() - t0) * 1000.0
    return Tracked(out, ms, session.n_reinits > n_reinits, session.calibration())


class SessionHandle:
    """One session in a host: the async face of a TrackingSession."""

    def __init__(self, host: ThreadHost | ProcessHost, sid: str, local: TrackingSession | None):
        self._host = host
        self.sid = sid
        self._local = local

    async def _call(self, method: str, *args: Any) -> Any:
        if self._local is not None:
            return getattr(self._local, method)(*args)
        return await self._host.run(_child_call, self.sid, method, *args)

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

    async def track(self, spec: FrameSpec, frame: Frame) -> Tracked:
        """Run :func:`track_frame` for this session off the event loop."""
        if self._local is not None:
            return await self._host.run(track_frame, self._local, spec, frame)
        return await self._host.run(_child_track, self.sid, spec, frame)

    async def close(self) -> None:
        """Free the session's state."""
        self._local = None
        if isinstance(self._host, ProcessHost):
            await self._host.run(_child_close, self.sid)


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


class ProcessHost:
    """Sessions in one spawned child process that loads its own copy of the model."""

    def __init__(self, model_path: Path | None) -> None:
        ctx = multiprocessing.get_context("spawn")
        self.pool: Executor = ProcessPoolExecutor(
            1, mp_context=ctx, initializer=_child_init, initargs=(model_path,)
        )

    async def start(self) -> None:
        """Wait until the child has loaded the model."""
        await self.run(_child_ping)

    async def run(self, fn: Any, *args: Any) -> Any:
        """Run ``fn(*args)`` in the child."""
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    async def open(self, sid: str, options: SessionOptions) -> SessionHandle:
        """Create a session in the child."""
        await self.run(_child_open, sid, options)
        return SessionHandle(self, sid, None)

    def shutdown(self) -> None:
        """Stop the child."""
        self.pool.shutdown(wait=True, cancel_futures=True)


# -- child process side (module state exists only in the compute child) ----------------------

_MODEL: Any = None
_SESSIONS: dict[str, TrackingSession] = {}


def _child_init(model_path: Path | None) -> None:
    global _MODEL
    import cv2

    from service.core.model import ensure_model, load_model

    cv2.setNumThreads(1)
    _MODEL = load_model(model_path) if model_path is not None else ensure_model()


def _child_ping() -> bool:
    return _MODEL is not None


def _child_open(sid: str, options: SessionOptions) -> None:
    _SESSIONS[sid] = TrackingSession(_MODEL, options)


def _child_call(sid: str, method: str, *args: Any) -> Any:
    return getattr(_SESSIONS[sid], method)(*args)


def _child_track(sid: str, spec: FrameSpec, frame: Frame) -> Tracked:
    return track_frame(_SESSIONS[sid], spec, frame)


def _child_close(sid: str) -> int:
    _SESSIONS.pop(sid, None)
    return len(_SESSIONS)
