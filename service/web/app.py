"""The FastAPI app: ``/v1/track`` WebSocket streaming, ``/v1/track/file`` upload, health, metrics.

Build it with :func:`create_app` (tests, embedding) or let uvicorn call :func:`app_factory`
(``uvicorn --factory service.web.app:app_factory``, which is what ``facetrack serve`` does). The
lifespan loads the shared model once per process; each connection owns one
:class:`~service.session.TrackingSession`, created at the hello and dropped at close. The
numerical work (decode, track, FAP mapping, FBA coding) runs in a small thread pool, one frame
of a session at a time, so the event loop only moves bytes.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import logging
import tempfile
import time
import uuid
from collections import deque
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import cv2
from fastapi import FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import JSONResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.background import BackgroundTask
from starlette.types import ASGIApp, Receive, Scope, Send
from starlette.websockets import WebSocketDisconnect

from service.session import SessionOptions

from .compute import (
    IMAGE_SUFFIXES,
    ComputeLost,
    Frame,
    ProcessHost,
    ReplyOptions,
    Served,
    SessionHandle,
    ThreadHost,
    UploadHandle,
)
from .frames import FrameError, FrameSpec, check_payload, image_size, sniff_upload
from .metrics import CONTENT_TYPE_LATEST, Metrics
from .origins import OriginGuard
from .protocol import (
    PROTOCOL_VERSION,
    CalibrationReply,
    CloseCode,
    Control,
    EndReply,
    ErrorCode,
    ErrorReply,
    FbaOptions,
    FrameEncoding,
    FrameFlag,
    Hello,
    Mode,
    Ready,
    UploadDone,
    UploadProgress,
    unpack_frame,
)
from .rooms import Publication, PublisherInfo, RoomHub, serve_watcher
from .settings import WebSettings, compute_processes, n_workers, settings_from_env
from .webclient import add_web_client

__all__ = ["create_app", "app_factory", "load_service_model"]

log = logging.getLogger("facetrack.web")


def load_service_model(settings: WebSettings) -> Any:
    """Load the model the settings name, or the default one (built first if absent)."""
    from service.core.model import ensure_model, load_model

    if settings.model_path is not None:
        return load_model(settings.model_path)
    return ensure_model()


def _model_file(settings: WebSettings) -> Path:
    from service.settings import default_model_path  # no numerical imports needed for this

    return settings.model_path or default_model_path()


class _Gate:
    """Per-process session count against ``max_sessions`` (a count, not a registry)."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.n_open = 0

    def try_enter(self) -> bool:
        if self.n_open >= self.limit:
            return False
        self.n_open += 1
        return True

    def leave(self) -> None:
        self.n_open -= 1


def _process_host(settings: WebSettings, n_compute: int, inline_model: Any = None
                  ) -> ProcessHost:
    return ProcessHost(
        settings.model_path,
        n_compute,
        n_detect=settings.detect_processes,
        detect_nice=settings.detect_nice,
        heavy_pixels=settings.heavy_pixels,
        inline_model=inline_model,
    )


def create_app(settings: WebSettings | None = None, *, model: Any = None) -> FastAPI:
    """Build the service.

    Parameters
    ----------
    settings : WebSettings, optional
        Limits and knobs; default :func:`settings_from_env` (read now, not at import).
    model : ActiveModel, optional
        An already loaded model to share (tests); default: the lifespan loads
        ``settings.model_path`` or the default model.

    Returns
    -------
    FastAPI
    """
    settings = settings if settings is not None else settings_from_env()
    metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if n_workers(settings) > 1 or settings.compute == "inline":
            cv2.setNumThreads(1)  # one core per worker process; no nested thread pools
        pool = ThreadPoolExecutor(settings.compute_threads, thread_name_prefix="facetrack-track")
        n_compute = compute_processes(settings)
        loop = asyncio.get_running_loop()
        host: ThreadHost | ProcessHost
        if settings.compute == "inline":
            loaded = model
            if loaded is None:
                loaded = await loop.run_in_executor(pool, load_service_model, settings)
            host = _process_host(settings, 1, inline_model=loaded)
            await host.start()
        elif settings.compute == "process":
            # The compute processes load the model themselves (they never build it); this
            # process needs none, unless the file is missing and must be built first.
            if model is None and not _model_file(settings).exists():
                await loop.run_in_executor(pool, load_service_model, settings)
            host = _process_host(settings, n_compute)
            try:
                await host.start()
            except ComputeLost:
                host.shutdown()
                if model is not None or settings.model_path is not None:
                    raise
                # an outdated default model: rebuilt here once, then loaded by the children
                log.warning("compute processes could not load the model; rebuilding it")
                await loop.run_in_executor(pool, load_service_model, settings)
                host = _process_host(settings, n_compute)
                await host.start()
        else:
            loaded = model
            if loaded is None:
                loaded = await loop.run_in_executor(pool, load_service_model, settings)
            host = ThreadHost(loaded, pool)
        relay = None
        if settings.rooms_redis_url:
            from .relay import RedisRelay

            relay = RedisRelay(settings.rooms_redis_url, app.state.rooms, settings, metrics)
            await relay.start()
            app.state.rooms.relay = relay
        app.state.ready = True
        app.state.host = host
        try:
            yield
        finally:
            app.state.ready = False
            if relay is not None:
                await relay.stop()
            host.shutdown()
            pool.shutdown(wait=True, cancel_futures=True)

    app = FastAPI(
        title="facetrack",
        version="0.1.0",
        summary="CANDIDE-3 face tracking with MPEG-4 FBA output",
        description="WebSocket protocol: see docs/protocol.md (`/v1/track`).",
        lifespan=lifespan,
        docs_url=None,  # served by add_web_client with local assets (no CDN)
        redoc_url=None,
    )
    add_web_client(app)
    app.state.settings = settings
    app.state.metrics = metrics
    if settings.protect_docs_metrics and settings.api_keys:
        app.add_middleware(DocsMetricsKey, api_keys=settings.api_keys)
    app.state.gate = _Gate(settings.max_sessions)
    app.state.rooms = RoomHub(settings.max_watcher_queue)
    app.state.ready = False
    app.add_middleware(OriginGuard, allowed=settings.allowed_origins)

    @app.get("/healthz", tags=["health"])
    async def healthz() -> dict[str, str]:
        """Liveness: the process answers."""
        return {"status": "ok"}

    @app.get("/readyz", tags=["health"])
    async def readyz() -> JSONResponse:
        """Readiness: the model is loaded (by every compute process) and a session slot is free."""
        gate: _Gate = app.state.gate
        ready = app.state.ready and gate.n_open < gate.limit
        body = {"ready": ready, "sessions": gate.n_open, "max_sessions": gate.limit}
        return JSONResponse(body, status_code=200 if ready else 503)

    @app.get("/metrics", tags=["health"])
    async def get_metrics() -> Response:
        """Prometheus metrics: sessions, frames, drops, re-initialisations, latencies."""
        return Response(metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @app.websocket("/v1/track")
    async def track_ws(ws: WebSocket) -> None:
        await ws.accept()
        await _Connection(ws, app).run()

    @app.websocket("/v1/rooms/{room}")
    async def room_ws(ws: WebSocket, room: str) -> None:
        await ws.accept()
        await serve_watcher(ws, room, app.state.rooms, settings, metrics)

    @app.post(
        "/v1/track/file",
        tags=["track"],
        response_class=StreamingResponse,
        openapi_extra=_UPLOAD_OPENAPI,
    )
    async def track_file(request: Request) -> StreamingResponse:
        """Track an uploaded video or image sequence; streams NDJSON progress and results.

        Multipart fields: ``files`` (one video, or images in order) and ``options`` (JSON,
        :class:`UploadOptions`). The response is ``application/x-ndjson``: ``progress`` lines,
        one ``frame`` line per frame, and a last ``done`` line with the ``.fba`` (base64).
        """
        _check_http_key(settings, request)
        length = int(request.headers.get("content-length") or 0)
        if length > settings.max_upload_bytes:
            raise HTTPException(413, f"upload of {length} bytes; limit {settings.max_upload_bytes}")
        # a body that stalls for body_timeout_s is answered 408 (slow-body connections)
        request = Request(request.scope, _timed_receive(request.receive, settings.body_timeout_s))
        tmp = tempfile.TemporaryDirectory(prefix="facetrack-upload-")
        job: UploadHandle | None = None
        try:
            paths, options = await _save_upload(request, Path(tmp.name), settings)
            opened = await _open_upload(app, paths, options)
        except BaseException:
            tmp.cleanup()
            raise
        if isinstance(opened, bytes):  # refused before any frame: one error line
            tmp.cleanup()
            return StreamingResponse(iter([opened]), media_type="application/x-ndjson")
        job = opened[0]
        metrics.uploads.inc()

        async def cleanup() -> None:  # also when the stream never starts (client gone)
            with contextlib.suppress(Exception):
                await asyncio.shield(job.close())
            tmp.cleanup()

        return StreamingResponse(
            _upload_stream(app, opened, options, tmp),
            media_type="application/x-ndjson",
            background=BackgroundTask(cleanup),
        )

    return app


def app_factory() -> FastAPI:
    """Uvicorn factory (``--factory``): settings from the environment of the worker."""
    return create_app(settings_from_env())


# --------------------------------------------------------------------------------------------
# WebSocket sessions


class _Closed(Exception):
    """The session is over; ``code``/``reason`` say how (``code=None``: socket is gone)."""

    def __init__(self, code: int | None, reason: str = "") -> None:
        super().__init__(reason)
        self.code = code
        self.reason = reason


class _Connection:
    """The event-loop side of one WebSocket: receive, buffer, hand frames to the pool, reply."""

    def __init__(self, ws: WebSocket, app: FastAPI) -> None:
        self.ws = ws
        self.settings: WebSettings = app.state.settings
        self.metrics: Metrics = app.state.metrics
        self.gate: _Gate = app.state.gate
        self.host: ThreadHost | ProcessHost = app.state.host
        self.rooms: RoomHub = app.state.rooms
        self.pub: Publication | None = None  # the room this session publishes to
        self.room_claim: str | None = None
        self.room_splice_first = False  # a resumed stream's first chunk has no stuffing byte
        self.send_lock = asyncio.Lock()
        self.session: SessionHandle | None = None
        self.hello: Hello | None = None
        self.spec: FrameSpec | None = None
        self.session_id = ""
        self.n_dropped = 0
        self.n_frames = 0
        self.n_errors = 0
        self.last_seq = -1
        self.last_ts_in: int | None = None
        self.last_ts_done: int | None = None
        self.pending_reset = False
        self.calibration: dict[str, Any] | None = None
        # live mode: one slot; lossless mode: a bounded queue (None = end of input)
        self.slot: Frame | None = None
        self.slot_event = asyncio.Event()
        self.input_done = False
        self.queue: asyncio.Queue[Frame | None] = asyncio.Queue(maxsize=self.settings.max_queue)

    # -- sending -------------------------------------------------------------------------

    async def _send(self, text: str, data: bytes | None = None) -> None:
        """Send a text message (and its binary companion) or raise ``_Closed`` (4009/gone)."""
        try:
            async with asyncio.timeout(self.settings.send_timeout_s):
                async with self.send_lock:
                    await self.ws.send_text(text)
                    if data:
                        await self.ws.send_bytes(data)
        except TimeoutError:
            raise _Closed(CloseCode.NOT_READING, "client is not reading replies") from None
        except (WebSocketDisconnect, RuntimeError, OSError):
            raise _Closed(None) from None

    async def _error(self, code: ErrorCode, message: str, seq: int | None = None) -> None:
        self.n_errors += 1
        self.metrics.frame_errors.labels(code=str(code)).inc()
        await self._send(ErrorReply(code=code, message=message, seq=seq).model_dump_json())

    async def _close(self, code: int, reason: str) -> None:
        # a client that is not reading (4009) cannot take the close frame either: do not wait
        # for it (the connection's protocol then aborts the transport)
        wait = 0.1 if code == CloseCode.NOT_READING else 1.0
        self.metrics.sessions_closed.labels(code=str(int(code))).inc()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(wait):
                await self.ws.close(code=code, reason=reason.encode()[:120].decode(errors="ignore"))

    # -- lifecycle -----------------------------------------------------------------------

    async def run(self) -> None:
        """Serve the connection to its end; never raises for the client's misbehaviour."""
        try:
            await self._serve()
        except _Closed as closed:
            if closed.code is not None:
                await self._close(closed.code, closed.reason)
        except ComputeLost as exc:  # the session's compute process died (crash, OOM kill)
            log.error("session %s: %s", self.session_id, exc)
            self.metrics.compute_lost.inc()
            await self._close(CloseCode.INTERNAL_ERROR, "compute process lost; resume the session")
        except Exception:  # a bug: log it, tell the client, keep the server up
            log.exception("session %s failed", self.session_id)
            await self._close(CloseCode.INTERNAL_ERROR, "internal error")
        finally:
            if self.pub is not None:
                self.pub.leave()  # watchers get the end chunk and close 1000
            elif self.room_claim is not None:
                self.rooms.release(self.room_claim, self.session_id)
            if self.session is not None:
                with contextlib.suppress(Exception):
                    await asyncio.shield(self.session.close())
            self.session = None
            self.slot = None

    async def _serve(self) -> None:
        hello = await self._receive_hello()
        self.session_id = hello.resume.session_id if hello.resume is not None else uuid.uuid4().hex
        if hello.room is not None:
            if not await self.rooms.claim(hello.room, self.session_id):
                await self._refuse(
                    CloseCode.ROOM_BUSY, f"room {hello.room} already has a publisher", "room_busy"
                )
            self.room_claim = hello.room
        if not self.gate.try_enter():
            self.metrics.sessions_refused.labels(reason="busy").inc()
            raise _Closed(CloseCode.TRY_AGAIN_LATER, f"server has {self.gate.limit} sessions")
        self.metrics.sessions_active.inc()
        self.metrics.sessions_total.labels(mode=str(hello.mode)).inc()
        try:
            await self._start(hello)
            await self._stream(hello)
        finally:
            self.gate.leave()
            self.metrics.sessions_active.dec()

    async def _receive_hello(self) -> Hello:
        s = self.settings
        try:
            async with asyncio.timeout(s.idle_timeout_s):
                msg = await self.ws.receive()
        except TimeoutError:
            raise _Closed(CloseCode.IDLE_TIMEOUT, "no hello received") from None
        if msg["type"] == "websocket.disconnect":
            raise _Closed(None)
        if msg.get("text") is None:
            self.metrics.sessions_refused.labels(reason="frame_before_hello").inc()
            raise _Closed(CloseCode.FRAME_BEFORE_HELLO, "the first message must be the JSON hello")
        try:
            hello = Hello.model_validate_json(msg["text"])
        except ValidationError as exc:
            detail = "; ".join(
                f"{'.'.join(str(p) for p in e['loc']) or 'hello'}: {e['msg']}" for e in exc.errors()
            )
            await self._refuse(CloseCode.BAD_HELLO, f"bad hello: {detail}", "bad_hello")
        if hello.protocol != PROTOCOL_VERSION:
            await self._refuse(
                CloseCode.UNSUPPORTED_VERSION,
                f"protocol {hello.protocol} not supported; this server speaks {PROTOCOL_VERSION}",
                "version",
            )
        if s.api_keys and hello.api_key not in s.api_keys:
            await self._refuse(CloseCode.UNAUTHORIZED, "missing or unknown api_key", "unauthorized")
        f = hello.frame
        raw = f.encoding in (FrameEncoding.GREY, FrameEncoding.BGR)
        if raw and (f.width is None or f.height is None):
            await self._refuse(
                CloseCode.BAD_HELLO,
                f"bad hello: frame.width and frame.height are required for {f.encoding}",
                "bad_hello",
            )
        if (f.width is None) != (f.height is None):
            await self._refuse(
                CloseCode.BAD_HELLO,
                "bad hello: give both frame.width and frame.height",
                "bad_hello",
            )
        if f.width is not None and f.height is not None and f.width * f.height > s.max_pixels:
            await self._refuse(
                CloseCode.BAD_HELLO,
                f"bad hello: {f.width}x{f.height} exceeds max_pixels {s.max_pixels}",
                "bad_hello",
            )
        if hello.fba.mask is not None and any(not 1 <= m <= 68 for m in hello.fba.mask):
            await self._refuse(
                CloseCode.BAD_HELLO, "bad hello: fba.mask FAPs are 1-68", "bad_hello"
            )
        return hello

    async def _refuse(self, code: CloseCode, reason: str, label: str) -> None:
        self.metrics.sessions_refused.labels(reason=label).inc()
        with contextlib.suppress(_Closed):
            await self._send(json.dumps({"type": "close", "code": int(code), "reason": reason}))
        raise _Closed(code, reason)

    async def _start(self, hello: Hello) -> None:
        self.hello = hello
        self.spec = FrameSpec(
            hello.frame.encoding,
            hello.frame.width,
            hello.frame.height,
            self.settings.max_pixels,
            self.settings.max_jpeg_scans,
            self.settings.reduced_decode,
        )
        options = session_options(hello.fps, hello.fba, hello.calibration,
                                  self.settings.fine_landmarks)
        o = hello.outputs
        reply = ReplyOptions(json_params=o.json_params, points=o.points, fap=o.fap, fba=o.fba,
                             landmarks=o.landmarks)
        try:
            self.session = await self.host.open(uuid.uuid4().hex, options, self.spec, reply)
        except ValueError as exc:  # the tracker refused an option: the calibration
            field = "calibration" if hello.calibration is not None else "hello"
            await self._refuse(CloseCode.BAD_HELLO, f"bad hello: {field}: {exc}", "bad_hello")
        session = self.session
        assert session is not None  # opened, or _refuse raised
        header = b""
        if hello.resume is not None:
            r = hello.resume
            self.n_frames, self.n_dropped, self.last_seq = r.n_frames, r.n_dropped, r.last_seq
            # no header; the first chunk continues the client's file and its stream clock
            await session.resume(r.fba_t0_ms, r.fba_next_pts_ms)
        else:
            header = await session.header()
        self.calibration = dict(hello.calibration) if hello.calibration else None
        fba = header if hello.outputs.fba else b""
        ready = Ready(
            session_id=self.session_id,
            mode=hello.mode,
            resumed=hello.resume is not None,
            fba_header_bytes=len(fba),
            max_message_bytes=self.settings.max_message_bytes,
            max_pixels=self.settings.max_pixels,
            max_fps=self.settings.max_fps,
            max_queue=self.settings.max_queue,
            idle_timeout_s=self.settings.idle_timeout_s,
        )
        await self._send(ready.model_dump_json(), fba)
        if hello.room is not None:
            fps = max(1, round(hello.fps * 16)) / 16  # what the stream codes
            info = PublisherInfo(hello.room, self.session_id, fps, await session.fapu())
            self.pub = self.rooms.publish(info)
            self.room_claim = None
            self.room_splice_first = hello.resume is not None

    async def _stream(self, hello: Hello) -> None:
        worker = asyncio.create_task(self._process_loop(hello))
        try:
            end_code = await self._receive_loop(hello, worker)
        except BaseException:
            worker.cancel()
            with contextlib.suppress(BaseException):
                await worker
            raise
        # input is over: let the worker finish what is queued (lossless) or the slot (live)
        if hello.mode is Mode.LOSSLESS:
            await self._put(None, worker)
        else:
            self.input_done = True
            self.slot_event.set()
        await worker  # re-raises _Closed from the worker
        assert self.session is not None
        end = await self.session.end()
        fba = end if hello.outputs.fba else b""
        reply = EndReply(
            n_frames=self.n_frames,
            n_dropped=self.n_dropped,
            n_errors=self.n_errors,
            fba_bytes=len(fba),
        )
        await self._send(reply.model_dump_json(), fba)
        raise _Closed(end_code[0], end_code[1])

    async def _put(self, item: Frame | None, worker: asyncio.Task[None]) -> None:
        """Queue a lossless frame; while the queue is full, reading stops (backpressure)."""
        put = asyncio.ensure_future(self.queue.put(item))
        done, _ = await asyncio.wait({put, worker}, return_when=asyncio.FIRST_COMPLETED)
        if put not in done:  # the worker died (client not reading, gone): give up
            put.cancel()
            await worker  # raises its _Closed

    async def _receive_loop(self, hello: Hello, worker: asyncio.Task[None]) -> tuple[int, str]:
        """Read messages until the client ends; returns the close code and reason to use."""
        s = self.settings
        assert self.spec is not None
        while True:
            receive = asyncio.ensure_future(self.ws.receive())
            done, _ = await asyncio.wait(
                {receive, worker}, timeout=s.idle_timeout_s, return_when=asyncio.FIRST_COMPLETED
            )
            if receive not in done:
                receive.cancel()
                with contextlib.suppress(BaseException):
                    await receive
                if worker in done:
                    await worker  # raises the worker's _Closed (or its bug)
                    raise _Closed(CloseCode.INTERNAL_ERROR, "worker stopped")
                return CloseCode.IDLE_TIMEOUT, f"nothing received for {s.idle_timeout_s:g} s"
            msg = receive.result()
            if msg["type"] == "websocket.disconnect":
                raise _Closed(None)
            t_recv = time.perf_counter()
            data = msg.get("bytes")
            if data is None:
                text = msg.get("text") or ""
                try:
                    control = Control.model_validate_json(text)
                except ValidationError:
                    await self._error(
                        ErrorCode.EXPECTED_BINARY,
                        "expected a binary frame or a control message {'type': 'end'|'reset'}",
                    )
                    continue
                if control.type == "end":
                    return CloseCode.NORMAL, "session ended"
                self.pending_reset = True
                continue
            if len(data) > s.max_message_bytes:
                raise _Closed(
                    CloseCode.MESSAGE_TOO_BIG,
                    f"message of {len(data)} bytes; limit {s.max_message_bytes}",
                )
            try:
                seq, flags, ts, payload = unpack_frame(data)
            except ValueError as exc:
                await self._error(ErrorCode.EMPTY_MESSAGE, str(exc))
                continue
            if self.last_ts_in is not None and ts <= self.last_ts_in:
                await self._error(
                    ErrorCode.TIMESTAMP_BACKWARDS,
                    f"timestamp_ms must increase: {ts} after {self.last_ts_in}",
                    seq,
                )
                continue
            try:
                width, height = check_payload(self.spec, payload)
            except FrameError as exc:
                await self._error(exc.code, str(exc), seq)
                continue
            self.last_ts_in = ts
            if self.pending_reset:
                flags |= FrameFlag.RESET
                self.pending_reset = False
            frame = Frame(seq, flags, ts, bytes(payload), t_recv, checked=(width, height))
            if hello.mode is Mode.LOSSLESS:
                await self._put(frame, worker)
            else:
                if self.slot is not None:
                    self._drop()
                self.slot = frame
                self.slot_event.set()

    def _drop(self) -> None:
        self.n_dropped += 1
        self.metrics.drops.inc()

    async def _next_frame(self, hello: Hello) -> Frame | None:
        if hello.mode is Mode.LOSSLESS:
            return await self.queue.get()
        while self.slot is None:
            if self.input_done:
                return None
            self.slot_event.clear()
            await self.slot_event.wait()
        frame, self.slot = self.slot, None
        return frame

    async def _process_loop(self, hello: Hello) -> None:
        period = 1.0 / self.settings.max_fps if self.settings.max_fps > 0 else 0.0
        next_start = 0.0
        m = self.metrics
        frames_metric = m.frames.labels(mode=str(hello.mode))
        want_fba = hello.outputs.fba
        while True:
            if period:  # the per-session frame-rate limit: live drops, lossless slows down
                wait = next_start - time.perf_counter()
                if wait > 0:
                    await asyncio.sleep(wait)
            frame = await self._next_frame(hello)
            if frame is None:
                return
            next_start = time.perf_counter() + period
            assert self.session is not None
            pub = self.pub
            if pub is not None:
                if pub.take_intra_request():  # a watcher joined: start it at an intra frame
                    frame.flags |= FrameFlag.INTRA
                frame.snapshot = pub.needs_snapshot
            try:
                out = await self.session.track(frame)
            except FrameError as exc:
                await self._error(exc.code, str(exc), frame.seq)
                continue
            self.n_frames += 1
            self.last_seq = frame.seq
            self.last_ts_done = frame.timestamp_ms
            frames_metric.inc()
            m.track_time.observe(out.track_ms / 1000.0)
            if out.reinit:
                m.reinits.inc()
            latency_ms = (time.perf_counter() - frame.t_recv) * 1000.0
            m.latency.observe(latency_ms / 1000.0)
            reply = self._reply(out, latency_ms)
            await self._send(reply, out.chunk if want_fba else b"")
            if pub is not None:
                self._publish(pub, frame, out)
            if out.calibration is not None:
                self.calibration = out.calibration
                await self._send(CalibrationReply(calibration=out.calibration).model_dump_json())

    def _publish(self, pub: Publication, frame: Frame, out: Served) -> None:
        """Hand one frame to the room (never waits; see service.web.rooms)."""
        chunk = out.chunk
        if self.room_splice_first:  # the room splices at byte 1 of an intra chunk
            chunk = b"\x7f" + chunk
            self.room_splice_first = False
        meta = {"seq": frame.seq, "timestamp_ms": frame.timestamp_ms, "status": out.status}
        pub.frame(meta, chunk, out.intra, out.tail)
        if (
            pub.needs_snapshot
            and out.status == "tracking"
            and self.spec is not None
            and self.spec.encoding is FrameEncoding.JPEG
            and out.points
        ):
            # the most neutral, frontal frame of the first tracked ones textures the far end
            try:
                d = json.loads(out.reply_json + "}")
                pose, aus = d.get("pose") or {}, d.get("action_units") or {}
                score = sum(abs(v) for v in aus.values()) + 2 * sum(
                    abs(pose.get(k, 0.0)) for k in ("rx", "ry", "rz")
                )
            except ValueError:
                score = 0.0
            width, height = image_size(FrameEncoding.JPEG, frame.payload)
            pub.offer_snapshot(
                score,
                lambda: json.dumps(
                    {
                        "type": "snapshot",
                        "jpeg_base64": base64.b64encode(frame.payload).decode("ascii"),
                        "width": width,
                        "height": height,
                        "points": out.points,
                    }
                ),
            )

    def _reply(self, out: Served, latency_ms: float) -> str:
        """The frame reply: the compute side's JSON plus this connection's fields.

        Equal to ``FrameReply.model_dump_json(exclude_none=True)``, without pydantic.
        """
        ts = "" if self.last_ts_done is None else f',"last_timestamp_ms":{self.last_ts_done}'
        t0, next_pts = out.clock
        return (
            f'{out.reply_json},"latency_ms":{round(latency_ms, 3)!r},'
            f'"n_dropped":{self.n_dropped},"resume":{{"session_id":{json.dumps(self.session_id)},'
            f'"n_frames":{self.n_frames},"n_dropped":{self.n_dropped},'
            f'"last_seq":{self.last_seq}{ts},"fba_t0_ms":{int(t0)},'
            f'"fba_next_pts_ms":{float(next_pts)!r}}}}}'
        )


def session_options(
    fps: float, fba: FbaOptions, calibration: dict[str, Any] | None,
    fine_landmarks: bool = True,
) -> SessionOptions:
    """Turn protocol options into a session's options (the one place that does).

    ``fine_landmarks`` is the server's setting (``FACETRACK_FINE_LANDMARKS``).
    """
    return SessionOptions(
        fps=fps,
        intra_period=fba.intra_period,
        fap_quant=fba.fap_quant,
        fap_mask=tuple(fba.mask) if fba.mask is not None else None,
        calibration=calibration,
        fine_landmarks=fine_landmarks,
    )


# --------------------------------------------------------------------------------------------
# HTTP upload


class UploadOptions(BaseModel):
    """The ``options`` form field of ``POST /v1/track/file`` (JSON)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    fps: float | None = Field(
        default=None, gt=0, le=240, description="Frame rate (default: the video's, or 25)."
    )
    fba: FbaOptions = Field(default_factory=FbaOptions)
    calibration: dict[str, Any] | None = None
    points: bool = Field(default=False, description="Include the projected mesh points.")
    landmarks: bool = Field(default=False, description="Include the 68 iBUG points (landmarks).")
    max_frames: int | None = Field(default=None, ge=1, description="Track at most this many.")


_UPLOAD_OPENAPI: dict[str, Any] = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["files"],
                    "properties": {
                        "files": {
                            "type": "array",
                            "items": {"type": "string", "format": "binary"},
                            "description": "One video file, or images in frame order.",
                        },
                        "options": {"type": "string", "description": "UploadOptions as JSON."},
                    },
                }
            }
        },
    },
    "responses": {
        "200": {"description": "NDJSON: progress, frame, done lines (see docs/protocol.md)."}
    },
}


def _key_of(headers: Any) -> str | None:
    """The API key a request carries: ``X-API-Key``, ``Bearer`` or Basic (key as password)."""
    key = headers.get("x-api-key")
    if key is not None:
        return str(key)
    auth = str(headers.get("authorization", ""))
    scheme, _, value = auth.partition(" ")
    if scheme.lower() == "bearer":
        return value.strip()
    if scheme.lower() == "basic":
        with contextlib.suppress(ValueError, UnicodeDecodeError):
            return base64.b64decode(value.strip(), validate=True).decode().partition(":")[2]
    return None


def _check_http_key(settings: WebSettings, request: Request) -> None:
    if not settings.api_keys:
        return
    if _key_of(request.headers) not in settings.api_keys:
        raise HTTPException(401, "missing or unknown API key (X-API-Key header)")


#: Paths :class:`DocsMetricsKey` protects (``FACETRACK_PROTECT_DOCS_METRICS``).
PROTECTED_PATHS = ("/metrics", "/docs", "/redoc", "/openapi.json")


class DocsMetricsKey:
    """ASGI middleware: ``/metrics`` and the OpenAPI docs need an API key.

    Any path equal to or under :data:`PROTECTED_PATHS` answers 401 (with
    ``WWW-Authenticate: Basic``, so a browser asks for the key as a password) unless the
    request carries an accepted key. Everything else passes through untouched.
    """

    def __init__(self, app: ASGIApp, api_keys: frozenset[str]) -> None:
        self.app = app
        self.api_keys = api_keys

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http" and _protected(scope.get("path", "")):
            from starlette.datastructures import Headers

            if _key_of(Headers(scope=scope)) not in self.api_keys:
                response = JSONResponse(
                    {"detail": "API key required (X-API-Key, Bearer, or Basic password)"},
                    status_code=401,
                    headers={"WWW-Authenticate": 'Basic realm="facetrack"'},
                )
                await response(scope, receive, send)
                return
        await self.app(scope, receive, send)


def _protected(path: str) -> bool:
    return any(path == p or path.startswith(p + "/") for p in PROTECTED_PATHS)


def _timed_receive(receive: Receive, timeout_s: float) -> Receive:
    """``receive`` that answers 408 when the client sends nothing for ``timeout_s``."""

    async def timed() -> Any:
        try:
            async with asyncio.timeout(timeout_s):
                return await receive()
        except TimeoutError:
            raise HTTPException(408, f"upload body stalled for {timeout_s:g} s") from None

    return timed


async def _save_upload(
    request: Request, folder: Path, settings: WebSettings
) -> tuple[list[Path], UploadOptions]:
    """Write the uploaded files to ``folder``; returns their paths (in order) and options.

    Raises
    ------
    HTTPException
        413 (too large), 422 (bad options, no files), 408 (the body stalled).
    """
    paths: list[Path] = []
    total = 0
    async with request.form(max_files=settings.max_upload_frames) as form:
        raw_options = form.get("options")
        try:
            options = UploadOptions.model_validate_json(
                raw_options if isinstance(raw_options, str) and raw_options else "{}"
            )
        except ValidationError as exc:
            raise HTTPException(422, f"bad options: {exc.errors()}") from None
        for i, item in enumerate(form.getlist("files")):
            if isinstance(item, str):
                raise HTTPException(422, "files must be file parts")
            suffix = Path(item.filename or "").suffix.lower() or ".bin"
            path = folder / f"{i:06d}{suffix}"
            with path.open("wb") as out:
                while chunk := await item.read(1 << 20):
                    total += len(chunk)
                    if total > settings.max_upload_bytes:
                        raise HTTPException(413, f"upload over {settings.max_upload_bytes} bytes")
                    out.write(chunk)
            paths.append(path)
    if not paths:
        raise HTTPException(422, "no files uploaded (multipart field 'files')")
    return paths, options


_Opened = tuple[UploadHandle, int | None, float, float, bytes]


async def _open_upload(app: FastAPI, paths: list[Path], options: UploadOptions) -> _Opened | bytes:
    """Open an upload's frames and session before the response starts.

    Returns the job, frame count (or None), the video's fps, the fps used and the FBA header;
    or one NDJSON error line (``bad_upload``, ``too_many_pixels``) when the files are not
    a video or images the service tracks.

    Raises
    ------
    HTTPException
        422 when the options cannot be used (a calibration the tracker refuses).
    """
    settings: WebSettings = app.state.settings
    host: ThreadHost | ProcessHost = app.state.host
    if len(paths) == 1 and paths[0].suffix not in IMAGE_SUFFIXES:  # a video, by its content
        with paths[0].open("rb") as f:
            if sniff_upload(f.read(512)) is None:
                return _line({"type": "error", "code": "bad_upload",
                              "message": "not a video or image file (recognised: mp4/mov, "
                              "mkv/webm, avi, mpeg, flv, ogg, y4m, gif, h264; jpeg, png, bmp, "
                              "pgm/ppm, tiff)"})  # fmt: skip
    try:
        # decoding and tracking run where the sessions do (a compute process by default)
        job, n_total, video_fps = await host.open_upload(
            uuid.uuid4().hex, paths, settings.max_pixels
        )
    except FrameError as exc:
        return _line({"type": "error", "code": str(exc.code), "message": str(exc)})
    except ValueError as exc:
        return _line({"type": "error", "code": "bad_upload", "message": str(exc)})
    fps = options.fps or video_fps or 25.0
    try:
        header = await job.start(session_options(fps, options.fba, options.calibration,
                                                 settings.fine_landmarks))
    except ValueError as exc:
        with contextlib.suppress(Exception):
            await asyncio.shield(job.close())
        field = "calibration" if options.calibration is not None else "options"
        raise HTTPException(422, f"bad options: {field}: {exc}") from None
    except BaseException:
        with contextlib.suppress(Exception):
            await asyncio.shield(job.close())
        raise
    return job, n_total, video_fps, fps, header


async def _upload_stream(
    app: FastAPI, opened: _Opened, options: UploadOptions, tmp: tempfile.TemporaryDirectory[str]
) -> AsyncIterator[bytes]:
    settings: WebSettings = app.state.settings
    metrics: Metrics = app.state.metrics
    job, n_total, _, fps, header = opened
    try:
        limit = min(options.max_frames or settings.max_upload_frames, settings.max_upload_frames)
        if n_total is not None:
            n_total = min(n_total, limit)
        chunks: deque[bytes] = deque([header])
        yield _line(UploadProgress(n_done=0, n_total=n_total).model_dump())
        last_progress = time.perf_counter()
        i = 0
        while i < limit:
            try:
                step = await job.step(i, fps, options.points or options.landmarks)
            except (ValueError, FrameError) as exc:
                # the WebSocket's codes (too_many_pixels, undecodable, ...); bad_frame else
                code = str(exc.code) if isinstance(exc, FrameError) else "bad_frame"
                metrics.frame_errors.labels(code=code).inc()
                yield _line({"type": "error", "seq": i, "code": code, "message": str(exc)})
                i += 1
                continue
            if step is None:
                break
            metrics.frames.labels(mode="upload").inc()
            chunks.append(step.chunk)
            d = step.result.to_json(with_points=options.points or options.landmarks)
            if options.landmarks:
                d["landmarks"] = d.get("landmarks68")
            if not options.points:
                d.pop("points", None)
                d.pop("landmarks68", None)
            d.update(
                type="frame",
                seq=i,
                faps={str(k): v for k, v in step.faps.items()},
                fba_bytes=len(step.chunk),
                intra=step.intra,
                track_ms=round(step.track_ms, 3),
            )
            yield _line(d)
            i += 1
            if time.perf_counter() - last_progress > 0.5:
                last_progress = time.perf_counter()
                yield _line(UploadProgress(n_done=i, n_total=n_total).model_dump())
        end, calibration = await job.end()
        chunks.append(end)
        yield _line(UploadProgress(n_done=i, n_total=n_total).model_dump())
        done = UploadDone(
            n_frames=i,
            fps=fps,
            fba_base64=base64.b64encode(b"".join(chunks)).decode("ascii"),
            calibration=calibration,
        )
        yield _line(done.model_dump())
    except ComputeLost as exc:  # the compute process died mid-upload: say so, end cleanly
        log.error("upload: %s", exc)
        metrics.compute_lost.inc()
        yield _line({"type": "error", "code": "compute_lost", "message": str(exc)})
    finally:
        with contextlib.suppress(Exception):
            await asyncio.shield(job.close())  # releases the VideoCapture
        tmp.cleanup()


def _line(obj: dict[str, Any]) -> bytes:
    return (json.dumps(obj, separators=(",", ":")) + "\n").encode()
